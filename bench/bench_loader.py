"""The depth-view loader (training.loader): images/s, a streamed HBEONet epoch against the same
epoch in memory, and the peak memory of both.

    python bench/bench_loader.py --store STORE --snapshot V [--class couch] [--quick]

Figures, each measured in this run:

* loader images/s at 0, 1 and 2 ``DataLoader`` workers: (a) decode + crop, the once-per-fit
  view-cache build (zstd ``.npz`` per object, crop, median); (b) a training epoch's batches
  (``pread`` of cached crops, normalisation), what a GPU is fed every epoch; (c) decode + the
  whole preprocessing in order, what prediction reads. Goal: (b) >= 20,000 images/s with 2
  workers (one GPU busy); (a) and (c) are stated with what limits them.
* one HBEONet epoch (``fit_hbeonet``, one epoch, no dev set; setup included: the cache build
  against the whole-set preprocessing) streamed against in memory, as a speed ratio (goal
  >= 0.9x), each in a child process whose peak resident memory is measured for the whole
  process tree (children included: workers are processes), sampled from /proc every 20 ms.

``--quick`` (CI) uses synthetic views in memory blobs (the same zstd codec, no store) and a tiny
network; its figures are not the benchmark's.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from harness import REPO, Bench, descendants

GOAL_IMAGES_PER_S = 20_000


OCCLUSION = 0.25   # the occluded case: amt-proxy-scenes-couch-occlusion's setting


def synthetic_views(objects: int, per_object: int, size: int = 128):
    """A ``DepthViews`` over synthetic depth renders, stored as real blobs (zstd ``.npz``) in
    memory: the decode path of a snapshot without a store."""
    from dataset.core.codec import load_npz, npz_bytes
    from training.loader import DepthViews

    class MemoryBlobs(DepthViews):
        def blob(self, obj: int):
            self.blobs_read += 1
            return load_npz(self.blobs[obj])

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size] / size - 0.5
    blobs = []
    for _ in range(objects):
        d = np.zeros((per_object, size, size), np.float16)
        for v in range(per_object):
            rx, ry = rng.uniform(0.1, 0.35, 2)
            r = (xx / rx) ** 2 + (yy / ry) ** 2
            d[v] = np.where(r < 1, 2.5 - 0.4 * np.sqrt(np.clip(1 - r, 0, 1)), 0)
        blobs.append(npz_bytes({"depth": d}))
    views = MemoryBlobs(None, [str(i) for i in range(objects)], np.full(objects, per_object),
                        (size, size))
    views.blobs = blobs
    return views


def open_views(args):
    if args.quick:
        return synthetic_views(6, 16, 64), None
    from dataset import snapshot
    from dataset.core.store import Store
    from training.data import load_class
    data = load_class(snapshot.load(args.snapshot, Store(args.store)), args.cls)
    return data.depth, data


def training_rows(args, views, data) -> np.ndarray:
    rows = data.views_of("train") if data is not None else np.arange(len(views))
    return rows[:args.limit] if args.limit else rows


def network(quick: bool):
    from training.config import ARCHS, HBEONetConfig
    arch = dict(conv_widths=(4, 8), fc_sizes=(16,), image_size=16) if quick else ARCHS["small"]
    # one torch thread: the children's CPU seconds then measure the work, not spinning
    # threads, and compare on a shared machine where wall-clock seconds swing 2x
    return HBEONetConfig(**arch, device="cpu", max_epochs=1, progress=False, num_threads=1)


def rates(args, views, rows, workers: int, tmp: Path, occlusion: float = 0.0) -> dict:
    """(a) cache build, (b) an epoch of batches, (c) streamed preprocessing: images/s.
    ``occlusion`` > 0: the cache of an ``hbeonet.occlusion`` fit (raw views, each batch cut
    and cropped), without (c)."""
    from training.loader import BatchLoader, Preprocess, Preprocessing, ViewCache, stream_inputs
    size = network(args.quick).image_size
    t, cpu = time.perf_counter(), time.process_time()
    cache = ViewCache(views, rows, Preprocessing(size=size, occlusion=occlusion), tmp, workers)
    build = len(rows) / (time.perf_counter() - t)
    build_cpu = len(rows) / (time.process_time() - cpu)
    try:
        loader = BatchLoader(cache, workers)
        perm = np.random.default_rng(0).permutation(len(rows))
        batches = [perm[i:i + 64] for i in range(0, len(perm), 64)]
        for _ in loader.epoch(0, batches[:2]):   # start the workers
            pass
        t, cpu = time.perf_counter(), time.process_time()
        n = sum(len(x) for x, _, _ in loader.epoch(1, batches))
        epoch = n / (time.perf_counter() - t)
        epoch_cpu = n / (time.process_time() - cpu)
        del loader
    finally:
        cache.close()
    if occlusion:
        return {"build": build, "epoch": epoch, "epoch_per_cpu_s": epoch_cpu}
    t = time.perf_counter()
    n = sum(len(x) for x in stream_inputs(views, Preprocess(size), rows, 256, workers))
    stream = n / (time.perf_counter() - t)
    # per CPU-second of this process: the work itself when it is all here (0 workers), a
    # figure that holds still on a shared machine where wall-clock rates do not
    return {"build": build, "epoch": epoch, "stream": stream,
            **({"build_per_cpu_s": build_cpu, "epoch_per_cpu_s": epoch_cpu} if not workers else {})}


# ----------------------------------------------------------------------------- the child runs

def child(args) -> None:
    """One HBEONet epoch on the training views, streamed or in memory; prints its seconds."""
    from training.loader import Selection
    from training.object.hbeonet import fit_hbeonet
    views, data = open_views(args)
    rows = training_rows(args, views, data)
    targets = np.random.default_rng(0).normal(size=(len(rows), 8)).astype(np.float32)
    cfg = network(args.quick)
    import resource
    t, cpu = time.perf_counter(), time.process_time()
    if args.child == "stream":
        fit_hbeonet(cfg, Selection(views, rows), targets, log=None, cache_dir=args.tmp)
    else:
        fit_hbeonet(cfg, views[rows], targets, log=None)
    workers = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(json.dumps({"seconds": time.perf_counter() - t, "images": int(len(rows)),
                      "cpu_seconds": time.process_time() - cpu + workers.ru_utime
                      + workers.ru_stime}))


def _tree_rss(pid: int) -> int:
    """Resident bytes of ``pid`` and every descendant (from /proc)."""
    total = 0
    for p in descendants(pid):
        try:
            with open(f"/proc/{p}/status") as f:
                total += next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) << 10
        except (OSError, StopIteration, ValueError):
            continue
    return total


def measured_child(argv: list[str], mode: str, tmp: Path) -> dict:
    cmd = [sys.executable, __file__, *argv, "--child", mode, "--tmp", str(tmp)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=REPO)
    peak = 0
    while proc.poll() is None:
        peak = max(peak, _tree_rss(proc.pid))
        time.sleep(0.02)
    out = proc.stdout.read()
    if proc.returncode != 0:
        raise RuntimeError(f"the {mode} child failed ({proc.returncode}): {out[-2000:]}")
    return {**json.loads(out.strip().splitlines()[-1]), "peak_rss": peak}


def main(argv: list[str] | None = None) -> None:
    bench = Bench("bench_loader", __doc__, store=True)
    ap = bench.parser
    ap.add_argument("--snapshot", default="demo-v1")
    ap.add_argument("--class", dest="cls", default="couch")
    ap.add_argument("--limit", type=int, default=0, help="at most this many training views")
    ap.add_argument("--child", choices=["stream", "memory"], help=argparse_hidden())
    ap.add_argument("--tmp", default=None, help=argparse_hidden())
    args = bench.parse(argv)
    if args.child:
        return child(args)
    import tempfile
    passed = [a for a in (argv if argv is not None else sys.argv[1:])]
    with tempfile.TemporaryDirectory(prefix="bench-loader-") as tmp:
        views, data = open_views(args)
        rows = training_rows(args, views, data)
        figures = {w: rates(args, views, rows, w, Path(tmp)) for w in (0, 1, 2)}
        for w, f in figures.items():
            print(f"{w} workers: cache build (decode + crop) {f['build']:,.0f} images/s, epoch "
                  f"batches (read + normalise) {f['epoch']:,.0f} images/s, decode + "
                  f"preprocess in order {f['stream']:,.0f} images/s")
        print(f"per CPU-second (0 workers): cache build {figures[0]['build_per_cpu_s']:,.0f}, "
              f"epoch batches {figures[0]['epoch_per_cpu_s']:,.0f} images")
        bench.note(images=int(len(rows)), cpus=os.cpu_count(), load=os.getloadavg(),
                   rates={str(w): {k: round(v) for k, v in f.items()} for w, f in figures.items()})
        bench.compare("epoch batches images/s, 2 workers", figures[2]["epoch"], GOAL_IMAGES_PER_S,
                      "the goal's 20,000 images/s", unit="images/s", goal=1.0,
                      lower_is_better=False)
        bench.compare("decode + crop images/s, 2 workers", figures[2]["build"],
                      figures[0]["build"], "0 workers", unit="images/s", lower_is_better=False)
        # an occlusion-trained fit (hbeonet.occlusion) cuts and crops every batch from the raw
        # views: what that costs against the clean cache, in this process (no goal)
        cut = rates(args, views, rows, 0, Path(tmp), OCCLUSION)
        print(f"0 workers, hbeonet.occlusion {OCCLUSION:g}: epoch batches (read, cut, crop, "
              f"normalise) {cut['epoch']:,.0f} images/s, {cut['epoch_per_cpu_s']:,.0f} per "
              f"CPU-second")
        bench.note(occluded=({k: round(v) for k, v in cut.items()}))
        bench.compare("occluded epoch batches per CPU-second, 0 workers",
                      cut["epoch_per_cpu_s"], figures[0]["epoch_per_cpu_s"],
                      "the clean cache's", unit="images/s", lower_is_better=False)
        stream = measured_child(passed, "stream", Path(tmp))
        memory = measured_child(passed, "memory", Path(tmp))
    print(f"one HBEONet epoch on {stream['images']:,} views: streamed {stream['seconds']:.1f}s, "
          f"{stream['cpu_seconds']:.1f} CPU-s (peak RSS {stream['peak_rss'] / 2**20:,.0f} MiB, "
          f"process tree), in memory {memory['seconds']:.1f}s, {memory['cpu_seconds']:.1f} "
          f"CPU-s (peak {memory['peak_rss'] / 2**20:,.0f} MiB)")
    bench.note(epoch_streamed=stream, epoch_in_memory=memory)
    bench.compare("streamed epoch speed (CPU seconds)", memory["cpu_seconds"],
                  stream["cpu_seconds"], "in-memory epoch speed", unit="x", goal=0.9,
                  lower_is_better=False)
    bench.compare("streamed epoch speed (wall clock)", memory["seconds"], stream["seconds"],
                  "in-memory epoch speed", unit="x", lower_is_better=False)
    bench.compare("streamed epoch peak RSS", stream["peak_rss"], memory["peak_rss"],
                  "in-memory epoch peak RSS", unit="bytes")
    bench.finish()


def argparse_hidden():
    import argparse
    return argparse.SUPPRESS


if __name__ == "__main__":
    main()
