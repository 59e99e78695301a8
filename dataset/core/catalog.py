"""Which snapshot versions a store holds: names, manifests, listing. Light on purpose.

Listing versions is needed by commands that never load a snapshot's data (the SQL console,
`snapshot list`), so this module imports only the standard library; `dataset.snapshot` creates,
verifies and loads versions on top of it.

One broken version (a manifest cut short, edited by hand, or pointing outside its folder) must
not take the others down: `scan_versions` returns it apart, by name and path, and every command
goes on with the rest.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

from dataset.core.store import MANIFEST, Store
from dataset.core.errors import GroundingError

VERSION_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
# Catalog names of the SQL console (`store`, DuckDB's own, the result tables' `results`): a
# snapshot of that name would shadow them. DuckDB compares names case-insensitively.
RESERVED_NAMES = frozenset({"store", "memory", "main", "temp", "system", "results",
                            "information_schema", "pg_catalog"})
_FILE_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*\.parquet$")


class SnapshotError(GroundingError, RuntimeError):
    pass


@dataclass(frozen=True)
class BrokenVersion:
    version: str
    path: Path
    reason: str

    def __str__(self) -> str:
        return f"snapshot {self.version!r} is broken and was skipped: {self.path}: {self.reason}"


def check_version_name(version: str) -> None:
    if not VERSION_RE.match(version):
        raise SnapshotError(f"invalid snapshot version {version!r}: use letters, digits, '.', '_' "
                            f"or '-', starting with a letter or digit (e.g. v3, demo-v1)")


def check_new_version_name(version: str, existing: set[str] | list[str]) -> None:
    """A name for a new version: valid, not reserved, and not an existing one in another case."""
    check_version_name(version)
    if version.lower() in RESERVED_NAMES:
        raise SnapshotError(f"snapshot version {version!r} is reserved: SQL needs the names "
                            f"{sorted(RESERVED_NAMES)} for itself; choose another name")
    clash = sorted(v for v in existing if v.lower() == version.lower() and v != version)
    if clash:
        raise SnapshotError(f"snapshot version {version!r} differs from the existing {clash[0]!r} "
                            f"only in case, and SQL names are case-insensitive; choose another name")


def read_manifest(folder: Path) -> dict:
    """The manifest of one version folder, checked enough to list, query and load it."""
    m, problem = _read(folder)
    if problem:
        raise SnapshotError(f"{folder / MANIFEST}: {problem}")
    return m


def _read(folder: Path) -> tuple[dict | None, str | None]:
    try:
        m = json.loads((folder / MANIFEST).read_text())
    except FileNotFoundError:
        return None, "missing"
    except (OSError, UnicodeDecodeError) as exc:
        return None, f"cannot be read ({exc})"
    except json.JSONDecodeError as exc:
        return None, f"not valid JSON ({exc})"
    problem = _manifest_problem(m, folder.name)
    return (None, problem) if problem else (m, None)


def _manifest_problem(m, name: str) -> str | None:
    if not isinstance(m, dict):
        return "not a JSON object"
    if m.get("version") != name:
        return f"names version {m.get('version')!r}, but its folder is {name!r}"
    if not isinstance(m.get("created_at"), str):
        return "has no created_at"
    files = m.get("files")
    if not isinstance(files, dict) or not files:
        return "lists no files"
    for file, meta in files.items():
        if not _FILE_RE.match(file):
            return f"lists {file!r}, which is not a plain .parquet file name in its folder"
        if not isinstance(meta, dict) or not isinstance(meta.get("sha256"), str):
            return f"has no sha256 for {file!r}"
    counts, rules = m.get("counts"), m.get("rules")
    if not (isinstance(counts, dict) and isinstance(counts.get("objects_by_class"), dict)
            and isinstance(counts.get("responses"), int)):
        return "has no counts.objects_by_class / counts.responses"
    if not isinstance(rules, dict) or "tie_rule" not in rules:
        return "has no rules.tie_rule"
    return None


def scan_versions(store: Store) -> tuple[list[dict], list[BrokenVersion]]:
    """(published versions oldest first, broken ones by name). Hidden folders are in progress."""
    if not store.snapshots_dir.exists():
        return [], []
    good, broken = [], []
    for d in sorted(store.snapshots_dir.iterdir()):
        if d.name.startswith(".") or not d.is_dir():
            continue
        m, problem = _read(d)
        if m is not None:
            good.append(m)
        elif problem != "missing" or any(d.iterdir()):  # an empty folder is nobody's version
            broken.append(BrokenVersion(d.name, d / MANIFEST, problem))
    return sorted(good, key=lambda m: (m["created_at"], m["version"])), broken


def list_versions(store: Store) -> list[dict]:
    """Published versions (folders with a valid manifest), oldest first; broken ones skipped."""
    return scan_versions(store)[0]


def version_folders(store: Store) -> list[str]:
    """Every version name in use, broken ones included (a new version may reuse none)."""
    if not store.snapshots_dir.exists():
        return []
    return sorted(d.name for d in store.snapshots_dir.iterdir()
                  if d.is_dir() and not d.name.startswith("."))
