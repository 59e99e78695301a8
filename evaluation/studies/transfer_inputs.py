"""Study `transfer-inputs`: which half of the chain loses top-1 between full-view and view
transfer (dev split only).

    python -m evaluation --store STORE study transfer-inputs --run RUN --class car \
        --variant wordmean:infonce:soft [--condition partial]

A view-transfer row mixes two errors: HBEONet's error on the test image, and a grounding model
trained on HBEONet's vectors rather than on true coefficients. This crosses the run's grounding
models (the full-view one and the condition's one) with three object inputs, on the condition's
retrieval protocol (``build_condition``) over the *dev* split:

* ``true coefficients``: the projection of the candidate's voxels (what full-view sees);
* ``HBEONet, one view``: HBEONet's prediction for the trial's depth image (what it is scored on);
* ``HBEONet, all views``: its predictions averaged over every stored view of the candidate, so
  what is left of the gap is HBEONet's error on the object, shared by all its views.

Top-1 among 3 (ties against the target, as the evaluation scores); the test split is never read.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from evaluation.studies.common import open_context, parser, print_table


def top1(model, texts: list[str], inputs: np.ndarray, target: np.ndarray) -> float:
    """Top-1 (%) of ``model`` on trials whose candidates' object inputs are ``inputs`` (T, C, k),
    scored as the evaluation scores a grounding row."""
    from evaluation import metrics
    from evaluation.retrieval import model_scores
    return float(metrics.topk_hits(model_scores(model, texts, inputs), target, 1).mean() * 100)


def per_object_mean(predictions: np.ndarray, view_object: np.ndarray, n_objects: int) -> np.ndarray:
    """HBEONet's prediction averaged over every stored view of each object."""
    sums = np.zeros((n_objects, predictions.shape[1]))
    np.add.at(sums, view_object, predictions)
    return sums / np.maximum(np.bincount(view_object, minlength=n_objects), 1)[:, None]


def transfer_inputs(ctx, variant: str, condition: str = "transfer", split: str = "dev"
                    ) -> pd.DataFrame:
    from evaluation.evaluate import build_condition, descriptions_of
    from training import config as C
    data, cls = ctx.data, ctx.data.class_name
    coeffs, predictions = ctx.run.coefficients(cls), ctx.run.predictions(cls)
    averaged = per_object_mean(predictions, data.view_object, len(data.object_ids))
    cond = build_condition(condition, data, ctx.cfg, descriptions_of(data, split), split=split)
    if cond is None:
        raise ValueError(f"{cls}: too few {split} objects or descriptions for {condition}")
    texts, target = list(cond.trials["text"]), cond.trials["target_index"].to_numpy()
    inputs = {"true coefficients": coeffs[cond.object_rows],
              "HBEONet, one view": predictions[cond.drawn[:, :, 0]],
              "HBEONet, all views": averaged[cond.object_rows]}
    rows = []
    for trained in ("full", condition):
        model = ctx.run.grounding(cls, trained, C.parse_variant(variant).name, "all", ctx.vectors)
        rows.append({"grounding model trained on": C.CONDITION_NAMES[trained],
                     **{k: f"{top1(model, texts, x, target):.1f}" for k, x in inputs.items()}})
    table = pd.DataFrame(rows)
    table.attrs["trials"] = len(texts)
    return table


def main(argv: list[str] | None = None, store=None) -> int:
    p = parser("transfer-inputs", __doc__)
    p.add_argument("--condition", default="transfer", choices=("partial", "transfer"))
    args = p.parse_args(argv)
    ctx = open_context(args, store)
    table = transfer_inputs(ctx, args.variant, args.condition)
    print_table(f"{args.cls} {args.condition} trials on the dev split ({table.attrs['trials']}), "
                f"run {ctx.run.run_id}, {args.variant}: top-1 %", table)
    return 0
