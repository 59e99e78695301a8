"""How long and how much memory one SQL console query may use, and the errors that say so.

The limits are enforced by `dataset.snapshot.sandbox` (the query runs in a child process with
an OS memory cap and is killed at its deadline) and, inside that child, by DuckDB's own
`memory_limit`. This module only holds the values, where they come from (the command line's
flags, environment variables, presets) and the messages, so that the parent process, the child
and the tests all say the same thing. Standard library only.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass

from dataset.core.errors import GroundingError, Refused


class QueryLimitError(GroundingError):
    """A console query ran past its time or memory limit and was stopped (nothing changed)."""


class LimitRefused(Refused, ValueError):
    """A time or memory limit out of its range: refused before any query runs (exit 2).

    A ValueError too, so that callers that catch bad settings as such keep doing so."""


#: The longest a query may be given: a day. Past it the deadline overflowed `select`'s timeout
#: (1e10 s: an OverflowError traceback, in the app a traceback on the page).
MAX_SECONDS = 86400.0
#: The least memory a query may be given (`0KB` was accepted).
MIN_MEMORY_BYTES = 1_000_000


def physical_memory() -> int:
    """This machine's physical memory in bytes: the most a query's limit may be (past it the
    OS cap overflowed setrlimit, and no query could use it anyway)."""
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


MEMORY_RE = re.compile(r"^\s*([0-9]+(?:\.[0-9]+)?)\s*(KB|MB|GB|TB|KiB|MiB|GiB|TiB)\s*$", re.I)


def size_bytes(text: str) -> int:
    """A size that `MEMORY_RE` matches, in bytes, as DuckDB reads it (KB = 1000, KiB = 1024)."""
    m = MEMORY_RE.match(text)
    unit = m.group(2).upper()
    base = 1024 if "I" in unit else 1000
    size = float(m.group(1)) * base ** ("KMGT".index(unit[0]) + 1)
    return int(min(size, 2.0 ** 63))  # 400 nines are inf as a float, and past every bound


@dataclass(frozen=True)
class Limits:
    """How long and how much memory one console query may use, and how the user changes them.

    `seconds` counts from the start of the query's process to its last row: at the deadline the
    process is killed, whatever it is doing (DuckDB's own interrupt does not reach inside one
    expression's evaluation, so a timer alone does not hold). `memory` is both DuckDB's
    `memory_limit` (no spilling), which stops what DuckDB tracks with a clean error, and the
    OS cap on the process's address space beyond what the idle session had mapped
    (RLIMIT_AS), which stops what it does not track (one huge list or string).
    """
    seconds: float = 300.0
    memory: str = "4GB"
    seconds_hint: str = "--timeout SECONDS or $GBEO_SQL_TIMEOUT"
    memory_hint: str = "--memory-limit SIZE or $GBEO_SQL_MEMORY"

    def __post_init__(self) -> None:
        if not isinstance(self.seconds, (int, float)) or isinstance(self.seconds, bool) \
                or not math.isfinite(self.seconds) or not 0 < self.seconds <= MAX_SECONDS:
            raise LimitRefused(f"SQL time limit ({self.seconds_hint}) must be a number of "
                               f"seconds > 0 and <= {MAX_SECONDS:,.0f}, got {self.seconds!r}")
        most = physical_memory()
        if not isinstance(self.memory, str) or not MEMORY_RE.match(self.memory) \
                or not MIN_MEMORY_BYTES <= self.memory_bytes <= most:
            raise LimitRefused(f"SQL memory limit ({self.memory_hint}) must be a size such as "
                               f"512MB or 4GB, >= 1MB and <= this machine's memory "
                               f"({most // 2**20:,}MiB), got {self.memory!r}")

    @property
    def memory_bytes(self) -> int:
        """`memory` in bytes, as DuckDB reads it (KB = 1000, KiB = 1024)."""
        return size_bytes(self.memory)

    def as_dict(self) -> dict:
        """The fields, for a child process started afresh (JSON)."""
        return {"seconds": self.seconds, "memory": self.memory,
                "seconds_hint": self.seconds_hint, "memory_hint": self.memory_hint}

    # -- the messages, one wording wherever the limit was hit ----------------------------------
    def time_exceeded(self) -> QueryLimitError:
        return QueryLimitError(f"query stopped after {self.seconds:g} s (limit "
                               f"{self.seconds_hint}); nothing was changed")

    def memory_exceeded(self) -> QueryLimitError:
        return QueryLimitError(f"query stopped: it needs more than {self.memory.strip()} of "
                               f"memory (limit {self.memory_hint}); nothing was changed")

    def result_exceeded(self) -> QueryLimitError:
        return QueryLimitError(f"query stopped: its result needs more than {self.memory.strip()} "
                               f"of memory (limit {self.memory_hint}); add a LIMIT or an "
                               f"aggregate")


# name: (time env var, default seconds, memory env var, default memory, how to change them)
LIMIT_PRESETS = {
    "cli": ("GBEO_SQL_TIMEOUT", 300.0, "GBEO_SQL_MEMORY", "4GB",
            "--timeout SECONDS or $GBEO_SQL_TIMEOUT", "--memory-limit SIZE or $GBEO_SQL_MEMORY"),
    "app": ("GBEO_APP_SQL_TIMEOUT", 10.0, "GBEO_APP_SQL_MEMORY", "1GB",
            "$GBEO_APP_SQL_TIMEOUT where the app runs", "$GBEO_APP_SQL_MEMORY where the app runs"),
}


def limits(preset: str = "cli", seconds: float | None = None, memory: str | None = None) -> Limits:
    """The console limits of `preset` (cli: 300 s, 4GB; app: 10 s, 1GB), overridden by its
    environment variables and then by the explicit arguments (the CLI's flags)."""
    t_env, t_default, m_env, m_default, t_hint, m_hint = LIMIT_PRESETS[preset]
    if seconds is None:
        raw = os.environ.get(t_env, "").strip()
        try:
            seconds = float(raw) if raw else t_default
        except ValueError:
            raise LimitRefused(f"SQL time limit ({t_hint}) must be a number of seconds > 0 and "
                               f"<= {MAX_SECONDS:,.0f}, got {raw!r}") from None
    if memory is None:
        memory = os.environ.get(m_env, "").strip()
        if not memory:  # the default, or all of a smaller machine's memory
            memory = m_default if size_bytes(m_default) <= physical_memory() \
                else f"{physical_memory() // 2**20}MiB"
    return Limits(float(seconds), memory, t_hint, m_hint)
