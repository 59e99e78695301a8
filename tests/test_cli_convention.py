"""One command-line convention for every entry point (issue 28 point 6; issue 26 point 9).

Exit 2 means "refused, nothing written" in this project, so a usage error must not exit 2 as
argparse does by default; every command prints `error: …` for the errors a user causes.
"""
from __future__ import annotations

import pytest

from conftest import run_cli
from dataset.core.cli import run_command
from dataset.core.errors import EXIT_ERROR, EXIT_INTERRUPTED, EXIT_REFUSED, GroundingError, Refused


@pytest.mark.parametrize("module,args", [
    ("dataset", ["snapshot", "frobnicate"]),
    ("dataset", ["no-such-command"]),
    ("dataset", ["render", "--views", "many"]),
    ("annotation", ["agreement", "--bogus"]),
    ("evaluation", ["query"]),
    ("evaluation", ["study"]),
    ("training.run", ["--joint.max-epochs", "many"]),
    ("training.run", []),                      # --snapshot is required
])
def test_26_9_argparse_errors_exit_1_not_the_refused_code(module, args, store):
    proc = run_cli(module, *args, store=store)
    assert proc.returncode == EXIT_ERROR, (proc.returncode, proc.stderr)
    assert "error:" in proc.stderr and "Traceback" not in proc.stderr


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
