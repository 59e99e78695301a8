"""Arrays for one class of a snapshot: voxel vectors, view index, labels, splits; depth views
read on demand.

Training reads snapshots only (never the live store), so a model is always traceable to the
exact, hash-verified data it saw. What is resident is per object (voxels, labels, ratings)
plus the view index (object row, label, angles: ~50 B a view); the depth views stay in the
store's blobs and are read through ``training.loader`` (``ClassData.depth`` is a
``DepthViews``), so a class of 600 views per object costs what one of 20 does.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from dataset.core.fingerprint import keyed_rng
from dataset.core.schema import get_class
from dataset.snapshot import Snapshot, SnapshotError
from dataset.core.store import ChecksumError

if TYPE_CHECKING:
    from training.loader import DepthViews


@dataclass
class ClassData:
    class_name: str
    object_ids: list[str]
    split: np.ndarray          # (N,) train/dev/test
    voxels: np.ndarray         # (N, R, R, R) bool
    view_object: np.ndarray    # (M,) index into object_ids
    view_label: np.ndarray     # (M,) front / front-side / side / side-rear / rear
    view_angles: np.ndarray    # (M, 2) azimuth, elevation in degrees
    # (M, H, W) float16 as stored (z-depth, unit-cube units), background 0: a
    # ``training.loader.DepthViews`` read from the blobs by rows (or, in tests, an array)
    depth: "DepthViews | np.ndarray"
    attributes: list[str]      # the class's attributes in the schema's order
    labels: np.ndarray         # (N, 6) float32 binarized labels, NaN where a tie was dropped
    sentences: pd.DataFrame    # response_id, object (row in object_ids), text
    ratings: np.ndarray        # (N, 6) float32 mean human rating, 1..5, NaN where none
    # (M, 3, 3) float32 camera intrinsics of each view, as rendered (what ``hbeonet.sensor_noise``
    # corrupts the depth with), read like ``depth``; None where the blobs hold none
    intrinsics: "DepthViews | np.ndarray | None" = None

    def views(self) -> "DepthViews":
        """The depth views as a ``training.loader.DepthViews`` (arrays wrapped)."""
        from training.loader import as_views
        return as_views(self.depth, self.view_object, self.intrinsics)

    def soft_labels(self) -> np.ndarray:
        """Mean ratings rescaled to [0, 1] (1 -> 0, 3 -> 0.5, 5 -> 1): the targets of a
        ``:soft`` grounding variant. An object with no rating keeps its label (or NaN)."""
        soft = np.clip((self.ratings - 1.0) / 4.0, 0.0, 1.0).astype(np.float32)
        return np.where(np.isnan(soft), self.labels, soft).astype(np.float32)

    def rating_inputs(self) -> np.ndarray:
        """Mean ratings with an unknown one set to its attribute's mean over objects: the object
        input of a ratings oracle (what the AMT proxy shapes are built from)."""
        return np.where(np.isnan(self.ratings), np.nanmean(self.ratings, axis=0),
                        self.ratings).astype(np.float32)

    @property
    def resolution(self) -> int:
        return self.voxels.shape[1]

    def X(self) -> np.ndarray:
        """Voxel vectors as float32 rows, as the BEO subspace sees them."""
        return self.voxels.reshape(len(self.voxels), -1).astype(np.float32)

    def objects_in(self, split: str) -> np.ndarray:
        return np.flatnonzero(self.split == split)

    def views_of(self, split: str, labels: tuple[str, ...] | None = None,
                 per_object: int = 0, seed: int = 0) -> np.ndarray:
        """View rows of a split's objects (of those labels); when ``per_object`` > 0, that many
        of each object's, drawn by a generator seeded per (seed, object id).

        Drawn, never the first N: the renderer stores each object's views along a spiral, so
        elevation rises with view index and the first half are the lowest views. (A network
        trained on those erred twice as much on the highest test views.)"""
        keep = np.isin(self.view_object, self.objects_in(split))
        if labels is not None:
            keep &= np.isin(self.view_label, labels)
        rows = np.flatnonzero(keep)
        if per_object <= 0 or not len(rows):
            return rows
        obj = self.view_object[rows]
        starts = np.flatnonzero(np.r_[True, obj[1:] != obj[:-1]])  # rows are sorted by object
        out = []
        for own in np.split(rows, starts[1:]):
            rng = keyed_rng(seed, self.object_ids[self.view_object[own[0]]])
            out.append(np.sort(rng.choice(own, size=min(per_object, len(own)), replace=False)))
        return np.concatenate(out)

    def sentences_in(self, split: str) -> pd.DataFrame:
        return self.sentences[np.isin(self.sentences["object"], self.objects_in(split))]


#: The split of a train or dev object named in a run's ``holdout``: no stage reads it.
HOLDOUT = "holdout"


def hold_out(data: ClassData, ids) -> ClassData:
    """``data`` with the train and dev objects among ``ids`` moved to the ``HOLDOUT`` split, so
    that no stage trains or early-stops on them (BEO, HBEONet and grounding all read their
    objects by split) while they stay in every array, scored like any object. Test objects
    keep their split: they are never trained on. Ids of other classes are ignored here;
    ``unknown_holdout`` checks that each names some object."""
    move = np.isin(np.asarray(data.object_ids, dtype=object), list(ids)) & (data.split != "test")
    if not move.any():
        return data
    return replace(data, split=np.where(move, HOLDOUT, data.split))  # widens a short "<U5" dtype


def unknown_holdout(ids, object_ids) -> list[str]:
    """The ids of ``ids`` that are not among ``object_ids`` (those of every class trained)."""
    known = set(object_ids)
    return sorted(i for i in set(ids) if i not in known)


def load_class(snap: Snapshot, class_name: str, max_views: int | None = None) -> ClassData:
    """Every array of one class. Bad data (a corrupt or missing blob, a missing table) raises
    ValueError with the snapshot's own message, which names the blob, object and fix.

    ``max_views`` keeps only each object's first stored views in the index, where views are
    barely used (they are the lowest ones, see ``ClassData.views_of``); to train on a subset
    of views, index them all and draw with ``views_of``: only the views drawn are read. No
    depth is read here (``ClassData.depth`` reads blobs on demand)."""
    try:
        return _load_class(snap, class_name, max_views)
    except (ChecksumError, SnapshotError) as exc:
        raise ValueError(str(exc)) from exc


def class_object_ids(snap: Snapshot, class_name: str) -> list[str]:
    """The objects a run trains on for a class of a snapshot, in the row order of every array
    (``ClassData.object_ids``, the BEO coefficients): those with both voxels and depth views,
    sorted. Reads only the snapshot's small tables."""
    objects = snap.table("objects")
    objects = objects[objects["class"] == class_name]
    with_vox = set(snap.table("voxels")["object_id"])
    renders = snap.table("renders")
    with_depth = set(renders[renders["kind"] == "depth"]["object_id"])
    return sorted(set(objects["object_id"]) & with_vox & with_depth)


def _class_views(snap: Snapshot, ids: list[str]) -> pd.DataFrame:
    """The views-table rows of ``ids``, sorted by object and view, read from the snapshot's
    parquet with a filter: the whole table (every class, 5.2M rows at the paper's scale) is
    neither cached in the ``Snapshot`` nor copied."""
    if "views.parquet" not in snap.manifest["files"]:
        raise ValueError(f"snapshot {snap.version} has no views table; snapshot again")
    views = pd.read_parquet(snap.path / "views.parquet",
                            columns=["object_id", "view_index", "azimuth", "elevation",
                                     "view_label"], filters=[("object_id", "in", list(ids))])
    return views.sort_values(["object_id", "view_index"], kind="stable")


def _load_class(snap: Snapshot, class_name: str, max_views: int | None) -> ClassData:
    from training.loader import DepthViews
    ids = class_object_ids(snap, class_name)
    if not ids:
        raise ValueError(f"snapshot {snap.version} has no {class_name} objects with both voxels "
                         f"and depth views; run the voxelize/render jobs before snapshotting")
    splits = snap.table("splits").set_index("object_id")["split"]
    _, voxels = snap.voxels(ids)
    views = _class_views(snap, ids)
    if max_views is not None:
        views = views[views.groupby("object_id").cumcount() < max_views]
    row = {o: i for i, o in enumerate(ids)}
    vobj = views["object_id"].map(row).to_numpy(dtype=np.int64)
    counts = np.bincount(vobj, minlength=len(ids))
    if (counts == 0).any():
        raise ValueError(f"snapshot {snap.version}: object {ids[int(np.argmin(counts))]} has a "
                         f"depth-view blob but no rows in the views table; snapshot again")
    renders = snap.table("renders")
    renders = renders[(renders["kind"] == "depth") & renders["object_id"].isin(ids)]
    sizes = set(zip(renders["height"].astype(int), renders["width"].astype(int)))
    if len(sizes) != 1:
        raise ValueError(f"snapshot {snap.version}: {class_name} depth views come in sizes "
                         f"{sorted(sizes)}; render them at one size (`python -m dataset render`)")
    depth = DepthViews(snap, ids, counts, sizes.pop())
    intrinsics = depth.with_field("intrinsics") if depth.has_intrinsics() else None
    attributes = get_class(class_name).attribute_names
    labels = (snap.labels_wide.reindex(index=ids, columns=attributes)
              .to_numpy(dtype=np.float32))
    stats = snap.table("object_stats")
    ratings = (stats[stats["class"] == class_name]
               .pivot(index="object_id", columns="attribute", values="mean")
               .reindex(index=ids, columns=attributes).to_numpy(dtype=np.float32))
    sent = snap.table("sentences")
    sent = sent[sent["object_id"].isin(row)].sort_values("response_id")
    sentences = pd.DataFrame({"response_id": sent["response_id"].to_numpy(),
                              "object": sent["object_id"].map(row).to_numpy(dtype=np.int64),
                              "text": sent["text"].to_numpy()})
    return ClassData(class_name, ids, splits.loc[ids].to_numpy(), voxels, vobj,
                     views["view_label"].to_numpy().astype(str),
                     views[["azimuth", "elevation"]].to_numpy().astype(np.float32),
                     depth, attributes, labels, sentences.reset_index(drop=True), ratings,
                     intrinsics)


def metrics_frame(rows: list[dict]) -> pd.DataFrame:
    return pd.DataFrame(rows, columns=["run_id", "snapshot", "class", "model", "condition",
                                       "method", "metric", "value", "n"])
