"""Ground: published runs, their grounding models, and candidate depth images."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from app.services.common import load_snapshot, released
from app.services.results import results_table
from dataset.core.store import Store

NO_RUN = "no trained run yet: train one with `python -m training.run` and publish its results"


def grounding_runs(store: Store) -> pd.DataFrame | None:
    """Published runs (results.runs), or None when there are none."""
    runs = results_table(store, "runs")
    if runs is None or runs.empty:
        return None
    return runs.sort_values("started", ascending=False) if "started" in runs else runs


def load_grounder(store: Store, run_id: str, class_name: str):
    """`evaluation.ground.Grounder` for a run and class; LookupError(NO_RUN) if unavailable."""
    try:
        from evaluation.ground import Grounder
    except ImportError as exc:
        raise LookupError(f"{NO_RUN} (the grounding query API is not installed: {exc})") from None
    return Grounder.load(store, run_id, class_name)


def run_classes(store: Store, run_id: str) -> list[str]:
    """Classes a run published metrics for, else every schema class."""
    from dataset.core.schema import class_names
    metrics = results_table(store, "metrics")
    if metrics is not None and not metrics.empty:
        have = sorted(metrics.loc[metrics["run_id"] == run_id, "class"].dropna().unique())
        if have:
            return have
    return class_names()


@lru_cache(maxsize=8)
def _grounder(store: Store, run_id: str, class_name: str):
    return load_grounder(store, run_id, class_name)


def cached_grounder(store: Store, run_id: str, class_name: str):
    """One loaded model per (store, run, class) per process: loading costs seconds."""
    with released(store):
        return _grounder(store, run_id, class_name)


def split_objects(store: Store, version: str, class_name: str, split: str = "test") -> list[str]:
    """A snapshot's objects of one class in one split (the Ground page offers the test split)."""
    snap = load_snapshot(store, version)
    objs = snap.table("objects")
    splits = snap.table("splits")
    inside = set(splits.loc[splits["split"] == split, "object_id"])
    return sorted(o for o in objs.loc[objs["class"] == class_name, "object_id"] if o in inside)


def object_depth(store: Store, version: str, object_id: str, view: int = 0) -> np.ndarray:
    d = load_snapshot(store, version).depth_views(object_id)["depth"]
    return d[int(view) % len(d)]


UPLOAD_FORMATS = "a 16-bit PNG in millimetres (as a Kinect writes, the query command's format) " \
                 "or a .npy (H, W) float array in scene units, background 0"
MASK_FORMATS = ("a PNG (8-bit or 1-bit greyscale, nonzero = the object) or a .npy of the depth "
                "image's shape; with one depth image every mask is one candidate of it, with "
                "several a mask goes with the depth image of its name (depth.png: depth_mask.png "
                "or depth.png again)")
MASK_SUFFIXES = ("_mask", "-mask", ".mask", " mask")


def read_depth_upload(name: str, data: bytes) -> np.ndarray:
    """A depth image from an upload, in scene units: a 16-bit PNG in millimetres (converted as
    `python -m evaluation query` converts it: segmented, divided by the estimated object size)
    or a .npy (H, W) float array already in scene units. Every message names the file."""
    return read_upload(name, data)[0]


def read_upload(name: str, data: bytes, mask: tuple[str, bytes] | None = None
                ) -> tuple[np.ndarray, np.ndarray | None]:
    """(depth in scene units, the object's mask or None) from an upload and its mask upload,
    read by `evaluation.ground.load_depth` itself on private temporary copies, exactly as
    ``python -m evaluation query DEPTH --mask MASK`` reads the files: the same checks, the same
    segmentation and size estimate, so the page scores a Kinect frame as the CLI does (without
    the mask a frame is a whole room). Every message names the uploads, never the copies."""
    import tempfile

    from evaluation.ground import load_depth
    shown = str(name)[:120]
    suffix = Path(shown).suffix.lower()
    if suffix not in (".png", ".npy"):
        raise ValueError(f"{shown}: not a depth image; upload {UPLOAD_FORMATS}")
    mask_shown = None if mask is None else str(mask[0])[:120]
    if mask is not None and Path(mask_shown).suffix.lower() not in (".png", ".npy"):
        raise ValueError(f"{mask_shown}: not a mask; upload {MASK_FORMATS}")
    with tempfile.TemporaryDirectory(prefix="gbeo-upload-") as tmp:
        path = Path(tmp) / f"upload{suffix}"
        path.write_bytes(data)
        mask_path = None
        if mask is not None:
            mask_path = Path(tmp) / f"mask{Path(mask_shown).suffix.lower()}"
            mask_path.write_bytes(mask[1])
        try:
            depth, got = load_depth(path, mask_path, units="scene" if suffix == ".npy" else None)
        except ValueError as exc:   # QueryError too; PIL's bare ValueErrors (chunk bombs)
            message = str(exc).replace(str(path), shown)
            if mask_path is not None:
                message = message.replace(str(mask_path), mask_shown)
            starts = (f"{shown}", f"{mask_shown}") if mask_shown else (f"{shown}",)
            raise ValueError(message if message.startswith(starts)
                             else f"{shown}: not a readable {suffix[1:].upper()} "
                                  f"({message})") from None
    if suffix == ".npy":
        depth = depth.astype(np.float32)
        if not np.isfinite(depth).all() or (depth < 0).any():
            raise ValueError(f"{shown}: depth must be finite and non-negative (background 0)")
    return depth, (got if mask is not None else None)


def is_mask_png(data: bytes) -> bool:
    """Whether an upload is a greyscale PNG of 1 to 8 bits (a mask), from its IHDR header only:
    a depth PNG is 16-bit, so such a file in the depth uploader is a mask, not a refusal."""
    head = bytes(data[:26])
    return (head.startswith(b"\x89PNG\r\n\x1a\n") and head[12:16] == b"IHDR" and len(head) == 26
            and head[25] == 0 and head[24] in (1, 2, 4, 8))


def pair_masks(depth_names: list[str], mask_names: list[str]
               ) -> tuple[list[tuple[int, int | None]], list[str]]:
    """The candidates (depth index, mask index or None) and a message per unmatched mask.

    One depth image: every mask is one candidate of it (one frame, several objects, as the
    CLI's repeated ``--mask``); none: the image alone. Several: a mask goes with the depth
    image whose name it extends (``sofa.png`` ← ``sofa_mask.png``, ``sofa-mask.png``, or a
    mask named ``sofa.png`` uploaded under Masks); an image without one is ranked alone."""
    if len(depth_names) == 1:
        return ([(0, j) for j in range(len(mask_names))] or [(0, None)]), []
    stems = {Path(str(n)).stem.lower(): i for i, n in enumerate(depth_names)}
    of: dict[int, list[int]] = {}
    unmatched = []
    for j, m in enumerate(mask_names):
        stem = Path(str(m)).stem.lower()
        base = next((stem[:-len(x)] for x in MASK_SUFFIXES if stem.endswith(x)), stem)
        if base in stems:
            of.setdefault(stems[base], []).append(j)
        else:
            unmatched.append(f"{str(m)[:120]}: no depth image of that name (for sofa.png, name "
                             f"its mask sofa_mask.png); left out")
    pairs = [(i, j) for i in range(len(depth_names)) for j in (of.get(i) or [None])]
    return pairs, unmatched


def max_candidates() -> int:
    """How many candidates one query ranks (``evaluation.ground.MAX_IMAGES``)."""
    from evaluation.ground import MAX_IMAGES
    return MAX_IMAGES


def too_many_uploads(n: int) -> str | None:
    """The query's refusal of too many candidates (``evaluation.ground.too_many_images``) for
    ``n`` uploaded files, given before any of them is read; None when within."""
    from evaluation.ground import too_many_images
    refusal = too_many_images(n, "files uploaded")
    return None if refusal is None else f"{refusal} and rank again (none was read)"


def duplicate_uploads(uploads: list[tuple[str, bytes]]) -> dict[int, str]:
    """Uploads whose bytes repeat an earlier one's (by SHA-256): position → a note naming both.

    Ranking the same image twice gives two equal scores, and the model then asks a clarifying
    question between two identical candidates; the page leaves the repeats out and says so."""
    import hashlib
    first: dict[str, str] = {}
    repeats: dict[int, str] = {}
    for i, (name, data) in enumerate(uploads):
        digest = hashlib.sha256(data).hexdigest()
        if digest in first:
            same = "uploaded twice" if first[digest] == name else f"the same file as {first[digest]}"
            repeats[i] = f"{str(name)[:120]}: {same}; left out (its content is already a candidate)"
        else:
            first[digest] = str(name)[:120]
    return repeats


def name_images(message: str, names: list[str]) -> str:
    """A query message with "image 3" (the query API's zero-based position) as the file's name."""
    import re

    def named(m: re.Match) -> str:
        i = int(m.group(1))
        return names[i] if 0 <= i < len(names) else m.group(0)
    return re.sub(r"\bimage (\d+)\b", named, str(message))


def familiarity_warnings(result, names: list[str], class_name: str) -> list[str]:
    """One plain warning per candidate the query API flags as unfamiliar (``RankResult.unfamiliar``,
    issue 27.5), named by file or object, in rank order; none when the run has no reference."""
    from evaluation.familiarity import warning
    if not result.unfamiliar:
        return []
    return [names[i] + ": " + warning(class_name, result.familiarity[i], result.familiarity_threshold,
                                      result.familiarity_reference)
            for i in result.order if result.unfamiliar[i]]


def depth_preview(depth: np.ndarray) -> np.ndarray:
    """A depth image as uint8 for display: near is bright, background black."""
    d = np.asarray(depth, float)
    fg = d > 0
    out = np.zeros(d.shape, np.uint8)
    if fg.any():
        lo, hi = d[fg].min(), d[fg].max()
        out[fg] = np.round(255 - 200 * (d[fg] - lo) / max(hi - lo, 1e-9)).astype(np.uint8)
    return out


SCENE_FORMATS = ("one frame of a whole scene (several objects), metric: a 16-bit PNG in "
                 "millimetres or a .npy in metres; its candidate objects are found in it")
SCENE_LEGEND = ("green: the best match; yellow: ranked; orange: set aside, unlike a {cls} the "
                "run knows; grey: set aside by size")


def read_scene_upload(name: str, data: bytes) -> np.ndarray:
    """A scene frame in metres from an upload, read as ``query --scene FRAME`` reads it
    (`load_depth(..., units="scene")`: a PNG's millimetres / 1000, a .npy as is); every
    message names the upload."""
    import tempfile

    from evaluation.ground import load_depth
    shown = str(name)[:120]
    suffix = Path(shown).suffix.lower()
    if suffix not in (".png", ".npy"):
        raise ValueError(f"{shown}: not a scene frame; upload {SCENE_FORMATS}")
    with tempfile.TemporaryDirectory(prefix="gbeo-scene-") as tmp:
        path = Path(tmp) / f"scene{suffix}"
        path.write_bytes(data)
        try:
            depth, _ = load_depth(path, units="scene")
        except ValueError as exc:
            message = str(exc).replace(str(path), shown)
            raise ValueError(message if message.startswith(shown)
                             else f"{shown}: not a readable frame ({message})") from None
    return depth.astype(np.float32)


def rank_scene_upload(grounder, phrase: str, depth_m: np.ndarray, fx: float | None = None):
    """(``SceneResult``, the frame drawn with every candidate outlined as PNG bytes, a note on
    the intrinsics) for one frame: ``Grounder.rank_scene``, as ``query --scene`` answers it.
    ValueError (the query's QueryError) when no candidate of the class's size is found."""
    import tempfile
    import warnings

    from evaluation.scenes.query import draw
    from evaluation.scenes.segment import Intrinsics, default_intrinsics
    d = default_intrinsics(depth_m.shape)
    if fx:
        intr, note = Intrinsics(float(fx), float(fx), d.cx, d.cy), None
    else:
        intr = d
        note = (f"no focal length given: a Kinect's field of view is assumed (fx = fy = "
                f"{d.fx:.0f} px for {depth_m.shape[1]} px across), so sizes in metres scale "
                f"with the true focal length")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = grounder.rank_scene(phrase, depth_m, intr)
    with tempfile.TemporaryDirectory(prefix="gbeo-scene-") as tmp:
        out = Path(tmp) / "scene.png"
        draw(depth_m, result, out)
        picture = out.read_bytes()
    return result, picture, note
