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


def code_fingerprint(functions: list, modules: list[str]) -> dict:
    """The code a derived result depends on: the source of the functions that build it and of
    the modules they call into (Hugging Face datasets hashes its transforms the same way).
    Editing anything else — a report, a log line — leaves the result reusable."""
    import inspect
    return {"functions": {f.__qualname__: hashlib.sha256(inspect.getsource(f).encode())
                          .hexdigest()[:LENGTH] for f in functions},
            "modules": {m: source_digest(m) for m in modules}}


def keyed_rng(seed: int, key: str) -> np.random.Generator:
    """A random generator that depends only on (seed, key): draws for one object or one
    description do not change when other objects or descriptions come or go."""
    digest = hashlib.sha256(f"{seed}\x1f{key}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def snapshot_identity(manifest: dict) -> dict:
    """What a snapshot's content is: its version and the hash of every file it holds."""
    return {"version": manifest["version"], "files": fingerprint(manifest["files"]),
            "blobs": manifest.get("blobs", {}).get("sha256_of_list")}
