"""Train the object side of the grounding model from one snapshot, and measure it.

    python -m training.run --snapshot demo-v1 [--class couch] [--arch small|paper]

Per class, top to bottom:
  1. BEO: VBPCA over the training objects' voxel vectors (W' = orth([W, μ])), scored on
     held-out objects by explained variance and IoU of the back-projected voxels.
  2. HBEONet on depth views of training objects → full-view BEO coefficients, early-stopped on
     dev objects; scored on test views by IoU of back-projected predictions, per view label.
  3. Nearest-neighbour baseline in the same run: the training object whose depth view is
     closest to the query view (the object-database approach the paper contrasts with).
  4. View transfer: HBEONet and the baseline see only frontal views in training and are tested
     on side-rear views.
Metrics go to `STORE/tables/results/beo_metrics/<run_id>.parquet` (SQL: results.beo_metrics);
models to `STORE/models/<snapshot>/<run_id>/<class>/`.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone

import joblib
import numpy as np
import torch

from dataset import snapshot as snapshots
from dataset.store import Store
from training.artifacts import model_dir
from training.data import ClassData, load_class, metrics_frame
from training.hbeonet import HBEONetConfig, fit_hbeonet, predict, save_model
from training.preprocess import preprocess_depth
from training.subspace_quality import explained_variance, voxel_iou
from training.vbpca import VBPCA

FRONTAL = ("front", "front-side")
TRANSFER_TEST = ("side-rear",)
VIEW_LABELS = ("front", "front-side", "side", "side-rear", "rear")
ARCHS = {
    "small": dict(conv_widths=(16, 32, 64, 128), fc_sizes=(256,)),  # demo scale on a laptop
    "paper": dict(conv_widths=(32, 64, 128, 256), fc_sizes=(512, 256)),
}


@dataclass
class RunConfig:
    snapshot: str
    classes: tuple[str, ...] = ()       # empty: every class in the snapshot
    n_components: int = 300             # capped by the number of training objects
    vbpca_max_iter: int = 300
    arch: str = "small"
    max_views: int | None = None        # per object; None uses every stored view
    view_transfer: bool = True
    seed: int = 0
    hbeonet: HBEONetConfig = field(default_factory=lambda: HBEONetConfig(
        max_epochs=25, patience=5, batch_size=64, progress=True))


def fit_subspace(cfg: RunConfig, data: ClassData) -> VBPCA:
    X = data.X()
    train = data.objects_in("train")
    k = min(cfg.n_components, len(train) - 1)
    return VBPCA(n_components=k, max_iter=cfg.vbpca_max_iter,
                 random_state=cfg.seed).fit(X[train])


def nearest_neighbour_voxels(cfg: HBEONetConfig, data: ClassData, train_views: np.ndarray,
                             query_views: np.ndarray) -> np.ndarray:
    """Voxels of the training object whose preprocessed depth view is closest to each query."""
    prep = lambda idx: torch.from_numpy(preprocess_depth(  # noqa: E731
        data.depth[idx], cfg.image_size, cfg.margin, cfg.depth_scale).reshape(len(idx), -1))
    db, q = prep(train_views), prep(query_views)
    best = torch.cdist(q, db).argmin(dim=1).numpy()
    return data.voxels[data.view_object[train_views[best]]]


def run_class(cfg: RunConfig, snap, data: ClassData, run_id: str, log=print) -> list[dict]:
    rows = []
    def record(model, condition, method, metric, values):
        values = np.atleast_1d(values)
        rows.append({"run_id": run_id, "snapshot": snap.version, "class": data.class_name,
                     "model": model, "condition": condition, "method": method, "metric": metric,
                     "value": float(np.mean(values)), "n": int(values.size)})
    X = data.X()
    test, train = data.objects_in("test"), data.objects_in("train")
    if len(test) == 0 or len(train) < 2:
        raise ValueError(f"{data.class_name}: need train and test objects, got "
                         f"{len(train)} train / {len(test)} test")

    # 1. BEO subspace
    t = time.perf_counter()
    beo = fit_subspace(cfg, data)
    log(f"[{data.class_name}] VBPCA: {beo.n_components_} components from {len(train)} objects "
        f"in {time.perf_counter() - t:.1f}s")
    record("beo", "subspace", "vbpca", "explained_variance_train", explained_variance(beo, X[train]))
    held_out = test if len(test) >= 2 else np.union1d(test, data.objects_in("dev"))
    record("beo", "subspace", "vbpca", "explained_variance_test",
           explained_variance(beo, X[held_out]) if len(held_out) >= 2 else np.nan)
    record("beo", "full-view", "vbpca", "iou",
           voxel_iou(data.voxels[test], beo.inverse_transform(beo.transform(X[test]))
                     .reshape(data.voxels[test].shape)))
    record("beo", "subspace", "vbpca", "n_components", beo.n_components_)
    coeffs = beo.transform(X)  # the full-view targets of every object

    # 2-4. HBEONet and the nearest-neighbour baseline, all views and frontal-only
    hb = replace(cfg.hbeonet, seed=cfg.seed, **ARCHS[cfg.arch])
    out = model_dir(snap.store, snap.version, run_id, data.class_name)
    out.mkdir(parents=True, exist_ok=True)
    joblib.dump(beo, out / "vbpca.joblib")
    conditions = [("partial-view", None, None, "hbeonet.pt")]
    if cfg.view_transfer:
        conditions.append(("view-transfer", FRONTAL, TRANSFER_TEST, "hbeonet_frontal.pt"))
    for condition, train_labels, test_labels, filename in conditions:
        tr, dv = data.views_of("train", train_labels), data.views_of("dev", train_labels)
        te = data.views_of("test", test_labels)
        if len(tr) == 0 or len(te) == 0:
            log(f"[{data.class_name}] {condition}: no views to train or test on; skipped")
            continue
        if len(dv) == 0:
            dv = tr  # tiny snapshots: early stopping on training views
        t = time.perf_counter()
        net, history = fit_hbeonet(hb, data.depth[tr], coeffs[data.view_object[tr]],
                                   data.depth[dv], coeffs[data.view_object[dv]], log=lambda *_: None)
        log(f"[{data.class_name}] HBEONet ({condition}): {len(tr)} views, "
            f"{len(history['train_loss'])} epochs, {time.perf_counter() - t:.1f}s")
        save_model(out / filename, net, {"snapshot": snap.version, "run_id": run_id,
                                         "class": data.class_name, "condition": condition})
        truth = data.voxels[data.view_object[te]]
        pred = beo.inverse_transform(predict(net, data.depth[te])).reshape(truth.shape)
        iou_hb = voxel_iou(truth, pred)
        iou_nn = voxel_iou(truth, nearest_neighbour_voxels(hb, data, tr, te).astype(np.float32))
        record("hbeonet", condition, "hbeonet", "iou", iou_hb)
        record("hbeonet", condition, "nearest-neighbour", "iou", iou_nn)
        for label in VIEW_LABELS:
            sel = data.view_label[te] == label
            if sel.any():
                record("hbeonet", f"{condition}:{label}", "hbeonet", "iou", iou_hb[sel])
                record("hbeonet", f"{condition}:{label}", "nearest-neighbour", "iou", iou_nn[sel])
    (out / "run.json").write_text(json.dumps({"snapshot": snap.version, "run_id": run_id,
                                              "config": asdict(cfg)}, indent=2, default=str))
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.run", description=__doc__.split("\n")[0])
    p.add_argument("--snapshot", required=True)
    p.add_argument("--store", default=None)
    p.add_argument("--class", dest="classes", action="append", default=[])
    p.add_argument("--components", type=int, default=300)
    p.add_argument("--arch", choices=sorted(ARCHS), default="small")
    p.add_argument("--max-epochs", type=int, default=25)
    p.add_argument("--max-views", type=int, default=None)
    p.add_argument("--no-view-transfer", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    store = Store(args.store) if args.store else Store()
    cfg = RunConfig(args.snapshot, tuple(args.classes), args.components, arch=args.arch,
                    max_views=args.max_views, view_transfer=not args.no_view_transfer,
                    seed=args.seed)
    cfg.hbeonet = replace(cfg.hbeonet, max_epochs=args.max_epochs)
    try:
        snap = snapshots.load(cfg.snapshot, store)
    except (snapshots.SnapshotError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    classes = cfg.classes or tuple(sorted(snap.manifest["counts"]["objects_by_class"]))
    run_id = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
    rows = []
    for cls in classes:
        try:
            rows += run_class(cfg, snap, load_class(snap, cls, cfg.max_views), run_id)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    df = metrics_frame(rows)
    path = store.root / "tables" / "results" / "beo_metrics" / f"{run_id}.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    df.to_parquet(tmp, index=False)
    tmp.replace(path)
    summary = df[~df["condition"].str.contains(":")].pivot_table(
        index=["class", "condition", "method"], columns="metric", values="value")
    print(summary.to_string(float_format=lambda x: f"{x:.3f}"))
    print(f"\nrun {run_id}: metrics in {path} (SQL: results.beo_metrics)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
