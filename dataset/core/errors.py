"""The exit codes of every command, and the base of every error a user is meant to read.

One table for `python -m dataset`, `python -m annotation`, `python -m training.run` and
`python -m evaluation`: scripts and CI branch on these numbers, so they mean the same everywhere.
"""
from __future__ import annotations

EXIT_OK = 0
EXIT_ERROR = 1        # an error: bad arguments, missing or bad input, a job item failed
EXIT_REFUSED = 2      # refused and nothing written: --strict, SQL that would write
EXIT_PARTIAL = 3      # imported, but some rows or files were refused (the report lists them)
EXIT_INTERRUPTED = 130  # Ctrl-C: finished work is kept, rerunning the command resumes

EXIT_CODES = {EXIT_OK: "done", EXIT_ERROR: "error", EXIT_REFUSED: "refused, nothing written",
              EXIT_PARTIAL: "done, but some inputs were refused", EXIT_INTERRUPTED: "interrupted"}


class GroundingError(Exception):
    """An expected failure with a message for the person at the terminal (no traceback).

    Commands print `error: <message>` and exit with `exit_code`; anything else that escapes a
    command is a bug and keeps its traceback.
    """

    exit_code = EXIT_ERROR


class Refused(GroundingError):
    """The request was refused before anything was written."""

    exit_code = EXIT_REFUSED
