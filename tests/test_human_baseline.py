"""Human retrieval baseline: accuracy ± s.e. per class beside the models' top-1 (Table II)."""
from __future__ import annotations

import math
from datetime import datetime

import pandas as pd
import pytest

from conftest import run_cli
from evaluation.human import accuracy_by_class, is_model, model_top1, side_by_side

METRICS = pd.DataFrame(
    [("r1", "couch", "full-view", "joint", "top1", 0.60, 0.5, 0.7, 30),
     ("r1", "couch", "full-view", "attributes", "top1", 0.70, 0.6, 0.8, 30),
     ("r2", "couch", "full-view", "joint", "top1", 0.55, 0.45, 0.65, 30),
     ("r2", "couch", "full-view", "attributes", "top1", 0.52, 0.42, 0.62, 30),
     ("r2", "couch", "view-transfer", "joint", "top1", 0.48, 0.4, 0.56, 30),
     ("r2", "couch", "full-view", "joint", "iou", 0.99, 0.9, 1.0, 30),
     ("r1", "car", "partial-view", "joint", "top1", 0.41, 0.3, 0.5, 30),
     ("r1", "car", "partial-view", "chance", "top1", 1 / 3, 1 / 3, 1 / 3, 30),
     ("r2", "couch", "view-transfer", "chance", "top1", 0.9, 0.9, 0.9, 30)],
    columns=["run_id", "class", "condition", "model", "metric", "value", "ci_low", "ci_high", "n"])
RUNS = pd.DataFrame({"run_id": ["r1", "r2"], "snapshot": ["v1", "v1"], "config": ["{}", "{}"],
                     "code_version": ["x", "x"],
                     "started": [datetime(2026, 1, 1), datetime(2026, 2, 1)],
                     "wall_seconds": [10.0, 12.0]})


def test_accuracy_and_standard_error_by_hand():
    trials = pd.DataFrame({"class": ["car"] * 4 + ["couch"] * 5,
                           "correct": [True, True, True, False, True, False, False, True, False]})
    t = accuracy_by_class(trials).set_index("class")
    assert t.loc["car", ["n", "correct"]].tolist() == [4, 3]
    assert t.loc["car", "accuracy"] == 0.75
    assert t.loc["car", "se"] == pytest.approx(math.sqrt(0.75 * 0.25 / 4))
    assert t.loc["couch", "accuracy"] == pytest.approx(0.4)
    assert t.loc["couch", "se"] == pytest.approx(math.sqrt(0.4 * 0.6 / 5))
    assert accuracy_by_class(pd.DataFrame(columns=["class", "correct"])).empty
    with pytest.raises(ValueError, match="correct"):
        accuracy_by_class(pd.DataFrame({"class": ["car"]}))


def test_model_numbers_are_the_latest_runs_best_model_per_condition():
    best = model_top1(METRICS, RUNS).set_index(["class", "condition"])
    # couch's latest run is r2: its best full-view model is joint (0.55), not r1's 0.70
    assert best.loc[("couch", "full-view"), ["model", "run_id", "value"]].tolist() == \
        ["joint", "r2", 0.55]
    assert best.loc[("couch", "view-transfer"), "value"] == 0.48  # chance rows never "win"
    assert best.loc[("car", "partial-view"), "run_id"] == "r1"  # car has only r1
    assert 0.99 not in best["value"].tolist()  # IoU rows are not retrieval accuracy
    without_runs = model_top1(METRICS).set_index(["class", "condition"])
    assert without_runs.loc[("couch", "full-view"), "value"] == 0.70
    assert model_top1(None).empty and model_top1(METRICS.assign(metric="iou")).empty


def test_side_by_side_puts_model_columns_next_to_humans():
    human = accuracy_by_class(pd.DataFrame({"class": ["couch", "airplane"],
                                            "correct": [True, False]}))
    t = side_by_side(human, METRICS, RUNS).set_index("class")
    assert t.loc["couch", "full-view"] == 0.55 and t.loc["couch", "full-view model"] == "joint"
    assert pd.isna(t.loc["couch", "partial-view"]) and pd.isna(t.loc["airplane", "full-view"])


def test_people_are_compared_with_real_models_only():
    """Regression (issue 38): the CLI's table named the yardstick, which reads the candidates'
    true ratings and counts ties as wins, as the best model."""
    yard = pd.DataFrame([{"run_id": "r2", "class": "couch", "condition": "full-view",
                          "model": "yardstick:tfidf-lr+true-labels:ties-win", "metric": "top1",
                          "value": 0.9}])
    human = accuracy_by_class(pd.DataFrame({"class": ["couch"], "correct": [True]}))
    t = side_by_side(human, pd.concat([METRICS, yard], ignore_index=True), RUNS).set_index("class")
    assert t.loc["couch", "full-view"] == 0.55 and t.loc["couch", "full-view model"] == "joint"
    assert not is_model("yardstick:tfidf-lr+true-labels") and not is_model("chance")
    assert is_model("joint:wordmean:cosine")


def _trial(con, i, cls, correct):
    now = datetime(2026, 3, 1, 12, 0, i)
    con.execute("INSERT INTO human_trials VALUES (?, 'p1', 'v1', 'test', 0, ?, ?, "
                "['a', 'b', 'c'], 0, 'a', ?, ?, ?, ?, ?)",
                [f"trial-{i:024x}", cls, f"resp{i}", 0 if correct else 1,
                 "a" if correct else "b", correct, now, now])


def test_cli_prints_accuracy_per_class_next_to_the_model(store):
    proc = run_cli("evaluation", "human-baseline", "--store", str(store.root))
    assert proc.returncode == 0 and "no human-baseline trials yet" in proc.stdout
    with store.write() as con:
        for i, (cls, ok) in enumerate([("couch", True), ("couch", True), ("couch", False),
                                       ("car", False)]):
            _trial(con, i, cls, ok)
    for name, frame in (("metrics", METRICS), ("runs", RUNS)):
        folder = store.root / "tables" / "results" / name
        folder.mkdir(parents=True)
        frame.to_parquet(folder / "part-0.parquet", index=False)
    proc = run_cli("evaluation", "human-baseline", "--store", str(store.root), check=True)
    lines = {ln.split()[0]: ln for ln in proc.stdout.strip().splitlines()}
    assert "human accuracy ± s.e." in lines["class"] and "view-transfer" in lines["class"]
    se = math.sqrt(2 / 3 * 1 / 3 / 3)
    assert f"0.667 ± {se:.3f}" in lines["couch"]
    assert "0.550 (joint)" in lines["couch"] and "0.480 (joint)" in lines["couch"]
    assert "0.000 ± 0.000" in lines["car"] and "0.410 (joint)" in lines["car"]
    proc = run_cli("evaluation", "human-baseline", "--store", str(store.root), "--split", "dev")
    assert "no human-baseline trials yet" in proc.stdout  # the split filter applies
