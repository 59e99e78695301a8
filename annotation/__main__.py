"""`python -m annotation agreement …`: kept for scripts that call it; it runs
`python -m dataset agreement …`.

`annotation` is pure statistics (frames in, frames out) and never opens the store, so the
command that reads ratings from the store and writes the statistics back lives with the store's
other commands. This module starts that command in a child process with the same arguments and
returns its exit code.
"""
from __future__ import annotations

import subprocess
import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return subprocess.call([sys.executable, "-m", "dataset", *argv])
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
