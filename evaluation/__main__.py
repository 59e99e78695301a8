"""`python -m evaluation …`: score runs, write reports, ground a phrase in depth images.

    python -m evaluation run --run RUN_ID          # evaluate a trained run (training.run does it)
    python -m evaluation report --run latest [--compare RUN]
    python -m evaluation report --docs docs/results [--figures]   # the generated results pages
    python -m evaluation query --run latest --class couch --text "the couch with no arms" a.png b.png c.png
    python -m evaluation query --run latest --class couch --text "…" --scene FRAME.png [--fx …] [--out p.png]
    python -m evaluation human-baseline [--snapshot V] [--split test|any]
    python -m evaluation study ceiling|transfer-inputs|dev-sweep|hbeonet-attributes|... [OPTIONS]
"""
from __future__ import annotations

import argparse
import json
import sys

from dataset.core.cli import (allow_negative_numbers, command_parser, existing_folder, int_in,
                              nonempty_text, open_store, print_rows, refusing, run_command)
from dataset.core.errors import GroundingError, Refused

#: ``--run``: a run id, a unique prefix of one, or ``latest``; an empty prefix would match
#: every run and silently pick one (``run --run ''`` re-scored the latest run).
RUN_ID = nonempty_text("--run (a run id, a unique prefix of one, or latest)")


def snapshot_name(text: str) -> str:
    """``--snapshot`` as an argparse ``type=``: a valid version name (``../x`` is none)."""
    from dataset.core.catalog import SnapshotError, check_version_name
    try:
        check_version_name(text)
    except SnapshotError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _run(args) -> int:
    from evaluation.evaluate import evaluate_run
    from training.runs import open_run
    store = open_store(args)
    with refusing():                 # a run or snapshot that is not there: nothing was done
        run = open_run(store, args.run)
    snap = None
    if args.snapshot:
        from dataset import snapshot as snapshots
        if not (store.snapshots_dir / args.snapshot).is_dir():
            with refusing():
                snapshots.load(args.snapshot, store)   # its message lists the versions there
        try:
            snap = snapshots.load(args.snapshot, store)
        except snapshots.SnapshotError as exc:   # broken: an error, its message, no traceback
            raise ValueError(str(exc)) from None
    try:
        evaluate_run(store, run, snap, split=args.split, scenes=_scene_plan(args))
    except KeyboardInterrupt:
        print(f"\ninterrupted: no results were published for run {run.run_id}; rerun "
              f"`python -m evaluation run --run {run.run_id}`", file=sys.stderr)
        return 130
    return 0


def _scene_plan(args):
    """``--scenes``: the scene condition's plan (``evaluation.scenes.protocol``), or None."""
    if not args.scenes:
        return None
    from dataset.geometry.scene import SceneConfig
    from evaluation.scenes.protocol import ScenePlan
    low, high = args.scene_occlusion
    with refusing():   # a share out of range: refused before any work, with the field named
        config = (SceneConfig.occluding(low, high, args.scene_spacing) if low > 0 else
                  SceneConfig(max_occlusion=high, **({"spacing": args.scene_spacing}
                                                     if args.scene_spacing else {})))
    return ScenePlan(max_trials=args.scene_trials, seed=args.scene_seed, noise=args.scene_noise,
                     config=config)


def _pair(text: str, what: str, hi: float) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LOW,HIGH ({what}), got {text!r}") from None
    if not (0.0 <= low <= high <= hi):
        raise argparse.ArgumentTypeError(f"expected 0 <= LOW <= HIGH <= {hi:g}, got {text!r}")
    return low, high


def spacing_range(text: str) -> tuple[float, float]:
    """``--scene-spacing LOW,HIGH`` as an argparse ``type=``: object sizes 0..10, LOW <= HIGH."""
    return _pair(text, "centre-to-centre gaps in object sizes, e.g. 0.4,1.0", 10.0)


def occlusion_range(text: str) -> tuple[float, float]:
    """``--scene-occlusion LOW,HIGH`` as an argparse ``type=``: two shares 0..0.95, LOW <= HIGH."""
    return _pair(text, "two shares, e.g. 0,0.2", 0.95)


def _report(args) -> int:
    from evaluation import report, results
    store = open_store(args)
    if args.docs:
        from pathlib import Path

        from evaluation.docs import write_docs
        only = None if args.only is None else [n.strip() for n in args.only.split(",") if n.strip()]
        # write_docs checks everything (runs, experiments, --only, the folder) before it writes,
        # and what it raises once writing is an OSError, which stays an error (exit 1)
        with refusing((GroundingError, ValueError)):
            pages = write_docs(store, Path(args.docs), Path(args.experiments or "experiments")
                               .resolve(),
                               figures=args.figures, root=Path.cwd().resolve(), only=only)
        for page in pages:
            print(f"wrote {page}")
        return 0
    with refusing():                 # no such run (or none evaluated yet): nothing was done
        run_id = results.resolve_run(store, args.run)
        other = results.resolve_run(store, args.compare) if args.compare else None
    metrics = results.read(store, "metrics", run_id)
    run = results.read(store, "runs", run_id).iloc[0]
    print(report.text_report(metrics, run))
    if args.compare:
        print(f"\nTop-1 %: run {other} vs run {run_id}")
        print(report.compare_table(results.read(store, "metrics", other), metrics, other, run_id)
              .to_string(index=False))
    path = report.write_report(store, run_id, args.compare, examples=not args.no_examples)
    print(f"\nreport: {path}")
    return 0


def _query(args) -> int:
    from evaluation.ground import Grounder, QueryError, check_options, load_depth, too_many_images
    from evaluation.familiarity import warning as familiarity_warning
    store = open_store(args)
    if args.scene is not None:
        return _query_scene(args, store)
    if not args.images:
        raise Refused("give the depth images to rank, or one frame of several objects with --scene")
    # The request's own checks, before any file is read: a refusal (exit 2), not an error.
    if args.masks and len(args.masks) != len(args.images):
        raise Refused(f"{len(args.masks)} masks for {len(args.images)} images")
    refusal = too_many_images(len(args.images))
    if refusal:
        raise Refused(refusal)
    images, masks = [], []
    with refusing():   # the options, then each image and mask named (missing, unreadable, ...)
        check_options(args.size, args.fx, args.fy, args.cx, args.cy)
        for i, path in enumerate(args.images):
            depth, mask = load_depth(path, args.masks[i] if args.masks else None, fx=args.fx,
                                     size=args.size, units=args.units, fy=args.fy, cx=args.cx,
                                     cy=args.cy, fill=args.fill)
            images.append(depth)
            masks.append(mask)
    with refusing((QueryError,)):   # no such run, class or variant in it: nothing was done
        g = Grounder.load(store, args.run, args.class_name, args.variant, mirror=args.mirror)
    r = g.rank(args.text, images, masks, fill=args.fill)
    # One frame with several masks (the cars of a street scene) is several candidates: each is
    # named by its image and its mask, or the lines would not say which object is which.
    names = [f"{path} [mask {args.masks[i]}]" if args.masks else path
             for i, path in enumerate(args.images)]
    if args.json:
        print(json.dumps({"best": r.best, "best_image": args.images[r.best],
                          "best_mask": args.masks[r.best] if args.masks else None,
                          "scores": [float(s) for s in r.scores], "attributes": r.attributes,
                          "text_attributes": r.text_attributes, "question": r.question,
                          "familiarity": r.familiarity, "unfamiliar": r.unfamiliar,
                          "familiarity_threshold": r.familiarity_threshold, "warning": r.warning},
                         indent=2))
        return 0
    for rank, i in enumerate(r.order, 1):
        attrs = ", ".join(f"{k} {v:.2f}" for k, v in r.attributes[i].items())
        fam = "" if r.familiarity is None else \
            f"  familiarity {r.familiarity[i]:.2f}{' UNFAMILIAR' if r.unfamiliar[i] else ''}"
        print(f"{rank}. {names[i]}  score {r.scores[i]:+.3f}{fam}  ({attrs})")
    print(f"best: {names[r.best]}")
    if r.question:
        print(f"not sure — ask: {r.question}")
    if r.familiarity is None:
        print(g.familiarity_note)
    for i in (i for i in r.order if r.unfamiliar and r.unfamiliar[i]):
        text = familiarity_warning(args.class_name, r.familiarity[i], r.familiarity_threshold,
                                   r.familiarity_reference)
        print(f"warning: {names[i]}: {text}")
    return 0


def _query_scene(args, store) -> int:
    """``query --scene FRAME``: the frame's candidate objects found and ranked
    (``evaluation.scenes``); each printed with its box, size, score, attribute probabilities and
    familiarity, unfamiliar ones set aside with the warning; ``--out`` draws them."""
    import warnings
    from pathlib import Path

    from evaluation.ground import Grounder, QueryError, check_options, load_depth
    from evaluation.scenes.query import draw
    from evaluation.scenes.segment import Intrinsics, default_intrinsics
    if args.images or args.masks:
        raise Refused("--scene takes one frame: give no other depth images or --mask (its "
                      "candidates' masks are found)")
    if args.units == "scene" or args.size is not None:
        raise Refused("--scene: the frame must be metric (a 16-bit PNG in millimetres or a .npy "
                      "in metres); each candidate's size is estimated (--size-range bounds it)")
    if args.out is not None and not Path(args.out).parent.is_dir():
        raise Refused(f"--out {args.out}: no such folder {Path(args.out).parent}")
    with refusing():
        check_options(fx=args.fx, fy=args.fy, cx=args.cx, cy=args.cy)
        depth, _ = load_depth(args.scene, units="scene")   # metres as read (PNG: mm / 1000)
    h, w = depth.shape
    given = args.fx is not None
    d = default_intrinsics((h, w))
    fx = args.fx if given else d.fx
    intr = Intrinsics(fx, args.fy or fx, d.cx if args.cx is None else args.cx,
                      d.cy if args.cy is None else args.cy)
    if not given:
        print(f"note: no --fx given; assuming a Kinect's field of view (fx = fy = {fx:.0f} px "
              f"for {w} px across, principal point at the centre): sizes in metres scale with "
              f"the true focal length", file=sys.stderr)
    with refusing((QueryError,)):   # no such run, class or variant in it: nothing was done
        g = Grounder.load(store, args.run, args.class_name, args.variant, mirror=args.mirror)
    with refusing((QueryError,)), warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the intrinsics note is printed above
        r = g.rank_scene(args.text, depth, intr, size_range=args.size_range, fill=args.fill)
    if args.out is not None:
        draw(depth, r, args.out)
    if args.json:
        print(json.dumps({
            "best": r.best, "question": r.question, "warning": r.warning,
            "familiarity_threshold": r.familiarity_threshold, "text_attributes": r.text_attributes,
            "candidates": [{"box": list(c.box), "size_m": list(c.size_m),
                            "longest_side_m": c.scale_m, "n_points": c.n_points,
                            "set_aside": c.reason, "score": r.scores[i],
                            "attributes": r.attributes[i], "familiarity": r.familiarity[i],
                            "unfamiliar": r.unfamiliar[i]}
                           for i, c in enumerate(r.candidates)],
            "out": args.out}, indent=2))
        return 0
    print(f"{args.scene}: {len(r.ranked)} candidate{'s' if len(r.ranked) != 1 else ''} of a "
          f"{args.class_name}'s size, {len(r.candidates) - len(r.ranked)} set aside")
    for rank, i in enumerate(r.order, 1):
        c = r.candidates[i]
        attrs = ", ".join(f"{k} {v:.2f}" for k, v in r.attributes[i].items())
        fam = "" if r.familiarity[i] is None else \
            f"  familiarity {r.familiarity[i]:.2f}{' UNFAMILIAR (set aside)' if r.unfamiliar[i] else ''}"
        print(f"{rank}. candidate {i} box {c.box} size {' x '.join(f'{v:.2f}' for v in c.size_m)}"
              f" m (longest side {c.scale_m:.2f} m)  score {r.scores[i]:+.3f}{fam}  ({attrs})")
    aside = [i for i in range(len(r.candidates)) if i not in r.ranked]
    for i in aside[:5]:
        print(f"   set aside: candidate {i} box {r.candidates[i].box}: {r.candidates[i].reason}")
    if len(aside) > 5:
        print(f"   set aside: {len(aside) - 5} more, smaller (--json lists them all)")
    print(f"best: candidate {r.best} box {r.candidates[r.best].box}" if r.best is not None else
          f"best: none (every candidate looks unlike a {args.class_name} the run knows)")
    if r.question:
        print(f"not sure — ask: {r.question}")
    if r.familiarity_threshold is None:
        print(g.familiarity_note)
    if r.warning:
        print(f"warning: {r.warning}")
    if args.out is not None:
        print(f"picture: {args.out}")
    return 0


def human_baseline(args) -> int:
    """Human retrieval accuracy ± s.e. per class beside the best model's top-1 (Table II)."""
    from evaluation.human import accuracy_by_class, format_table, side_by_side
    from evaluation.results import published
    store = open_store(args)
    where, params = [], []
    if args.snapshot:
        where.append("snapshot = ?")
        params.append(args.snapshot)
    if args.split != "any":
        where.append("split = ?")
        params.append(args.split)
    trials = store.df("SELECT class, correct FROM human_trials"
                      + (" WHERE " + " AND ".join(where) if where else ""), params)
    if trials.empty:
        print("no human-baseline trials yet (participants take them on the app's Human baseline "
              "page: `streamlit run app/Home.py`)")
        return 0
    table = side_by_side(accuracy_by_class(trials), published(store, "metrics"),
                         published(store, "runs"))
    cols, rows = format_table(table)
    if args.csv:
        cols = list(table.columns)
        rows = table.astype(object).where(table.notna(), None).values.tolist()
    print_rows(cols, rows, "csv" if args.csv else "table")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = command_parser("python -m evaluation", __doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("run", help="evaluate a trained run and publish its result tables")
    s.add_argument("--run", required=True, type=RUN_ID, help="run id (from training.run)")
    s.add_argument("--snapshot", default=None, type=snapshot_name,
                   help="score on this snapshot instead of the run's own (nothing retrained; "
                        "published as SNAPSHOT@RUN)")
    s.add_argument("--split", default="test", choices=["test", "dev", "train", "holdout"],
                   help="score this split's objects as the test split's (default test; published "
                        "as SNAPSHOT:SPLIT@RUN; the shared real cars are in AMT's train split; "
                        "holdout: the run's held-out objects)")
    s.add_argument("--scenes", action="store_true",
                   help="also score the scene condition: each partial-view trial's three "
                        "candidates rendered in one depth frame on a floor, segmented and ranked "
                        "(about 1 s a trial, so off unless asked)")
    s.add_argument("--scene-trials", type=int_in(0, 100_000), default=300, metavar="N",
                   help="with --scenes: at most N trials per class, a seeded subset of the "
                        "partial-view ones (default 300; 0 = all)")
    s.add_argument("--scene-seed", type=int_in(0, 2**31 - 1), default=0, metavar="S",
                   help="with --scenes: the seed of the scene layouts (default 0)")
    s.add_argument("--scene-noise", default="none",
                   choices=["none", "kinect_v1", "kinect_v2", "realsense_d435"],
                   help="with --scenes: sensor noise over each frame (dataset.geometry.sensor; "
                        "default none)")
    s.add_argument("--scene-spacing", type=spacing_range, default=None, metavar="LOW,HIGH",
                   help="with --scenes: neighbours' centres this many object sizes apart across "
                        "the view (default: dataset.geometry.scene.SceneConfig's, or with an "
                        "occlusion floor above 0 its staggered row's, SceneConfig.occluding)")
    s.add_argument("--scene-occlusion", type=occlusion_range, default=(0.0, 0.2),
                   metavar="LOW,HIGH",
                   help="with --scenes: a layout is redrawn until its most occluded object has "
                        "LOW to HIGH of its silhouette hidden and none more (default 0,0.2; "
                        "with LOW above 0 the objects stand in a staggered row, closer)")
    s.set_defaults(func=_run)
    s = sub.add_parser("report", help="paper-style tables and a Markdown report with figures")
    s.add_argument("--run", default="latest", type=RUN_ID)
    s.add_argument("--compare", default=None, type=RUN_ID, help="a second run to put side by side")
    s.add_argument("--no-examples", action="store_true", help="skip the example figures")
    s.add_argument("--docs", default=None, metavar="DIR",
                   help="instead: write the results pages (index.md, one per study) from every "
                        "run's results.* rows, e.g. docs/results: a new or empty folder, or one "
                        "they were generated into (only generated pages are replaced)")
    # default None, not "experiments": argparse runs a string default through type=, and a
    # report outside the checkout (no experiments/ there) must not be refused for it
    s.add_argument("--experiments", default=None, metavar="DIR", type=existing_folder,
                   help="with --docs: the folder of experiment TOML files runs are matched to "
                        "(default experiments)")
    s.add_argument("--figures", action="store_true", help="with --docs: a top-1 figure per run")
    s.add_argument("--only", default=None, metavar="STUDY,...",
                   help="with --docs: write only these studies' pages and index rows (the "
                        "other pages, from other stores, are left as they are)")
    s.set_defaults(func=_report)
    s = sub.add_parser("query", help="rank depth images by how well they fit a phrase")
    allow_negative_numbers(s)   # `--cx -1e3` and `--cx -inf` are values (then checked)
    s.add_argument("--run", default="latest", type=RUN_ID)
    s.add_argument("--class", dest="class_name", required=True)
    s.add_argument("--text", required=True)
    s.add_argument("images", nargs="*", help="16-bit PNG (mm) or .npy (m) depth images")
    s.add_argument("--scene", default=None, metavar="FRAME",
                   help="instead: one metric depth frame (16-bit PNG in mm, .npy in m) holding "
                        "several objects; its candidates are found (support planes removed, the "
                        "rest clustered, sized against the class's size_m) and ranked. Without "
                        "--fx: a Kinect's field of view (fx = 525 px x width / 640), with a note")
    s.add_argument("--size-range", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="with --scene: the longest visible side of an object of the class, metres "
                        "(default the class's size_m in dataset/core/attributes.json)")
    s.add_argument("--out", default=None, metavar="PICTURE.png",
                   help="with --scene: draw the frame with every candidate outlined and the chosen "
                        "one marked (a PNG of the frame's size)")
    s.add_argument("--mask", dest="masks", action="append", default=[],
                   help="a mask per image, in order (PNG or .npy, nonzero = object)")
    s.add_argument("--units", choices=["metres", "scene"], default=None,
                   help="units of .npy depth (default metres; scene: the training renders')")
    s.add_argument("--size", type=float, default=None,
                   help="the object's longest side in metres (default: estimated)")
    s.add_argument("--fx", type=float, default=None,
                   help="focal length across, pixels (default: a Kinect's, scaled to the width)")
    s.add_argument("--fy", type=float, default=None, help="focal length down, pixels (default --fx)")
    s.add_argument("--cx", type=float, default=None, help="principal point x, pixels (default centre)")
    s.add_argument("--cy", type=float, default=None, help="principal point y, pixels (default centre)")
    s.add_argument("--fill", choices=["auto", "none"], default="auto",
                   help="fill unmeasured pixels inside the object (auto: holes in a mask, and "
                        "sparse LiDAR rows; refused when too sparse) or not (none)")
    s.add_argument("--variant", default=None, help="grounding variant, e.g. wordmean:cosine")
    s.add_argument("--mirror", action="store_true",
                   help="average HBEONet over each image and its mirror image (symmetric objects)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_query)
    s = sub.add_parser("human-baseline", help="human retrieval accuracy per class (Table II)")
    s.add_argument("--store", default=argparse.SUPPRESS, help="store folder (as before the command)")
    s.add_argument("--snapshot", default=None, type=snapshot_name,
                   help="only trials on this snapshot")
    s.add_argument("--split", default="test", choices=["test", "dev", "train", "all", "any"],
                   help="only trials drawn from this split (default test, the paper's; 'all': "
                        "the trials drawn from every split; 'any': every trial)")
    s.add_argument("--csv", action="store_true")
    s.set_defaults(func=human_baseline)
    from evaluation.studies import names
    s = sub.add_parser("study", help="a maintained research study (evaluation/studies/)",
                       description="Run a study; its own options follow its name "
                                   "(python -m evaluation study NAME --help).")
    s.add_argument("name", choices=names())
    s.add_argument("options", nargs=argparse.REMAINDER, help="the study's own options")
    s.set_defaults(func=_study)
    return p


def _study(args) -> int:
    """Import the study's module and hand it its options (and the store given before the
    command, for the studies that read one)."""
    import importlib
    import inspect
    module = importlib.import_module(f"evaluation.studies.{args.name.replace('-', '_')}")
    if "store" in inspect.signature(module.main).parameters:
        return module.main(args.options, store=open_store(args) if args.store else None)
    return module.main(args.options)


def _main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


def main(argv: list[str] | None = None) -> int:
    return run_command(_main, argv, "evaluation")


if __name__ == "__main__":
    sys.exit(main())
