"""`python -m evaluation` arguments checked when parsed (issue 37 points 15 and 18).

Each was accepted, or refused only after the work: `run --run ''` re-scored the latest run,
`human-baseline --snapshot ../x` and `--split nope` exited 0, `report --experiments /dev/zero`
was taken, `study dev-sweep --values ''` printed "(no rows)", `study ceiling --seeds -1` was
refused after 24.6 s and `--seeds x` said "invalid literal for int()", `study worker-model
--seeds 99999999999` printed "± nan", and `query --cx -inf` failed in argparse while
`--cx=-inf` worked. Now each is refused (exit 2) with the option and what it takes, before any
run is loaded.
"""
from __future__ import annotations

import time

import pytest

from conftest import REPO, run_cli
from dataset.core.errors import EXIT_REFUSED


@pytest.mark.parametrize("args,message", [
    (["run", "--run", ""], "argument --run: --run (a run id, a unique prefix of one, or latest) "
                           "must not be empty"),
    (["run", "--run", " "], "must not be empty"),
    (["report", "--run", ""], "must not be empty"),
    (["human-baseline", "--snapshot", "../x"], "argument --snapshot: invalid snapshot version "
                                                "'../x'"),
    (["human-baseline", "--split", "nope"], "argument --split: invalid choice: 'nope'"),
    (["report", "--docs", "out", "--experiments", "/dev/zero"],
     "argument --experiments: '/dev/zero' is a character device, not a folder"),
    (["study", "dev-sweep", "--class", "car", "--field", "dropout", "--values", ""],
     "--values: give 1 to 50 comma-separated values of joint.dropout, got ''"),
    (["study", "dev-sweep", "--class", "car", "--field", "dropout", "--values", "0.1,2"],
     "joint.dropout must be a number >= 0 and < 1, got 2.0"),
    (["study", "dev-sweep", "--class", "car", "--field", "nope", "--values", "1"],
     "--field: the joint section has no field 'nope'"),
    (["study", "ceiling", "--class", "car", "--seeds", "-1"],
     "--seeds: -1 is out of range; a seed is an integer 0..4,294,967,295"),
    (["study", "ceiling", "--class", "car", "--seeds", "x"],
     "--seeds must be comma-separated integers 0..4,294,967,295, got 'x'"),
    (["study", "worker-model", "--seeds", "99999999999", "1"],
     "argument --seeds: 99,999,999,999 is out of range: an integer 0..4,294,967,295"),
    (["study", "worker-model", "--seeds", "7"],
     "give at least 2 different seeds; the table's ± is the sample standard deviation"),
    (["study", "label-source", "--class", "car", "--seeds", "1,99999999999"],
     "--seeds: 99,999,999,999 is out of range"),
])
def test_37_15_arguments_are_refused_when_parsed(args, message, store, tmp_path):
    t = time.perf_counter()
    proc = run_cli("evaluation", *args, store=store)
    assert proc.returncode == EXIT_REFUSED, (proc.returncode, proc.stderr)
    assert message in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and "invalid literal" not in proc.stderr
    assert time.perf_counter() - t < 30              # refused on parsing, not after the work
    assert not store.root.exists()                   # no store opened, nothing written


@pytest.mark.parametrize("value", ["-inf", "-Infinity", "-nan"])
def test_37_18_a_negative_non_finite_number_is_a_value_then_refused(value, store, tmp_path):
    """`--cx -inf` gave argparse's "expected one argument"; it now reaches the finite check."""
    proc = run_cli("evaluation", "query", "--class", "car", "--text", "x",
                   str(tmp_path / "a.npy"), "--cx", value, store=store)
    assert proc.returncode == EXIT_REFUSED, proc.stderr
    assert "--cx: must be a finite number (pixels)" in proc.stderr, proc.stderr


def test_37_18_negative_numbers_with_an_exponent_parse_as_values(store, tmp_path):
    from evaluation.__main__ import build_parser
    args = build_parser().parse_args(["query", "--class", "car", "--text", "x", "a.npy",
                                      "--cx", "-1e3", "--cy", "-2.5E+2", "--fx", "500"])
    assert (args.cx, args.cy) == (-1000.0, -250.0) and args.images == ["a.npy"]
    proc = run_cli("evaluation", "query", "--class", "car", "--text", "x",
                   str(tmp_path / "a.npy"), "--cx", "-1e3", store=store)
    assert "expected one argument" not in proc.stderr, proc.stderr   # on to the file: missing
    assert "a.npy" in proc.stderr


def test_37_15_the_experiments_default_is_not_checked_outside_the_checkout(store, tmp_path):
    """argparse runs a string default through ``type=``: with the folder check on the default
    'experiments', every `report` run outside the checkout would have been refused."""
    import os
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-m", "evaluation", "--store", str(store.root),
                           "report"], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert "--experiments" not in proc.stderr and "no evaluated runs" in proc.stderr, proc.stderr
