"""Latency of one grounding query: one phrase, three depth images, models loaded, on CPU.

    python bench/bench_query.py [--store STORE] [--run latest] [--class couch] [--repeats 300]
                                [--mirror]

End to end is ``Grounder.rank`` (segmentation, crop and resample, HBEONet, both branches of the
grounding model, cosine, the optional question); the baseline in the same run is the bare
network forward passes on already preprocessed inputs (HBEONet on three images, the object
branch, the text branch on pre-tokenised input). The paper reports under 100 ms per query; the
goal here is a median at or under 5 ms on 2 cores. Each grounding variant of the run is timed
(MiniLM variants include the transformer's forward pass for the phrase). ``--mirror`` also
times each variant with HBEONet averaged over every image and its mirror image (``+mirror``),
against the same baseline.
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

from dataset import snapshot as snapshots  # noqa: E402
from dataset.core.store import Store  # noqa: E402
from evaluation.ground import Grounder  # noqa: E402
from training.artifacts import run_manifest  # noqa: E402
from training.object.preprocess import preprocess_depth  # noqa: E402

PHRASES = ["the couch with no arms", "a long sleek car", "a jet airliner with two engines"]


def timeit(fn, repeats: int) -> list[float]:
    for _ in range(10):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--store", default="store")
    p.add_argument("--run", default="latest")
    p.add_argument("--class", dest="class_name", default="couch")
    p.add_argument("--repeats", type=int, default=300)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--mirror", action="store_true", help="also time the +mirror switch")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    store = Store(args.store)
    manifest = run_manifest(store, args.run)
    snap = snapshots.load(manifest["snapshot"], store)
    objects = snap.table("objects")
    ids = list(objects[objects["class"] == args.class_name]["object_id"][:3])
    images = [snap.depth_views(o)["depth"][0] for o in ids]
    text = {"couch": PHRASES[0], "car": PHRASES[1], "airplane": PHRASES[2]}[args.class_name]
    print(f"run {manifest['run_id']}, class {args.class_name}, {len(images)} images of "
          f"{images[0].shape}, {args.threads} torch threads, {args.repeats} repeats")
    print(f"{'variant':28s} {'e2e median ms':>14s} {'p90 ms':>8s} {'bare forward ms':>16s} "
          f"{'ratio':>6s}")
    for variant in manifest["config"]["joint"]["variants"]:
        g = Grounder.load(store, manifest["run_id"], args.class_name, variant)
        c = g.hbeonet.config
        x = torch.from_numpy(np.concatenate([preprocess_depth(d, c.image_size, c.margin,
                                                              c.depth_scale) for d in images]))
        tokens = g.model.text_inputs([text])

        def bare():
            with torch.inference_mode():
                coeffs = g.hbeonet(x)
                g.model.module_["object"](coeffs)
                g.model.module_["text"](tokens)

        phrases = iter(f"{text} {i}" for i in range(10 ** 6))  # a new phrase every query
        base = timeit(bare, args.repeats)
        b = statistics.median(base) * 1e3
        grounders = [(variant, g)]
        if args.mirror:
            grounders.append((variant + "+mirror", Grounder.load(
                store, manifest["run_id"], args.class_name, variant, mirror=True)))
        for name, gr in grounders:
            e2e = timeit(lambda gr=gr: gr.rank(next(phrases), images), args.repeats)
            med, p90 = statistics.median(e2e) * 1e3, sorted(e2e)[int(0.9 * len(e2e))] * 1e3
            print(f"{name:28s} {med:14.2f} {p90:8.2f} {b:16.2f} {med / b:6.2f}x")
    print("\ngoal: median <= 5 ms per query (the paper: < 100 ms)")


if __name__ == "__main__":
    main()
