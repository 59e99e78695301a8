"""The object side's stages of a run: the BEO subspace (VBPCA) and HBEONet.

Each ``fit_*`` function builds one stage into the folder it is given (``training.stages``) and
writes only through the run API (``training.runs``); it returns the stage's summary. What a
stage's fingerprint hashes of the code is derived from these modules' imports
(``training.run.stage_code``): editing this package, the configuration or the data loader
retrains the stages built from them.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from training import config as C
from training import runs
from training.data import ClassData
from training.distributed import is_writer


def fit_beo(cfg: C.RunConfig, data: ClassData, out: Path) -> dict:
    from training.object.vbpca import VBPCA
    train = data.objects_in("train")
    k = min(cfg.beo.n_components, len(train) - 1)
    beo = VBPCA(n_components=k, max_iter=cfg.beo.max_iter, random_state=cfg.seed, verbose=True)
    # only the training objects as float32 (all of them, then a copy, was 2.3x the memory)
    beo.fit(data.voxels[train].reshape(len(train), -1).astype(np.float32))
    runs.save_beo(out, beo, transform_in_batches(beo, data))
    return {"n_components": int(beo.n_components_), "n_basis": int(beo.components_.shape[0]),
            "n_iter": int(beo.n_iter_), "train_objects": int(len(train))}


def transform_in_batches(beo, data: ClassData, batch: int = 256) -> np.ndarray:
    """o' = W'^T o for every object, without a float copy of all voxel grids at once."""
    flat = data.voxels.reshape(len(data.voxels), -1)
    return np.concatenate([beo.transform(flat[i:i + batch].astype(np.float32))
                           for i in range(0, len(flat), batch)]).astype(np.float32)


def fit_hbeonet_stage(cfg: C.RunConfig, data: ClassData, coeffs: np.ndarray,
                      labels: tuple[str, ...] | None, out: Path, desc: str) -> dict:
    from training.object.hbeonet import ObjectTargets, attribute_metric, fit_hbeonet, predict
    tr = data.views_of("train", labels, cfg.hbeonet.max_views, cfg.seed)
    dv = data.views_of("dev", labels, cfg.hbeonet.max_views, cfg.seed)
    if len(tr) == 0:
        raise ValueError(f"{data.class_name}: no training views for {desc}")
    if len(dv) == 0:
        dv = tr  # tiny snapshots: early stopping on training views
    metric = None
    if cfg.hbeonet.attribute_weight > 0:
        train = data.objects_in("train")
        try:
            metric = attribute_metric(coeffs[train], data.soft_labels()[train],
                                      cfg.hbeonet.attribute_weight)
        except ValueError as exc:
            raise ValueError(f"{data.class_name}: hbeonet.attribute_weight "
                             f"{cfg.hbeonet.attribute_weight} trains HBEONet on the training "
                             f"objects' ratings: {exc}; `--hbeonet.attribute-weight 0` (or "
                             f"`--preset paper`) trains the paper's plain loss") from exc
    noisy = cfg.hbeonet.sensor_noise != "none"
    if noisy and data.intrinsics is None:
        raise ValueError(f"{data.class_name}: hbeonet.sensor_noise {cfg.hbeonet.sensor_noise!r} "
                         f"needs each depth view's intrinsics, and this snapshot's depth-view "
                         f"blobs lack them; re-render (`python -m dataset render`) and snapshot "
                         f"again, or train with `--hbeonet.sensor-noise none`")
    from training.loader import Selection
    views = data.views()
    scratch = out / ".views"   # the view caches; inside the stage's temporary folder, so a
    try:                       # killed run's are removed with it (``training.stages``)
        net, history = fit_hbeonet(cfg.hbeonet.hbeonet(cfg.seed), Selection(views, tr),
                                   ObjectTargets(coeffs, data.view_object[tr]),
                                   Selection(views, dv), ObjectTargets(coeffs, data.view_object[dv]),
                                   log=None, desc=desc, target_metric=metric, cache_dir=scratch)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    if is_writer():
        runs.save_hbeonet(out, net, {"class": data.class_name, "views": list(labels or [])},
                          predict(net, views))
    return {"train_views": int(len(tr)), "epochs": len(history["train_loss"]),
            "steps": int(history["steps"]),
            "best_epoch": int(history["best_epoch"]),
            "best_dev_loss": float(history["best_dev_loss"]),
            **({"sensor_noise": cfg.hbeonet.sensor_noise,
                "sensor_fallbacks": int(history["sensor_fallbacks"])} if noisy else {}),
            **({"occlusion": cfg.hbeonet.occlusion} if cfg.hbeonet.occlusion > 0 else {})}
