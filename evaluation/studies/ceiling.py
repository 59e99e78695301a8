"""Study `ceiling`: what the shapes could give at most, full-view grounding from the true mean
ratings, on the evaluation's own test trials.

    python -m evaluation --store STORE study ceiling --run RUN --class airplane \
        --variant wordmean:infonce:soft --seeds 0,1,2

The AMT proxy shapes are generated from each object's six mean human ratings (plus nuisance), so
no model that reads a shape can learn more of what its sentences say than those six numbers
tell. Rows, all on the run's full-view test trials (same sentences, same distractors):

* the run's model from shapes and the label-fit yardsticks (true binarized labels against
  P(attribute | sentence), ties at random and ties as hits): the run's own ``results.metrics``
  rows, read, not recomputed;
* the yardstick on the true mean ratings rescaled to [0, 1] (cannot tie), with the evaluation's
  ``sentence_attribute_probabilities`` and ``baselines.label_fit``;
* the same grounding model trained as ``training.run`` trains it, with the six true mean ratings
  (``ClassData.rating_inputs``) in place of the BEO vector, once per seed.

It reads test, so it chooses nothing: a ceiling to report beside the bar (``dev-sweep
--ratings-oracle`` is its dev-split twin, for choices). Which attributes the shapes lose on the
way is the `hbeonet-attributes` study's question.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from evaluation.studies.common import (fit_full_view, open_context, parse_seeds, parser,
                                       print_table, top1)

YARDSTICKS = {"minilm": "MiniLM-LR", "tfidf": "TF-IDF-LR"}


def _row(name: str, hits: np.ndarray, distinct: np.ndarray) -> dict:
    return {"model": name, **top1(hits),
            "label-distinct": f"{100 * hits[distinct].mean():.1f}" if distinct.any() else ""}


def _stored(metrics: pd.DataFrame, cls: str, model: str) -> dict | None:
    m = metrics[(metrics["class"] == cls) & (metrics["condition"] == "full-view")
                & (metrics["model"] == model)].set_index("metric")
    if "top1" not in m.index:
        return None
    t = m.loc["top1"]
    distinct = m.loc["top1_distinct_labels", "value"] if "top1_distinct_labels" in m.index else np.nan
    return {"model": f"{model} (results.metrics)", "top-1": round(100 * t["value"], 1),
            "ci": f"[{100 * t['ci_low']:.1f}, {100 * t['ci_high']:.1f}]", "n": int(t["n"]),
            "label-distinct": "" if np.isnan(distinct) else f"{100 * distinct:.1f}"}


def ceiling(ctx, variant: str, seeds: list[int], log=print) -> pd.DataFrame:
    from evaluation import baselines, metrics, results
    from evaluation.evaluate import build_condition, descriptions_of, sentence_attribute_probabilities
    from evaluation.retrieval import model_scores
    from training import config as C
    data, cfg = ctx.data, ctx.cfg
    cond = build_condition("full", data, cfg, descriptions_of(data, "test"))
    if cond is None:
        raise ValueError(f"{data.class_name}: too few test objects or descriptions")
    target, texts = cond.trials["target_index"].to_numpy(), list(cond.trials["text"])
    stored = results.read(ctx.store, "metrics", ctx.run.run_id)
    names = [f"joint:{C.parse_variant(variant).name}"] + [
        f"yardstick:{k}-lr+true-labels{rule}" for k in YARDSTICKS for rule in ("", ":ties-win")]
    rows = [r for r in (_stored(stored, data.class_name, n) for n in names) if r is not None]
    soft = data.soft_labels()[cond.object_rows]
    for name, p_text in sentence_attribute_probabilities(data, texts, ctx.vectors).items():
        rows.append(_row(f"yardstick {YARDSTICKS[name]}, mean ratings in [0, 1] (no ties)",
                         metrics.topk_hits(baselines.label_fit(p_text, soft), target, 1),
                         cond.distinct))
    ratings = data.rating_inputs()
    for seed in seeds:
        model, info = fit_full_view(C.update(cfg, {"seed": seed}, "--seeds").validate(), data,
                                    variant, ratings, ctx.vectors)
        scores = model_scores(model, texts, ratings[cond.object_rows])
        rows.append(_row(f"joint:{variant} from the true mean ratings, seed {seed} "
                         f"({info['epochs']} epochs)", metrics.topk_hits(scores, target, 1),
                         cond.distinct))
        log(f"seed {seed} trained")
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None, store=None) -> int:
    p = parser("ceiling", __doc__, variant="wordmean:infonce:soft")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds (1 to 20)")
    args = p.parse_args(argv)
    seeds = parse_seeds(p, args.seeds, 1, 20)     # before the run is loaded
    ctx = open_context(args, store, max_views=1)
    table = ceiling(ctx, args.variant, seeds)
    print_table(f"{args.cls}: full-view test trials, run {ctx.run.run_id} (snapshot "
                f"{ctx.run.snapshot_version}); top-1 %", table)
    return 0
