"""The human retrieval baseline (the paper's Table II): accuracy per class with its standard
error, beside the models' top-1 accuracy on the same class. Pure: frames in, frames out.

A trial is one description and three objects of its class (``evaluation.protocol``); the
participant is right when they pick the object the description was written for, so chance is
1/3. The standard error is the binomial one, sqrt(p (1 - p) / n), over trials.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from training.config import CONDITION_NAMES

CONDITIONS = tuple(CONDITION_NAMES.values())
# Names the retrieval top-1 accuracy may be published under in results.metrics, first match wins.
TOP1_METRICS = ("top1", "top1_accuracy", "retrieval_top1", "retrieval_accuracy")


def accuracy_by_class(trials: pd.DataFrame) -> pd.DataFrame:
    """(class, correct) rows → class, n, correct, accuracy, se; one row per class, sorted."""
    cols = ["class", "n", "correct", "accuracy", "se"]
    if trials is None or trials.empty:
        return pd.DataFrame(columns=cols)
    missing = {"class", "correct"} - set(trials.columns)
    if missing:
        raise ValueError(f"trials lack columns {sorted(missing)}")
    g = trials.assign(correct=trials["correct"].astype(bool)).groupby("class")["correct"]
    out = g.agg(n="count", correct="sum").reset_index()
    out["correct"] = out["correct"].astype(int)
    out["accuracy"] = out["correct"] / out["n"]
    out["se"] = np.sqrt(out["accuracy"] * (1 - out["accuracy"]) / out["n"])
    return out[cols].sort_values("class", ignore_index=True)


def model_top1(metrics: pd.DataFrame | None, runs: pd.DataFrame | None = None) -> pd.DataFrame:
    """The best model's top-1 retrieval accuracy per class and condition.

    Rows come from ``results.metrics`` (run_id, class, condition, model, metric, value, ...). With
    ``runs`` (run_id, started) only each class's latest run counts, so a number is never the
    best of many runs; within it the best model per condition is reported, with its name
    (the `chance` rows are a reference, not a model).
    """
    cols = ["class", "condition", "model", "run_id", "value"]
    if metrics is None or metrics.empty:
        return pd.DataFrame(columns=cols)
    names = [m for m in TOP1_METRICS if (metrics["metric"] == m).any()]
    if not names:
        return pd.DataFrame(columns=cols)
    m = metrics[(metrics["metric"] == names[0]) & (metrics["model"] != "chance")]
    if "attribute" in m:  # per-attribute rows are not the retrieval accuracy
        m = m[m["attribute"].isna()]
    if runs is not None and not runs.empty and "started" in runs:
        m = m.merge(runs[["run_id", "started"]], on="run_id", how="left")
        latest = m.groupby("class")["started"].transform("max")
        m = m[(m["started"] == latest) | latest.isna()]
    best = m.sort_values("value", ascending=False).drop_duplicates(["class", "condition"])
    return best[cols].sort_values(["class", "condition"], ignore_index=True)


def is_model(name: str) -> bool:
    """A real model: not `chance` (a reference) nor a `yardstick:*` row, which reads the
    candidates' true ratings (an oracle on the language side, not a competitor)."""
    return name != "chance" and not str(name).startswith("yardstick:")


def side_by_side(human: pd.DataFrame, metrics: pd.DataFrame | None = None,
                 runs: pd.DataFrame | None = None) -> pd.DataFrame:
    """Human accuracy ± s.e. per class, then one column per condition with the best real
    model's top-1 (``is_model``: people are never compared with a yardstick) and one naming
    the model (empty where results.metrics has no such row)."""
    out = human.copy()
    if metrics is not None and not metrics.empty:
        metrics = metrics[metrics["model"].map(is_model)]
    best = model_top1(metrics, runs)
    for cond in CONDITIONS:
        b = best[best["condition"] == cond].set_index("class")
        out[cond] = out["class"].map(b["value"]).astype(float)
        out[f"{cond} model"] = out["class"].map(b["model"])
    return out


def format_table(table: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """Columns and text rows for printing: accuracy as `0.733 ± 0.081`."""
    cols = ["class", "n", "human accuracy ± s.e.", *CONDITIONS]
    rows = []
    for d in table.to_dict("records"):
        cells = [str(d["class"]), str(int(d["n"])), f"{d['accuracy']:.3f} ± {d['se']:.3f}"]
        for cond in CONDITIONS:
            v = d.get(cond)
            cells.append("—" if v is None or pd.isna(v) else f"{v:.3f} ({d[f'{cond} model']})")
        rows.append(cells)
    return cols, rows
