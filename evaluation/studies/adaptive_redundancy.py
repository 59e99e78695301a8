"""Study `adaptive-redundancy`: the share of ratings saved by stopping once labels are settled.

    python -m evaluation --store STORE study adaptive-redundancy --snapshot amt-proxy-v1 \
        [--seeds 0,1,2,3,4] [--agreement 0.98] [--out runs/studies/adaptive-redundancy]

The snapshot's stored responses play the crowd (on `amt-proxy-v1`: the paper's real AMT
ratings, ~10 per object). Each seed shuffles every object's responses into the order they
would have been asked in; ``annotation.redundancy.stop_points`` then stops an object as soon
as all its attributes are settled. A label agrees when it equals the label from all of the
object's ratings (``annotation.binarize`` of the full mean, the snapshot's tie rule); a tie at
the stop (only when every response was asked) takes the same rule, so it agrees.

The rule's settings (z, minimum responses, sd floor) are chosen on the *train* split's objects,
per class (``--one-rule``: one for all): the setting with the largest saving whose agreement,
pooled over seeds, is at least ``--agreement``. The test split then reports what that choice
saves and keeps, per class and overall, mean ± sd over seeds. Saving counts responses not
asked (each response rates all of an object's attributes and brings one sentence, so the
sentences shrink in the same proportion).
"""
from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from annotation.binarize import binarize
from annotation.redundancy import StoppingRule, ratings_cube, stop_points
from dataset.core.cli import command_parser
from evaluation.studies.common import docs_folder, parse_seeds

GRID = {"z": (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0), "min_ratings": (2, 3, 4, 5),
        "sd_floor": (0.5, 1.0)}


def class_cubes(ratings: pd.DataFrame, objects: pd.DataFrame, seed: int) -> dict:
    """Per (class, split): (object ids, attributes, cube in a seeded shuffled response order)."""
    r = ratings.merge(objects[["object_id", "class", "split"]], on="object_id")
    out = {}
    for (cls, split), g in r.groupby(["class", "split"]):
        ids = sorted(g["object_id"].unique())
        attrs = sorted(g["attribute"].unique())
        oi = {o: i for i, o in enumerate(ids)}
        ai = {a: i for i, a in enumerate(attrs)}
        resp = g[["object_id", "response_id"]].drop_duplicates()
        rng = np.random.default_rng([seed, 0x7ED])
        resp = resp.assign(u=rng.random(len(resp))).sort_values(["object_id", "u"])
        resp["order"] = resp.groupby("object_id").cumcount()
        g = g.merge(resp[["response_id", "object_id", "order"]], on=["object_id", "response_id"])
        cube = ratings_cube(g["object_id"].map(oi).to_numpy(), g["order"].to_numpy(),
                            g["attribute"].map(ai).to_numpy(), g["value"].to_numpy(float),
                            len(ids), len(attrs))
        out[(cls, split)] = (ids, attrs, cube)
    return out


def full_labels(ids, attrs, cube: np.ndarray, tie_rule: str, tie_seed: int) -> np.ndarray:
    mean = np.nanmean(cube, axis=1)
    stats = pd.DataFrame({"object_id": np.repeat(ids, len(attrs)), "attribute": np.tile(attrs, len(ids)),
                          "mean": mean.ravel()})
    lab = binarize(stats.dropna(), tie_rule, tie_seed)  # "drop": a tie has no label, not scored
    out = np.full(mean.shape, np.nan)
    pos = {(o, a): (i, j) for i, o in enumerate(ids) for j, a in enumerate(attrs)}
    for o, a, v in lab[["object_id", "attribute", "label"]].itertuples(index=False):
        out[pos[(o, a)]] = v
    return out


def evaluate_rule(cubes: dict, full: dict, rule: StoppingRule, split: str) -> list[dict]:
    rows = []
    for (cls, sp), (ids, attrs, cube) in cubes.items():
        if sp != split:
            continue
        asked, labels = stop_points(cube, rule)
        f = full[(cls, sp)]
        labels = np.where(np.isnan(labels), f, labels)
        valid = ~np.isnan(f)
        n_all = (~np.isnan(cube).all(axis=2)).sum()
        rows.append({"class": cls, "split": sp, "objects": len(ids), "responses": int(n_all),
                     "asked": int(asked.sum()), "agree": int((labels[valid] == f[valid]).sum()),
                     "labels": int(valid.sum())})
    return rows


def choose_rule(per_seed: list, agreement: float, cls: str | None) -> tuple[StoppingRule, pd.DataFrame]:
    """The grid's setting with the largest saving on train (of one class, or all) whose label
    agreement, pooled over seeds, is at least ``agreement``; and the whole grid's figures."""
    rules = [StoppingRule(z, m, s) for z, m, s in itertools.product(*GRID.values())]
    grid = []
    for rule in rules:
        rows = [r for cubes, full in per_seed for r in evaluate_rule(cubes, full, rule, "train")
                if cls is None or r["class"] == cls]
        d = pd.DataFrame(rows)
        grid.append({"class": cls or "all", **rule.__dict__,
                     "train_agreement": d["agree"].sum() / d["labels"].sum(),
                     "train_saved": 1 - d["asked"].sum() / d["responses"].sum()})
    grid = pd.DataFrame(grid)
    ok = grid[grid["train_agreement"] >= agreement]
    if ok.empty:
        raise ValueError(f"no setting of the grid reaches {agreement:.1%} agreement on train"
                         + (f" for {cls}" if cls else ""))
    best = ok.sort_values(["train_saved", "z"], ascending=[False, False]).iloc[0]
    return StoppingRule(float(best["z"]), int(best["min_ratings"]), float(best["sd_floor"])), grid


def run_study(ratings: pd.DataFrame, objects: pd.DataFrame, seeds: list[int], agreement: float,
              tie_rule: str = "random", tie_seed: int = 0, per_class: bool = True) -> dict:
    per_seed = []
    for seed in seeds:
        cubes = class_cubes(ratings, objects, seed)
        full = {k: full_labels(*v, tie_rule, tie_seed) for k, v in cubes.items()}
        per_seed.append((cubes, full))
    classes = sorted({c for c, _ in per_seed[0][0]}) if per_class else [None]
    chosen = {c: choose_rule(per_seed, agreement, c) for c in classes}
    grid = pd.concat([g for _, g in chosen.values()], ignore_index=True)
    test = []
    for seed, (cubes, full) in zip(seeds, per_seed):
        for c, (rule, _) in chosen.items():
            for r in evaluate_rule(cubes, full, rule, "test"):
                if c is None or r["class"] == c:
                    test.append({**r, "seed": seed, "agreement": r["agree"] / r["labels"],
                                 "saved": 1 - r["asked"] / r["responses"], **rule.__dict__})
    test = pd.DataFrame(test)
    overall = test.groupby("seed")[["asked", "responses", "agree", "labels"]].sum()
    overall = overall.assign(agreement=overall["agree"] / overall["labels"],
                             saved=1 - overall["asked"] / overall["responses"])
    return {"rules": {c or "all": r for c, (r, _) in chosen.items()}, "grid": grid, "test": test,
            "overall": overall}


def markdown(res: dict, meta: dict) -> str:
    test, overall = res["test"], res["overall"]
    scope = "per class" if meta["per_class"] else "for all classes at once"
    lines = [f"Snapshot `{meta['snapshot']}`, seeds {meta['seeds']}; the rule is chosen on the train "
             f"split {scope}, the largest saving with ≥ {meta['agreement']:.0%} label agreement there. "
             "Test split, mean ± sd over seeds.", "",
             "| class | rule (z, min responses, sd floor) | objects | responses (all) | saved | agreement |",
             "|---|---|---:|---:|---:|---:|"]
    for cls, g in test.groupby("class"):
        rule = (f"{g['z'].iloc[0]:g}, {g['min_ratings'].iloc[0]}, {g['sd_floor'].iloc[0]:g}")
        lines.append(f"| {cls} | {rule} | {g['objects'].iloc[0]} | {g['responses'].iloc[0]} | "
                     f"{100 * g['saved'].mean():.1f} ± {100 * g['saved'].std(ddof=1):.1f} % | "
                     f"{100 * g['agreement'].mean():.2f} ± {100 * g['agreement'].std(ddof=1):.2f} % |")
    lines.append(f"| all | | {int(test.groupby('seed')['objects'].sum().iloc[0])} | "
                 f"{int(overall['responses'].iloc[0])} | "
                 f"{100 * overall['saved'].mean():.1f} ± {100 * overall['saved'].std(ddof=1):.1f} % | "
                 f"{100 * overall['agreement'].mean():.2f} ± {100 * overall['agreement'].std(ddof=1):.2f} % |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None, store=None) -> int:
    p = command_parser("python -m evaluation study adaptive-redundancy", __doc__.split("\n")[0])
    p.add_argument("--snapshot", required=True, help="snapshot whose ratings play the crowd")
    p.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated response-order seeds")
    p.add_argument("--agreement", type=float, default=0.98, help="label agreement to keep, 0.5..1")
    p.add_argument("--one-rule", action="store_true", help="one rule for every class")
    p.add_argument("--out", type=Path, default=Path("runs/studies/adaptive-redundancy"))
    p.add_argument("--docs", type=docs_folder, default=None, help="also write the generated page here")
    args = p.parse_args(argv)
    seeds = parse_seeds(p, args.seeds, 2, 50)
    if not 0.5 <= args.agreement <= 1.0:
        p.error(f"--agreement must be within 0.5..1, got {args.agreement}")
    from dataset import snapshot as snapshots
    from dataset.core.store import Store
    store = store if store is not None else (Store(args.store) if args.store else Store())
    snap = snapshots.load(args.snapshot, store)
    rules = snap.manifest.get("rules", {})
    objects = snap.table("objects").merge(snap.table("splits")[["object_id", "split"]], on="object_id")
    res = run_study(snap.table("ratings"), objects, seeds, args.agreement,
                    rules.get("tie_rule", "random"), int(rules.get("tie_seed", 0)),
                    per_class=not args.one_rule)
    meta = {"snapshot": args.snapshot, "seeds": seeds, "agreement": args.agreement,
            "per_class": not args.one_rule,
            "rules": {c: r.__dict__ for c, r in res["rules"].items()}}
    args.out.mkdir(parents=True, exist_ok=True)
    res["grid"].to_csv(args.out / "grid.csv", index=False)
    res["test"].to_csv(args.out / "test.csv", index=False)
    (args.out / "config.json").write_text(json.dumps(meta, indent=2))
    table = markdown(res, meta)
    (args.out / "table.md").write_text(table)
    if args.docs is not None:
        from evaluation.studies.common import study_command, write_page
        cmd = study_command("adaptive-redundancy", argv)
        write_page(args.docs, "adaptive-redundancy", "adaptive-redundancy",
                   "Adaptive redundancy", f"Command: `{cmd}`.\n\n{table}")
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
