"""Choose a grounding hyper-parameter on dev trials, never on test.

    python bench/dev_sweep.py --store /work/stores/amt --run 8260237281f35e88 --class couch \
        --variant wordmean:infonce --field temperature --values 0.1,0.2,0.3,0.5

For each value, trains the full-view grounding model exactly as ``training.run`` does (the
run's configuration and BEO stage, ``joint.<field>`` set to the value) into a temporary folder,
and scores top-1 among three on *dev* trials: the evaluation's protocol (``build_condition``)
applied to the dev split's objects and sentences. Prints one row per value. This is how the
InfoNCE temperature default (0.2) was chosen; the test split is never read. With
``--ratings-oracle`` the object input is the true mean ratings (what the AMT proxy shapes are
built from), a ceiling for what shapes can give.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    from dataset import snapshot as snapshots
    from dataset.core.store import Store
    from evaluation import metrics
    from evaluation.evaluate import build_condition, descriptions_of
    from evaluation.retrieval import model_scores
    from training import config as C
    from training.runs import open_run, read_grounding
    from training.data import load_class
    from training.language.fit import fit_joint_stage

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--store", default="store")
    p.add_argument("--run", default="latest", help="a run holding the class's beo stage")
    p.add_argument("--class", dest="cls", required=True)
    p.add_argument("--variant", default="wordmean:cosine")
    p.add_argument("--field", required=True, help="a JointConfig field, e.g. temperature")
    p.add_argument("--values", required=True, help="comma-separated")
    p.add_argument("--ratings-oracle", action="store_true",
                   help="object input: the six true mean ratings instead of the BEO vector "
                        "(how much the shapes lose of what the ratings say)")
    args = p.parse_args()

    store = Store(args.store)
    run = open_run(store, args.run)
    manifest = run.manifest
    cfg = run.config
    snap = snapshots.load(manifest["snapshot"], store)
    data = load_class(snap, args.cls, max_views=1)
    coeffs = run.coefficients(args.cls)
    if args.ratings_oracle:
        coeffs = data.rating_inputs()
    cond = build_condition("full", data, cfg, descriptions_of(data, "dev"), split="dev")
    target = cond.trials["target_index"].to_numpy()
    vectors = run.sentence_vectors()
    print(f"{args.cls} {args.variant}: {len(target)} dev trials (run {manifest['run_id']}"
          f"{', ratings oracle' if args.ratings_oracle else ''})")
    print(f"| {args.field} | dev top-1 | epochs | seconds |\n|---|---|---|---|")
    for raw in args.values.split(","):
        run_cfg = C.update(cfg, {"joint": {args.field: raw}}, "--values").validate()
        value = getattr(run_cfg.joint, args.field)
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            info = fit_joint_stage(run_cfg, data, "full", args.variant, coeffs, None, vectors,
                                   Path(tmp))
            model = read_grounding(Path(tmp), vectors)
        scores = model_scores(model, list(cond.trials["text"]), coeffs[cond.object_rows])
        a = metrics.accuracy_with_ci(metrics.topk_hits(scores, target, 1))
        print(f"| {value} | {100 * a['value']:.1f} [{100 * a['ci_low']:.1f}, "
              f"{100 * a['ci_high']:.1f}] | {info['epochs']} | {time.perf_counter() - t:.0f} |",
              flush=True)


if __name__ == "__main__":
    main()
