"""Which snapshot versions a store holds: names, manifests, listing. Light on purpose.

Listing versions is needed by commands that never load a snapshot's data (the SQL console,
`snapshot list`), so this module imports only the standard library; `dataset.snapshot` creates,
verifies and loads versions on top of it.
"""
from __future__ import annotations

import json
import re

from dataset.store import Store

VERSION_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
MANIFEST = "manifest.json"


class SnapshotError(RuntimeError):
    pass


def check_version_name(version: str) -> None:
    if not VERSION_RE.match(version):
        raise SnapshotError(f"invalid snapshot version {version!r}: use letters, digits, '.', '_' "
                            f"or '-', starting with a letter or digit (e.g. v3, demo-v1)")


def list_versions(store: Store) -> list[dict]:
    """Published versions (folders with a manifest), oldest first."""
    if not store.snapshots_dir.exists():
        return []
    out = []
    for d in store.snapshots_dir.iterdir():
        if d.name.startswith(".") or not (d / MANIFEST).exists():
            continue
        m = json.loads((d / MANIFEST).read_text())
        out.append(m)
    return sorted(out, key=lambda m: (m["created_at"], m["version"]))
