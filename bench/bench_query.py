"""Latency of one grounding query: one phrase, three depth images, models loaded, on CPU.

    python bench/bench_query.py [--store STORE] [--run latest] [--class couch] [--repeats 300]
                                [--mirror] [--quick] [--scene]

End to end is ``Grounder.rank`` (segmentation, crop and resample, HBEONet, both branches of the
grounding model, cosine, the optional question); the baseline in the same run is the bare
network forward passes on already preprocessed inputs (HBEONet on three images, the object
branch, the text branch on pre-tokenised input). The paper reports under 100 ms per query; the
goals here are a median at or under 5 ms on 2 cores and at most 1.3x the bare passes (issue
40). Each grounding variant of the run is timed (MiniLM variants include the transformer's
forward pass for the phrase). ``--mirror`` also
times each variant with HBEONet averaged over every image and its mirror image (``+mirror``),
against the same baseline. ``--quick`` without ``--store`` times models of the same
architecture built in-process, so CI can run it without a trained run.
"""
from __future__ import annotations

import statistics

import numpy as np
from harness import Bench, timed

RATIO_GOAL = 1.3   # issue 40: the familiarity warning on, at most 1.3x the networks' own passes
BUDGET_S = 0.005   # median per query of three 128^2 images on 2 threads
PHRASES = {"couch": "the couch with no arms", "car": "a long sleek car",
           "airplane": "a jet airliner with two engines"}


def quick_grounder(class_name: str, mirror: bool):
    """A grounder of the run's architecture built in-process (``--quick`` without a store):
    HBEONet untrained, the grounding model fitted for one epoch on a few phrases. Latency
    depends on the shapes of the networks, not on their weights, so this times the same work."""
    import torch

    from dataset.core.schema import get_class
    from evaluation.ground import Grounder
    from training.config import ARCHS
    from training.language.joint import GroundingData, GroundingModel
    from training.object.hbeonet import HBEONet, HBEONetConfig
    torch.manual_seed(0)
    k = 40
    net = HBEONet(HBEONetConfig(**ARCHS["small"], device="cpu"), k).eval()
    rng = np.random.default_rng(0)
    texts = [PHRASES[class_name], "a small one", "the big square one", "round and soft"] * 4
    objects = np.arange(len(texts)) % 8
    data = GroundingData(texts, objects, rng.standard_normal((8, k)).astype(np.float32),
                         np.arange(8), (rng.random((8, 6)) > 0.5).astype(np.float32))
    model = GroundingModel(max_epochs=1, patience=1, progress=False).fit(data, data)
    schema = get_class(class_name)
    return Grounder(class_name, net, model, schema.attribute_names, schema.attributes,
                    mirror=mirror)


SCENE_BUDGET_S = 0.300   # issue 36: a 640 x 480 frame's candidates and ranking, one core


def scene_case(bench, g, text: str, repeats: int) -> None:
    """``Grounder.rank_scene`` on a 640 x 480 frame (``evaluation.scenes.synthetic``: a floor,
    two couch-sized boxes, an armchair-sized one and a cup) with torch on one thread, against
    ``Grounder.rank`` on the same candidates' images already cut (the per-image query a user
    with hand-made masks runs): what finding the candidates adds, and the absolute budget."""
    import torch

    from evaluation.scenes import synthetic
    from evaluation.scenes.query import candidate_image
    from evaluation.scenes.segment import find_candidates
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cam = synthetic.camera((480, 640))
    depth, _ = synthetic.frame([synthetic.Box(-1.0, 3.2, (1.9, 0.85, 0.9), 0.3),
                                synthetic.Box(1.1, 3.8, (2.1, 0.8, 0.95), -0.4),
                                synthetic.Box(0.1, 2.4, (0.9, 0.8, 0.85), 0.8),
                                synthetic.Box(0.8, 2.2, (0.09, 0.1, 0.09))], (480, 640), cam)
    cands = [c for c in find_candidates(depth, cam, g.class_name) if c.reason is None]
    cut = [candidate_image(depth, c.mask, cam) for c in cands]
    images, masks = [i for i, _ in cut], [m for _, m in cut]
    phrases = iter(f"{text} {i}" for i in range(10 ** 6))
    warm = 1 if bench.quick else 3
    base = statistics.median(timed(lambda: g.rank(next(phrases), images, masks), repeats,
                                   warmup=warm))
    scene = timed(lambda: g.rank_scene(next(phrases), depth, cam), max(3, repeats // 10),
                  warmup=warm)
    med = statistics.median(scene)
    torch.set_num_threads(threads)
    print(f"scene 640x480, {len(cands)} candidates, 1 thread: rank_scene median {med * 1e3:.1f} "
          f"ms, per-image query of the same candidates {base * 1e3:.1f} ms")
    bench.compare("scene query", med, base, "per-image query of the same candidates")
    bench.compare("scene query median", med, SCENE_BUDGET_S, "the 300 ms budget", goal=1.0)
    bench.note(**{"scene candidates": len(cands), "scene median ms": med * 1e3,
                  "scene per-image median ms": base * 1e3})


def main(argv: list[str] | None = None) -> None:
    import torch

    from evaluation.ground import Grounder
    from training.object.preprocess import preprocess_depth
    bench = Bench("bench_query", __doc__, store=True)
    p = bench.parser
    p.add_argument("--class", dest="class_name", default="couch", choices=sorted(PHRASES))
    p.add_argument("--repeats", type=int, default=300)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--mirror", action="store_true", help="also time the +mirror switch")
    p.add_argument("--scene", action="store_true",
                   help="also time the scene query (issue 36): a 640 x 480 frame of several "
                        "objects, candidates and ranking on one thread, against the per-image "
                        "query of the same candidates; goal <= 300 ms")
    args = bench.parse(argv)
    torch.set_num_threads(args.threads)
    text = PHRASES[args.class_name]
    if args.quick and args.store is None:
        from bench_hbeonet import depth_images
        args.repeats = min(args.repeats, 10)
        images = list(depth_images(3, seed=2))
        variants = {"wordmean:cosine (untrained, quick)": lambda m: quick_grounder(
            args.class_name, m)}
        source = "in-process models (no --store)"
    else:
        if args.quick:
            args.repeats = min(args.repeats, 10)
        run, store = bench.run(), bench.store()
        objects = run.snapshot().table("objects")
        ids = list(objects[objects["class"] == args.class_name]["object_id"][:3])
        images = [run.snapshot().depth_views(o)["depth"][0] for o in ids]
        variants = {v: (lambda m, v=v: Grounder.load(store, run.run_id, args.class_name, v,
                                                       mirror=m))
                    for v in run.config.joint.variants}
        source = f"run {run.run_id}"
    print(f"{source}, class {args.class_name}, {len(images)} images of {images[0].shape}, "
          f"{args.threads} torch threads, {args.repeats} repeats")
    print(f"{'variant':36s} {'e2e median ms':>14s} {'p90 ms':>8s} {'bare forward ms':>16s} "
          f"{'ratio':>6s}")
    for variant, load in variants.items():
        g = load(False)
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
        warm = 2 if args.quick else 10
        b = statistics.median(timed(bare, args.repeats, warmup=warm))
        grounders = [(variant, g)] + ([(variant + "+mirror", load(True))] if args.mirror else [])
        for name, gr in grounders:
            e2e = timed(lambda gr=gr: gr.rank(next(phrases), images), args.repeats, warmup=warm)
            med, p90 = statistics.median(e2e), sorted(e2e)[int(0.9 * len(e2e))]
            print(f"{name:36s} {med * 1e3:14.2f} {p90 * 1e3:8.2f} {b * 1e3:16.2f} {med / b:6.2f}x")
            bench.compare(f"query {name}", med, b, "bare forward passes", goal=RATIO_GOAL)
            bench.compare(f"query {name} median", med, BUDGET_S, "the 5 ms budget", goal=1.0)
            bench.note(**{f"{name} median ms": med * 1e3, f"{name} p90 ms": p90 * 1e3})
    if args.scene:
        scene_case(bench, g, text, args.repeats if not args.quick else 3)
    print(f"\ngoals: at most {RATIO_GOAL:g}x the bare forward passes, median <= "
          f"{BUDGET_S * 1e3:g} ms per query (the paper: < 100 ms)")
    bench.finish()


if __name__ == "__main__":
    main()
