"""One fingerprint for everything derived: (inputs, configuration, code) -> a short id.

Modelled on Hugging Face datasets' fingerprints: whatever a stage produces is named by a hash
of what it was made from (its parent's fingerprint, the exact configuration, the code), never
by a timestamp. Two runs with the same inputs find each other's results; two different runs
started in the same second cannot overwrite each other.
"""
from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from importlib import import_module
from pathlib import Path
from typing import Any

import numpy as np

LENGTH = 16  # hex digits: 64 bits, ample for the few thousand stages a store will hold


def fingerprint(*parts: Any) -> str:
    """SHA-256 of the parts' canonical JSON (sorted keys; tuples as lists), first 16 hex."""
    blob = json.dumps(parts, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:LENGTH]


@lru_cache(maxsize=None)
def source_digest(module: str) -> str:
    """Hash of a module's source, or of every source file of a package: its code version.

    Unlike `git describe`, it is the same on every machine for the same code, needs no git,
    and changes with an uncommitted edit — so a stage trained by edited code is never reused.
    """
    path = Path(import_module(module).__file__).resolve()
    if path.name != "__init__.py":
        return hashlib.sha256(path.read_bytes()).hexdigest()[:LENGTH]
    root = path.parent
    h = hashlib.sha256()
    for file in sorted(root.rglob("*.py")):
        h.update(str(file.relative_to(root)).encode() + b"\0" + file.read_bytes() + b"\0")
    return h.hexdigest()[:LENGTH]


def _imports(module: str, everywhere: bool) -> set[str]:
    """The modules ``module``'s source imports (absolute imports): at its top level, or
    ``everywhere`` (inside functions too). ``from pkg import name`` counts ``pkg.name`` when
    that is a module."""
    import ast
    from importlib.util import find_spec
    path = Path(import_module(module).__file__)
    tree = ast.parse(path.read_text(), str(path))
    nodes = ast.walk(tree) if everywhere else iter(tree.body)
    out: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            for a in node.names:
                name = f"{node.module}.{a.name}"
                try:
                    if find_spec(name) is not None:
                        out.add(name)
                except (ImportError, ValueError):  # a name in a module, not a submodule
                    pass
    return out


def _unit(module: str, root: str) -> str | None:
    """What is hashed for a module of ``root``: its whole subpackage (``training.object`` for
    ``training.object.hbeonet``), or the module itself when it sits directly in ``root``."""
    parts = module.split(".")
    if parts[0] != root or len(parts) == 1:
        return None
    return ".".join(parts[:2])


def code_fingerprint(functions: list, root: str = "training") -> dict:
    """The code a derived result depends on, derived rather than listed: the modules that
    define ``functions``, every ``root`` module they import (inside functions too), and what
    those import at their top level, recursively; each hashed as its whole subpackage (or as
    the module, directly under ``root``). A changed network size in ``training/config.py`` or
    an edit anywhere in ``training/object/`` makes a new fingerprint; editing an unrelated
    package (a report, the app) leaves the result reusable."""
    start = {f.__module__ for f in functions}
    todo = [(m, True) for m in sorted(start)]
    seen: set[str] = set()
    while todo:
        module, everywhere = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        todo += [(m, False) for m in _imports(module, everywhere)
                 if _unit(m, root) and m not in seen]
    units = sorted({u for m in seen if (u := _unit(m, root))})
    return {u: source_digest(u) for u in units}


def keyed_rng(seed: int, key: str) -> np.random.Generator:
    """A random generator that depends only on (seed, key): draws for one object or one
    description do not change when other objects or descriptions come or go."""
    digest = hashlib.sha256(f"{seed}\x1f{key}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def snapshot_identity(manifest: dict) -> dict:
    """What a snapshot's content is: its version and the hash of every file it holds."""
    return {"version": manifest["version"], "files": fingerprint(manifest["files"]),
            "blobs": manifest.get("blobs", {}).get("sha256_of_list")}
