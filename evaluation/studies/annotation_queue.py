"""Study `annotation-queue`: which objects to annotate first, simulated on a run's snapshot.

    python -m evaluation --store STORE study annotation-queue --run RUN --class car \
        [--policies random,active] [--seeds 0,1,2] [--fractions 0.1,0.2,0.3,0.5,0.7] \
        [--out runs/studies/annotation-queue] [--docs docs/studies]

The snapshot's annotations play the annotators (on `amt-proxy-v1`, the paper's real AMT
sentences and ratings): an object "gets annotated" when the policy picks it, and then has all
of its stored responses. Each seed starts from the same random 10 % of the training objects
(drawn per seed), then grows the annotated set to each fraction of the training objects by a
policy of `annotation.queue` (the app's queue code):

* ``random``: the seed's random order;
* ``active``: the model trained on the current set scores every unannotated training object by
  the entropy of its object-side attribute probabilities, with the farthest-point diversity
  term in BEO space (``--diversity``), and the batch to the next fraction is chosen at once;
* ``least-annotated`` is accepted but, with whole objects annotated at once from an empty
  pool, it is a hash order over the unannotated objects, so a second random order: it differs
  from ``random`` only when objects are partly annotated, which this simulation does not model.

At each point the full-view grounding model is retrained from scratch exactly as
``training.run`` trains it (``common.fit_full_view``: same config, dev early stopping) on the
annotated objects' sentences and labels, with the run's BEO coefficients as object inputs (the
shape subspace needs no annotation, so it stays the run's). Dev and test stay fully annotated;
every point is scored on the evaluation's own full-view test trials (same sentences, same
distractors). "Full data" is the model on all training objects, once per seed.

Outputs in ``--out``: points.csv (one row per class, policy, fraction, seed), summary.csv (mean,
sd and 95 % t interval over seeds), table.md and learning-curves.png; ``--docs DIR`` also writes
the generated page DIR/annotation-queue.md with its figure.
"""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from annotation.queue import POLICIES, attribute_entropy, choose
from evaluation.studies.common import (check_docs_folder, docs_folder, fit_full_view, open_context,
                                       parse_seeds, parser, study_command, write_page)

UNANNOTATED = "unannotated"   # the split of training objects nobody has annotated yet


def annotated_subset(data, chosen: np.ndarray):
    """``data`` as if only the training objects in ``chosen`` had been annotated: the other
    training objects leave the train split and their sentences are gone (also from the word
    vocabulary, which a real partly annotated pool would not have seen)."""
    train = data.objects_in("train")
    keep = np.zeros(len(data.split), dtype=bool)
    keep[chosen] = True
    if not np.isin(chosen, train).all():
        raise ValueError("chosen objects must be training objects")
    split = data.split.copy()
    split[np.isin(np.arange(len(split)), train) & ~keep] = UNANNOTATED
    gone = np.isin(data.sentences["object"].to_numpy(), np.flatnonzero(split == UNANNOTATED))
    return replace(data, split=split, sentences=data.sentences[~gone].reset_index(drop=True))


def targets(n_train: int, fractions: list[float]) -> list[int]:
    """Annotated-object counts for the fractions, increasing, at least 3 (a batch needs them)."""
    return sorted({max(3, round(f * n_train)) for f in fractions})


class Scorer:
    """The evaluation's full-view test trials of one class, scored for any trained model."""

    def __init__(self, data, cfg, coeffs: np.ndarray):
        from evaluation.evaluate import build_condition, descriptions_of
        self.cond = build_condition("full", data, cfg, descriptions_of(data, "test"))
        if self.cond is None:
            raise ValueError(f"{data.class_name}: too few test objects or descriptions for trials")
        self.texts = list(self.cond.trials["text"])
        self.target = self.cond.trials["target_index"].to_numpy()
        self.inputs = coeffs[self.cond.object_rows]

    def top1(self, model) -> float:
        from evaluation import metrics
        from evaluation.retrieval import model_scores
        return float(metrics.topk_hits(model_scores(model, self.texts, self.inputs), self.target, 1).mean())


def learning_curve(ctx, variant: str, policy: str, seed: int, counts: list[int],
                   diversity: float, scorer: Scorer, log=print, start: tuple | None = None
                   ) -> list[dict]:
    """One policy's points for one seed: (objects, top-1) at each count, from the seed's start
    share. ``start`` is (row, model) of the start point when already trained (every policy
    starts from the same objects, so it is trained once per seed)."""
    from training import config as C
    data, coeffs = ctx.data, ctx.run.coefficients(ctx.data.class_name)
    cfg = C.update(ctx.cfg, {"seed": seed}, "--seeds").validate()
    train = data.objects_in("train")
    order = seed_order(data, seed)
    chosen = order[:counts[0]]
    rows, model = [], None
    for n in counts:
        if len(chosen) < n:
            k = n - len(chosen)
            if policy == "random" or model is None:
                chosen = np.concatenate([chosen, order[~np.isin(order, chosen)][:k]])
            else:
                pool = train[~np.isin(train, chosen)]
                unc = np.full(len(data.split), np.nan)
                unc[pool] = attribute_entropy(model.embed_objects(coeffs[pool])[1])
                annotated = np.zeros(len(data.split), dtype=bool)
                annotated[chosen] = True
                exclude = ~np.isin(np.arange(len(data.split)), pool)
                ids = [data.object_ids[i] for i in range(len(data.split))]
                pick = choose(policy, ids, k, uncertainty=unc if policy == "active" else None,
                              features=coeffs, annotated=annotated, exclude=exclude,
                              diversity=diversity, seed=seed)
                chosen = np.concatenate([chosen, pick])
        if start is not None and n == counts[0]:
            row, model = start
        else:
            row, model = _point(ctx, cfg, variant, policy, seed, chosen, scorer, log)
        rows.append({**row, "policy": policy})
    return rows


def seed_order(data, seed: int) -> np.ndarray:
    """The training objects in the seed's random order; every policy starts from its head."""
    return np.random.default_rng([seed, 0x51]).permutation(data.objects_in("train"))


def _point(ctx, cfg, variant: str, policy: str, seed: int, chosen: np.ndarray, scorer: Scorer,
           log) -> tuple[dict, object]:
    """One point of a curve: the model trained on the ``chosen`` objects, and its test top-1."""
    data, coeffs = ctx.data, ctx.run.coefficients(ctx.data.class_name)
    t0 = time.perf_counter()
    model, info = fit_full_view(cfg, annotated_subset(data, chosen), variant, coeffs, ctx.vectors)
    n = len(chosen)
    row = {"class": data.class_name, "policy": policy, "seed": seed, "objects": int(n),
           "fraction": n / len(data.objects_in("train")), "top1": 100 * scorer.top1(model),
           "epochs": info["epochs"], "seconds": round(time.perf_counter() - t0, 1)}
    log(f"[{data.class_name}] {policy} seed {seed}: {n} objects, top-1 {row['top1']:.1f} "
        f"({info['epochs']} epochs, {row['seconds']} s)")
    return row, model


def run_study(ctx, variant: str, policies: list[str], seeds: list[int], fractions: list[float],
              diversity: float, log=print) -> pd.DataFrame:
    """Every point of every policy and seed, plus the full-data model per seed (policy 'full')."""
    from training import config as C
    data, coeffs = ctx.data, ctx.run.coefficients(ctx.data.class_name)
    scorer = Scorer(data, ctx.cfg, coeffs)
    n_train = len(data.objects_in("train"))
    counts = [c for c in targets(n_train, fractions) if c < n_train]
    rows = []
    for seed in seeds:
        cfg = C.update(ctx.cfg, {"seed": seed}, "--seeds").validate()
        model, info = fit_full_view(cfg, data, variant, coeffs, ctx.vectors)
        rows.append({"class": data.class_name, "policy": "full", "seed": seed, "objects": n_train,
                     "fraction": 1.0, "top1": 100 * scorer.top1(model), "epochs": info["epochs"],
                     "seconds": np.nan})
        log(f"[{data.class_name}] full data seed {seed}: top-1 {rows[-1]['top1']:.1f}")
        start = _point(ctx, cfg, variant, "start", seed, seed_order(data, seed)[:counts[0]],
                       scorer, log)
        for policy in policies:
            rows += learning_curve(ctx, variant, policy, seed, counts, diversity, scorer, log,
                                   start)
    return pd.DataFrame(rows)


def summarize(points: pd.DataFrame) -> pd.DataFrame:
    """Mean, sd and 95 % t interval of top-1 over seeds per (class, policy, objects)."""
    from scipy import stats
    out = []
    for (cls, policy, n), g in points.groupby(["class", "policy", "objects"], sort=False):
        v = g["top1"].to_numpy()
        half = stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else np.nan
        out.append({"class": cls, "policy": policy, "objects": int(n),
                    "fraction": float(g["fraction"].iloc[0]), "seeds": len(v), "top1": v.mean(),
                    "sd": v.std(ddof=1) if len(v) > 1 else np.nan,
                    "ci_low": v.mean() - half, "ci_high": v.mean() + half})
    return pd.DataFrame(out).sort_values(["class", "policy", "objects"], ignore_index=True)


def objects_needed(summary: pd.DataFrame, margin: float = 1.0) -> pd.DataFrame:
    """Per class and policy: the fewest annotated objects whose mean top-1 reaches the full-data
    mean minus ``margin`` points (NaN: no point of the curve reaches it)."""
    rows = []
    for cls, g in summary.groupby("class"):
        full = g[g["policy"] == "full"]
        if full.empty:
            continue
        goal = float(full["top1"].iloc[0]) - margin
        n_full = int(full["objects"].iloc[0])
        for policy, p in g[g["policy"] != "full"].groupby("policy"):
            ok = p[p["top1"] >= goal]
            n = int(ok["objects"].min()) if not ok.empty else np.nan
            rows.append({"class": cls, "policy": policy, "full_top1": goal + margin, "goal": goal,
                         "objects_needed": n, "of": n_full,
                         "share": n / n_full if not ok.empty else np.nan})
    return pd.DataFrame(rows)


def paired_gap(points: pd.DataFrame, a: str = "active", b: str = "random") -> pd.DataFrame:
    """Per class and objects: top-1 of ``a`` minus ``b``, paired by seed, with a 95 % t interval."""
    from scipy import stats
    rows = []
    pa, pb = points[points["policy"] == a], points[points["policy"] == b]
    m = pa.merge(pb, on=["class", "seed", "objects"], suffixes=("_a", "_b"))
    for (cls, n), g in m.groupby(["class", "objects"]):
        d = (g["top1_a"] - g["top1_b"]).to_numpy()
        half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else np.nan
        rows.append({"class": cls, "objects": int(n), "seeds": len(d), "gap": d.mean(),
                     "ci_low": d.mean() - half, "ci_high": d.mean() + half})
    return pd.DataFrame(rows)


def plot(summary: pd.DataFrame, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    classes = sorted(summary["class"].unique())
    fig, axes = plt.subplots(1, len(classes), figsize=(4.8 * len(classes), 3.6), squeeze=False)
    for ax, cls in zip(axes[0], classes):
        g = summary[summary["class"] == cls]
        full = g[g["policy"] == "full"]
        for policy, p in g[g["policy"] != "full"].groupby("policy"):
            ax.plot(p["objects"], p["top1"], marker="o", label=policy)
            ax.fill_between(p["objects"], p["ci_low"], p["ci_high"], alpha=0.2)
        if not full.empty:
            f = float(full["top1"].iloc[0])
            ax.axhline(f, color="k", lw=1, label=f"all {int(full['objects'].iloc[0])} objects")
            ax.axhline(f - 1, color="k", lw=1, ls=":", label="all − 1 point")
        ax.set_title(cls)
        ax.set_xlabel("annotated training objects")
        ax.set_ylabel("full-view test top-1 (%)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(summary: pd.DataFrame, needed: pd.DataFrame, gap: pd.DataFrame, meta: dict,
             figure: str | None = None) -> str:
    lines = [f"Run `{meta['run']}` (snapshot `{meta['snapshot']}`), variant `{meta['variant']}`, "
             f"seeds {meta['seeds']}, diversity {meta['diversity']}. Full-view test top-1 (%) among 3, "
             "mean ± sd over seeds [95 % t interval]. Command: `" + meta["command"] + "`.", ""]
    if figure:
        lines += [f"![learning curves]({figure})", ""]
    lines += ["| class | policy | objects | share | top-1 | sd | 95 % CI |", "|---|---|---:|---:|---:|---:|---|"]
    for r in summary.itertuples():
        lines.append(f"| {r._1} | {r.policy} | {r.objects} | {r.fraction:.0%} | {r.top1:.1f} | "
                     f"{r.sd:.1f} | [{r.ci_low:.1f}, {r.ci_high:.1f}] |")
    lines += ["", "Objects needed to reach the full-data top-1 minus 1 point (mean over seeds; "
              "empty: no point of the curve reaches it):", "",
              "| class | policy | full top-1 | goal | objects needed | of | share |",
              "|---|---|---:|---:|---:|---:|---:|"]
    for r in needed.itertuples():
        n = "" if np.isnan(r.objects_needed) else f"{int(r.objects_needed)}"
        s = "" if np.isnan(r.share) else f"{r.share:.0%}"
        lines.append(f"| {r._1} | {r.policy} | {r.full_top1:.1f} | {r.goal:.1f} | {n} | {r.of} | {s} |")
    if not gap.empty:
        lines += ["", "active − random, paired by seed (points of top-1, 95 % t interval):", "",
                  "| class | objects | seeds | gap | 95 % CI |", "|---|---:|---:|---:|---|"]
        for r in gap.itertuples():
            lines.append(f"| {r._1} | {r.objects} | {r.seeds} | {r.gap:+.1f} | "
                         f"[{r.ci_low:+.1f}, {r.ci_high:+.1f}] |")
    return "\n".join(lines) + "\n"


def _floats(p, text: str, what: str, lo: float, hi: float) -> list[float]:
    """Comma-separated numbers within (lo, hi], or ``p``'s usage error naming the option."""
    try:
        v = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        p.error(f"{what} must be comma-separated numbers, got {text!r}")
    if not v or any(not lo < x <= hi for x in v):
        p.error(f"{what} must be within ({lo:g}, {hi:g}], got {text!r}")
    return v


def main(argv: list[str] | None = None, store=None) -> int:
    import sys
    p = parser("annotation-queue", __doc__, variant="wordmean:infonce:soft")
    p.add_argument("--policies", default="random,active", help=f"comma-separated, of {POLICIES}")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (at most 20)")
    p.add_argument("--fractions", default="0.1,0.2,0.3,0.5,0.7",
                   help="annotated shares of the training objects, the first is the start")
    p.add_argument("--diversity", type=float, default=0.5, help="active's diversity weight, 0..1")
    p.add_argument("--out", type=Path, default=Path("runs/studies/annotation-queue"))
    p.add_argument("--docs", type=docs_folder, default=None, help="also write the generated page here")
    args = p.parse_args(argv)
    policies = [x for x in args.policies.split(",") if x]
    bad = [x for x in policies if x not in POLICIES]
    if bad or not policies:
        p.error(f"--policies must be a comma-separated subset of {POLICIES}, got {args.policies!r}")
    seeds = parse_seeds(p, args.seeds, 1, 20)
    fractions = _floats(p, args.fractions, "--fractions", 0.0, 1.0)
    if not 0.0 <= args.diversity <= 1.0:
        p.error(f"--diversity must be within 0..1, got {args.diversity}")
    ctx = open_context(args, store, max_views=1)
    points = run_study(ctx, args.variant, policies, seeds, fractions, args.diversity,
                       log=lambda m: print(m, file=sys.stderr, flush=True))
    out = args.out / args.cls
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(points)
    needed, gap = objects_needed(summary), paired_gap(points)
    meta = {"run": ctx.run.run_id, "snapshot": ctx.run.snapshot_version, "variant": args.variant,
            "seeds": seeds, "fractions": fractions, "policies": policies,
            "diversity": args.diversity, "class": args.cls,
            "command": study_command("annotation-queue", argv)}
    points.to_csv(out / "points.csv", index=False)
    summary.to_csv(out / "summary.csv", index=False)
    (out / "config.json").write_text(json.dumps(meta, indent=2))
    plot(summary, out / "learning-curves.png")
    table = markdown(summary, needed, gap, meta)
    (out / "table.md").write_text(table)
    if args.docs is not None:
        check_docs_folder(args.docs, [f"annotation-queue-{args.cls}.md"])   # before the figure
        args.docs.mkdir(parents=True, exist_ok=True)
        fig = f"figures/annotation-queue-{args.cls}.png"
        plot(summary, args.docs / fig)
        write_page(args.docs, f"annotation-queue-{args.cls}", "annotation-queue",
                   f"Annotation queue: {args.cls}", markdown(summary, needed, gap, meta, figure=fig),
                   checked=True)
    print(table, end="")
    return 0
