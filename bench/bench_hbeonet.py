"""HBEONet inference time per depth image on CPU, against the nearest-neighbour lookup.

    python bench/bench_hbeonet.py [--k 300] [--database 2000] [--arch small|paper]

Both answer the same query ("which shape is this depth image?"): HBEONet by one forward pass
(preprocessing included), the object-database baseline by a nearest-neighbour search over a
database of preprocessed training views. The paper reports under 100 ms per query.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.object.hbeonet import HBEONet, HBEONetConfig, predict  # noqa: E402
from training.object.preprocess import preprocess_depth  # noqa: E402
from training.run import ARCHS  # noqa: E402


def depth_images(n: int, size: int = 128, seed: int = 0) -> np.ndarray:
    """Boxes and ellipsoids of random size and position, rendered analytically."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size - 0.5
    out = np.zeros((n, size, size), np.float32)
    for i in range(n):
        cx, cy, rx, ry = rng.uniform(-0.1, 0.1, 2).tolist() + rng.uniform(0.1, 0.35, 2).tolist()
        r = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2
        out[i] = np.where(r < 1, 2.5 - 0.4 * np.sqrt(np.clip(1 - r, 0, 1)), 0)
    return out


def timed(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--k", type=int, default=300, help="BEO coefficients")
    ap.add_argument("--database", type=int, default=2000, help="views in the NN database")
    ap.add_argument("--arch", choices=sorted(ARCHS), default="small")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    torch.manual_seed(0)
    cfg = HBEONetConfig(**ARCHS[args.arch], device="cpu")
    net = HBEONet(cfg, args.k).eval()
    queries = depth_images(256, seed=1)
    db = torch.from_numpy(preprocess_depth(depth_images(args.database), cfg.image_size)
                          .reshape(args.database, -1))

    def nn_lookup(q):
        x = torch.from_numpy(preprocess_depth(q, cfg.image_size).reshape(len(q), -1))
        return torch.cdist(x, db).argmin(dim=1)

    predict(net, queries[:8]), nn_lookup(queries[:8])  # warm up both
    single_net = timed(lambda: predict(net, queries[:1]), args.repeats)
    single_nn = timed(lambda: nn_lookup(queries[:1]), args.repeats)
    batch_net = timed(lambda: predict(net, queries), max(3, args.repeats // 5)) / len(queries)
    batch_nn = timed(lambda: nn_lookup(queries), max(3, args.repeats // 5)) / len(queries)
    params = sum(p.numel() for p in net.parameters())
    print(f"HBEONet ({args.arch}, {params / 1e6:.2f}M parameters, k={args.k}), "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'':28s} {'HBEONet ms':>11s} {'NN (' + str(args.database) + ' views) ms':>22s} "
          f"{'ratio NN/HBEONet':>17s}")
    print(f"{'single query':28s} {1e3 * single_net:11.2f} {1e3 * single_nn:22.2f} "
          f"{single_nn / single_net:17.2f}")
    print(f"{'per image, batch of 256':28s} {1e3 * batch_net:11.2f} {1e3 * batch_nn:22.2f} "
          f"{batch_nn / batch_net:17.2f}")
    print(f"paper's bound: 100 ms per query -> HBEONet single query is "
          f"{100 / (1e3 * single_net):.0f}x under it")


if __name__ == "__main__":
    main()
