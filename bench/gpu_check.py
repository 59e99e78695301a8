"""Can the view loader keep a GPU busy? HBEONet training images/s on CUDA fed by the loader,
against the same steps on inputs already on the GPU, and their ratio (issue 35.2).

    python bench/gpu_check.py [--store STORE --snapshot V --class couch] [--views 20000]
                              [--workers 4] [--arch paper] [--seconds 60]

Without ``--store`` it makes synthetic 128x128 depth views in memory blobs (the same zstd codec
as the store, ``bench_loader.synthetic_views``). Both paths run the same HBEONet training steps
(``fit_hbeonet``, one epoch, no dev set): once with a ``training.loader.Selection`` (the view
cache built by ``--workers`` processes, batches pinned and copied with ``non_blocking``), once
with the preprocessed set moved whole to the GPU first (the in-memory path), timed from the
first to the last step after a warm-up fit. A ratio near 1 means the loader is not what limits
the GPU. Prints one JSON line; exits 2 without a CUDA device. Not run by CI (no GPU there).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    import torch
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store")
    ap.add_argument("--snapshot", default="demo-v1")
    ap.add_argument("--class", dest="cls", default="couch")
    ap.add_argument("--views", type=int, default=20_000, help="training views (synthetic or the first N)")
    ap.add_argument("--workers", type=int, default=min(8, (os.cpu_count() or 2) - 1))
    ap.add_argument("--arch", default="small")
    ap.add_argument("--batch-size", type=int, default=256)
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; run it where one is lent", file=sys.stderr)
        return 2
    os.environ["GBEO_LOADER_WORKERS"] = str(args.workers)
    from training.config import ARCHS, HBEONetConfig
    from training.loader import Selection
    from training.object.hbeonet import fit_hbeonet
    from training.object.preprocess import preprocess_depth
    if args.store:
        from dataset import snapshot
        from dataset.core.store import Store
        from training.data import load_class
        data = load_class(snapshot.load(args.snapshot, Store(args.store)), args.cls)
        views, rows = data.depth, data.views_of("train")[:args.views]
    else:
        from bench_loader import synthetic_views
        views = synthetic_views(max(1, args.views // 100), 100, 128)
        rows = np.arange(min(args.views, len(views)))
    cfg = HBEONetConfig(**ARCHS[args.arch], device="cuda", max_epochs=1, progress=False,
                        batch_size=args.batch_size)
    y = np.random.default_rng(0).normal(size=(len(rows), 16)).astype(np.float32)

    def timed(images) -> float:
        torch.cuda.synchronize()
        t = time.perf_counter()
        fit_hbeonet(cfg, images, y, log=None, cache_dir=tmp)
        torch.cuda.synchronize()
        return time.perf_counter() - t

    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        resident = preprocess_depth(views[rows], cfg.image_size, cfg.margin, cfg.depth_scale)
        timed(resident[:2 * args.batch_size])                     # warm up CUDA and cuDNN
        t_resident = timed(resident)                               # set moved whole to the GPU
        t_loader = timed(Selection(views, rows))                   # cache built, then batches
    out = {"device": torch.cuda.get_device_name(0), "views": int(len(rows)),
           "workers": args.workers, "arch": args.arch, "batch_size": args.batch_size,
           "resident_images_per_s": len(rows) / t_resident,
           "loader_images_per_s": len(rows) / t_loader,
           "ratio_loader_to_resident": t_resident / t_loader,
           "note": "loader time includes its once-per-fit cache build (decode + crop)"}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
