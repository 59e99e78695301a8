"""Mesh ingest: files → checked, canonical, normalized meshes stored once by content hash.

Workers load, check and normalize; the calling process writes results in small transactions,
so an interrupted import keeps what it finished and a rerun skips files whose bytes it has
already ingested. A file that cannot become a mesh gets a per-file error in the report and
nothing of it is stored.

Status policy: the automatic checks only propose. An object whose blocking checks all pass is
`accepted` by `auto-curation`; otherwise it is `pending` for a curator. `non_watertight` is
informational (the voxelizer handles triangle soups, and most ShapeNet models are soups). A
curator's decision on a mesh is kept when the same mesh is ingested again.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from dataset.core import progress
from dataset.curation.checks import CurationConfig, class_outliers, run_checks, shape_features
from dataset.core.executor import LocalExecutor
from dataset.geometry.binvox import BINVOX_METHOD
from dataset.geometry.frames import SOURCE_ROTATIONS, axes_matrix
from dataset.geometry.normalize import apply_transform, normalize
from dataset.core.codec import mesh_checksum, pack_mesh
from dataset.sources.mesh_io import (DEFAULT_MAX_BYTES, MeshLoadError, discover, load_binvox,
                                     load_mesh)
from dataset.core.safefile import FileRefused, sha256_checked
from dataset.core.store import Store, atomic_write_bytes
from dataset.core.text import id_problem, terminal_safe

AUTO = "auto-curation"
INFORMATIONAL_CHECKS = {"non_watertight"}
AUTO_DECIDERS = (AUTO, "import-amt")  # decisions a new mesh may overturn


@dataclass
class MeshImportReport:
    root: str
    layout: str
    found: int = 0
    ingested: int = 0
    unchanged: int = 0
    attached_to_annotated: int = 0
    replaced_proxy: int = 0
    flagged: int = 0  # objects of this import left pending by their checks or as class outliers
    outliers_elsewhere: int = 0  # objects stored earlier that this import made class outliers
    errors: list[tuple[str, str]] = field(default_factory=list)  # (path, reason)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [f"{self.found} mesh files under {self.root} ({self.layout}) in "
                 f"{self.seconds:.1f}s: {self.ingested} ingested, {self.unchanged} unchanged, "
                 f"{self.attached_to_annotated} attached to annotated objects, "
                 f"{self.replaced_proxy} replaced proxies, {self.flagged} flagged for curation"]
        if self.errors:
            lines.append(f"{len(self.errors)} files refused:")
            lines += [f"  {p}: {r}" for p, r in self.errors]
        if self.outliers_elsewhere:
            lines.append(f"{self.outliers_elsewhere} objects stored before this import are now "
                         f"flagged as class outliers (pending for curation)")
        if self.skipped:
            lines.append(f"{len(self.skipped)} paths skipped:")
            lines += [f"  {p}: {r}" for p, r in self.skipped[:50]]
            if len(self.skipped) > 50:
                lines.append(f"  … and {len(self.skipped) - 50} more (see the JSON report)")
        return terminal_safe("\n".join(lines))  # file names may hold ANSI escapes


@dataclass(frozen=True)
class IngestTask:
    object_id: str
    class_name: str
    path: str
    root: str
    rotation: tuple
    max_bytes: int
    curation: CurationConfig
    voxel_resolutions: tuple[int, ...] = ()  # grids made at import from a binvox-only model


def prepare_mesh(vertices: np.ndarray, faces: np.ndarray, rotation: np.ndarray,
                 curation: CurationConfig = CurationConfig(),
                 bounds: np.ndarray | None = None) -> dict:
    """Check the source geometry, then rotate into the canonical frame and normalize.

    ``bounds`` (a (2, 3) source-frame box) centres and scales on that box instead of the
    vertices' own: a binvox-only model's surface is its voxels, whose box is not the model's
    (``binvox.binvox_bounds``), and both import paths must place one object the same way."""
    checks = run_checks(vertices, faces, curation)
    features = shape_features(vertices)
    rotation = np.asarray(rotation)
    canonical = np.asarray(vertices, dtype=np.float64) @ rotation.T
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            if bounds is None:
                normalized, transform = normalize(canonical)
                check_normalized(canonical, normalized)
            else:  # the box's 8 corners, rotated, give the transform
                b = np.asarray(bounds, dtype=np.float64)
                corners = np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1)
                                    for j in (0, 1) for k in (0, 1)]) @ rotation.T
                placed, transform = normalize(corners)
                check_normalized(corners, placed)
                normalized = apply_transform(canonical, transform)
                if not np.isfinite(normalized).all():
                    raise NormalizeError("placing on the model's bounds gives NaN or infinite "
                                         "coordinates")
    except NormalizeError:
        raise
    except ValueError as exc:  # coincident points, e.g. a cube shrunk below float64's range
        raise NormalizeError(f"cannot be normalized into the unit cube: {exc}") from None
    faces = np.asarray(faces, dtype=np.int64)
    return {
        "checksum": mesh_checksum(normalized, faces),
        "packed": pack_mesh(normalized, faces),
        "n_vertices": int(len(normalized)), "n_faces": int(len(faces)),
        "checks": [asdict(c) for c in checks],
        "features": {k: (list(v) if isinstance(v, tuple) else v) for k, v in features.items()},
        "transform": transform.tolist(),
    }


class NormalizeError(ValueError):
    """The mesh is fine as given but cannot be brought into the unit cube in float64."""


def check_normalized(source: np.ndarray, normalized: np.ndarray) -> None:
    """Refuse a normalization that float64 cannot represent, before anything is stored.

    The input checks pass a cube 5e-324 wide (1 / extent overflows: every vertex becomes NaN)
    and a box from -1.7e308 to 1.7e308 (the extent overflows to inf: every vertex becomes 0).
    The stored mesh must be finite with a longest side of 1, as voxels and renders assume.
    """
    with np.errstate(over="ignore"):
        extent = " x ".join(f"{e:.4g}" for e in source.max(axis=0) - source.min(axis=0))
    if not np.isfinite(normalized).all():
        raise NormalizeError(f"normalizing into the unit cube gives NaN or infinite coordinates "
                             f"(bounding box {extent}: too small for float64 to scale up)")
    longest = float((normalized.max(axis=0) - normalized.min(axis=0)).max())
    if not abs(longest - 1.0) <= 1e-6:
        raise NormalizeError(f"normalizing into the unit cube gives a longest side of "
                             f"{longest:.4g}, not 1 (bounding box {extent}: too large or too "
                             f"small for float64)")


def _ingest_one(task: IngestTask) -> dict:
    if task.path.endswith(".binvox"):
        return _ingest_binvox(task)
    mesh = load_mesh(Path(task.path), Path(task.root), max_bytes=task.max_bytes)
    try:
        return prepare_mesh(mesh.vertices, mesh.faces, np.array(task.rotation), task.curation)
    except NormalizeError as exc:
        raise MeshLoadError(task.path, str(exc)) from None


def _ingest_binvox(task: IngestTask) -> dict:
    """A voxels-only model: its surface becomes the mesh (for renders and checks), and its
    grid, resampled onto the store's lattice, becomes the voxels (not re-voxelized)."""
    from dataset.core.codec import pack_voxels
    from dataset.geometry.binvox import binvox_bounds, binvox_to_grid, solid_surface
    bv = load_binvox(Path(task.path), Path(task.root), max_bytes=task.max_bytes)
    extents = _shapenet_extents(Path(task.path), Path(task.root))
    try:  # bounded: the surface's faces are counted, and the resolutions checked, first
        bounds = binvox_bounds(bv, extents)
        vertices, faces = solid_surface(bv)
        prepared = prepare_mesh(vertices, faces, np.array(task.rotation), task.curation, bounds)
        del vertices, faces
        transform = np.asarray(prepared["transform"])
        prepared["voxels"] = []
        for resolution in task.voxel_resolutions:
            grid = binvox_to_grid(bv, transform, "shapenet", resolution)
            prepared["voxels"].append((resolution, pack_voxels(grid), int(grid.sum())))
    except ValueError as exc:   # NormalizeError too
        raise MeshLoadError(task.path, str(exc)) from None
    return prepared


def _shapenet_extents(binvox: Path, root: Path) -> np.ndarray | None:
    """The model's extents from ShapeNet's ``model_normalized.json`` beside a binvox (its
    bounds, whose proportions place the model as its mesh would be placed), or None where
    there is none (a bare binvox: placed on its occupied voxels). A json that is there but not
    readable or not a box is refused, naming the file and the field."""
    from dataset.core.safefile import read_checked
    from dataset.geometry.binvox import model_extents
    given = binvox if binvox.is_absolute() else root / binvox
    meta = given.with_name("model_normalized.json")
    if not os.path.lexists(meta):
        return None
    try:
        return model_extents(read_checked(meta, root.resolve(), 1 << 20), meta)
    except FileRefused as exc:
        raise MeshLoadError(str(meta), exc.reason) from None
    except ValueError as exc:
        raise MeshLoadError(str(meta), str(exc)) from None


def _status_for(checks: list[dict]) -> tuple[str, str]:
    blocking = [c for c in checks if c["flagged"] and c["name"] not in INFORMATIONAL_CHECKS]
    if blocking:
        return "pending", "flagged: " + "; ".join(c["reason"] for c in blocking)
    return "accepted", "all automatic checks passed"


def store_prepared(con, object_id: str, class_name: str, source: str, source_path: str,
                   prepared: dict, blob: str, now: datetime, source_file_sha256: str | None = None,
                   params: dict | None = None, true_scores: dict | None = None) -> str:
    """Write one prepared mesh and its checks; returns what happened to the object."""
    con.execute("INSERT OR IGNORE INTO meshes (checksum, n_vertices, n_faces, blob, features) "
                "VALUES (?, ?, ?, ?, ?)", [prepared["checksum"], prepared["n_vertices"],
                                           prepared["n_faces"], blob,
                                           json.dumps(prepared["features"])])
    row = con.execute("SELECT source, mesh_checksum, status, status_by, class FROM objects "
                      "WHERE object_id = ?", [object_id]).fetchone()
    if row is not None and row[4] != class_name:
        raise ValueError(class_conflict(object_id, row[4], class_name))
    status, reason = _status_for(prepared["checks"])
    outcome = "new"
    if row is None:
        con.execute("""INSERT INTO objects (object_id, class, source, source_path, mesh_checksum,
                       status, status_reason, status_by, status_at, params, true_scores,
                       source_file_sha256) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)""",
                    [object_id, class_name, source, source_path, prepared["checksum"], status,
                     reason, AUTO, now, json.dumps(params) if params is not None else None,
                     json.dumps(true_scores) if true_scores is not None else None,
                     source_file_sha256])
    else:
        old_source, old_checksum, old_status, old_by, _ = row
        if old_checksum == prepared["checksum"]:
            outcome = "unchanged"
        elif old_source == "proxy" and source != "proxy":
            outcome = "replaced_proxy"
        elif old_checksum is None:
            outcome = "attached"
        keep_decision = old_checksum == prepared["checksum"] and old_by not in AUTO_DECIDERS
        if keep_decision:
            status, reason, by = old_status, None, old_by
        else:
            by = AUTO
        con.execute("""UPDATE objects SET source = ?, source_path = ?, mesh_checksum = ?,
                       source_file_sha256 = ?,
                       status = ?, status_reason = coalesce(?, status_reason), status_by = ?,
                       status_at = CASE WHEN ? THEN status_at ELSE ? END,
                       params = coalesce(?, params), true_scores = coalesce(?, true_scores)
                       WHERE object_id = ?""",
                    [source, source_path, prepared["checksum"], source_file_sha256, status,
                     reason, by, keep_decision, now,
                     json.dumps(params) if params is not None else None,
                     json.dumps(true_scores) if true_scores is not None else None, object_id])
    con.execute("DELETE FROM curation_checks WHERE object_id = ? AND check_name NOT IN "
                "('aspect_outlier', 'scale_outlier')", [object_id])
    con.executemany("INSERT INTO curation_checks (object_id, mesh_checksum, check_name, score, "
                    "threshold, flagged, reason) VALUES (?, ?, ?, ?, ?, ?, ?)",
                    [[object_id, prepared["checksum"], c["name"], _finite(c["score"]),
                      _finite(c["threshold"]), c["flagged"], c["reason"]]
                     for c in prepared["checks"]])
    return outcome


def same_id_twice(sources: list, root: Path) -> dict[Path, str]:
    """A refusal for every file whose object id another file of the same import also has.

    ShapeNet ids are folder names, unique within a synset only: ``02958343/m1`` and
    ``04256520/m1`` are one id with two classes. Importing both made the last one win (a car
    stored as a couch, issue 37.7); which is right cannot be known, so every copy is refused,
    each line naming the others, and nothing of that id is written.
    """
    by_id: dict[str, list] = {}
    for src in sources:
        by_id.setdefault(src.object_id, []).append(src)
    out: dict[Path, str] = {}
    for object_id, copies in by_id.items():
        if len(copies) < 2:
            continue
        for src in copies:
            others = ", ".join(f"{_shown(o.path, root)} ({o.class_name})"
                               for o in copies if o is not src)
            out[src.path] = (f"object id {object_id!r} ({src.class_name} here) is also in this "
                             f"import as {others}; an id names one model, so no copy is imported "
                             f"(rename or remove all but one)")
    return out


def _shown(path: Path, root: Path) -> str:
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return str(path)


def class_conflict(object_id: str, stored: str, new: str) -> str:
    return (f"object {object_id!r} is already stored as a {stored}; refusing to attach a {new} "
            f"mesh to it (check --class, or give the file another name)")


def _finite(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def update_class_outliers(store: Store, classes: list[str]) -> set[str]:
    """Robust z-scores of aspect ratio and scale within each class and source.

    Returns the ids this call moved to `pending` (ones already pending are not counted again,
    so an import's summary counts each flagged object once)."""
    flagged: set[str] = set()
    with store.write() as con:
        # Like with like: a source's scale is in its own units (ShapeNet v2 normalizes every
        # model to a unit diagonal, proxies are in metres, loose files in whatever their author
        # used), so each (class, source) group is its own population.
        groups = con.execute("SELECT DISTINCT o.class, o.source FROM objects o JOIN meshes m "
                             "ON m.checksum = o.mesh_checksum WHERE list_contains(?, o.class) "
                             "ORDER BY 1, 2", [classes]).fetchall()
        for cls, source in groups:
            rows = con.execute("SELECT o.object_id, o.mesh_checksum, m.features FROM objects o "
                               "JOIN meshes m ON m.checksum = o.mesh_checksum "
                               "WHERE o.class = ? AND o.source = ?", [cls, source]).fetchall()
            feats = {oid: json.loads(f) for oid, _, f in rows if f}
            results = class_outliers(feats, population=f"{source} {cls}s")
            checksum = {oid: c for oid, c, _ in rows}
            for oid, checks in results.items():
                con.execute("DELETE FROM curation_checks WHERE object_id = ? AND check_name IN "
                            "('aspect_outlier', 'scale_outlier')", [oid])
                for c in checks:
                    con.execute("INSERT INTO curation_checks (object_id, mesh_checksum, "
                                "check_name, score, threshold, flagged, reason) "
                                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                                [oid, checksum[oid], c.name, _finite(c.score),
                                 _finite(c.threshold), c.flagged, c.reason])
                bad = [c for c in checks if c.flagged]
                if bad:
                    was = con.execute("SELECT status FROM objects WHERE object_id = ? AND "
                                      "status_by = ?", [oid, AUTO]).fetchone()
                    con.execute("UPDATE objects SET status = 'pending', status_by = ?, "
                                "status_reason = ? WHERE object_id = ? AND status_by = ?",
                                [AUTO, "flagged: " + "; ".join(c.reason for c in bad), oid, AUTO])
                    if was is not None and was[0] != "pending":
                        flagged.add(oid)
    return flagged


def import_meshes(store: Store, root: str | Path, layout: str, class_name: str | None = None,
                  max_bytes: int = DEFAULT_MAX_BYTES, executor=None, up: str = "+y",
                  front: str = "-z", curation: CurationConfig = CurationConfig(),
                  batch_size: int = 32) -> MeshImportReport:
    """Ingest every mesh under `root`. Loose files default to ShapeNet's axes (+Y up, -Z front)."""
    t0 = time.perf_counter()
    # Absolute from here on: discovery yields paths under `root`, the loader checks each stays
    # inside it, and stored source paths must not depend on the directory the import ran from.
    root = Path(os.path.abspath(root))
    if not root.exists():
        raise FileNotFoundError(f"{root}: no such folder")
    if layout not in ("shapenet", "files"):
        raise ValueError(f"--layout must be 'shapenet' or 'files', got {layout!r}")
    report = MeshImportReport(str(root), layout)
    skip = lambda p, r: report.skipped.append((str(p), r))  # noqa: E731
    sources = list(discover(root, layout, class_name, on_skip=skip))
    report.found = len(sources)
    rotation = SOURCE_ROTATIONS["shapenet"] if layout == "shapenet" else axes_matrix(up, front)
    source = "shapenet" if layout == "shapenet" else "files"
    store.ensure_schema()
    known = dict(store.df("SELECT source_path, source_file_sha256 FROM objects "
                          "WHERE source_file_sha256 IS NOT NULL").values)
    stored_class = dict(store.df("SELECT object_id, class FROM objects").values)
    binvox_current = set(store.df("SELECT DISTINCT object_id FROM voxels WHERE method = ?",
                                  [BINVOX_METHOD]).object_id)
    # Binvox-only models get their grids at import, at every resolution the store holds.
    voxel_resolutions = tuple(sorted({64} | {int(r) for r in store.df(
        "SELECT DISTINCT resolution FROM voxels").resolution}))
    tasks, file_sha = [], {}
    twice = same_id_twice(sources, root)
    for s in sources:
        if s.path in twice:
            report.errors.append((str(s.path), twice[s.path]))
            continue
        problem = id_problem(s.object_id, folders=s.layout == "files")  # dataset.core.text
        if problem:
            report.errors.append((str(s.path), f"{problem} (rename the file or folder)"))
            continue
        if stored_class.get(s.object_id, s.class_name) != s.class_name:
            report.errors.append((str(s.path), class_conflict(s.object_id,
                                                              stored_class[s.object_id],
                                                              s.class_name)))
            continue
        try:  # checked (type, root, size) before a byte is hashed
            digest = sha256_checked(s.path, root, max_bytes)
        except FileRefused as exc:
            report.errors.append((str(s.path), exc.reason))
            continue
        except OSError as exc:
            report.errors.append((str(s.path), f"cannot read: {exc.strerror or exc}"))
            continue
        # A binvox stored with an older BINVOX_METHOD is imported again (placement and grid).
        if known.get(str(s.path)) == digest and (s.path.suffix != ".binvox" or
                                                 s.object_id in binvox_current):
            report.unchanged += 1
            continue
        file_sha[s.object_id] = digest
        tasks.append(IngestTask(s.object_id, s.class_name, str(s.path), str(root),
                                tuple(map(tuple, rotation)), max_bytes, curation,
                                voxel_resolutions if s.path.suffix == ".binvox" else ()))
    executor = executor or LocalExecutor()
    by_key = {t.object_id: t for t in tasks}
    batch: list = []
    flagged: set[str] = set()

    def flush():
        if not batch:
            return
        now = datetime.now(timezone.utc).replace(tzinfo=None)
        blobs = [store.put_blob(r["packed"]) for _, r in batch]  # blobs first: rows point at them
        grids = [[(res, store.put_blob(packed), n) for res, packed, n in r.get("voxels", ())]
                 for _, r in batch]
        with store.write() as con:
            for (task, r), blob, task_grids in zip(batch, blobs, grids):
                outcome = store_prepared(con, task.object_id, task.class_name, source, task.path,
                                         r, blob, now, file_sha[task.object_id])
                for res, digest, n in task_grids:
                    con.execute("INSERT OR REPLACE INTO voxels (object_id, mesh_checksum, "
                                "resolution, blob, occupied, method) VALUES (?, ?, ?, ?, ?, ?)",
                                [task.object_id, r["checksum"], res, digest, n, BINVOX_METHOD])
                report.ingested += outcome != "unchanged"
                report.unchanged += outcome == "unchanged"
                report.attached_to_annotated += outcome == "attached"
                report.replaced_proxy += outcome == "replaced_proxy"
                if _status_for(r["checks"])[0] == "pending":
                    flagged.add(task.object_id)
        batch.clear()
        progress.record("import meshes", f"{report.ingested} of {len(tasks)} files stored")

    items = ((t.object_id, t) for t in tasks)
    for out in executor.map(_ingest_one, items, total=len(tasks), desc="import meshes"):
        task = by_key[out.key]
        if not out.ok:
            prefix = f"MeshLoadError: {task.path}: "
            reason = out.error[len(prefix):] if out.error.startswith(prefix) else out.error
            report.errors.append((task.path, reason))
            continue
        batch.append((task, out.result))
        if len(batch) >= batch_size:
            flush()
    flush()
    classes = sorted({t.class_name for t in tasks})
    if classes:
        outliers = update_class_outliers(store, classes)
        flagged |= outliers & set(by_key)
        report.outliers_elsewhere = len(outliers - set(by_key))
    report.flagged = len(flagged)
    report.errors.sort()
    report.seconds = time.perf_counter() - t0
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%f")
    atomic_write_bytes(store.reports_dir / f"import-meshes-{stamp}.json",
                       json.dumps(asdict(report), indent=2).encode())
    return report
