"""What the shapes could give at most: full-view grounding from the true mean ratings, on test.

    python bench/ratings_ceiling.py --store /work/stores/amt --run 2526a9657a90e7fc \
        --class airplane --variant wordmean:infonce:soft --seeds 0,1,2

The AMT proxy shapes are generated from each object's six mean human ratings (plus nuisance),
so no model that reads a shape can learn more of what its sentences say than those six numbers
tell. This scores, on the evaluation's own full-view test trials (the run's configuration, the
same sentences and distractors):

* the run's model from shapes (its ``results.metrics`` row);
* the same grounding model trained as ``training.run`` trains it (early stopping on dev), with
  the six true mean ratings as the object input instead of the BEO vector, once per seed;
* the label-fit yardstick (true binarized labels against logistic-regression probabilities
  from the sentence), ties broken at random and ties counted as hits (the issue's rule), and
  the same fit of the true mean ratings rescaled to [0, 1], which cannot tie.

Which attributes the shapes lose on the way is ``bench/hbeonet_attributes.py``'s question.

It reads test, so nothing here chooses anything: it is a ceiling to report beside the bar
(``bench/dev_sweep.py --ratings-oracle`` is its dev-split twin, for choices).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    from dataset import snapshot as snapshots
    from dataset.core.store import Store
    from evaluation import baselines, metrics, results
    from evaluation.evaluate import (build_condition, descriptions_of,
                                     sentence_attribute_probabilities)
    from evaluation.retrieval import model_scores
    from training import config as C
    from training.runs import open_run, read_grounding
    from training.data import load_class
    from training.language.fit import fit_joint_stage

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--store", default="store")
    p.add_argument("--run", default="latest", help="an evaluated run of the class")
    p.add_argument("--class", dest="cls", required=True)
    p.add_argument("--variant", default="wordmean:infonce:soft")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    args = p.parse_args()

    store = Store(args.store)
    run = open_run(store, args.run)
    manifest = run.manifest
    run_id = manifest["run_id"]
    cfg = run.config
    snap = snapshots.load(manifest["snapshot"], store)
    data = load_class(snap, args.cls, max_views=1)
    cond = build_condition("full", data, cfg, descriptions_of(data, "test"))
    target = cond.trials["target_index"].to_numpy()
    texts = list(cond.trials["text"])
    vectors = run.sentence_vectors()

    def row(name: str, hits: np.ndarray) -> None:
        a = metrics.accuracy_with_ci(hits)
        distinct = (f"{100 * hits[cond.distinct].mean():.1f}" if cond.distinct.any() else "none")
        print(f"| {name} | {100 * a['value']:.1f} [{100 * a['ci_low']:.1f}, "
              f"{100 * a['ci_high']:.1f}] | {distinct} |", flush=True)

    print(f"{args.cls}: {len(target)} full-view test trials, {int(cond.distinct.sum())} with "
          f"label-distinct candidates (run {run_id}, snapshot {manifest['snapshot']})")
    print("| model | top-1 | top-1, label-distinct |\n|---|---|---|")
    m = results.read(store, "metrics", run_id)
    shape = m[(m["class"] == args.cls) & (m["condition"] == "full-view")
              & (m["model"] == f"joint:{args.variant}")]
    for metric in ("top1", "top1_distinct_labels"):
        got = shape[shape["metric"] == metric]["value"]
        print(f"  run's {metric} from shapes: "
              + (f"{100 * got.iloc[0]:.1f}" if len(got) else "not in results.metrics"))

    labels, soft = data.labels[cond.object_rows], data.soft_labels()[cond.object_rows]
    for name, p_text in sentence_attribute_probabilities(data, texts, vectors).items():
        fit = baselines.label_fit(p_text, labels)
        features = {"minilm": "MiniLM-LR", "tfidf": "TF-IDF-LR"}[name]
        row(f"yardstick {features}, binary labels, ties random",
            metrics.topk_hits(fit, target, 1, "random",  # the evaluation's draw
                              np.random.default_rng(cfg.eval.seed)))
        row(f"yardstick {features}, binary labels, ties win (the issue's rule)",
            metrics.topk_hits(fit, target, 1, "for"))
        row(f"yardstick {features}, mean ratings in [0, 1]",
            metrics.topk_hits(baselines.label_fit(p_text, soft), target, 1))

    ratings = data.rating_inputs()
    for seed in (int(s) for s in args.seeds.split(",")):
        run_cfg = C.update(cfg, {"seed": seed}, "--seeds").validate()
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            info = fit_joint_stage(run_cfg, data, "full", args.variant, ratings, None, vectors,
                                   Path(tmp))
            model = read_grounding(Path(tmp), vectors)
        scores = model_scores(model, texts, ratings[cond.object_rows])
        row(f"joint:{args.variant} from the true mean ratings, seed {seed} "
            f"({info['epochs']} epochs, {time.perf_counter() - t:.0f} s)",
            metrics.topk_hits(scores, target, 1))


if __name__ == "__main__":
    main()
