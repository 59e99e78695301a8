"""Maintained studies: research diagnostics beyond the evaluation's tables, each a module here
with ``main(argv)``, run as ``python -m evaluation study NAME ...`` (NAME is the module name
with '-' for '_': ``ceiling``, ``transfer-inputs``, ``dev-sweep``, ``hbeonet-attributes``, ...).

The run-based ones (``common``) read a run through ``training.runs`` and score with the
evaluation's own functions, so they cannot drift from it.
"""
from __future__ import annotations

import pkgutil
from pathlib import Path

HELPERS = {"common"}   # shared code, not a study


def names() -> list[str]:
    """Every study's command name, from the modules in this package."""
    return sorted(m.name.replace("_", "-") for m in pkgutil.iter_modules([str(Path(__file__).parent)])
                  if m.name not in HELPERS and not m.name.startswith("_"))
