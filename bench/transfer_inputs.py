"""Which half of the chain loses top-1 between full-view and view transfer (dev split only).

    python bench/transfer_inputs.py --store /work/stores/amt --run 51ae87968706269e --class car \
        --variant wordmean:infonce:soft

A view-transfer row mixes two errors: HBEONet's error on the test image, and a grounding model
trained on HBEONet's vectors rather than on true coefficients. This crosses the run's grounding
models (the full-view one and the condition's one) with three object inputs, on the
condition's retrieval protocol over the *dev* split (the evaluation's trials, drawn from dev):

* ``true coefficients``: the projection of the candidate's voxels (what full-view sees);
* ``HBEONet, one view``: HBEONet's prediction for the trial's depth image (what it is scored on);
* ``HBEONet, all views``: its predictions averaged over every stored view of the candidate, so
  what is left of the gap is HBEONet's error on the object, shared by all its views.

Top-1 among 3; the test split is never read.
"""
from __future__ import annotations

import argparse

import numpy as np


def top1(model, texts: list[str], inputs: np.ndarray, target: np.ndarray) -> float:
    """Top-1 (%) of ``model`` on trials whose candidates' object inputs are ``inputs`` (T, 3, k)."""
    from evaluation import metrics
    from evaluation.retrieval import model_scores
    hits = metrics.topk_hits(model_scores(model, texts, inputs), target, 1, "against")
    return float(hits.mean() * 100)


def main() -> None:
    from dataset import snapshot as snapshots
    from dataset.core.store import Store
    from evaluation.evaluate import build_condition, descriptions_of
    from training import config as C
    from training.runs import joint_stage, open_run
    from training.data import load_class

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--store", default="store")
    p.add_argument("--run", default="latest", help="a run with full-view and the condition's models")
    p.add_argument("--class", dest="cls", required=True)
    p.add_argument("--variant", default="wordmean:cosine")
    p.add_argument("--condition", default="transfer", choices=("partial", "transfer"))
    args = p.parse_args()

    store = Store(args.store)
    run = open_run(store, args.run)
    manifest = run.manifest
    cfg = run.config
    variant = C.parse_variant(args.variant).name
    data = load_class(snapshots.load(manifest["snapshot"], store), args.cls, max_views=None)
    coeffs = run.coefficients(args.cls)
    predictions = run.predictions(args.cls)
    sums = np.zeros((len(data.object_ids), predictions.shape[1]))
    np.add.at(sums, data.view_object, predictions)
    averaged = sums / np.bincount(data.view_object, minlength=len(sums))[:, None]

    cond = build_condition(args.condition, data, cfg, descriptions_of(data, "dev"), split="dev")
    if cond is None:
        raise SystemExit(f"{args.cls}: too few dev objects or descriptions for {args.condition}")
    texts, target = list(cond.trials["text"]), cond.trials["target_index"].to_numpy()
    inputs = {"true coefficients": coeffs[cond.object_rows],
              "HBEONet, one view": predictions[cond.drawn[:, :, 0]],
              "HBEONet, all views": averaged[cond.object_rows]}
    vectors = run.sentence_vectors()
    print(f"{args.cls} {args.condition} trials on the dev split ({len(texts)}), run "
          f"{manifest['run_id']}, {variant}: top-1 %")
    print("| grounding model trained on | " + " | ".join(inputs) + " |")
    print("|---|" + "---|" * len(inputs))
    for trained in ("full", args.condition):
        stage = joint_stage(trained, variant, "all")
        model = run.grounding(args.cls, trained, variant, "all", vectors)
        row = [top1(model, texts, x, target) for x in inputs.values()]
        print(f"| {C.CONDITION_NAMES[trained]} ({stage}) | "
              + " | ".join(f"{v:.1f}" for v in row) + " |")


if __name__ == "__main__":
    main()
