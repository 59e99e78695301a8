"""Immutable, versioned snapshots: what training and evaluation read, and nothing else.

A snapshot freezes the accepted objects with their ratings, sentences, binarized labels,
agreement statistics, splits and (when present) voxel and render references into Parquet files
plus `manifest.json` (row counts, SHA-256 of every file, parent, creation time, rules, code
version). It is written into a hidden temporary folder and appears by one atomic rename, so a
crash never leaves a visible half version; an existing version is never overwritten. Loading
re-hashes every file and fails loudly on a mismatch. Voxels and depth images stay in the store's
content-addressed blobs; the snapshot lists their digests and every read re-verifies them.

The agreement statistics and binarized labels come from `annotation`: a snapshot is the stage
after annotation, even though its command lives with the other store commands.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

from dataset.core.catalog import (MANIFEST, SnapshotError, check_new_version_name, check_version_name,
                             list_versions, read_manifest, version_folders)
from dataset.core.schema import attribute_order
from dataset.core.text import terminal_safe
from dataset.core.store import ChecksumError, Store, pid_alive, sha256_bytes, sha256_file

if TYPE_CHECKING:
    # Imported where used: `python -m dataset sql` and `snapshot list` import this package
    # (its `sql` module) and must not pay for pandas, numpy and scipy (issue 40.2).
    import numpy as np
    import pandas as pd

FAULT_SLEEP_ENV = "GBEO_FAULT_SLEEP_PER_FILE"  # fault injection for the crash-safety tests
FAULT_SLEEP_PUBLISHED_ENV = "GBEO_FAULT_SLEEP_AFTER_RENAME"  # between folder rename and table row

# Each frozen table and the query that reads it from the live store; `obj` is the accepted set.
# Banned annotators' ratings and sentences stay in the store but are not frozen.
NOT_BANNED = "annotator_id NOT IN (SELECT annotator_id FROM bans)"
TABLE_QUERIES = {
    "objects": "SELECT object_id, class, source, source_path, mesh_checksum, "
               "CAST(params AS VARCHAR) AS params, CAST(true_scores AS VARCHAR) AS true_scores "
               "FROM objects WHERE status = 'accepted' {cls} ORDER BY object_id",
    "splits": "SELECT s.object_id, s.split, s.origin FROM splits s JOIN obj USING (object_id) "
              "ORDER BY object_id",
    "ratings": "SELECT r.response_id, r.object_id, r.annotator_id, r.attribute, r.value, "
               "r.submitted_at, r.batch FROM ratings r JOIN obj USING (object_id) "
               f"WHERE r.{NOT_BANNED} ORDER BY response_id, attribute",
    "sentences": "SELECT t.response_id, t.object_id, t.annotator_id, t.text, t.submitted_at, "
                 f"t.batch FROM sentences t JOIN obj USING (object_id) WHERE t.{NOT_BANNED} "
                 "ORDER BY response_id",
    "voxels": "SELECT v.object_id, v.mesh_checksum, v.resolution, v.blob, v.occupied, v.method "
              "FROM voxels v JOIN obj o USING (object_id) "
              "WHERE v.mesh_checksum = o.mesh_checksum ORDER BY object_id, resolution",
    "renders": "SELECT r.object_id, r.mesh_checksum, r.kind, r.config_hash, r.n_views, r.width, "
               "r.height, r.blob FROM renders r JOIN obj o USING (object_id) "
               "WHERE r.mesh_checksum = o.mesh_checksum ORDER BY object_id, kind",
    "views": "SELECT v.* FROM views v JOIN obj USING (object_id) "
             "ORDER BY object_id, view_index",
    # The human retrieval baseline collected so far (the app's page), for the run's tables.
    "human_trials": "SELECT h.* FROM human_trials h WHERE h.target_object IN "
                    "(SELECT object_id FROM obj) ORDER BY trial_id",
}
BLOB_TABLES = ("voxels", "renders")


def _code_version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        v = version("grounding-beo")
    except PackageNotFoundError:
        v = "unknown"
    try:
        here = Path(__file__).resolve().parent
        sha = subprocess.run(["git", "-C", str(here), "describe", "--always", "--dirty"],
                             capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{v}+{sha}" if sha else v


def _remove_stale_tmp(snapshots_dir: Path) -> None:
    """Temporary folders of writers that died (SIGKILL, power loss) are garbage."""
    for tmp in snapshots_dir.glob(".tmp-*"):
        pid = tmp.name.rsplit("-", 1)[-1]
        alive = pid.isdigit() and pid_alive(int(pid))
        if not alive:
            shutil.rmtree(tmp, ignore_errors=True)


def create(store: Store, version: str, note: str = "", tie_rule: str = "random", seed: int = 0,
           parent: str | None = None, class_name: str | None = None, labels: str = "mean") -> dict:
    """Freeze the accepted part of the store as `version`; returns the manifest.

    ``labels``: binarize the plain mean (`mean`) or the worker model's estimated true rating
    (`model`, annotation.workers; its per-object and per-worker estimates are frozen beside).
    """
    from annotation.agreement import agreement_table, object_stats
    from annotation.binarize import TIE_RULES, binarize
    from annotation.workers import LABEL_SOURCES, MODEL_RULE, fit_worker_model
    from dataset.curation.splits import assign_missing
    check_new_version_name(version, version_folders(store))
    if tie_rule not in TIE_RULES:
        raise SnapshotError(f"--tie-rule must be one of {TIE_RULES}, got {tie_rule!r}")
    if labels not in LABEL_SOURCES:
        raise SnapshotError(f"--labels must be one of {LABEL_SOURCES}, got {labels!r}")
    final = store.snapshots_dir / version
    existing = {m["version"] for m in list_versions(store)}
    if final.exists() or version in existing:
        raise _exists(store, version)
    if parent is None and existing:
        parent = list_versions(store)[-1]["version"]
    elif parent is not None and parent not in existing:
        raise SnapshotError(f"parent snapshot {parent!r} does not exist")

    from dataset.core.mover import move
    move(store)  # issue 38: every answer the app took before this point is in the snapshot
    assign_missing(store, seed=seed)  # every frozen object needs a split
    tables = _read_tables(store, class_name)
    excluded = exclude_without_derived(tables)
    if tables["objects"].empty:
        raise SnapshotError("no accepted objects to snapshot (curate or import some first)")
    stats_input = tables["ratings"].merge(tables["objects"][["object_id", "class"]], on="object_id")
    tables["object_stats"] = object_stats(stats_input)
    tables["agreement"] = agreement_table(stats_input, attribute_order())
    if labels == "model":
        model = fit_worker_model(stats_input)
        tables["model_stats"], tables["worker_estimates"] = model.objects, model.workers
    tables["labels"] = binarize(tables["model_stats" if labels == "model" else "object_stats"],
                                tie_rule=tie_rule, seed=seed)

    store.snapshots_dir.mkdir(parents=True, exist_ok=True)
    _remove_stale_tmp(store.snapshots_dir)
    tmp = store.snapshots_dir / f".tmp-{version}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    fault_sleep = float(os.environ.get(FAULT_SLEEP_ENV, "0") or 0)
    files = {}
    try:
        for name, df in tables.items():
            path = tmp / f"{name}.parquet"
            df.to_parquet(path, index=False)
            with open(path, "rb") as f:
                os.fsync(f.fileno())
            files[f"{name}.parquet"] = {"rows": int(len(df)), "sha256": sha256_file(path),
                                        "bytes": path.stat().st_size}
            if fault_sleep:
                time.sleep(fault_sleep)
        blobs = sorted({b for t in BLOB_TABLES for b in tables[t]["blob"]})
        missing = [b for b in blobs if not store.blob_path(b).exists()]
        if missing:
            raise SnapshotError(f"{len(missing)} referenced blobs are missing from the store, "
                                f"e.g. {missing[0]}")
        objs = tables["objects"]
        manifest = {
            "version": version,
            "parent": parent,
            "created_at": datetime.now(timezone.utc).isoformat(timespec="microseconds"),
            "note": note,
            "code_version": _code_version(),
            "rules": {"tie_rule": tie_rule, "tie_seed": seed, "labels": labels,
                      "binarize": MODEL_RULE if labels == "model" else "label = mean > 3",
                      "status": "accepted", "class": class_name,
                      "annotators": "banned ones left out"},
            "counts": {
                "objects_by_class": objs["class"].value_counts().sort_index().to_dict(),
                "responses": int(len(tables["sentences"])),
                "ratings": int(len(tables["ratings"])),
            },
            "excluded": excluded,
            # alphas that are NaN and why (e.g. one rating per object): not a failed snapshot
            "agreement": {"not_computable": _not_computable(tables["agreement"])},
            "files": files,
            "blobs": {"count": len(blobs),
                      "sha256_of_list": sha256_bytes("\n".join(blobs).encode())},
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, default=str))
        _fsync_dir(tmp)
        _publish(store, tmp, final, manifest)
    except OSError as exc:  # disk full, quota, I/O error: one line, not pyarrow's traceback
        shutil.rmtree(tmp, ignore_errors=True)
        raise SnapshotError(_write_failed(store, version, exc)) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _not_computable(table: pd.DataFrame) -> list[dict]:
    from dataset.snapshot.agreement import not_computable
    return not_computable(table)


def _write_failed(store: Store, version: str, exc: OSError) -> str:
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        why = (f"the disk holding {store.snapshots_dir} is full "
               f"({os.strerror(exc.errno)})")
    else:
        why = f"writing into {store.snapshots_dir} failed ({exc.strerror or exc})"
    return (f"snapshot {version!r} was not created: {why}; its partial files were removed and "
            f"the store is unchanged. Free some space and run the command again")


def _exists(store: Store, version: str) -> SnapshotError:
    return SnapshotError(f"snapshot {version!r} already exists in {store.snapshots_dir}; "
                         f"versions are immutable — choose a new name")


def _publish(store: Store, tmp: Path, final: Path, manifest: dict) -> None:
    """Rename the finished folder into place and record it, under the store's write lock.

    The lock makes concurrent creates take turns, so the names are checked again here, where
    they cannot change underneath: a loser sees the winner's version and says so. A kill after
    the rename but before the commit leaves a complete version without its row; the store
    records it on the next open (`Store.ensure_schema`).
    """
    version = manifest["version"]
    with store.write() as con:
        check_new_version_name(version, version_folders(store))
        try:
            os.rename(tmp, final)  # the atomic step: before it nothing is visible, after it all is
        except OSError as exc:
            if exc.errno in (errno.ENOTEMPTY, errno.EEXIST) or final.exists():
                raise _exists(store, version) from None
            raise
        _fsync_dir(store.snapshots_dir)
        fault_sleep = float(os.environ.get(FAULT_SLEEP_PUBLISHED_ENV, "0") or 0)
        if fault_sleep:
            time.sleep(fault_sleep)
        con.execute("INSERT OR REPLACE INTO snapshots VALUES (?, ?, ?, ?)",
                    [version, manifest["parent"], manifest["created_at"],
                     json.dumps(manifest, default=str)])


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def exclude_without_derived(tables: dict[str, pd.DataFrame]) -> list[dict]:
    """Leave out accepted objects whose mesh lacks the derived data its class has; say why.

    Policy: within a class, every voxel resolution and render kind that some object of the
    class has is required of every object of the class with a mesh; a voxel grid with no
    occupied voxel counts as missing. An object without one (its mesh failed to voxelize or
    render, or the job has not reached it) is left out of every table and listed in the
    manifest's ``excluded`` with the reason, rather than frozen with no or empty voxels where
    training would fail later. Objects without a mesh (annotations only) are kept: there is
    nothing to derive from them. Before any voxelize/render job a snapshot requires nothing.
    """
    objs = tables["objects"]
    meshed = objs[objs["mesh_checksum"].notna()]
    vox, ren = tables["voxels"], tables["renders"]
    cls_of = dict(zip(objs["object_id"], objs["class"]))
    need: dict[str, set] = {}
    for oid, res in zip(vox["object_id"], vox["resolution"]):
        need.setdefault(cls_of[oid], set()).add(("voxels", int(res)))
    for oid, kind in zip(ren["object_id"], ren["kind"]):
        need.setdefault(cls_of[oid], set()).add(("renders", kind))
    have_vox = {(o, int(r)): int(n) for o, r, n in zip(vox["object_id"], vox["resolution"],
                                                      vox["occupied"])}
    have_ren = set(zip(ren["object_id"], ren["kind"]))
    excluded = []
    for oid, cls in zip(meshed["object_id"], meshed["class"]):
        reasons = []
        for table, key in sorted(need.get(cls, ()), key=str):
            if table == "voxels" and (oid, key) not in have_vox:
                reasons.append(f"no {key}³ voxel grid for its current mesh (other {cls}s have "
                               f"one; `python -m dataset voxelize --resolution {key}` makes it)")
            elif table == "voxels" and have_vox[(oid, key)] == 0:
                reasons.append(f"its {key}³ voxel grid is empty (0 occupied voxels)")
            elif table == "renders" and (oid, key) not in have_ren:
                reasons.append(f"no {key} renders for its current mesh (other {cls}s have them)")
        if reasons:
            excluded.append({"object_id": oid, "class": cls, "reason": "; ".join(reasons)})
    gone = {e["object_id"] for e in excluded}
    if gone:
        for name, df in tables.items():
            col = "object_id" if "object_id" in df.columns else "target_object"
            if col in df.columns:
                tables[name] = df[~df[col].isin(gone)].reset_index(drop=True)
    return excluded


def excluded_summary(excluded: list[dict], limit: int = 20) -> str:
    """The lines `snapshot create` prints for objects left out (ids shown terminal-safe)."""
    lines = [f"left out {len(excluded)} accepted objects without valid derived data "
             f"(listed in the manifest's 'excluded'):"]
    lines += [f"  {terminal_safe(e['object_id'])} ({e['class']}): {e['reason']}"
              for e in excluded[:limit]]
    if len(excluded) > limit:
        lines.append(f"  … and {len(excluded) - limit} more")
    return "\n".join(lines)


def _read_tables(store: Store, class_name: str | None) -> dict[str, pd.DataFrame]:
    cls = "AND class = ?" if class_name else ""
    params = [class_name] if class_name else []
    with store.read() as con:
        con.execute("BEGIN TRANSACTION")  # one consistent view of every table
        out = {"objects": con.execute(TABLE_QUERIES["objects"].format(cls=cls), params).df()}
        con.register("obj", out["objects"])
        for name, sql in TABLE_QUERIES.items():
            if name != "objects":
                out[name] = con.execute(sql).df()
        con.execute("COMMIT")
    return out


@dataclass
class Snapshot:
    """A verified, read-only snapshot; tables load lazily as DataFrames."""
    version: str
    path: Path
    manifest: dict
    store: Store
    _cache: dict = field(default_factory=dict, repr=False)

    def table(self, name: str) -> pd.DataFrame:
        if name not in self._cache:
            file = f"{name}.parquet"
            if file not in self.manifest["files"]:
                raise KeyError(f"snapshot {self.version} has no table {name!r}; it has "
                               f"{sorted(f.removesuffix('.parquet') for f in self.manifest['files'])}")
            import pandas as pd
            self._cache[name] = pd.read_parquet(self.path / file)
        return self._cache[name].copy()

    @property
    def tables(self) -> list[str]:
        return sorted(f.removesuffix(".parquet") for f in self.manifest["files"])

    def blob(self, digest: str, object_id: str | None = None, what: str = "blob",
             rerun: str | None = None) -> bytes:
        """A referenced blob, verified against its digest. A corrupt or missing one stops the
        reader with the digest, the object and `rerun`, the job that makes the blob again."""
        try:
            return self.store.get_blob(digest, verify=True)
        except (ChecksumError, FileNotFoundError) as exc:
            state = "is corrupt" if isinstance(exc, ChecksumError) else "is missing"
            hint = (f"re-run `{rerun}` (it recomputes missing and corrupt outputs), then load "
                    f"the snapshot again" if rerun else "restore the store's blobs")
            raise ChecksumError(f"snapshot {self.version}: {what} {digest} of object "
                                f"{object_id or '?'} {state} ({self.store.blob_path(digest)}); "
                                f"{hint}", digest=digest) from None

    def voxels(self, object_ids: list[str] | None = None,
               resolution: int | None = None) -> tuple[list[str], np.ndarray]:
        """(ids, bool (N, R, R, R)) occupancy grids, each blob verified against its digest."""
        import numpy as np

        from dataset.core.codec import unpack_voxels
        t = self.table("voxels")
        if resolution is None:
            if t.empty:
                raise SnapshotError(f"snapshot {self.version} has no voxel grids")
            resolution = int(t["resolution"].max())
        t = t[t["resolution"] == resolution].set_index("object_id")
        ids = list(t.index) if object_ids is None else list(object_ids)
        missing = [o for o in ids if o not in t.index]
        if missing:
            raise SnapshotError(f"snapshot {self.version}: no {resolution}³ voxels for "
                                f"{len(missing)} objects, e.g. {missing[0]}")
        rerun = f"python -m dataset voxelize --resolution {resolution}"
        grids = np.stack([unpack_voxels(self.blob(t.at[o, "blob"], o, "voxel grid", rerun),
                                        resolution) for o in ids]) \
            if ids else np.zeros((0,) + (resolution,) * 3, bool)
        return ids, grids

    def depth_views(self, object_id: str, dtype: "np.typing.DTypeLike" = "float32"
                    ) -> dict[str, np.ndarray]:
        """All depth views of one object (background 0) with their camera arrays.

        Depth is stored as float16; ``dtype=np.float16`` keeps it so (half the memory)."""
        from dataset.core.codec import load_npz
        t = self._renders_by_object()
        try:
            row = t.loc[(object_id, "depth")]
        except KeyError:
            raise SnapshotError(f"snapshot {self.version}: no depth views for {object_id}") from None
        rerun = f"python -m dataset render --views {row['n_views']} --size {row['width']}"
        out = load_npz(self.blob(row["blob"], object_id, "depth-view blob", rerun))
        out["depth"] = out["depth"].astype(dtype, copy=False)
        return out

    def _renders_by_object(self) -> pd.DataFrame:
        if "_renders_index" not in self._cache:
            self._cache["_renders_index"] = (self.table("renders")
                                             .set_index(["object_id", "kind"]).sort_index())
        return self._cache["_renders_index"]

    @cached_property
    def labels_wide(self) -> pd.DataFrame:
        """object × attribute matrix of binarized labels (NaN where a tie was dropped)."""
        return self.table("labels").pivot(index="object_id", columns="attribute", values="label")


def load(version: str, store: Store | None = None) -> Snapshot:
    """Open a snapshot after checking every file against the manifest's SHA-256."""
    store = store or Store()
    check_version_name(version)
    path = store.snapshots_dir / version
    if not path.is_dir():
        have = [m["version"] for m in list_versions(store)]
        raise SnapshotError(f"snapshot {version!r} not found in {store.snapshots_dir}; "
                            f"available: {have or 'none'}")
    try:
        manifest = read_manifest(path)
    except SnapshotError as exc:
        raise SnapshotError(f"snapshot {version!r} is broken: {exc}") from None
    for file, meta in manifest["files"].items():
        f = path / file
        if not f.exists():
            raise ChecksumError(f"snapshot {version}: file {f} is missing")
        digest = sha256_file(f)
        if digest != meta["sha256"]:
            raise ChecksumError(f"snapshot {version}: checksum mismatch in {f} "
                                f"(expected sha256 {meta['sha256']}, found {digest}); "
                                f"the snapshot was modified or corrupted")
    return Snapshot(version, path, manifest, store)


def diff(store: Store, old: str, new: str) -> dict:
    """Objects and annotations added or removed, labels and geometry changed, between versions."""
    a, b = load(old, store), load(new, store)
    out = {}
    for name, key in (("objects", ["object_id"]), ("sentences", ["response_id"]),
                      ("ratings", ["response_id", "attribute"])):
        ka = set(map(tuple, a.table(name)[key].to_numpy()))
        kb = set(map(tuple, b.table(name)[key].to_numpy()))
        out[name] = {"added": len(kb - ka), "removed": len(ka - kb)}
    la = a.table("labels").set_index(["object_id", "attribute"])["label"]
    lb = b.table("labels").set_index(["object_id", "attribute"])["label"]
    common = la.index.intersection(lb.index)
    out["labels_changed"] = int((la[common] != lb[common]).sum())
    oa, ob = set(a.table("objects")["object_id"]), set(b.table("objects")["object_id"])
    out["objects_added_ids"] = sorted(ob - oa)[:20]
    out["objects_removed_ids"] = sorted(oa - ob)[:20]
    out["geometry_changed"], changed = _geometry_diff(a, b, oa & ob)
    out["geometry_changed_ids"] = sorted(changed)[:20]
    return out


def _geometry_diff(a: Snapshot, b: Snapshot, common: set[str]) -> tuple[dict, set[str]]:
    """Objects in both versions whose mesh, voxel grids or renders differ (by checksum/digest).

    Labels can stay the same while the geometry behind them changes (a proxy replaced by the
    real ShapeNet model, a re-voxelization): that changes what training sees, so diff says so.
    """
    keyed = {"meshes": ("objects", ["object_id"], "mesh_checksum"),
             "voxels": ("voxels", ["object_id", "resolution"], "blob"),
             "renders": ("renders", ["object_id", "kind"], "blob")}
    counts, every = {}, set()
    for what, (table, key, value) in keyed.items():
        ta, tb = a.table(table), b.table(table)
        da, db = ({tuple(k): v if isinstance(v, str) else None  # no mesh: None, not NaN
                   for *k, v in t[key + [value]].itertuples(index=False)} for t in (ta, tb))
        ids = {k[0] for k in set(da) | set(db) if da.get(k) != db.get(k)} & common
        counts[what] = len(ids)
        every |= ids
    return counts, every
