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


#: A sweep trains one model per value: more than this is a batch job, not a study command.
MAX_VALUES = 50


def _check_values(p, field: str, text: str) -> list[str]:
    """The ``--values`` of ``joint.<field>``, each checked as the configuration checks it (the
    field exists, its type and range), or a usage error before anything is loaded."""
    from dataclasses import fields

    from training import config as C
    names = sorted(f.name for f in fields(C.JointConfig))
    if field not in names:
        p.error(f"--field: the joint section has no field {field!r}; it has {names}")
    values = [v.strip() for v in text.split(",") if v.strip()]
    if not 1 <= len(values) <= MAX_VALUES:
        p.error(f"--values: give 1 to {MAX_VALUES} comma-separated values of joint.{field}, "
                f"got {text!r}")
    for raw in values:
        try:
            C.update(C.RunConfig(), {"joint": {field: raw}}, "--values")
        except ValueError as exc:
            p.error(str(exc))
    return values


def main(argv: list[str] | None = None, store=None) -> int:
    p = parser("dev-sweep", __doc__)
    p.add_argument("--field", required=True, help="a joint section field, e.g. temperature")
    p.add_argument("--values", required=True, help="comma-separated")
    p.add_argument("--ratings-oracle", action="store_true",
                   help="object input: the six true mean ratings instead of the BEO vector")
    args = p.parse_args(argv)
    values = _check_values(p, args.field, args.values)   # before the run is loaded
    ctx = open_context(args, store, max_views=1)
    table = dev_sweep(ctx, args.variant, args.field, values, args.ratings_oracle)
    print_table(f"{args.cls} {args.variant}: dev trials, run {ctx.run.run_id}"
                f"{', ratings oracle' if args.ratings_oracle else ''}; top-1 %", table)
    return 0
