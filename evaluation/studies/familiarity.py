"""Study `familiarity`: how well the familiarity score (``evaluation.familiarity``) tells the
class's test renders from inputs it should not answer, and what setting flagged inputs aside
does to top-1 (issue 27.5).

    python -m evaluation --store STORE study familiarity --run RUN[,RUN...] --class couch \
        [--variant wordmean:cosine] [--real ../shared/real] [--docs docs/studies]

Each row is a set of inputs scored against the class's *test* renders (in distribution):
AUROC (``sklearn.metrics.roc_auc_score``; 1 = every input scores above every test render) and
the share flagged by the threshold chosen on the dev renders. For comparison, in the same run:
the AUROC of the same nearest-neighbour distance at k = 1 and k = 20 (the score uses
``familiarity.K``), of the same features under a Mahalanobis distance (the bank's mean and
shrunk covariance: the Gaussian score this module's ``VERSION`` 3 used, there over several
layers), and of the predicted coefficients' distance alone (``familiarity.coefficient_distance``).
Sets: every other class's test
renders; whole-room-like inputs built here (each test render composited onto a background
plane three times its size, and depth images of an empty box room seen from inside); and,
when ``--real`` holds ``../shared/real``, the Kinect v2 frame unmasked (the whole room) and
masked (the sofa), and KITTI's masked cars (those dense enough to fill). Then partial-view
top-1 on the test trials (the grounding model on HBEONet's predictions, as the evaluation
scores it): all trials, and the trials whose candidates' images are all familiar.

Several runs (``--run A,B``, e.g. HBEONet trained on clean and on sensor-like depth) are scored
one after the other; ``--docs DIR`` writes every table to ``DIR/familiarity-CLASS.md``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from evaluation.studies.common import docs_folder, markdown, open_context, parser, print_table, top1

MAX_SET = 256                # images per built set (bounds the time)
MAX_TEST = 4096              # the class's test renders scored, evenly spaced (bounds memory: at
                             # 600 views a couch class has 112,000, 7 GB as float32 at 128²)
KITTI = dict(fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854)   # ../shared/real/README.md


def on_plane(renders: np.ndarray, factor: int = 3) -> list[np.ndarray]:
    """Each render placed in the middle of a background plane ``factor`` times its size, just
    behind the object: the object is there, but so is a wall (an unmasked frame). At most
    ``MAX_SET`` renders, evenly spaced (the first ones would be a few objects' lowest views)."""
    from evaluation.familiarity import spaced
    out = []
    renders = np.asarray(renders)
    for d in renders[spaced(np.arange(len(renders)), MAX_SET)]:
        d = np.asarray(d, np.float32)
        h, w = d.shape
        plane = np.full((h * factor, w * factor), float(d[d > 0].max()) + 0.5, np.float32)
        inner = plane[h:2 * h, w:2 * w]
        plane[h:2 * h, w:2 * w] = np.where(d > 0, d, inner)
        out.append(plane)
    return out


def box_room(width: float, depth: float, eye: float, size: int = 128, fx: float = 100.0
             ) -> np.ndarray:
    """Z-depth of an empty box room (walls ``width`` apart, back wall ``depth`` away, floor
    ``eye`` below the camera, ceiling 2.5 - eye above), in units of the room's width (as the
    query would scale a frame by its estimated size)."""
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    x, y = (u - (size - 1) / 2) / fx, (v - (size - 1) / 2) / fx
    with np.errstate(divide="ignore"):
        side = np.where(np.abs(x) > 0, width / 2 / np.abs(x), np.inf)
        floor = np.where(y > 0, eye / np.maximum(y, 1e-12), np.inf)
        ceiling = np.where(y < 0, (2.5 - eye) / np.maximum(-y, 1e-12), np.inf)
    return (np.minimum.reduce([np.full_like(x, depth), side, floor, ceiling]) / width).astype(np.float32)


def real_frames(real: Path, class_name: str) -> tuple[dict[str, list[np.ndarray]], list[str]]:
    """The shared real frames as the query reads them (``load_depth``): {set name: images}, and
    notes on frames the query refuses (too sparse)."""
    from evaluation.ground import QueryError, load_depth
    sets, notes = {}, []
    sofa = real / "depth" / "kinect2_sofa"
    if (sofa / "depth.png").is_file():
        sets["real: Kinect frame, unmasked (whole room)"] = [load_depth(sofa / "depth.png")[0]]
        sets["real: Kinect sofa, masked"] = [load_depth(sofa / "depth.png", sofa / "mask.png")[0]]
    kitti = real / "depth" / "kitti_000008"
    cars = []
    for mask in sorted(kitti.glob("mask_car*.png")):
        try:
            cars.append(load_depth(kitti / "depth_lidar_mm.png", mask, **KITTI)[0])
        except QueryError as exc:
            notes.append(f"{mask.name}: {exc}")
    if cars:
        sets[f"real: KITTI cars, masked ({len(cars)})"] = cars
    return sets, notes


def coefficient_scores(net, images, train_coefficients: np.ndarray) -> np.ndarray:
    """The rejected first idea, for comparison: HBEONet's mirror-averaged predicted coefficients'
    distance under the training objects' coefficient distribution (``coefficient_distance``)."""
    from evaluation import familiarity as F
    from training.object.hbeonet import mirror_averaged
    return F.coefficient_distance(mirror_averaged(net, images), train_coefficients)


def auroc_table(ref, net, test: np.ndarray, sets: dict[str, object],
                train_coefficients: np.ndarray) -> pd.DataFrame:
    """One row per set: its size, AUROC against the test renders' scores, the median score and
    the share flagged; then the comparisons' AUROCs (the module docstring)."""
    from sklearn.metrics import roc_auc_score

    from evaluation import familiarity as F
    gauss = F.distribution(ref.bank)

    def scores(images) -> dict[str, np.ndarray]:
        h = F.layer_features(net, images)
        return {"score": F.score(ref, h),
                **{f"AUROC, k = {k}": F.knn_distance(ref.bank, h, k) for k in (1, 20)},
                "AUROC, Mahalanobis, same features": F.mahalanobis2(F.unit_rows(h), *gauss),
                "AUROC, coefficients only": coefficient_scores(net, images, train_coefficients)}
    familiar = scores(test)
    rows = [{"inputs": "test renders (in distribution)", "n": len(familiar["score"]), "AUROC": "",
             "median score": f"{np.median(familiar['score']):.2f}",
             "flagged %": f"{100 * np.mean(F.unfamiliar(familiar['score'], ref.threshold)):.1f}",
             **{k: "" for k in familiar if k != "score"}}]
    for name, images in sets.items():
        s = scores(images)
        y = np.r_[np.zeros(len(familiar["score"])), np.ones(len(s["score"]))]
        auc = {k: f"{roc_auc_score(y, np.r_[familiar[k], s[k]]):.3f}" for k in s}
        rows.append({"inputs": name, "n": len(s["score"]), "AUROC": auc.pop("score"),
                     "median score": f"{np.median(s['score']):.2f}",
                     "flagged %": f"{100 * np.mean(F.unfamiliar(s['score'], ref.threshold)):.1f}",
                     **auc})
    return pd.DataFrame(rows)


def accuracy_table(ctx, variant: str, ref, net) -> pd.DataFrame:
    """Partial-view top-1 on the test trials: all, and with trials that show an unfamiliar
    candidate image set aside."""
    from evaluation import familiarity as F
    from evaluation import metrics
    from evaluation.evaluate import build_condition, descriptions_of
    from evaluation.retrieval import model_scores
    from training import config as C
    data, cls = ctx.data, ctx.data.class_name
    cond = build_condition("partial", data, ctx.cfg, descriptions_of(data, "test"), split="test")
    if cond is None:
        return pd.DataFrame()
    views = cond.drawn[:, :, 0]
    used = np.unique(views)
    flag = np.zeros(len(data.depth), bool)
    flag[used] = F.unfamiliar(F.image_scores(ref, net, data.depth[used].astype(np.float32)),
                              ref.threshold)
    model = ctx.run.grounding(cls, "partial", C.parse_variant(variant).name, "all", ctx.vectors)
    texts, target = list(cond.trials["text"]), cond.trials["target_index"].to_numpy()
    hits = metrics.topk_hits(model_scores(model, texts, ctx.run.predictions(cls)[views]), target, 1)
    keep = ~flag[views].any(axis=1)
    rows = [{"trials": "all", **top1(hits)},
            {"trials": "all candidates familiar", **top1(hits[keep])} if keep.any() else
            {"trials": "all candidates familiar", "top-1": "", "ci": "", "n": 0}]
    if (~keep).any():
        rows.append({"trials": "set aside (an unfamiliar candidate)", **top1(hits[~keep])})
    return pd.DataFrame(rows)


def study_run(args, store, run_id: str) -> tuple[str, list[str]]:
    """One run's tables as Markdown (printed as they are made), and notes on inputs not scored."""
    import argparse

    from evaluation import familiarity as F
    from training.data import load_class
    ctx = open_context(argparse.Namespace(**{**vars(args), "run": run_id}), store)
    cls, run = args.cls, ctx.run
    net = run.hbeonet(cls)
    ref = F.reference(run, cls, net)
    test = ctx.data.depth[F.spaced(ctx.data.views_of("test"), MAX_TEST)].astype(np.float32)
    if not len(test):
        raise ValueError(f"{cls}: no test renders in snapshot {run.snapshot_version}")
    snap = run.snapshot()
    sets: dict[str, object] = {}
    notes = []
    # Every other class of the snapshot, whether the run trained it or not: a one-class run
    # (couch only) has to refuse car renders as well.
    for other in sorted(set(snap.table("objects")["class"]) - {cls}):
        try:
            od = load_class(snap, other)
        except ValueError as exc:   # no voxels or renders of that class in the snapshot
            notes.append(f"other class {other}: {exc}")
            continue
        rows = F.spaced(od.views_of("test"), MAX_SET)
        if len(rows):
            sets[f"other class: {other} test renders"] = od.depth[rows].astype(np.float32)
    sets["whole-room-like: test render on a background plane"] = on_plane(test)
    sets["whole-room-like: empty box room"] = [box_room(w, d, e) for w in (3.0, 4.0, 5.0)
                                               for d in (3.0, 6.0) for e in (0.8, 1.4)]
    if args.real:
        real_sets, real_notes = real_frames(Path(args.real), cls)
        sets.update(real_sets)
        notes += real_notes
    hb = ctx.cfg.hbeonet
    parts = [f"## Run {run.run_id} (snapshot {run.snapshot_version}, seed {ctx.cfg.seed}, HBEONet "
             f"sensor_noise {hb.sensor_noise})",
             f"threshold {ref.threshold:.2f}: the {100 * ref.quantile:.0f}th percentile of "
             f"{ref.n_dev} dev renders' scores; score: the cosine distance to the {ref.k}th "
             f"nearest of {ref.n_train} train views at HBEONet's last conv stage, over the dev "
             f"renders' median"]
    for title, table in (
            ("AUROC against the class's test renders (higher score = less familiar)",
             auroc_table(ref, net, test, sets, run.coefficients(cls)[ctx.data.objects_in("train")])),
            (f"partial-view top-1 % on the test trials, {args.variant}",
             accuracy_table(ctx, args.variant, ref, net))):
        print_table(f"\n{title}", table)
        parts.append(f"{title}\n\n{markdown(table)}")
    for note in notes:
        print(f"  not scored: {note}")
    return "\n\n".join(parts), notes


def main(argv: list[str] | None = None, store=None) -> int:
    from dataset.core.store import Store
    p = parser("familiarity", __doc__)
    p.add_argument("--real", default=None, metavar="DIR",
                   help="the shared real data (../shared/real): adds the Kinect and KITTI frames")
    p.add_argument("--docs", type=docs_folder, default=None, help="also write the generated page here")
    args = p.parse_args(argv)
    run_ids = [r.strip() for r in args.run.split(",") if r.strip()]
    if not run_ids:
        p.error("--run: at least one run id")
    store = store if store is not None else (Store(args.store) if args.store else Store())
    bodies, notes = [], []
    for run_id in run_ids:
        print(f"familiarity, run {run_id}, class {args.cls}")
        body, run_notes = study_run(args, store, run_id)
        bodies.append(body)
        notes += [n for n in run_notes if n not in notes]
    if args.docs is not None:
        from evaluation.studies.common import study_command, write_page
        text = (f"Command: `{study_command('familiarity', argv)}`.\n\n" + __doc__.strip() +
                "\n\n" + "\n\n".join(bodies) +
                "".join(f"\n\nnot scored: {n}" for n in notes) + "\n")
        page = write_page(args.docs, f"familiarity-{args.cls}", "familiarity",
                          f"Familiarity: {args.cls}", text)
        print(f"wrote {page}")
    return 0
