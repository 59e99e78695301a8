"""Find mesh files, load them defensively, and encode them for content-addressed storage.

Loading policy (why it is not just ``trimesh.load``):

* trimesh is called with ``process=False``. Its default processing merges vertices within a
  tolerance and (with validation) drops degenerate and duplicate faces and faces touching NaN
  vertices — that would hide exactly what curation must report, and change geometry silently.
* With ``process=False`` trimesh splits OBJ vertices per (position, normal, uv) corner and per
  group/material, so every hard edge or group border becomes a seam. We undo that by welding
  corners whose positions are *bit-identical* (no tolerance): geometry, face order and face count
  are untouched, only indexing changes. Vertices are the referenced positions, in order of first
  use; ``-0.0`` is stored as ``0.0``. STL soups get their connectivity back the same way.
* trimesh returns empty or partial geometry for many broken files without complaint, so the result
  is verified: finite 3-D coordinates, in-range faces, and — where the format declares counts
  (OBJ face statements, OFF and PLY headers, binary STL size) — no fewer faces than declared.
* Scenes (OBJ groups, glTF nodes) are flattened into one mesh in world coordinates.
"""
from __future__ import annotations

import io
import json
import logging
import os
import re
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from trimesh.resolvers import FilePathResolver

from dataset.core.safefile import FileRefused, check_file, read_checked
from dataset.core.schema import class_for_synset, class_names, get_class
from dataset.geometry.normalize import MAX_EXTENT
from dataset.geometry.weld import weld_corners
from dataset.core.errors import GroundingError

log = logging.getLogger(__name__)

# Extension -> trimesh file type. Kept explicit: these are the formats we test and verify.
MESH_SUFFIXES = {".obj": "obj", ".off": "off", ".ply": "ply", ".stl": "stl",
                 ".glb": "glb", ".gltf": "gltf"}
DEFAULT_MAX_BYTES = 200 * 2**20
LAYOUTS = ("shapenet", "files")
_SYNSET = re.compile(r"^\d{8}$")
SYMLINKED_FOLDER = "symlinked folder not followed"  # both layouts: a link would import twice
_TEXT_FORMATS = {"obj", "off", "gltf"}
# Leading bytes of common non-mesh files, to say what a misnamed file really is.
_MAGIC = ((b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"), (b"GIF8", "a GIF image"),
          (b"PK\x03\x04", "a ZIP archive"), (b"%PDF", "a PDF document"),
          (b"\x1f\x8b", "a gzip archive"), (b"glTF", "a GLB file"), (b"ply\n", "a PLY file"),
          (b"ply\r\n", "a PLY file"))
_MAGIC_FORMAT = {"a GLB file": "glb", "a PLY file": "ply"}


class MeshLoadError(GroundingError):
    """A file that cannot become a mesh; ``str()`` names the file and the reason."""

    def __init__(self, path: Path | str, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = Path(path)
        self.reason = reason


@dataclass(frozen=True)
class MeshSource:
    """One mesh file to import. ``layout`` is "shapenet_v1", "shapenet_v2" or "files"."""

    object_id: str
    class_name: str
    path: Path
    layout: str


@dataclass(frozen=True)
class LoadedMesh:
    vertices: np.ndarray  # float64 (V, 3), finite, unique positions
    faces: np.ndarray  # int64 (F, 3), indices into vertices
    path: Path  # the source file as given (not symlink-resolved)
    file_type: str


SkipHandler = Callable[[Path, str], None]


def _log_skip(path: Path, reason: str) -> None:
    log.warning("skipped %s: %s", path, reason)


# ---------------------------------------------------------------------------------- discovery

def discover(root: Path, layout: str, class_name: str | None = None, *,
             on_skip: SkipHandler | None = None) -> Iterator[MeshSource]:
    """Yield the meshes under ``root`` in a stable (sorted) order.

    Bad arguments raise ``ValueError``/``KeyError`` now, not at the first ``next()``. Things found
    but not importable (unknown synsets, model folders without a model file, symlinked folders)
    go to ``on_skip(path, reason)`` (default: a logged warning) so one bad entry never stops a scan.
    For "shapenet", ``class_name`` optionally restricts to that class's synset.
    """
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: import root is not a directory")
    skip = on_skip or _log_skip
    if layout == "shapenet":
        return _discover_shapenet(root, class_name, skip)
    if layout == "files":
        if class_name is None:
            raise ValueError(f"{root}: layout 'files' needs class_name (loose files carry no "
                             f"class); expected one of {class_names()}")
        get_class(class_name)
        return _discover_files(root, class_name, skip)
    raise ValueError(f"{root}: unknown layout {layout!r}; expected one of {list(LAYOUTS)}")


def _discover_shapenet(root: Path, class_name: str | None,
                       skip: SkipHandler) -> Iterator[MeshSource]:
    want = get_class(class_name).shapenet_synset if class_name else None
    if _SYNSET.match(root.name):
        synset_dirs = [root]
        if want and root.name != want:
            raise ValueError(f"{root}: synset folder {root.name} is not class {class_name!r} "
                             f"(synset {want})")
    else:
        synset_dirs = sorted(d for d in root.iterdir() if d.is_dir() and _SYNSET.match(d.name))
        for d in [d for d in synset_dirs if d.is_symlink()]:
            # `04256520 -> 02958343` would import the cars again as couches (issue 37.7)
            skip(d, SYMLINKED_FOLDER)
        synset_dirs = [d for d in synset_dirs if not d.is_symlink()]
        if not synset_dirs:
            raise ValueError(
                f"{root}: no ShapeNet synset folders (8-digit names such as 02691156); expected "
                "<synset>/<model_id>/model.obj (v1) or <synset>/<model_id>/models/"
                "model_normalized.obj (v2), with root the folder holding the synsets or a synset")
    return _walk_synsets(synset_dirs, want, skip)


def _walk_synsets(synset_dirs: list[Path], want: str | None,
                  skip: SkipHandler) -> Iterator[MeshSource]:
    for synset_dir in synset_dirs:
        if want and synset_dir.name != want:
            continue
        cls = class_for_synset(synset_dir.name)
        if cls is None:
            skip(synset_dir, f"unknown synset {synset_dir.name}: no class in the schema has it "
                             f"(classes: {class_names()})")
            continue
        for model_dir in sorted(p for p in synset_dir.iterdir() if p.is_dir()):
            # A linked model folder (or its `models` folder) would import a model twice, under
            # two ids: not followed, as the files layout does not follow linked folders.
            linked = next((d for d in (model_dir, model_dir / "models") if d.is_symlink()), None)
            if linked is not None:
                skip(linked, SYMLINKED_FOLDER)
                continue
            # Anything by that name counts as present (a broken link, a FIFO, a folder): the
            # loader then refuses it by name and says what it is.
            # A mesh wins over voxels; voxels alone (ShapeNet's solid.binvox, ShapeNetVox32's
            # model.binvox) are imported as they are, with a surface made from them.
            for layout, path in _model_files(model_dir):
                if os.path.lexists(path):
                    yield MeshSource(model_dir.name, cls.name, path, layout)
                    break
            else:
                skip(model_dir, "model folder has neither model.obj (ShapeNet v1) nor "
                                "models/model_normalized.obj (ShapeNet v2), nor voxels "
                                "(models/model_normalized.solid.binvox, or model.binvox as in "
                                "ShapeNetVox32)")


def _model_files(model_dir: Path) -> list[tuple[str, Path]]:
    return [("shapenet_v2", model_dir / "models" / "model_normalized.obj"),
            ("shapenet_v1", model_dir / "model.obj"),
            ("shapenet_v2_binvox", model_dir / "models" / "model_normalized.solid.binvox"),
            ("shapenet_vox32", model_dir / "model.binvox")]


def _discover_files(root: Path, class_name: str, skip: SkipHandler) -> Iterator[MeshSource]:
    found: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        here = Path(dirpath)
        for d in sorted(d for d in dirnames if d.startswith(".")):
            skip(here / d, "hidden folder (name starts with '.') not searched")
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for d in dirnames:
            if (here / d).is_symlink():
                skip(here / d, SYMLINKED_FOLDER)
        meshes = [f for f in sorted(filenames) if Path(f).suffix.lower() in MESH_SUFFIXES]
        for f in meshes:
            if f.startswith("."):
                skip(here / f, "hidden file (name starts with '.') not imported")
        found += [here / f for f in meshes if not f.startswith(".")]
    # The id is the path relative to root without its extension: stable as files are added
    # elsewhere, and just the stem for a flat folder. Only same-folder same-stem files
    # (chair.obj + chair.ply) keep their extension to stay distinct.
    stems = [p.relative_to(root).with_suffix("").as_posix() for p in found]
    clashes = {s for s, n in Counter(stems).items() if n > 1}
    for path, stem in zip(found, stems):
        object_id = path.relative_to(root).as_posix() if stem in clashes else stem
        yield MeshSource(object_id, class_name, path, "files")


# ------------------------------------------------------------------------------------ loading

class _RootedResolver(FilePathResolver):
    """Serve a mesh's side files (glTF buffers) only from inside the import root, within budget."""

    def __init__(self, source: Path, root: Path, budget: int):
        super().__init__(str(source))
        self.root, self.budget, self.problems = root, budget, []

    def absolute(self, name: str) -> Path:
        path = (Path(self.parent) / name.strip()).resolve()
        if not path.is_relative_to(self.root):
            self.problems.append(f"references '{name}', which resolves outside the import root "
                                 f"{self.root}")
            raise ValueError(self.problems[-1])
        return path

    def get(self, name: str) -> bytes:
        path = self.absolute(name)
        try:  # a buffer that is a FIFO or a device would hang or never end: checked first
            data = read_checked(path, self.root, self.budget)
        except FileRefused as exc:
            over = "over the limit" in exc.reason
            self.problems.append(f"referenced file '{name}' pushes the total over the size limit"
                                 if over else f"referenced file '{name}' {exc.reason}")
            raise ValueError(self.problems[-1]) from None
        self.budget -= len(data)
        return data

    def namespaced(self, namespace: str) -> _RootedResolver:
        child = _RootedResolver(Path(self.parent) / namespace, self.root, self.budget)
        child.problems = self.problems
        return child


def load_mesh(path: Path, root: Path, max_bytes: int = DEFAULT_MAX_BYTES) -> LoadedMesh:
    """Load one file as a single triangle mesh, or raise ``MeshLoadError`` saying why not.

    ``path`` may be relative to ``root``. It must resolve (symlinks followed) inside ``root``,
    and files over ``max_bytes`` are refused before anything is read.
    """
    root_r = Path(root).resolve()
    given = Path(path) if Path(path).is_absolute() else Path(root) / path
    try:
        # Type, place and size from lstat before any byte is read (a FIFO, /dev/zero or a
        # 3 GB sparse file must not be opened at all), then a non-blocking, no-follow open.
        resolved, _ = check_file(given, root_r, max_bytes)
        file_type = MESH_SUFFIXES.get(resolved.suffix.lower())
        if file_type is None:
            raise MeshLoadError(given, f"unsupported extension '{resolved.suffix}'; expected one "
                                       f"of {sorted(MESH_SUFFIXES)}")
        data = read_checked(given, root_r, max_bytes)
    except FileRefused as exc:
        raise MeshLoadError(given, exc.reason) from None
    if not data:
        raise MeshLoadError(given, "empty file (0 bytes)")
    try:
        vertices, faces = _parse(data, file_type, resolved, root_r, max_bytes - len(data))
    except _Bad as e:
        raise MeshLoadError(given, str(e)) from None
    return LoadedMesh(vertices, faces, given, file_type)


def load_binvox(path: Path, root: Path, max_bytes: int = DEFAULT_MAX_BYTES):
    """A checked, parsed binvox grid (``geometry.binvox.Binvox``), or ``MeshLoadError``.

    Bounded before allocating: the file by ``max_bytes`` and by ``MAX_BINVOX_BYTES`` (the most a
    file of the voxel budget needs), the grid by ``MAX_BINVOX_VOXELS`` from its header, and an
    empty grid is refused from its runs, before it is decoded."""
    from dataset.geometry.binvox import MAX_BINVOX_BYTES, parse_binvox, voxel_budget_text
    given = Path(path) if Path(path).is_absolute() else Path(root) / path
    cap = min(max_bytes, MAX_BINVOX_BYTES)
    try:
        data = read_checked(given, Path(root).resolve(), cap)
        bv = parse_binvox(data, given.name, allow_empty=False)
    except FileRefused as exc:
        reason = exc.reason
        if cap < max_bytes and "limit" in reason:
            reason += (f" (a binvox of the budget, {voxel_budget_text()}, needs at most "
                       f"{MAX_BINVOX_BYTES:,} bytes: two a voxel)")
        raise MeshLoadError(given, reason) from None
    except ValueError as exc:
        raise MeshLoadError(given, str(exc).removeprefix(f"{given.name}: ")) from None
    return bv


class _Bad(Exception):
    """Internal: a reason a file is not a usable mesh (wrapped into MeshLoadError)."""


def _parse(data: bytes, file_type: str, resolved: Path, root: Path,
           budget: int) -> tuple[np.ndarray, np.ndarray]:
    _precheck(data, file_type)
    resolver = _RootedResolver(resolved.parent, root, budget)
    kwargs = {"skip_materials": True} if file_type == "obj" else {}
    name = file_type.upper()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            scene = trimesh.load_scene(io.BytesIO(data), file_type=file_type, resolver=resolver,
                                       process=False, **kwargs)
    except Exception as e:  # trimesh raises many types for bad input
        if resolver.problems:
            raise _Bad(resolver.problems[0]) from None
        detail = str(e) or "no details"
        if isinstance(e, IndexError):
            detail = f"a face refers to a vertex that does not exist ({detail})"
        raise _Bad(f"could not be read as {name} ({type(e).__name__}: {detail}); "
                   "the file is truncated, corrupt or not a mesh") from None
    if resolver.problems:
        raise _Bad(resolver.problems[0])
    meshes = [g for g in scene.geometry.values() if isinstance(g, trimesh.Trimesh)]
    for g in meshes:
        if g.vertices.ndim != 2 or g.vertices.shape[1] != 3:
            raise _Bad(f"vertices have {g.vertices.shape[1:]} coordinates, expected 3 "
                       "(truncated or malformed vertex data)")
        bad = int((~np.isfinite(g.vertices)).any(axis=1).sum())
        if bad:
            raise _Bad(f"{bad} of {len(g.vertices)} vertices have NaN or infinite coordinates")
    _verify_counts(data, file_type, meshes)
    corners = _world_corners(scene)
    if len(corners) == 0:
        other = sorted({type(g).__name__ for g in scene.geometry.values()} - {"Trimesh"})
        raise _Bad(f"no triangle faces found (only {', '.join(other)})" if other else
                   f"no vertices or faces found; not a {name} mesh or nothing in it")
    if not np.isfinite(corners).all():
        raise _Bad("scene transforms produce NaN or infinite coordinates")
    far = float(np.abs(corners).max())
    if far > MAX_EXTENT:
        raise _Bad(f"coordinates reach {far:.3g}; at most {MAX_EXTENT:g} model units (beyond, "
                   "the shape's measures overflow)")
    return weld_corners(corners)


def _precheck(data: bytes, file_type: str) -> None:
    """Catch misnamed and truncated files that trimesh would read as empty or partial."""
    head = data[:65536]
    what = next((w for magic, w in _MAGIC if data.startswith(magic)), None)
    if what and _MAGIC_FORMAT.get(what) != file_type:
        raise _Bad(f"content is {what}, not {file_type.upper()} mesh data")
    if file_type in _TEXT_FORMATS and b"\0" in head:
        raise _Bad(f"contains binary data, but {file_type.upper()} is a text format")
    if file_type == "obj":
        if not re.search(rb"(?m)^[ \t]*(v|f)[ \t]", data):
            raise _Bad("no vertex ('v') or face ('f') statements; not an OBJ file")
        _check_obj_zero_index(data)
        _check_obj_complete(data)
    if file_type == "ply":
        _check_ply_ascii_body(data)
    if file_type == "gltf":
        try:
            doc = json.loads(data)
        except ValueError as e:
            raise _Bad(f"not valid glTF JSON ({e}); truncated or not a glTF file") from None
        if not isinstance(doc, dict) or "asset" not in doc:
            raise _Bad("JSON without a glTF 'asset' entry; not a glTF file")
    if file_type == "stl":
        count = int.from_bytes(data[80:84], "little") if len(data) >= 84 else -1
        if count >= 0 and len(data) == 84 + 50 * count:
            return  # a consistent binary STL
        if not data.lstrip().startswith(b"solid"):
            raise _Bad(f"not an STL file: as binary STL it declares {max(count, 0)} triangles "
                       f"({84 + 50 * max(count, 0)} bytes) but has {len(data)} bytes, and it "
                       "does not start with 'solid' (ASCII STL); truncated or not an STL")
        if b"endsolid" not in data[-4096:]:
            raise _Bad("ASCII STL does not end with 'endsolid': the file is truncated")


_OBJ_REF = rb"-?\d+(/-?\d+(/-?\d+)?|//-?\d+)?"  # v, v/vt, v/vt/vn or v//vn
_OBJ_LAST_LINE = {  # statement -> pattern of its arguments, for the unterminated last line
    b"v": rb"(\S+\s+){2,6}\S+", b"vn": rb"\S+\s+\S+\s+\S+", b"vt": rb"\S+(\s+\S+){0,2}",
    b"f": rb"%s(\s+%s){2,}" % (_OBJ_REF, _OBJ_REF), b"l": rb"-?\d+(/-?\d*)?(\s+-?\d+(/-?\d*)?)+",
}
# assimp (which wrote ShapeNet v2) announces each mesh: "# Mesh 'name' with 24 faces".
_ASSIMP_MESH = re.compile(rb"(?m)^# Mesh '[^'\n]*' with (\d+) faces")


# A face index that is 0 (OBJ counts from 1, or from -1 backwards): v, vt or vn part of a corner.
_OBJ_ZERO_INDEX = re.compile(rb"(?m)^[ \t]*f[ \t](?:[^\n]*?[ \t/])?[+-]?0+(?=[/ \t\r\n]|\Z)")


def _check_obj_zero_index(data: bytes) -> None:
    """Refuse index 0, which trimesh silently wraps to the last vertex (a spike across the mesh)."""
    m = _OBJ_ZERO_INDEX.search(data)
    if m:
        line = data.count(b"\n", 0, m.start()) + 1
        end = data.find(b"\n", m.start())
        text = data[m.start():end if end >= 0 else None].strip()[:60].decode("ascii", "replace")
        raise _Bad(f"line {line}: face {text!r} uses index 0, but OBJ indices start at 1 "
                   "(or count back from -1)")


def _check_ply_ascii_body(data: bytes) -> None:
    """Refuse an ASCII PLY whose body has more records than its header declares.

    trimesh reads the declared counts and drops the rest without a word; binary PLY bodies of
    the wrong length are already refused by trimesh ("unexpected length").
    """
    end = re.search(rb"(?m)^end_header[ \t]*\r?\n", data[:65536])
    header = data[:end.start()] if end else b""
    if not end or not re.search(rb"(?m)^format ascii ", header):
        return
    elements = [(name.decode("ascii", "replace"), int(n)) for name, n in
                re.findall(rb"(?m)^element[ \t]+(\S+)[ \t]+(\d+)", header)]
    declared = sum(n for _, n in elements)
    body = data[end.end():]
    records = sum(1 for _ in re.finditer(rb"(?m)^[ \t]*\S", body))  # non-blank lines, no list
    if elements and records > declared:
        counts = ", ".join(f"{n} {name}" for name, n in elements)
        first_extra = header.count(b"\n") + 1 + declared + 1
        raise _Bad(f"the header declares {counts} records ({declared} lines) but the body has "
                   f"{records}: {records - declared} lines from line {first_extra} on, after the "
                   f"last declared element '{elements[-1][0]}', would be dropped")


def _count_lines(keyword: bytes, data: bytes) -> int:
    """Statements starting with ``keyword`` (a regex), without building a list of matches."""
    return sum(1 for _ in re.finditer(rb"(?m)^[ \t]*%s[ \t]" % keyword, data))


def _check_obj_complete(data: bytes) -> None:
    """Detect an OBJ cut short; a cut exactly at a line end is undetectable in general."""
    declared = sum(int(n) for n in _ASSIMP_MESH.findall(data))
    if declared:
        written = _count_lines(rb"[flp]", data)
        if written < declared:
            raise _Bad(f"only {written} of the {declared} faces its 'Mesh ... with N faces' "
                       "comments announce are present: the file is truncated")
    if data.endswith((b"\n", b"\r")):
        return
    last = data.rsplit(b"\n", 1)[-1].strip()
    keyword, *args = re.split(rb"\s+", last, maxsplit=1)
    pattern = _OBJ_LAST_LINE.get(keyword)
    if pattern is not None and not re.fullmatch(pattern, b"".join(args)):
        raise _Bad(f"the last line {last[:60]!r} is an incomplete statement with no line end: "
                   "the file is truncated")


def _verify_counts(data: bytes, file_type: str, meshes: list[trimesh.Trimesh]) -> None:
    """Compare what trimesh returned against counts the file itself declares."""
    got = sum(len(m.faces) for m in meshes)  # polygons become >= 1 triangle each
    declared = None
    if file_type == "obj":
        declared = _count_lines(rb"f", data)
        label = "face statements"
    elif file_type in ("off", "ply"):
        declared = _header_faces(data, file_type)
        label = "faces declared in the header"
    if declared is not None and got < declared:
        raise _Bad(f"only {got} triangles read from {declared} {label}: the file is truncated "
                   "or has malformed face records")


def _header_faces(data: bytes, file_type: str) -> int | None:
    head = data[:65536]
    if file_type == "ply":
        m = re.search(rb"(?m)^element face (\d+)", head.split(b"end_header")[0])
        return int(m.group(1)) if m else None
    tokens = re.sub(rb"#[^\n]*", b"", head).split()
    if len(tokens) >= 4 and tokens[0].endswith(b"OFF"):
        try:
            return int(tokens[2])
        except ValueError:
            return None
    return None


def _world_corners(scene: trimesh.Scene) -> np.ndarray:
    """Triangle corner positions, (3F, 3), of every mesh instance in world coordinates."""
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
            if geom.faces.min() < 0 or geom.faces.max() >= len(geom.vertices):
                raise _Bad("a face refers to a vertex that does not exist")
            points = trimesh.transform_points(geom.vertices, transform)
            parts.append(points[geom.faces].reshape(-1, 3))
    return np.concatenate(parts) if parts else np.zeros((0, 3))
