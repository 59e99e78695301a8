"""Adaptive redundancy (annotation.redundancy) and its study, on known answers and a tiny store."""
from __future__ import annotations

import numpy as np
import pytest

from annotation.redundancy import StoppingRule, ratings_cube, stop_points
from conftest import run_cli

NAN = np.nan


def test_a_clear_object_stops_at_the_minimum_and_a_split_one_asks_everything():
    cube = np.array([
        [[5, 1], [5, 1], [5, 1], [5, 2], [5, 1]],        # clear on both: stops at 3
        [[3, 3], [3, 3], [3, 3], [3, 3], [3, 3]],        # a tie: never settled, all 5, label NaN
        [[5, 1], [1, 1], [5, 1], [1, 1], [NAN, NAN]],    # split on the first: all 4 it has
    ], dtype=float)
    asked, labels = stop_points(cube, StoppingRule(z=2.0, min_ratings=3, sd_floor=0.5))
    assert asked.tolist() == [3, 5, 4]
    assert labels[0].tolist() == [1.0, 0.0]
    assert np.isnan(labels[1]).all()
    # the split object's first attribute averages exactly 3 over its 4 responses: a tie, NaN
    assert np.isnan(labels[2, 0]) and labels[2, 1] == 0.0


def test_the_standard_error_rule_by_hand():
    # ratings 4, 4, 4: mean 4, sd 0 → floor 0.5, se = 0.5/√3 = 0.289; 1/0.289 = 3.46 standard errors
    cube = np.array([[[4], [4], [4], [4]]], dtype=float)
    assert stop_points(cube, StoppingRule(z=3.4, min_ratings=3, sd_floor=0.5))[0].tolist() == [3]
    assert stop_points(cube, StoppingRule(z=3.5, min_ratings=3, sd_floor=0.5))[0].tolist() == [4]
    assert stop_points(cube, StoppingRule(z=0.0, min_ratings=1, sd_floor=0.5))[0].tolist() == [1]


def test_ratings_cube_places_responses_in_their_order():
    cube = ratings_cube(np.array([0, 0, 1]), np.array([1, 0, 0]), np.array([0, 0, 1]),
                        np.array([5.0, 2.0, 3.0]), 2, 2)
    assert cube.shape == (2, 2, 2)
    assert cube[0, 0, 0] == 2 and cube[0, 1, 0] == 5 and cube[1, 0, 1] == 3
    assert np.isnan(cube[1, 1]).all()


@pytest.mark.parametrize("kw, match", [({"z": -1}, "z must"), ({"min_ratings": 0}, "min_ratings"),
                                       ({"sd_floor": float("nan")}, "sd_floor")])
def test_bad_rules_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        StoppingRule(**kw)


def test_study_saves_ratings_and_reports_agreement_on_the_tiny_demo(tiny_demo, tmp_path):
    store, _ = tiny_demo
    proc = run_cli("evaluation", "study", "adaptive-redundancy", "--snapshot", "demo-v1",
                   "--seeds", "0,1", "--out", str(tmp_path / "out"), store=store, check=True)
    rows = {line.split("|")[1].strip(): line for line in proc.stdout.splitlines()
            if line.startswith("| ") and "%" in line}
    assert set(rows) == {"airplane", "car", "couch", "all"}, proc.stdout
    saved = float(rows["all"].split("|")[4].split("±")[0])
    assert 0 < saved < 100
    assert (tmp_path / "out" / "grid.csv").exists()


def test_study_refuses_one_seed_and_a_bad_agreement(tiny_demo, tmp_path):
    store, _ = tiny_demo
    for args, msg in ((["--seeds", "0"], "2 to 50 seeds"), (["--agreement", "1.5"], "within 0.5..1")):
        proc = run_cli("evaluation", "study", "adaptive-redundancy", "--snapshot", "demo-v1",
                       *args, "--out", str(tmp_path), store=store)
        assert proc.returncode == 1 and msg in proc.stderr, proc.stderr
