"""Ground: published runs, their grounding models, and candidate depth images."""
from __future__ import annotations

from functools import lru_cache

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


def read_depth_upload(name: str, data: bytes) -> np.ndarray:
    """A depth image from an uploaded .npy (H, W) float array: background 0, finite, >= 0."""
    import io

    from evaluation.ground import read_npy   # the query's own bounds: header checked first
    if not name.lower().endswith(".npy"):
        raise ValueError(f"{name}: upload a .npy file holding one (H, W) depth array")
    arr = read_npy(io.BytesIO(data), name).astype(np.float32)
    if not np.isfinite(arr).all() or (arr < 0).any():
        raise ValueError(f"{name}: depth must be finite and non-negative (background 0)")
    return arr


def depth_preview(depth: np.ndarray) -> np.ndarray:
    """A depth image as uint8 for display: near is bright, background black."""
    d = np.asarray(depth, float)
    fg = d > 0
    out = np.zeros(d.shape, np.uint8)
    if fg.any():
        lo, hi = d[fg].min(), d[fg].max()
        out[fg] = np.round(255 - 200 * (d[fg] - lo) / max(hi - lo, 1e-9)).astype(np.uint8)
    return out
