"""Procedural shape families: the common API and the solid-part helpers they are built from.

Each class module (couch, car, airplane) goes params -> mesh in three documented steps:
``sample_params(rng)`` draws attribute-linked and nuisance parameters, ``scores(params)`` is the
ground-truth attribute score (1..5, schema direction) as a pure function of the params, and
``build(params)`` turns params into one solid. ``params_from_scores(targets, rng)`` inverts the
score mapping for the attribute-linked parameters and draws the nuisance ones, which is how proxy
shapes are made for real crowd ratings.

Parts are Manifold solids (manifold3d) joined by exact boolean union, so every object comes out
watertight and, because parts are placed to overlap, as one connected body. Manifold is used
directly rather than through ``trimesh.boolean`` to avoid a mesh round-trip per part: a whole
object is built and unioned in one ``batch_boolean`` call. Params are rounded before building
so that a shape rebuilt from its stored JSON params is byte-identical to the generated one.
"""
from __future__ import annotations

import importlib
import inspect
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import manifold3d
import numpy as np
import trimesh

from dataset.core.schema import class_names, get_class
from dataset.synthetic.proportions import DEFAULT_TABLES

Manifold = manifold3d.Manifold
_ADD = manifold3d.OpType.Add
_SUBTRACT = manifold3d.OpType.Subtract
_PARAM_DIGITS = 5


@dataclass
class GeneratedShape:
    class_name: str
    seed: int
    params: dict[str, Any]
    scores: dict[str, float]
    mesh: trimesh.Trimesh


# --------------------------------------------------------------------------------------------
# Public API


def family(class_name: str) -> ModuleType:
    """The generator module of a class; imported lazily because the modules import this one."""
    if class_name not in class_names():
        raise KeyError(f"unknown class {class_name!r}; expected one of {sorted(class_names())}")
    return importlib.import_module(f"dataset.synthetic.{class_name}")


def class_rng(class_name: str, seed: int, stream: str = "") -> np.random.Generator:
    """A generator seeded by (class, seed, stream): the same seed gives different classes
    different objects, and separate streams keep nuisance draws independent of targets."""
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    key = zlib.crc32(f"{class_name}/{stream}".encode())
    return np.random.default_rng([int(seed), key])


def generate(class_name: str, seed: int) -> GeneratedShape:
    """A random object of the class, deterministic in (class_name, seed)."""
    fam = family(class_name)
    params = _clean_params(fam.sample_params(class_rng(class_name, seed)))
    return _finish(class_name, seed, params)


def generate_from_scores(class_name: str, target_scores: Mapping[str, float],
                         seed: int, realism: str | None = None) -> GeneratedShape:
    """An object whose attribute-linked params follow `target_scores` (missing attributes are
    drawn at random); nuisance params come from the seed. Scores are recomputed from the
    params actually built, so they show where a target could not be met.

    ``realism``: None keeps the procedural proportions (as ``generate`` uses); a
    ``dataset.synthetic.proportions`` table name builds to real-shape statistics; ``"real"``
    picks the class's default table, or the procedural proportions where it has none."""
    cls = get_class(class_name)
    unknown = set(target_scores) - set(cls.attribute_names)
    if unknown:
        raise KeyError(f"{class_name} has no attribute(s) {sorted(unknown)}; "
                       f"expected {cls.attribute_names}")
    targets = {k: float(np.clip(float(v), 1.0, 5.0)) for k, v in target_scores.items()}
    fam = family(class_name)
    rng = class_rng(class_name, seed, "targets")
    if realism == "real":
        realism = DEFAULT_TABLES.get(class_name)
    if realism is not None and "realism" not in inspect.signature(fam.params_from_scores).parameters:
        raise ValueError(f"{class_name} proxies have no real-shape proportions (realism "
                         f"{realism!r}); classes with a table: {sorted(DEFAULT_TABLES)}")
    raw = (fam.params_from_scores(targets, rng) if realism is None
           else fam.params_from_scores(targets, rng, realism=realism))
    return _finish(class_name, seed, _clean_params(raw))


def build(class_name: str, params: Mapping[str, Any]) -> trimesh.Trimesh:
    """Rebuild the mesh of stored params (e.g. read back from JSON); it rests on z = 0."""
    solid = family(class_name).build(_clean_params(dict(params)))
    return to_trimesh(solid.translate((0.0, 0.0, -solid.bounding_box()[2])))


def scores_for(class_name: str, params: Mapping[str, Any]) -> dict[str, float]:
    """Ground-truth scores of params, keyed and ordered like the schema."""
    raw = family(class_name).scores(_clean_params(dict(params)))
    names = get_class(class_name).attribute_names
    if set(raw) != set(names):
        raise AssertionError(f"{class_name} scores {sorted(raw)} do not match schema {names}")
    return {n: round(float(np.clip(raw[n], 1.0, 5.0)), 4) for n in names}


def _finish(class_name: str, seed: int, params: dict[str, Any]) -> GeneratedShape:
    """Build; in the rare case a union leaves slivers the repair cannot remove, or two parts
    touch in a single point or edge (coincident vertices: non-manifold), scale the float
    params by 0.3% per attempt and rebuild, so every generated object is clean. Scores are
    computed from the params finally built, so the ground truth stays exact; deterministic."""
    for attempt in range(4):
        mesh = build(class_name, params)
        if _clean(mesh):
            break
        params = _clean_params({k: (v * (1.0 + 0.003 * (attempt + 1))
                                    if isinstance(v, float) else v)
                                for k, v in params.items()})
    return GeneratedShape(class_name, int(seed), params, scores_for(class_name, params), mesh)


def _clean(mesh: trimesh.Trimesh) -> bool:
    """What the curation checks ask of a mesh: closed, no slivers, no coincident vertices."""
    return (mesh.is_watertight and mesh.nondegenerate_faces(height=DEGENERATE_HEIGHT).all()
            and len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices))


def _clean_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """Plain JSON types, floats rounded, so the params are exactly what gets built."""
    def clean(v: Any) -> Any:
        if isinstance(v, (bool, np.bool_)):
            return bool(v)
        if isinstance(v, (int, np.integer)):
            return int(v)
        if isinstance(v, (float, np.floating)):
            return round(float(v), _PARAM_DIGITS) + 0.0
        if isinstance(v, str):
            return v
        if isinstance(v, Mapping):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple, np.ndarray)):
            return [clean(x) for x in v]
        raise TypeError(f"param value of type {type(v).__name__} is not JSON-serializable")
    return {str(k): clean(v) for k, v in params.items()}


# --------------------------------------------------------------------------------------------
# Score-scale helpers


def unit_to_score(u: float) -> float:
    return 1.0 + 4.0 * float(np.clip(u, 0.0, 1.0))


def score_to_unit(s: float) -> float:
    return float(np.clip((s - 1.0) / 4.0, 0.0, 1.0))


def sample_unit(rng: np.random.Generator, anchor_prob: float = 0.5) -> float:
    """A value in [0, 1] that lands near the five scale points half of the time (so clear-cut
    1s and 5s are common) and is uniform otherwise (so every intermediate score occurs)."""
    if rng.random() < anchor_prob:
        return float(np.clip(rng.integers(0, 5) / 4.0 + rng.normal(0.0, 0.03), 0.0, 1.0))
    return float(rng.random())


def lerp(a: float, b: float, t: float) -> float:
    return a + (b - a) * t


def unit_from_target(targets: Mapping[str, float], name: str, rng: np.random.Generator) -> float:
    """Attribute-linked unit parameter: from the target when given, else a random draw."""
    return score_to_unit(targets[name]) if name in targets else sample_unit(rng)


# --------------------------------------------------------------------------------------------
# Solid parts (all sizes in metres, canonical frame: +Z up, front +X, left +Y)


def box(size: Sequence[float], center: Sequence[float] = (0.0, 0.0, 0.0)) -> Manifold:
    return Manifold.cube(tuple(float(s) for s in size), True).translate(tuple(map(float, center)))


def rounded_box(size: Sequence[float], radius: float,
                center: Sequence[float] = (0.0, 0.0, 0.0), segments: int = 12) -> Manifold:
    """Box with all edges rounded: the hull of eight corner spheres."""
    half = np.asarray(size, dtype=float) / 2.0
    r = float(min(radius, half.min() * 0.999))
    if r <= 1e-4:
        return box(size, center)
    inner = half - r
    ball = Manifold.sphere(r, segments)
    corners = [ball.translate((sx * inner[0], sy * inner[1], sz * inner[2]))
               for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    return Manifold.batch_hull(corners).translate(tuple(map(float, center)))


def sphere(center: Sequence[float], radius: float, segments: int = 16) -> Manifold:
    return Manifold.sphere(float(radius), segments).translate(tuple(map(float, center)))


def ellipsoid(center: Sequence[float], radii: Sequence[float], segments: int = 16) -> Manifold:
    return Manifold.sphere(1.0, segments).scale(tuple(map(float, radii))).translate(
        tuple(map(float, center)))


def cylinder(p0: Sequence[float], p1: Sequence[float], r0: float, r1: float | None = None,
             segments: int = 16) -> Manifold:
    """Cylinder (or cone frustum) from p0 to p1."""
    a, b = np.asarray(p0, float), np.asarray(p1, float)
    axis = b - a
    length = float(np.linalg.norm(axis))
    r1 = r0 if r1 is None else r1
    c = Manifold.cylinder(length, float(r0), float(r1), segments)
    return c.transform(_frame_to(axis / length, a))


def _frame_to(direction: np.ndarray, origin: np.ndarray) -> list[list[float]]:
    """3x4 affine map taking +Z to `direction` and the origin to `origin`."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z], axis=1)
    return np.hstack([rot, origin.reshape(3, 1)]).tolist()


def hull(points: np.ndarray | Iterable[Sequence[float]]) -> Manifold:
    return Manifold.hull_points(np.ascontiguousarray(np.asarray(points, dtype=np.float64)))


def superellipse(n: int, exponent: float) -> np.ndarray:
    """(n, 2) points of |u|^p + |v|^p = 1, counter-clockwise. Exponent 2 is a circle; large
    exponents approach the square, which is how one parameter moves a section from round to
    boxy. Angles are spaced by arc so corners of boxy sections are sampled too."""
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False) + np.pi / n
    c, s = np.cos(t), np.sin(t)
    e = 2.0 / float(exponent)
    return np.stack([np.sign(c) * np.abs(c) ** e, np.sign(s) * np.abs(s) ** e], axis=1)


def section_ring(x: float, half_width_bottom: float, half_width_top: float, z_bottom: float,
                 z_top: float, exponent: float, n: int = 24) -> np.ndarray:
    """A rounded-trapezoid cross-section in the plane x = const, as (n, 3) points: the unit
    superellipse stretched to the heights and to a width that tapers from bottom to top."""
    uv = superellipse(n, exponent)
    t = (uv[:, 1] + 1.0) / 2.0
    half = half_width_bottom + (half_width_top - half_width_bottom) * t
    y = uv[:, 0] * half
    z = z_bottom + t * (z_top - z_bottom)
    return np.stack([np.full(n, x), y, z], axis=1)


def loft(rings: Sequence[np.ndarray]) -> Manifold:
    """Solid through a sequence of closed rings with equal vertex counts (a 1-point ring is an
    apex); open ring ends are capped by a fan to the ring centroid. Rings must be star-shaped
    about their centroid and must not cross each other."""
    rings = [np.atleast_2d(np.asarray(r, dtype=np.float64)) for r in rings]
    n = max(len(r) for r in rings)
    verts: list[np.ndarray] = []
    faces: list[tuple[int, int, int]] = []
    starts = []
    for r in rings:
        starts.append(sum(len(v) for v in verts))
        verts.append(r)
    for k in range(len(rings) - 1):
        a, b = starts[k], starts[k + 1]
        la, lb = len(rings[k]), len(rings[k + 1])
        for i in range(n):
            j = (i + 1) % n
            if la == 1:
                faces.append((a, b + i, b + j))
            elif lb == 1:
                faces.append((a + i, b, a + j))
            else:
                faces.append((a + i, b + i, b + j))
                faces.append((a + i, b + j, a + j))
    nv = sum(len(v) for v in verts)
    for end, flip in ((0, False), (len(rings) - 1, True)):
        r = rings[end]
        if len(r) == 1:
            continue
        verts.append(r.mean(axis=0, keepdims=True))
        c, s = nv, starts[end]
        nv += 1
        for i in range(n):
            j = (i + 1) % n
            faces.append((c, s + j, s + i) if flip else (c, s + i, s + j))
    v = np.concatenate(verts)
    f = np.asarray(faces, dtype=np.int64)
    if _signed_volume(v, f) < 0:
        f = f[:, ::-1]
    solid = Manifold(manifold3d.Mesh(np.ascontiguousarray(v, dtype=np.float32),
                                     np.ascontiguousarray(f, dtype=np.uint32)))
    if solid.status() != manifold3d.Error.NoError or solid.is_empty():
        raise ValueError(f"loft produced an invalid solid: {solid.status()}")
    return solid


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def revolve_profile(profile: Sequence[Sequence[float]], segments: int = 16) -> Manifold:
    """Lathe solid about +Z from (radius, z) points, e.g. turned legs and spinners."""
    pts = [(max(float(r), 0.0), float(z)) for r, z in profile]
    return Manifold.revolve(manifold3d.CrossSection([pts]), segments)


def mirror_y(parts: Iterable[Manifold]) -> list[Manifold]:
    """The parts and their mirror images across the y = 0 plane (left/right symmetry)."""
    out = []
    for p in parts:
        out += [p, p.mirror((0.0, 1.0, 0.0))]
    return out


def yaw(part: Manifold, degrees: float, about: Sequence[float] = (0.0, 0.0, 0.0)) -> Manifold:
    ax, ay = float(about[0]), float(about[1])
    return part.translate((-ax, -ay, 0.0)).rotate((0.0, 0.0, float(degrees))).translate(
        (ax, ay, 0.0))


def union(parts: Iterable[Manifold]) -> Manifold:
    parts = [p for p in parts if not p.is_empty()]
    return Manifold.batch_boolean(parts, _ADD) if len(parts) > 1 else parts[0]


def difference(base: Manifold, cutters: Iterable[Manifold]) -> Manifold:
    cutters = [c for c in cutters if not c.is_empty()]
    return Manifold.batch_boolean([base, *cutters], _SUBTRACT) if cutters else base


def to_trimesh(solid: Manifold) -> trimesh.Trimesh:
    """Mesh of a solid: shared vertices (watertight exactly when the solid is), cavities
    dropped (they are invisible and voxelize as solid anyway), and sub-micrometre slivers,
    which boolean unions leave where part faces almost coincide, collapsed."""
    if solid.status() != manifold3d.Error.NoError or solid.is_empty():
        raise ValueError(f"shape construction failed: {solid.status()}")
    pieces = solid.decompose()
    if len(pieces) > 1:
        solids = [p for p in pieces if p.volume() > 0]
        solid = Manifold.compose(solids) if len(solids) > 1 else solids[0]
    m = solid.to_mesh64()
    verts = np.asarray(m.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(m.tri_verts, dtype=np.int64)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if not mesh.nondegenerate_faces(height=DEGENERATE_HEIGHT).all():
        mesh = _repair_slivers(mesh)
    return mesh


DEGENERATE_HEIGHT = 2e-8  # above trimesh tol.merge (1e-8), its default degeneracy test
NEEDLE_EDGE = 2e-3  # metres: collapsing an edge this short moves nothing visible
FORCED_COLLAPSE_EDGE = 1e-2


def _repair_slivers(mesh: trimesh.Trimesh, max_rounds: int = 20) -> trimesh.Trimesh:
    """Remove zero-area triangles while keeping the surface closed. Booleans leave two kinds
    where part faces nearly coincide: needles (an edge under 2 mm), fixed by collapsing that
    edge, and caps (one vertex on the opposite edge), fixed by splitting the neighbour across
    the long edge at that vertex; caps that keep reappearing (several vertices on one line)
    are collapsed too, up to 1 cm. Returns the input unchanged if repair fails (the tests
    would then flag the mesh)."""
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64).copy()
    history: list[int] = []
    for _ in range(max_rounds):
        tri = verts[faces]
        edge_len = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)   # edge i: v_i -> v_i+1
        longest = edge_len.max(axis=1)
        area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        bad = np.where(area2 <= DEGENERATE_HEIGHT * np.maximum(longest, 1e-300))[0]
        if len(bad) == 0:
            break
        history.append(len(bad))
        stuck = len(history) >= 3 and history[-1] >= history[-3]
        # A cap whose split keeps re-creating caps (several vertices on one line) is
        # collapsed like a needle once the plain repair stops making progress.
        short = edge_len[bad].min(axis=1) < (FORCED_COLLAPSE_EDGE if stuck else NEEDLE_EDGE)
        if short.any():
            k = bad[short]
            i = np.argmin(edge_len[k], axis=1)
            pairs = np.stack([faces[k, i], faces[k, (i + 1) % 3]], axis=1)
            faces = _merge_vertices(len(verts), faces, pairs)
            continue
        edge_face = {(int(f[i]), int(f[(i + 1) % 3])): k for k, f in enumerate(faces)
                     for i in range(3)}
        drop, add = set(), []
        for k in bad:
            if k in drop:
                continue
            i = int(np.argmax(edge_len[k]))
            a, b, m = (int(faces[k][(i + j) % 3]) for j in range(3))
            n = edge_face.get((b, a))
            if n is None or n in drop:
                continue
            d = next(int(v) for v in faces[n] if v not in (a, b))
            drop.update((int(k), n))
            add += [(a, d, m), (d, b, m)]
        if not add:
            break
        keep = np.ones(len(faces), bool)
        keep[list(drop)] = False
        faces = _drop_coincident(np.concatenate([faces[keep], np.asarray(add, dtype=np.int64)]))
    out = trimesh.Trimesh(verts, faces, process=False)
    out.remove_unreferenced_vertices()
    ok = out.is_watertight and out.is_winding_consistent and \
        out.nondegenerate_faces(height=DEGENERATE_HEIGHT).all()
    return out if ok else mesh


def _merge_vertices(n_verts: int, faces: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Merge the vertex pairs (edge collapses); drop the faces that collapse, and pairs of
    opposite faces that become coincident."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                       shape=(n_verts, n_verts))
    _, label = connected_components(graph, directed=False)
    _, first = np.unique(label, return_index=True)
    faces = first[label[faces]]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
                  & (faces[:, 0] != faces[:, 2])]
    return _drop_coincident(faces)


def _drop_coincident(faces: np.ndarray) -> np.ndarray:
    """Remove faces sharing their vertex set with another face: after a collapse or split
    such pairs are opposite-facing and enclose nothing."""
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.ravel()] == 1]
