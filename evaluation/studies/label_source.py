"""Study `label-source`: the retrieval each label source gives, with known true labels.

    python -m evaluation --store STORE study label-source --run RUN --class car \
        [--share 0.3] [--kind spammer] [--seeds 0,1,2]

Needs a run on a snapshot of generated objects whose true attribute scores are stored (the
embedded default, `demo-v1`). Per seed, a crowd of the demo's worker pool with ``--share`` bad
workers of ``--kind`` (``worker-model``'s ``crowd_ratings``: spammers answer at random, biased
workers read every scale a point off) rates every object of the class ten times. Its ratings
are aggregated three ways, each the object side's training targets (binarized labels and, for a
``:soft`` variant, the mean ratings):

* ``mean``: the plain mean (``snapshot create --labels mean``);
* ``model``: the worker model's estimated true ratings (``--labels model``);
* ``truth``: the true scores themselves, the ceiling.

The full-view grounding model is retrained on each, exactly as ``training.run`` trains it, with
the run's BEO coefficients and the snapshot's sentences (what the labels change is the attribute
heads' targets). Reported on the test split: the labels' accuracy against the true labels, the
object-side attribute accuracy against the true labels, and full-view top-1 on the evaluation's
own test trials; mean ± sd over seeds, and model − mean paired by seed with a 95 % t interval.
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pandas as pd

from evaluation.studies.common import (docs_folder, fit_full_view, markdown, open_context,
                                       parse_seeds, parser, print_table)

SOURCES = ("mean", "model", "truth")


def true_scores(data, snapshot) -> dict:
    """{object_id: (class, {attribute: score})} from the snapshot's objects table."""
    objects = snapshot.table("objects").set_index("object_id")
    if "true_scores" not in objects.columns:
        raise ValueError(f"snapshot {snapshot.version} stores no true scores: this study needs "
                         "generated objects (the embedded default, demo-v1)")
    out = {}
    for oid in data.object_ids:
        raw = objects.at[oid, "true_scores"]
        if raw is None or (isinstance(raw, float) and np.isnan(raw)):
            raise ValueError(f"object {oid} of snapshot {snapshot.version} has no true scores")
        scores = json.loads(raw) if isinstance(raw, str) else dict(raw)
        out[oid] = (data.class_name, {a: float(scores[a]) for a in data.attributes})
    return out


def targets(data, ratings: pd.DataFrame, truth: pd.DataFrame, source: str, seed: int):
    """(labels (N, 6), mean ratings (N, 6)) of one label source, in ``data``'s row order."""
    from annotation.agreement import object_stats
    from annotation.binarize import binarize
    from annotation.workers import fit_worker_model
    if source == "truth":
        stats = truth.rename(columns={"score": "mean"})
    elif source == "model":
        stats = fit_worker_model(ratings).objects
    else:
        stats = object_stats(ratings)
    labels = binarize(stats, "random", seed)
    lab = labels.pivot(index="object_id", columns="attribute", values="label")
    mean = stats.pivot(index="object_id", columns="attribute", values="mean")
    lab = lab.reindex(index=data.object_ids, columns=data.attributes).to_numpy(np.float32)
    mean = mean.reindex(index=data.object_ids, columns=data.attributes).to_numpy(np.float32)
    return lab, np.clip(mean, 1.0, 5.0)


def run_study(ctx, variant: str, share: float, kind: str, seeds: list[int], log=print) -> pd.DataFrame:
    from evaluation.studies.annotation_queue import Scorer
    from evaluation.studies.worker_model import crowd_ratings
    from training import config as C
    data = ctx.data
    coeffs = ctx.run.coefficients(data.class_name)
    objects = true_scores(data, ctx.run.snapshot())
    scorer = Scorer(data, ctx.cfg, coeffs)
    test = data.objects_in("test")
    rows = []
    for seed in seeds:
        ratings, truth = crowd_ratings(objects, seed, share, kind)
        true_lab, _ = targets(data, ratings, truth, "truth", seed)
        cfg = C.update(ctx.cfg, {"seed": seed}, "--seeds").validate()
        for source in SOURCES:
            lab, mean = targets(data, ratings, truth, source, seed)
            model, info = fit_full_view(cfg, replace(data, labels=lab, ratings=mean), variant,
                                        coeffs, ctx.vectors)
            _, p = model.embed_objects(coeffs[test])
            rows.append({"class": data.class_name, "source": source, "seed": seed,
                         "label_acc": 100 * float((lab[test] == true_lab[test]).mean()),
                         "attr_acc": 100 * float(((p > 0.5) == (true_lab[test] > 0.5)).mean()),
                         "top1": 100 * scorer.top1(model), "epochs": info["epochs"]})
            log(f"[{data.class_name}] seed {seed} {source}: top-1 {rows[-1]['top1']:.1f}, "
                f"attribute accuracy {rows[-1]['attr_acc']:.1f}")
    return pd.DataFrame(rows)


def summarize(points: pd.DataFrame) -> pd.DataFrame:
    from scipy import stats
    out = []
    for source, g in points.groupby("source", sort=False):
        out.append({"labels": source, "seeds": len(g),
                    **{k: f"{g[k].mean():.1f} ± {g[k].std(ddof=1):.1f}"
                       for k in ("label_acc", "attr_acc", "top1")}})
    a = points[points["source"] == "model"].set_index("seed")
    b = points[points["source"] == "mean"].set_index("seed")
    for k in ("label_acc", "attr_acc", "top1"):
        d = (a[k] - b[k]).to_numpy()
        half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else np.nan
        out.append({"labels": f"model − mean, {k}", "seeds": len(d),
                    k: f"{d.mean():+.1f} [{d.mean() - half:+.1f}, {d.mean() + half:+.1f}]"})
    return pd.DataFrame(out).fillna("")


def main(argv: list[str] | None = None, store=None) -> int:
    import sys
    from evaluation.studies.worker_model import KINDS
    p = parser("label-source", __doc__, variant="wordmean:infonce:soft")
    p.add_argument("--share", type=float, default=0.3, help="share of bad workers, 0..1")
    p.add_argument("--kind", default="spammer", choices=KINDS)
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (2 to 20)")
    p.add_argument("--docs", type=docs_folder, default=None, help="also write the generated page here")
    args = p.parse_args(argv)
    if not 0.0 <= args.share <= 1.0:
        p.error(f"--share must be within 0..1, got {args.share}")
    seeds = parse_seeds(p, args.seeds, 2, 20)
    ctx = open_context(args, store, max_views=1)
    points = run_study(ctx, args.variant, args.share, args.kind, seeds,
                       log=lambda m: print(m, file=sys.stderr, flush=True))
    title = (f"{args.cls}: {args.share:.0%} {args.kind} workers, run {ctx.run.run_id} (snapshot "
             f"{ctx.run.snapshot_version}), variant {args.variant}; test split, %, mean ± sd "
             "over seeds (label_acc: training labels vs truth; attr_acc: object-side heads vs "
             "truth; top1: full-view test trials)")
    summary = summarize(points)
    print_table(title, summary)
    if args.docs is not None:
        from evaluation.studies.common import study_command, write_page
        cmd = study_command("label-source", argv)
        write_page(args.docs, f"label-source-{args.cls}", "label-source",
                   f"Label source: {args.cls}", f"{title}. Command: `{cmd}`.\n\n"
                   + markdown(summary) + "\n")
    return 0
