"""Study `dev-sweep`: choose a grounding hyper-parameter on dev trials, never on test.

    python -m evaluation --store STORE study dev-sweep --run RUN --class couch \
        --variant wordmean:infonce --field temperature --values 0.1,0.2,0.3,0.5

For each value, trains the full-view grounding model exactly as ``training.run`` does (the
run's configuration and BEO stage, ``joint.<field>`` set to the value) in a temporary folder,
and scores top-1 among three on *dev* trials: the evaluation's protocol (``build_condition``)
applied to the dev split's objects and sentences. This is how the InfoNCE temperature (0.2) and
the grounding model's dropout were chosen; the test split is never read. ``--ratings-oracle``
feeds the six true mean ratings instead of the BEO vector (what the AMT proxy shapes are built
from): the dev-split twin of the `ceiling` study.
"""
from __future__ import annotations

import pandas as pd

from evaluation.studies.common import fit_full_view, open_context, parser, print_table, top1


def dev_sweep(ctx, variant: str, field: str, values: list[str], ratings_oracle: bool = False,
              log=print) -> pd.DataFrame:
    from evaluation import metrics
    from evaluation.evaluate import build_condition, descriptions_of
    from evaluation.retrieval import model_scores
    from training import config as C
    data = ctx.data
    inputs = data.rating_inputs() if ratings_oracle else ctx.run.coefficients(data.class_name)
    cond = build_condition("full", data, ctx.cfg, descriptions_of(data, "dev"), split="dev")
    if cond is None:
        raise ValueError(f"{data.class_name}: too few dev objects or descriptions")
    target = cond.trials["target_index"].to_numpy()
    rows = []
    for raw in values:
        cfg = C.update(ctx.cfg, {"joint": {field: raw}}, "--values").validate()
        model, info = fit_full_view(cfg, data, variant, inputs, ctx.vectors)
        scores = model_scores(model, list(cond.trials["text"]), inputs[cond.object_rows])
        rows.append({field: str(getattr(cfg.joint, field)),
                     **top1(metrics.topk_hits(scores, target, 1)), "epochs": info["epochs"]})
        log(f"{field} = {raw}: done")
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None, store=None) -> int:
    p = parser("dev-sweep", __doc__)
    p.add_argument("--field", required=True, help="a joint section field, e.g. temperature")
    p.add_argument("--values", required=True, help="comma-separated")
    p.add_argument("--ratings-oracle", action="store_true",
                   help="object input: the six true mean ratings instead of the BEO vector")
    args = p.parse_args(argv)
    ctx = open_context(args, store, max_views=1)
    table = dev_sweep(ctx, args.variant, args.field, [v for v in args.values.split(",") if v],
                      args.ratings_oracle)
    print_table(f"{args.cls} {args.variant}: dev trials, run {ctx.run.run_id}"
                f"{', ratings oracle' if args.ratings_oracle else ''}; top-1 %", table)
    return 0
