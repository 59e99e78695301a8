"""Saved models: where they live and how later stages load them without retraining.

Layout: `STORE/models/<snapshot>/<run_id>/<class>/` holding `vbpca.joblib`, `hbeonet.pt`,
`hbeonet_frontal.pt` and `run.json` (the config and snapshot they came from). A model is only
ever read back together with the snapshot version it was trained on.
"""
from __future__ import annotations

import json
from pathlib import Path

import joblib

from dataset.store import Store
from training.hbeonet import load_model


def model_dir(store: Store, snapshot: str, run_id: str, class_name: str) -> Path:
    return store.root / "models" / snapshot / run_id / class_name


def latest_run(store: Store, snapshot: str) -> str:
    runs = sorted((store.root / "models" / snapshot).glob("*/"), key=lambda p: p.name)
    if not runs:
        raise FileNotFoundError(f"no trained models for snapshot {snapshot!r} under "
                                f"{store.root / 'models'}; run `python -m training.run "
                                f"--snapshot {snapshot}` first")
    return runs[-1].name


def load_beo(store: Store, snapshot: str, class_name: str, run_id: str | None = None,
             frontal: bool = False) -> tuple:
    """(vbpca, hbeonet, meta) for one class, from the newest run unless `run_id` is given."""
    run_id = run_id or latest_run(store, snapshot)
    d = model_dir(store, snapshot, run_id, class_name)
    if not d.exists():
        raise FileNotFoundError(f"run {run_id} of snapshot {snapshot} has no {class_name} models")
    vbpca = joblib.load(d / "vbpca.joblib")
    net, meta = load_model(d / ("hbeonet_frontal.pt" if frontal else "hbeonet.pt"))
    meta = {**meta, **json.loads((d / "run.json").read_text())}
    return vbpca, net, meta
