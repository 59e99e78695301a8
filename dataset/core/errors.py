"""The exit codes of every command, and the base of every error a user is meant to read.

One table for `python -m dataset`, `python -m annotation`, `python -m training.run` and
`python -m evaluation`: scripts and CI branch on these numbers, so they mean the same everywhere.

One rule decides between 1 and 2. A request that is refused before any work starts, so nothing
was written, exits 2: a usage error, an argument or setting out of its range, a name or a file
named on the command line that fails its checks, something it names that does not exist, a
write the SQL console refuses, `--strict`. An error met after the work started (bad data found
while reading it, a job item that failed, a store that cannot be written) exits 1, and says
what was kept. A script can so retry on 1 and must fix its command line on 2.
"""
from __future__ import annotations

EXIT_OK = 0
EXIT_ERROR = 1        # an error after the work started: bad input found, a job item failed
EXIT_REFUSED = 2      # refused before any work, nothing written: arguments, settings, names
EXIT_PARTIAL = 3      # imported, but some rows or files were refused (the report lists them)
EXIT_INTERRUPTED = 130  # Ctrl-C: finished work is kept, rerunning the command resumes
EXIT_TERMINATED = 143   # SIGTERM (kill, timeout, a scheduler), handled as Ctrl-C is
# An interrupted command exits 128 + the signal's number, as a shell reports a process the
# signal ended: 130 (SIGINT) or 143 (SIGTERM). Either way what was finished is kept and
# rerunning the same command resumes; a script tells "stopped" from "failed" by it.

EXIT_CODES = {EXIT_OK: "done", EXIT_ERROR: "error", EXIT_REFUSED: "refused, nothing written",
              EXIT_PARTIAL: "done, but some inputs were refused", EXIT_INTERRUPTED: "interrupted",
              EXIT_TERMINATED: "terminated (SIGTERM), handled as an interruption"}


class GroundingError(Exception):
    """An expected failure with a message for the person at the terminal (no traceback).

    Commands print `error: <message>` and exit with `exit_code`; anything else that escapes a
    command is a bug and keeps its traceback.
    """

    exit_code = EXIT_ERROR


class Refused(GroundingError):
    """The request was refused before any work started, so nothing was written (exit 2)."""

    exit_code = EXIT_REFUSED
