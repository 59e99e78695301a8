"""bench/harness.py (the speed benchmarks' shared harness) and one benchmark's quick mode.

`.ci/run` runs every bench/bench_*.py with --quick; this checks what the harness promises
(the ratio, the goal, the results file) and that a quick run writes it."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO

sys.path.insert(0, str(REPO / "bench"))
from harness import Bench, timed  # noqa: E402


def test_compare_records_the_ratio_against_a_baseline_of_the_same_run(tmp_path, capsys):
    bench = Bench("bench_x", "A test benchmark.\n\nmore")
    bench.parse(["--out", str(tmp_path / "x.json")])
    assert bench.compare("ours", 2.0, 8.0, "theirs", goal=0.5) == 0.25
    assert bench.compare("speed-up", 3.0, 1.0, "ours", goal=20, lower_is_better=False) == 3.0
    out = capsys.readouterr().out
    assert "ratio ours / theirs: 0.25 (goal <= 0.5)" in out
    assert "ratio speed-up / ours: 3.00 (goal >= 20, NOT MET)" in out
    bench.note(objects=7)
    with pytest.raises(SystemExit) as stop:   # a full run that misses a goal fails
        bench.finish()
    assert stop.value.code == 1 and "goal NOT MET: speed-up" in capsys.readouterr().err
    body = json.loads((tmp_path / "x.json").read_text())
    assert body["benchmark"] == "bench_x" and body["quick"] is False
    assert [(c["ratio"], c["goal_met"]) for c in body["comparisons"]] == [(0.25, True), (3.0, False)]
    assert body["notes"] == {"objects": 7}


def test_a_full_run_whose_goals_hold_exits_normally_and_a_quick_one_never_fails(tmp_path):
    full = Bench("bench_x", "A test benchmark.")
    full.parse(["--out", str(tmp_path / "full.json")])
    full.compare("ours", 1.0, 2.0, "theirs", goal=0.6)
    assert full.finish() == tmp_path / "full.json"
    quick = Bench("bench_x", "A test benchmark.")
    quick.parse(["--quick", "--out", str(tmp_path / "quick.json")])
    quick.compare("ours", 9.0, 1.0, "theirs", goal=0.6)   # missed, but quick figures are no verdict
    assert quick.finish() == tmp_path / "quick.json"


def test_a_baseline_that_measured_nothing_is_an_error(tmp_path):
    bench = Bench("bench_x", "A test benchmark.")
    bench.parse(["--out", str(tmp_path / "x.json")])
    with pytest.raises(ValueError, match="baseline 0"):
        bench.compare("ours", 1.0, 0.0, "theirs")
    with pytest.raises(RuntimeError, match="measured nothing"):
        bench.finish()
    assert not (tmp_path / "x.json").exists()


def test_timed_warms_up_then_times_each_call():
    calls = []
    seconds = timed(lambda: calls.append(1), repeats=3, warmup=2)
    assert len(calls) == 5 and len(seconds) == 3 and all(s >= 0 for s in seconds)


def test_a_quick_benchmark_runs_and_writes_its_results(tmp_path):
    """bench_hbeonet was broken for 88 commits (an import from training.run that moved); its
    quick mode now runs in CI and writes its comparisons."""
    out = tmp_path / "hb.json"
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "bench_hbeonet.py"), "--quick",
                           "--out", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    body = json.loads(out.read_text())
    assert body["quick"] is True and body["argv"][0] == "--quick"
    names = [c["name"] for c in body["comparisons"]]
    assert names == ["HBEONet single query", "HBEONet per image in a batch"]
    assert all(c["ratio"] > 0 and c["baseline_name"] == "NN lookup" for c in body["comparisons"])


def test_ci_runs_every_benchmark_in_quick_mode():
    """Each bench_*.py takes --quick (so `.ci/run`'s loop reaches them all) and .ci/run loops."""
    ci = (REPO / ".ci" / "run").read_text()
    assert 'for b in bench/bench_*.py' in ci and "--quick" in ci
    for path in sorted((REPO / "bench").glob("bench_*.py")):
        text = path.read_text()
        assert "Bench(" in text and "bench.finish()" in text, path.name
