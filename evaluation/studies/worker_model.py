"""Study `worker-model`: label accuracy of the plain mean vs the worker model, against known truth.

The crowd is the demo's (dataset.synthetic.annotators: a WorkerPool of 300 people with their own
offsets, noise, midpoint habit and a few careless ones), rating objects whose true scores come
from the calibrated prior (sample_true_scores), ten ratings per object as on AMT. A share of the
pool is then made bad:

* ``spammer``: every rating uniform on 1..5, whatever the object;
* ``biased``: the worker's offset moved by +1 or -1 (sign drawn per worker) before rounding, so
  they read every scale a point high or low (clipped to the scale like everyone's);
* ``mixed``: half of the bad workers of each kind;
* ``biased-up``: as ``biased`` but every one +1, so the crowd's level moves (the case a mean
  anchor of the biases would get wrong: the model anchors on their median).

The true label of an (object, attribute) is true score > 3 (scores are continuous, so never a
tie). Accuracy is the share of pairs whose label matches it: the mean's label is
`annotation.binarize` of the plain mean (ties by the random rule), the model's is the same rule
on `annotation.workers.fit_worker_model`'s estimated true rating. Each (share, kind) runs on
several seeds (a new pool, new objects and new bad workers each); the table gives mean ± sd over
seeds and the paired difference with a t interval.

Run: ``python -m evaluation study worker-model [--seeds 0 1 2 3 4] [--out runs/studies/worker-model]``.
"""
from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from dataset.core.cli import command_parser, int_in
from training.config import MAX_SEED

KINDS = ("spammer", "biased", "mixed", "biased-up")
SHARES = (0.0, 0.1, 0.2, 0.3)
CLASSES = ("couch", "car", "airplane")


def bad_worker_pool(seed: int, share: float, kind: str, n_workers: int = 300):
    """The demo's pool with round(share · n_workers) workers made bad; returns (pool, spammer ids).

    Spammers are returned as ids (their ratings are replaced after simulation, see
    ``simulate_crowd``); biased workers are in the pool with their offset moved by ±1.
    """
    from dataset.synthetic.annotators import WorkerPool
    if kind not in KINDS and not (kind == "none" and share == 0):
        raise ValueError(f"kind must be one of {KINDS} (or none at share 0), got {kind!r}")
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share must be within 0..1, got {share}")
    pool = WorkerPool(n_workers, seed=seed)
    rng = np.random.default_rng([seed, 0xBAD])
    n_bad = round(share * n_workers)
    bad = rng.choice(n_workers, size=n_bad, replace=False)
    n_spam = {"spammer": n_bad, "mixed": n_bad // 2}.get(kind, 0)
    spam_idx, biased_idx = bad[:n_spam], bad[n_spam:]
    workers = list(pool.workers)
    signs = (np.ones(len(biased_idx)) if kind == "biased-up"
             else rng.choice([-1.0, 1.0], size=len(biased_idx)))
    for i, s in zip(biased_idx, signs):
        workers[i] = replace(workers[i], bias=workers[i].bias + s)
    spammers = {workers[i].worker_id for i in spam_idx}
    return WorkerPool.from_workers(workers), spammers


def simulate_crowd(seed: int, share: float, kind: str, n_objects: int = 200, n_ratings: int = 10,
                   n_workers: int = 300, classes: Sequence[str] = CLASSES) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(ratings, truth): ratings has object_id, class, annotator_id, attribute, value, response_id;
    truth has object_id, attribute, score (the true score) and label (score > 3)."""
    from dataset.synthetic.annotators import sample_true_scores
    objects = {}
    for ci, cls in enumerate(classes):
        scores = sample_true_scores(cls, n_objects, np.random.default_rng([seed, 0x7E, ci]))
        objects.update({f"{cls}-{i:04d}": (cls, ts) for i, ts in enumerate(scores)})
    return crowd_ratings(objects, seed, share, kind, n_ratings, n_workers)


def crowd_ratings(objects: dict, seed: int, share: float, kind: str, n_ratings: int = 10,
                  n_workers: int = 300) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``simulate_crowd`` for given objects: {object_id: (class, {attribute: true score})}."""
    from dataset.synthetic.annotators import object_rng, simulate_annotations
    pool, spammers = bad_worker_pool(seed, share, kind, n_workers)
    rows, truth = [], []
    for oid, (cls, ts) in objects.items():
        rng = object_rng(seed, oid)
        for k, ann in enumerate(simulate_annotations(cls, ts, pool, n_ratings, rng)):
            vals = ann.ratings
            if ann.worker_id in spammers:
                vals = dict(zip(vals, (int(x) for x in rng.integers(1, 6, size=len(vals)))))
            rows += [(oid, cls, ann.worker_id, a, v, f"{oid}/{k}") for a, v in vals.items()]
        truth += [(oid, a, s) for a, s in ts.items()]
    ratings = pd.DataFrame(rows, columns=["object_id", "class", "annotator_id", "attribute", "value",
                                          "response_id"])
    truth_df = pd.DataFrame(truth, columns=["object_id", "attribute", "score"])
    truth_df["label"] = (truth_df["score"] > 3).astype(np.int8)
    return ratings, truth_df


def label_accuracy(labels: pd.DataFrame, truth: pd.DataFrame) -> float:
    """Share of (object, attribute) pairs of ``truth`` whose label in ``labels`` matches."""
    m = truth.merge(labels[["object_id", "attribute", "label"]], on=["object_id", "attribute"],
                    how="left", suffixes=("_true", ""))
    if m["label"].isna().any():
        raise ValueError(f"{int(m['label'].isna().sum())} truth pairs have no label")
    return float((m["label"].to_numpy() == m["label_true"].to_numpy()).mean())


def run_one(seed: int, share: float, kind: str, n_objects: int = 200) -> dict:
    """One crowd, both aggregations: accuracies, score MAE, and how well spammers were found."""
    from annotation.agreement import object_stats
    from annotation.binarize import binarize
    from annotation.workers import fit_worker_model
    ratings, truth = simulate_crowd(seed, share, kind, n_objects)
    mean_stats = object_stats(ratings)
    model = fit_worker_model(ratings)
    t = truth.set_index(["object_id", "attribute"])["score"]
    mae = {name: float(np.mean(np.abs(df.set_index(["object_id", "attribute"])["mean"]
                                      .reindex(t.index).to_numpy() - t.to_numpy())))
           for name, df in (("mean", mean_stats), ("model", model.objects))}
    return {"seed": seed, "share": share, "kind": kind, "pairs": len(truth),
            "acc_mean": label_accuracy(binarize(mean_stats, "random", seed), truth),
            "acc_model": label_accuracy(binarize(model.objects, "random", seed), truth),
            "mae_mean": mae["mean"], "mae_model": mae["model"],
            "iterations": model.iterations, "converged": model.converged}


def summarize(runs: pd.DataFrame) -> pd.DataFrame:
    """Per (kind, share): mean ± sd over seeds of both accuracies, and the paired gain's 95 % t interval."""
    from scipy import stats
    out = []
    for (kind, share), g in runs.groupby(["kind", "share"], sort=False):
        d = (g["acc_model"] - g["acc_mean"]).to_numpy() * 100
        half = (stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
                if len(d) > 1 else float("nan"))
        out.append({"kind": kind, "bad_share": share, "seeds": len(g),
                    "mean_acc": g["acc_mean"].mean() * 100, "mean_sd": g["acc_mean"].std(ddof=1) * 100,
                    "model_acc": g["acc_model"].mean() * 100, "model_sd": g["acc_model"].std(ddof=1) * 100,
                    "gain": d.mean(), "gain_lo": d.mean() - half, "gain_hi": d.mean() + half,
                    "mae_mean": g["mae_mean"].mean(), "mae_model": g["mae_model"].mean()})
    return pd.DataFrame(out)


def markdown(summary: pd.DataFrame, n_objects: int) -> str:
    lines = [f"Label accuracy (%) against the true labels, {n_objects} objects per class × 3 classes × "
             "6 attributes, 10 ratings per object from the demo's 300-worker pool; mean ± sd over seeds; "
             "gain = model − mean with its 95 % t interval (paired by seed); MAE = mean |estimate − true score|.",
             "",
             "| bad workers | share | seeds | mean | model | gain [95 % CI] | MAE mean | MAE model |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in summary.itertuples():
        lines.append(f"| {r.kind} | {r.bad_share:.0%} | {r.seeds} | {r.mean_acc:.2f} ± {r.mean_sd:.2f} | "
                     f"{r.model_acc:.2f} ± {r.model_sd:.2f} | {r.gain:+.2f} [{r.gain_lo:+.2f}, {r.gain_hi:+.2f}] | "
                     f"{r.mae_mean:.3f} | {r.mae_model:.3f} |")
    return "\n".join(lines) + "\n"


def run_study(seeds: Sequence[int], shares: Sequence[float] = SHARES, kinds: Sequence[str] = KINDS,
              n_objects: int = 200) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Every (kind, share, seed) run and their summary; share 0 runs once (it has no kind)."""
    runs = []
    for kind in kinds:
        for share in shares:
            if share == 0 and kind != kinds[0]:
                continue
            runs += [run_one(s, share, kind if share else "none", n_objects) for s in seeds]
    runs_df = pd.DataFrame(runs)
    return runs_df, summarize(runs_df)


def main(argv: Sequence[str] | None = None) -> int:
    p = command_parser("python -m evaluation study worker-model", __doc__.split("\n")[0], store=False)
    p.add_argument("--seeds", type=int_in(0, MAX_SEED), nargs="+", default=[0, 1, 2, 3, 4],
                   help="2 to 50 seeds, each 0..2**32-1 (the ± spread is their sample sd)")
    p.add_argument("--shares", type=float, nargs="+", default=list(SHARES))
    p.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    p.add_argument("--objects", type=int, default=200, help="objects per class (1..2000)")
    p.add_argument("--out", type=Path, default=Path("runs/studies/worker-model"),
                   help="folder for runs.csv, summary.csv, table.md and config.json")
    args = p.parse_args(argv)
    if not 1 <= args.objects <= 2000 or len(args.seeds) > 50 or any(not 0 <= s <= 1 for s in args.shares):
        p.error("--objects must be 1..2000, at most 50 seeds, shares within 0..1")
    if len(set(args.seeds)) < 2:
        p.error("--seeds: give at least 2 different seeds; the table's ± is the sample standard "
                "deviation over seeds, which one seed cannot give")
    runs, summary = run_study(args.seeds, args.shares, args.kinds, args.objects)
    args.out.mkdir(parents=True, exist_ok=True)
    runs.to_csv(args.out / "runs.csv", index=False)
    summary.to_csv(args.out / "summary.csv", index=False)
    table = markdown(summary, args.objects)
    (args.out / "table.md").write_text(table)
    (args.out / "config.json").write_text(json.dumps({"seeds": args.seeds, "shares": args.shares,
                                                      "kinds": args.kinds, "objects": args.objects}, indent=2))
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
