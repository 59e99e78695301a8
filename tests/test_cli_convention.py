"""One command-line convention for every entry point (issue 28 point 6; issue 26 point 9;
issue 37 point 16).

One rule for exit codes (``dataset.core.errors``): a request refused before any work, so with
nothing written, exits 2 (a usage error included); an error met after the work started exits 1.
Every command prints `error: …` for the errors a user causes, never a traceback.
"""
from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import REPO, run_cli
from dataset.core.cli import run_command
from dataset.core.errors import EXIT_ERROR, EXIT_INTERRUPTED, EXIT_REFUSED, GroundingError, Refused


@pytest.mark.parametrize("module,args", [
    ("dataset", ["snapshot", "frobnicate"]),
    ("dataset", ["no-such-command"]),
    ("dataset", ["render", "--views", "many"]),
    ("annotation", ["agreement", "--bogus"]),
    ("evaluation", ["query"]),
    ("evaluation", ["study"]),
    ("evaluation", ["study", "ceiling", "--bogus"]),          # a study's own usage error
    ("training.run", ["--joint.max-epochs", "many"]),
    ("training.run", []),                      # --snapshot is required
])
def test_37_16_usage_errors_are_refusals_exit_2(module, args, store):
    """Regression: a usage error exited 1 although nothing had been done (issue 37.16)."""
    proc = run_cli(module, *args, store=store)
    assert proc.returncode == EXIT_REFUSED, (proc.returncode, proc.stderr)
    assert "error:" in proc.stderr and "Traceback" not in proc.stderr
    assert not store.root.exists()                                # nothing written


@pytest.mark.parametrize("module,args,message", [
    # dataset: snapshot names
    ("dataset", ["snapshot", "create", "../x"], "invalid snapshot version '../x'"),
    ("dataset", ["snapshot", "create", "store"], "reserved"),
    ("dataset", ["snapshot", "show", "nope"], "snapshot 'nope' not found"),
    ("dataset", ["snapshot", "diff", "a", "b"], "snapshot 'a' not found"),
    ("dataset", ["snapshot", "create", "v9", "--parent", "v0"], "snapshot 'v0' not found"),
    # training.run: settings and the snapshot named
    ("training.run", ["--snapshot", "demo-v1", "--joint.variants", "bert:cosine"],
     "joint variant 'bert:cosine'"),
    ("training.run", ["--snapshot", "demo-v1", "--joint.hidden", "10000000000"],
     "joint.hidden must be an integer >= 1 and <= 16,384"),
    ("training.run", ["--config", "/no/such.toml"], "--config: no such file"),
    ("training.run", ["--snapshot", "v404"], "snapshot 'v404' not found"),
    # evaluation: arguments, runs, studies
    ("evaluation", ["run", "--run", ""], "--run (a run id"),
    ("evaluation", ["run", "--run", "nope"], "no trained runs"),
    ("evaluation", ["report", "--run", "nope"], "no evaluated runs"),
    ("evaluation", ["human-baseline", "--split", "nope"], "invalid choice: 'nope'"),
    ("evaluation", ["study", "worker-model", "--seeds", "0"], "at least 2 different seeds"),
    ("evaluation", ["study", "transfer-inputs", "--run", "nope", "--class", "car"],
     "no trained runs"),
    ("evaluation", ["study", "dev-sweep", "--class", "car", "--field", "dropout", "--values",
                    ","], "--values"),
])
def test_37_16_refusals_before_any_work_exit_2_and_write_nothing(module, args, message, store):
    """Regression (issue 37.16): snapshot names, settings and study usage errors exited 1."""
    proc = run_cli(module, *args, store=store)
    assert proc.returncode == EXIT_REFUSED, (proc.returncode, proc.stderr)
    assert message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not store.root.exists() or not any(store.root.rglob("*.parquet"))


def test_37_16_the_refusals_left_at_1_now_exit_2(tiny_demo, tmp_path):
    """Regression: an unknown class for `agreement`, a FIFO for `import-amt`, a short or taken
    curator password and a run without the class for `query` exited 1 (refused before work)."""
    import os
    import shutil

    import numpy as np

    from dataset.core.store import Store
    store = Store(tmp_path / "store")
    shutil.copytree(tiny_demo[0].root, store.root)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    npy = tmp_path / "d.npy"
    depth = np.zeros((32, 32), np.float32)
    depth[8:24, 8:24] = 1.0
    np.save(npy, depth)
    cases = [(("annotation", "agreement", "--class", "boat"), None, "unknown class 'boat'"),
             (("dataset", "import-amt", str(fifo)), None, "is a FIFO (named pipe), not a folder"),
             (("dataset", "curator", "add", "bob", "--password-stdin"), "short\n",
              "at least 8 characters"),
             (("evaluation", "query", "--run", "latest", "--class", "car", "--text", "a car",
               str(npy)), None, "no trained runs")]
    for (module, *args), stdin, message in cases:
        env = {**os.environ, "GBEO_STORE": str(store.root)}
        proc = subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=env,
                              input=stdin or "", capture_output=True, text=True, timeout=120)
        assert proc.returncode == EXIT_REFUSED, (args, proc.returncode, proc.stderr)
        assert message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    listed = subprocess.run([sys.executable, "-m", "dataset", "curator", "list"], cwd=REPO,
                            env={**os.environ, "GBEO_STORE": str(store.root)},
                            capture_output=True, text=True, timeout=120)
    assert "bob" not in listed.stdout                              # nothing stored


def test_37_16_an_error_after_the_work_started_still_exits_1(store):
    """The other half of the rule: a failure met while working is an error, not a refusal."""
    def failing(argv):
        raise GroundingError("the third blob is corrupt")
    assert run_command(failing, [], "dataset") == EXIT_ERROR


def test_37_16_readme_and_errors_state_the_same_rule():
    from conftest import REPO
    from dataset.core import errors
    readme = (REPO / "README.md").read_text()
    sentence = readme[readme.index("Exit codes are"):].split("\n\n")[0]
    assert "2 refused before any work, with nothing written" in " ".join(sentence.split())
    assert "1 an error after the work\nstarted" in sentence or "1 an error after the work started" \
        in " ".join(sentence.split())
    assert "refused before any work" in errors.__doc__ and errors.EXIT_REFUSED == 2


def test_run_command_maps_user_errors_to_their_exit_codes(capsys):
    def refuse(argv):
        raise Refused("would write \x1b[31m")

    def fail(argv):
        raise GroundingError("bad input")

    def missing(argv):
        raise KeyError("no stage 'hbeonet'")

    assert run_command(refuse, [], "dataset") == EXIT_REFUSED
    assert "would write \\x1b[31m" in capsys.readouterr().err   # shown, not run
    assert run_command(fail, [], "dataset") == EXIT_ERROR
    assert run_command(missing, [], "dataset") == EXIT_ERROR
    assert capsys.readouterr().err.splitlines()[-1] == "error: no stage 'hbeonet'"


def test_run_command_reports_ctrl_c_with_the_line_to_resume(capsys):
    def interrupted(argv):
        raise KeyboardInterrupt

    assert run_command(interrupted, ["render", "--views", "4"], "dataset") == EXIT_INTERRUPTED
    err = capsys.readouterr().err
    assert "interrupted (Ctrl-C)" in err and "python -m dataset render --views 4" in err


def test_a_bug_keeps_its_traceback():
    def bug(argv):
        raise ZeroDivisionError

    with pytest.raises(ZeroDivisionError):
        run_command(bug, [], "dataset")


@pytest.mark.parametrize("name,message", [
    ("nobody", "error: 'nobody' is not a curator (see `python -m dataset curator list`)"),
    ("bad name!", "error: curator name"),
])
def test_curator_unlock_of_no_curator_or_a_bad_name_is_a_refusal_exit_2(name, message, app_store):
    """Regression: `curator unlock nobody` and `curator unlock 'bad name!'` exited 1 (and the
    first printed its message as a KeyError's repr, in double quotes), although nothing had
    been done; `curator add` refused its bad names with 2 already."""
    proc = run_cli("dataset", "curator", "unlock", name, store=app_store)
    assert proc.returncode == EXIT_REFUSED, (proc.returncode, proc.stderr)
    assert message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert '"' not in proc.stderr, proc.stderr
