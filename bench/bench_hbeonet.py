"""HBEONet inference time per depth image on CPU, against the nearest-neighbour lookup.

    python bench/bench_hbeonet.py [--k 300] [--database 2000] [--arch small|paper] [--quick]

Both answer the same query ("which shape is this depth image?"): HBEONet by one forward pass
(preprocessing included), the object-database baseline by a nearest-neighbour search over a
database of preprocessed training views. The paper reports under 100 ms per query.
"""
from __future__ import annotations

import numpy as np
from harness import Bench, median, timed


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


def main(argv: list[str] | None = None) -> None:
    import torch

    from training.config import ARCHS
    from training.object.hbeonet import HBEONet, HBEONetConfig, predict
    from training.object.preprocess import preprocess_depth
    bench = Bench("bench_hbeonet", __doc__)
    ap = bench.parser
    ap.add_argument("--k", type=int, default=300, help="BEO coefficients")
    ap.add_argument("--database", type=int, default=2000, help="views in the NN database")
    ap.add_argument("--arch", choices=sorted(ARCHS), default="small")
    ap.add_argument("--repeats", type=int, default=20)
    args = bench.parse(argv)
    if args.quick:
        args.database, args.repeats = min(args.database, 200), min(args.repeats, 3)
    torch.manual_seed(0)
    cfg = HBEONetConfig(**ARCHS[args.arch], device="cpu")
    net = HBEONet(cfg, args.k).eval()
    queries = depth_images(32 if args.quick else 256, seed=1)
    db = torch.from_numpy(preprocess_depth(depth_images(args.database), cfg.image_size)
                          .reshape(args.database, -1))

    def nn_lookup(q):
        x = torch.from_numpy(preprocess_depth(q, cfg.image_size).reshape(len(q), -1))
        return torch.cdist(x, db).argmin(dim=1)

    predict(net, queries[:8]), nn_lookup(queries[:8])  # warm up both
    single_net = median(timed(lambda: predict(net, queries[:1]), args.repeats))
    single_nn = median(timed(lambda: nn_lookup(queries[:1]), args.repeats))
    batch_repeats = max(3, args.repeats // 5)
    batch_net = median(timed(lambda: predict(net, queries), batch_repeats)) / len(queries)
    batch_nn = median(timed(lambda: nn_lookup(queries), batch_repeats)) / len(queries)
    params = sum(p.numel() for p in net.parameters())
    print(f"HBEONet ({args.arch}, {params / 1e6:.2f}M parameters, k={args.k}), "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'':28s} {'HBEONet ms':>11s} {'NN (' + str(args.database) + ' views) ms':>22s} "
          f"{'ratio NN/HBEONet':>17s}")
    print(f"{'single query':28s} {1e3 * single_net:11.2f} {1e3 * single_nn:22.2f} "
          f"{single_nn / single_net:17.2f}")
    print(f"{'per image, batch of ' + str(len(queries)):28s} {1e3 * batch_net:11.2f} "
          f"{1e3 * batch_nn:22.2f} {batch_nn / batch_net:17.2f}")
    print(f"paper's bound: 100 ms per query -> HBEONet single query is "
          f"{100 / (1e3 * single_net):.1f}x under it")
    bench.compare("HBEONet single query", single_net, single_nn, "NN lookup")
    bench.compare("HBEONet per image in a batch", batch_net, batch_nn, "NN lookup")
    bench.note(single_query_ms=1e3 * single_net, arch=args.arch, parameters=params, k=args.k, database=args.database,
               torch=torch.__version__, threads=torch.get_num_threads())
    bench.finish()


if __name__ == "__main__":
    main()
