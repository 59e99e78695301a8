"""What `python -m training.run` will train, store and take, printed before it starts.

Per class: the objects and depth views it reads (from the snapshot's small tables), the
stages it trains (those whose fingerprint is already stored are reused and cost nothing), the
bytes of their files and the time at the rates below. The figures are estimates and say so:
the times assume every network runs its ``max_epochs`` (early stopping usually ends sooner),
and the BEO cost of a large class is the least certain of them.
"""
from __future__ import annotations

from pathlib import Path

from dataset.core import plan as planning
from training import config as C

# Measured 2026-12-25 on this 2-core machine (shared, load about 4), CPU, torch's own threads:
# the tiny demo (24 objects per class, 8 views of 64², 32³ grids, the demo preset) and the
# default one's couches (40 objects, 64³). Seconds per depth image per epoch (train and dev):
HBEONET_SECONDS_PER_IMAGE = {"small": 0.008, "paper": 0.032}   # the paper arch: issue 35's
                                                               # upper figure (32 s per 1,000)
# After its fit the stage predicts the coefficients of *every* stored view of the class (the
# later stages and the evaluation index them by view), whatever max_views or max_steps read:
# bench/bench_hbeonet.py, 1.07 ms per image in batches of 256 on 2 idle cores (small arch),
# the paper arch about 4x (its parameters, as NET_BYTES). Left out, a 600-view couch run
# planned at 7 min spent about 2 h predicting its 750,000 views (issue 35.7, loaded machine).
HBEONET_PREDICT_SECONDS_PER_IMAGE = {"small": 0.0011, "paper": 0.0044}
MONO_SECONDS_PER_IMAGE = 0.012
JOINT_SECONDS_PER_SENTENCE_EPOCH = 5e-5
BEO_SECONDS_PER_CELL = 1e-6   # VBPCA, per training object and voxel cell (6.3 s: 32 couches at 64³)
# Bytes of the stage files: measured at the tiny demo (small arch), the paper arch scaled by
# its parameters (about 4x: twice the conv widths, twice the first fully connected layer).
NET_BYTES = {"small": 2_520_000, "paper": 10_000_000}
MONO_BYTES = 4_150_000
JOINT_BYTES = 880_000
BEO_BYTES_PER_CELL_COMPONENT = 8.5   # float64 loadings and their variances (4.46 MB at 32³ x 16)
RATES = ("CPU times measured on this 2-core machine at every network's max_epochs; "
         "training/plan.py")


def _class_counts(snap, cls: str) -> dict:
    """Objects per split, depth views per object, and the grid size of one class."""
    from training.data import class_object_ids
    ids = set(class_object_ids(snap, cls))
    splits = snap.table("splits")
    splits = splits[splits["object_id"].isin(ids)]
    renders = snap.table("renders")
    renders = renders[(renders["kind"] == "depth") & renders["object_id"].isin(ids)]
    views = dict(zip(renders["object_id"], renders["n_views"].astype(int)))
    voxels = snap.table("voxels")
    resolution = int(voxels[voxels["object_id"].isin(ids)]["resolution"].max()) if ids else 0
    sentences = snap.table("sentences")
    by_split = {s: sorted(splits[splits["split"] == s]["object_id"]) for s in ("train", "dev",
                                                                               "test")}
    shape = (int(renders["height"].max()), int(renders["width"].max())) if len(renders) else (0, 0)
    return {"objects": len(ids), "views": sum(views.values()), "resolution": resolution,
            "image_shape": shape,
            "split": {s: len(v) for s, v in by_split.items()},
            "split_views": {s: sum(views.get(o, 0) for o in v) for s, v in by_split.items()},
            "sentences": int(sentences["object_id"].isin(set(by_split["train"])).sum())}


def cache_bytes_per_view(hbeonet: C.HBEONetConfig, image_shape: tuple[int, int],
                         raw: bool | None = None) -> int:
    """Bytes of one view in a fit's view cache (``training.loader.ViewCache``): a float16 crop
    and its float32 median; or, when batches are made from the raw views (sensor noise or
    occlusion: ``Preprocessing.raw``), the float16 render and its float32 intrinsics, which at
    the renders' 128² is four times the crop (the plan counted the crop for both and
    under-stated a sensor-noise or occlusion run's disk by that much)."""
    if raw is None:
        raw = hbeonet.sensor_noise != "none" or hbeonet.occlusion > 0
    if raw:
        h, w = image_shape
        return 2 * h * w + 4 * 9
    return 2 * hbeonet.image_size ** 2 + 4


def plan_run(cfg: C.RunConfig, snap, stages_dir: Path) -> planning.Plan:
    """The plan of `train(cfg, snap)`: per class, what its stages read, store and take."""
    have = snap.manifest["counts"]["objects_by_class"]
    classes = cfg.classes or tuple(sorted(have))
    steps, objects = [], 0
    arch = cfg.hbeonet.arch
    for cls in classes:
        if cls not in have:
            continue   # train() refuses it by name
        n = _class_counts(snap, cls)
        objects += n["objects"]
        train, dev = n["split"]["train"], n["split"]["dev"]
        per_obj = n["views"] / max(n["objects"], 1)
        seen = lambda cap: (train + dev) * (min(cap, per_obj) if cap else per_obj)  # noqa: E731
        k = max(1, min(cfg.beo.n_components, train - 1))
        cells = n["resolution"] ** 3
        nets = 1 + ("frontal" in C.transfer_nets(cfg))
        variants = len(cfg.joint.variants)
        joints = variants * (("full" in cfg.conditions) + ("partial" in cfg.conditions)
                             + ("transfer" in cfg.conditions) * len(C.transfer_nets(cfg)))
        monos = cfg.monolithic.enabled * (bool({"full", "partial"} & set(cfg.conditions))
                                          + ("transfer" in cfg.conditions))
        images = seen(cfg.hbeonet.max_views)
        steps_seen = cfg.hbeonet.max_epochs * images   # a step budget caps the images trained on
        if cfg.hbeonet.max_steps:
            steps_seen = min(steps_seen, cfg.hbeonet.max_steps * cfg.hbeonet.batch_size)
        seconds = (train * cells * BEO_SECONDS_PER_CELL
                   + nets * steps_seen * HBEONET_SECONDS_PER_IMAGE[arch]
                   + nets * n["views"] * HBEONET_PREDICT_SECONDS_PER_IMAGE[arch]
                   + monos * cfg.monolithic.max_epochs * seen(cfg.monolithic.max_views)
                   * MONO_SECONDS_PER_IMAGE
                   + joints * cfg.joint.max_epochs * n["sentences"]
                   * JOINT_SECONDS_PER_SENTENCE_EPOCH)
        size = (cells * (k + 1) * BEO_BYTES_PER_CELL_COMPONENT
                + nets * (NET_BYTES[arch] + n["views"] * (k + 1) * 4)   # + every view's prediction
                + monos * MONO_BYTES + joints * JOINT_BYTES
                # the fits' temporary view caches, on disk while a fit runs
                + nets * images * cache_bytes_per_view(cfg.hbeonet.hbeonet(cfg.seed),
                                                       n["image_shape"])
                + monos * seen(cfg.monolithic.max_views) * cache_bytes_per_view(
                    cfg.hbeonet.hbeonet(cfg.seed), n["image_shape"], raw=False))
        reused = (stages_dir / cls).is_dir()
        budget = f" (at most {cfg.hbeonet.max_steps:,} steps)" if cfg.hbeonet.max_steps else ""
        steps.append(planning.Step(
            f"[{cls}]", n["objects"], images=n["views"], bytes=int(size), seconds=seconds,
            basis=f"{train} train / {dev} dev / {n['split']['test']} test objects, "
                  f"{nets} HBEONet(s) x {cfg.hbeonet.max_epochs} epochs over {images:,.0f} "
                  f"views{budget}, then predicting all {n['views']:,} views, {monos} monolithic, "
                  f"{joints} grounding models, BEO {k} components "
                  f"at {n['resolution']}³" + ("; stages stored by an earlier run with the same inputs "
                                               "are reused and cost less" if reused else ""),
            verb="to train on"))
    return planning.Plan(f"training.run --snapshot {snap.version}", snap.store.root, objects,
                         tuple(steps), RATES,
                         ("images are the depth views read; the time assumes no early stop",))
