"""Benchmark VBPCA against scikit-learn's randomized PCA on voxel-like data at BEO scale.

    python bench/bench_vbpca.py [--n 1000] [--d 262144] [--k 300] [--n-test 200] [--repeats 1]
                                [--quick]

Data: binary "voxel objects" on a 64^3 grid, a ball whose surface is pushed around by a
low-rank latent field (random separable cosines with decaying weights) and thresholded, so the
spectrum decays smoothly like real shape classes rather than having a clean gap; float32.
Reports fit time of ``VBPCA(k).fit`` and ``PCA(k, svd_solver="randomized", random_state=0).fit``
(goal: ratio <= 3), the peak of memory allocated during each fit (tracemalloc, which sees numpy
arrays but not BLAS scratch), process peak RSS, and explained variance on the training and a
held-out set plus held-out voxel IoU of the reconstructions. The CPU is shared, so with
``--repeats`` > 1 the two fits are interleaved and medians reported.
"""
from __future__ import annotations

import resource
import statistics
import time
import tracemalloc

import numpy as np
from harness import Bench


def make_voxels(n: int, d: int, rank: int = 40, seed: int = 0) -> np.ndarray:
    """n binary objects of d voxels (the first d cells of the smallest enclosing cube)."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(d ** (1 / 3) - 1e-9))
    g = ((np.arange(side, dtype=np.float32) + 0.5) / side) * 2 - 1
    x, y, z = (a.ravel()[:d] for a in np.meshgrid(g, g, g, indexing="ij"))
    fields = np.empty((rank, d), dtype=np.float32)
    for i in range(rank):
        f, ph = rng.integers(1, 4, size=3), rng.uniform(0, 2 * np.pi, size=3)
        fields[i] = (np.cos(np.pi * f[0] * x + ph[0]) * np.cos(np.pi * f[1] * y + ph[1])
                     * np.cos(np.pi * f[2] * z + ph[2]))
    fields *= (0.5 / np.sqrt(np.arange(1, rank + 1, dtype=np.float32)))[:, None]
    ball = (0.6 - np.sqrt(x ** 2 + y ** 2 + z ** 2)).astype(np.float32)
    out = np.empty((n, d), dtype=np.float32)
    for s in range(0, n, 256):  # in row blocks: the latent field never exists at full size
        latent = rng.standard_normal((min(256, n - s), rank), dtype=np.float32) @ fields
        latent += ball
        out[s:s + len(latent)] = latent > 0
    return out


def timed_fit(make, X) -> tuple[object, float, float]:
    tracemalloc.start()
    t0 = time.perf_counter()
    model = make().fit(X)
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return model, seconds, peak / 2**20


def main(argv: list[str] | None = None) -> None:
    from sklearn.decomposition import PCA

    from evaluation.metrics import explained_variance, voxel_iou
    from training.object.vbpca import VBPCA
    bench = Bench("bench_vbpca", __doc__)
    ap = bench.parser
    ap.add_argument("--n", type=int, default=1000, help="training objects")
    ap.add_argument("--d", type=int, default=64 ** 3, help="voxels per object")
    ap.add_argument("--k", type=int, default=300, help="components for both methods")
    ap.add_argument("--n-test", type=int, default=200, help="held-out objects")
    ap.add_argument("--repeats", type=int, default=1)
    args = bench.parse(argv)
    if args.quick:  # 16^3 grids, 120 objects: seconds
        args.n, args.d, args.k, args.n_test = min(args.n, 120), min(args.d, 16 ** 3), \
            min(args.k, 20), min(args.n_test, 30)

    t0 = time.perf_counter()
    data = make_voxels(args.n + args.n_test, args.d)
    X, X_test = data[:args.n], data[args.n:]
    print(f"data: N={args.n} (+{args.n_test} held out), D={args.d}, k={args.k}, float32, "
          f"occupancy {X.mean():.3f}, {X.nbytes / 2**20:.0f} MiB, made in "
          f"{time.perf_counter() - t0:.1f} s")

    makers = {
        "VBPCA": lambda: VBPCA(n_components=args.k),
        "PCA randomized": lambda: PCA(n_components=args.k, svd_solver="randomized",
                                      random_state=0),
    }
    times: dict[str, list[float]] = {name: [] for name in makers}
    peaks: dict[str, float] = {}
    models: dict[str, object] = {}
    for _ in range(args.repeats):
        for name, make in makers.items():
            models[name], seconds, peak = timed_fit(make, X)
            times[name].append(seconds)
            peaks[name] = max(peaks.get(name, 0.0), peak)

    print(f"\n{'method':<16}{'fit s':>9}{'peak MiB':>10}{'comps':>7}{'EV train':>10}"
          f"{'EV test':>9}{'IoU test':>10}")
    for name, model in models.items():
        recon = model.inverse_transform(model.transform(X_test))
        iou = voxel_iou(X_test > 0.5, recon).mean()
        comps = model.n_components_
        print(f"{name:<16}{statistics.median(times[name]):>9.2f}{peaks[name]:>10.0f}{comps:>7d}"
              f"{explained_variance(model, X):>10.4f}{explained_variance(model, X_test):>9.4f}"
              f"{iou:>10.4f}")
    vb, pca = models["VBPCA"], models["PCA randomized"]
    bench.compare("VBPCA fit", statistics.median(times["VBPCA"]),
                  statistics.median(times["PCA randomized"]), "randomized PCA fit", goal=3)
    print(f"VBPCA: {vb.n_iter_} sweeps, {vb.n_components_}/{min(args.k, args.n - 1)} components "
          f"kept, basis {vb.components_.shape[0]} directions (W and mean), noise var "
          f"{vb.noise_variance_:.4g}")
    print(f"explained_variance_ratio_ sum: VBPCA {vb.explained_variance_ratio_.sum():.4f}, "
          f"PCA {pca.explained_variance_ratio_.sum():.4f}")
    print(f"process peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB "
          f"(includes the data, {data.nbytes / 2**30:.2f} GiB)")
    bench.note(n=args.n, d=args.d, k=args.k, vbpca_components=int(vb.n_components_),
               vbpca_sweeps=int(vb.n_iter_))
    bench.finish()


if __name__ == "__main__":
    main()
