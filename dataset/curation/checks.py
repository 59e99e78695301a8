"""Automatic, scored quality checks that propose objects for curators to confirm or dismiss.

Every check returns a ``CheckResult`` whatever the input (NaN vertices, no faces, bad indices):
a broken mesh is something to report, not a reason to crash an import. ``flagged`` means
``score > threshold`` except for ``face_count_low`` (``score < threshold``).

Topology is judged on geometry, not indexing: vertices at bit-identical positions are welded
first (``geometry.weld``), so an STL soup or an OBJ split per normal is not "fragmented".

Default thresholds (``CurationConfig``) and why:

* ``min_faces=50``: a couch, car or airplane built from a few boxes already needs ~70 triangles;
  fewer is a placeholder or a broken export. ``max_faces=500_000``: beyond this voxelizing and
  rendering get slow and ShapeNet's heaviest, scanned-looking models sit there; a curator decides.
* ``max_degenerate_share=0.05``: ShapeNet exports carry a sprinkling (<1%) of zero-area slivers,
  which are harmless; a twentieth of the faces means a broken tessellation.
* ``max_duplicate_share=0.10``: only same-winding copies count. Reversed copies are how ShapeNet
  models are made double-sided (half of the fixture's faces) and are reported but not scored;
  a tenth of the surface duplicated points to a part exported twice.
* ``top_components=10``, ``max_fragment_share=0.5``: objects are legitimately built from parts
  (wings, wheels, cushions), so only area *outside* the ten largest parts counts, and only a
  surface shattered so that most of it lies in small pieces is flagged.
* ``max_open_edge_share=0.0``: the flag is the watertightness predicate and the score ranks how
  far off a mesh is. Any open or non-manifold edge can break a solid (inside/outside)
  voxelization, and an edge share understates holes (an icosphere missing its whole upper half
  has only 5% open edges, fewer on finer meshes), so no tolerance is defensible. Most ShapeNet
  models fail it (double-sided surfaces make every edge shared by four faces); the reason tells
  open from over-shared edges and what remains once doubled faces are merged.
* ``zero_extent_rel=1e-6``: an axis shorter than a millionth of the longest is flat to float
  precision; a flat couch, car or airplane is a 2-D impostor.
* Class outliers: robust z-score (0.6745 * (x - median) / MAD) of log aspect ratios and log
  scale within a class, threshold 3.5 (Iglewicz & Hoaglin's customary cut-off). Logs because both
  are ratios; MAD is floored at ``min_mad`` (0.01, about 1%) because ShapeNet v2 normalizes every
  diagonal to 1 and a zero MAD would make any rounding difference an outlier.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from dataset.geometry.weld import weld


@dataclass(frozen=True)
class CheckResult:
    name: str
    score: float
    threshold: float
    flagged: bool
    reason: str


@dataclass(frozen=True)
class CurationConfig:
    min_faces: int = 50
    max_faces: int = 500_000
    max_degenerate_share: float = 0.05
    degenerate_rel_area: float = 1e-12  # face area <= this * bbox_diagonal**2 counts as zero
    max_duplicate_share: float = 0.10
    top_components: int = 10
    max_fragment_share: float = 0.5
    max_open_edge_share: float = 0.0
    zero_extent_rel: float = 1e-6
    max_zero_extent_axes: int = 0


CHECK_NAMES = ("empty", "invalid_indices", "non_finite", "zero_extent", "face_count_low",
               "face_count_high", "degenerate_faces", "duplicate_faces", "fragmented",
               "non_watertight")
OUTLIER_NAMES = ("aspect_outlier", "scale_outlier")


def _pct(x: float) -> str:
    return f"{100 * x:.3g}%"


def _result(name: str, score: float, threshold: float, reason: str,
            low: bool = False) -> CheckResult:
    flagged = score < threshold if low else score > threshold
    return CheckResult(name, float(score), float(threshold), bool(flagged), reason)


def _as_arrays(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    v = v.reshape(0, 3) if v.size == 0 else v
    f = f.reshape(0, 3) if f.size == 0 else f
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        if not (np.isfinite(f).all() and (f == np.round(f)).all()):
            raise ValueError(f"faces must hold integer indices, got {f.dtype} with fractions")
    return v, f.astype(np.int64)


def run_checks(vertices: np.ndarray, faces: np.ndarray,
               config: CurationConfig = CurationConfig()) -> list[CheckResult]:
    """All per-object checks, in ``CHECK_NAMES`` order."""
    c = config
    v, f = _as_arrays(vertices, faces)
    nv, nf = len(v), len(f)
    results = [_result("empty", float(nv == 0 or nf == 0), 0.0,
                       f"mesh has {nv} vertices and {nf} faces" + (
                           "; nothing to import" if nv == 0 or nf == 0 else ""))]

    valid = (f >= 0).all(axis=1) & (f < nv).all(axis=1) if nf else np.zeros(0, bool)
    bad = nf - int(valid.sum())
    results.append(_result("invalid_indices", bad / nf if nf else 0.0, 0.0,
                           f"{bad} of {nf} faces refer to vertices that do not exist "
                           "(ignored by the other checks)"))
    f = f[valid]

    finite_rows = np.isfinite(v).all(axis=1)
    n_bad = nv - int(finite_rows.sum())
    results.append(_result("non_finite", n_bad / nv if nv else 0.0, 0.0,
                           f"{n_bad} of {nv} vertices have NaN or infinite coordinates"))

    extents = _extents(v[finite_rows])
    results.append(_zero_extent(extents, c))
    diag = float(np.linalg.norm(extents)) if extents is not None else 0.0

    results.append(_result("face_count_low", nf, c.min_faces,
                           f"{nf} faces (minimum {c.min_faces})", low=True))
    results.append(_result("face_count_high", nf, c.max_faces,
                           f"{nf} faces (maximum {c.max_faces})"))
    if len(f) == 0:
        why = "no faces to check" if nf == 0 else "no face has valid indices"
        for name, threshold in (("degenerate_faces", c.max_degenerate_share),
                                ("duplicate_faces", c.max_duplicate_share),
                                ("fragmented", c.max_fragment_share),
                                ("non_watertight", c.max_open_edge_share)):
            results.append(_result(name, 0.0, threshold, f"not measurable: {why}"))
        return results

    wv, wf = weld(v, f)
    area = _face_areas(wv, wf)
    results.append(_degenerate(area, diag, c))
    results.append(_duplicates(wf, c))
    edge_ids, edge_counts = _edges(wf, len(wv))
    results.append(_fragmented(wf, edge_ids, len(edge_counts), area, c))
    results.append(_watertight(wf, len(wv), edge_counts, c))
    return results


def _extents(points: np.ndarray) -> np.ndarray | None:
    with np.errstate(over="ignore"):  # +-1.7e308 overflows to inf: reported, not warned
        return points.max(axis=0) - points.min(axis=0) if len(points) else None


def _zero_extent(extents: np.ndarray | None, c: CurationConfig) -> CheckResult:
    if extents is None:
        return _result("zero_extent", 3, c.max_zero_extent_axes,
                       "no finite vertices, so no bounding box")
    flat = extents <= c.zero_extent_rel * extents.max()
    axes = ", ".join("xyz"[i] for i in np.flatnonzero(flat)) or "none"
    size = " x ".join(f"{e:.4g}" for e in extents)
    return _result("zero_extent", int(flat.sum()), c.max_zero_extent_axes,
                   f"bounding box {size}: zero extent along {int(flat.sum())} axes ({axes}); "
                   f"at most {c.max_zero_extent_axes} allowed")


def _face_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", over="ignore"):
        tri = v[f]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def _degenerate(area: np.ndarray, diag: float, c: CurationConfig) -> CheckResult:
    # NaN areas (non-finite corners) fail "> eps" and so count as degenerate.
    share = float(np.mean(~(area > c.degenerate_rel_area * diag**2)))
    return _result("degenerate_faces", share, c.max_degenerate_share,
                   f"{_pct(share)} of faces are degenerate (zero area) "
                   f"(threshold {_pct(c.max_degenerate_share)})")


def _unique_rows(rows: np.ndarray) -> np.ndarray:
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    return np.unique(rows.view(np.dtype((np.void, 24))).ravel()).view(np.int64).reshape(-1, 3)


def _duplicates(f: np.ndarray, c: CurationConfig) -> CheckResult:
    # Rotate each face so its smallest index leads: same-winding copies become equal rows.
    start = np.argmin(f, axis=1)
    rows = np.arange(len(f))[:, None]
    rotated = f[rows, (start[:, None] + np.arange(3)) % 3]
    same = 1 - len(_unique_rows(rotated)) / len(f)
    any_order = 1 - len(_unique_rows(np.sort(f, axis=1))) / len(f)
    return _result("duplicate_faces", same, c.max_duplicate_share,
                   f"{_pct(same)} of faces duplicate another with the same winding "
                   f"(threshold {_pct(c.max_duplicate_share)}); {_pct(any_order)} counting "
                   "reversed copies (double-sided surfaces, not scored)")


def _edges(f: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-face edge ids (F, 3) and how many faces use each unique edge."""
    a = f[:, [0, 1, 2]].ravel()
    b = f[:, [1, 2, 0]].ravel()
    keys = np.minimum(a, b) * nv + np.maximum(a, b)
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return inverse.reshape(-1, 3), counts


def _fragmented(f: np.ndarray, edge_ids: np.ndarray, n_edges: int, area: np.ndarray,
                c: CurationConfig) -> CheckResult:
    # Faces are connected through shared edges: a bipartite face-edge graph.
    nf = len(f)
    graph = coo_matrix((np.ones(3 * nf), (np.repeat(np.arange(nf), 3), nf + edge_ids.ravel())),
                       shape=(nf + n_edges, nf + n_edges))
    _, labels = connected_components(graph, directed=False)
    labels = np.unique(labels[:nf], return_inverse=True)[1].ravel()
    comp_area = np.sort(np.bincount(labels, weights=np.nan_to_num(area)))[::-1]
    total = comp_area.sum()
    share = float(1 - comp_area[:c.top_components].sum() / total) if total > 0 else 0.0
    return _result("fragmented", max(share, 0.0), c.max_fragment_share,
                   f"{len(comp_area)} connected components; {_pct(max(share, 0.0))} of the "
                   f"surface area lies outside the largest {c.top_components} "
                   f"(threshold {_pct(c.max_fragment_share)})")


def _watertight(f: np.ndarray, nv: int, counts: np.ndarray, c: CurationConfig) -> CheckResult:
    share = float(np.mean(counts != 2))
    boundary = float(np.mean(counts == 1))
    # The same measure once doubled faces (either winding) are merged, to tell a double-sided
    # closed surface from one with holes.
    single = _unique_rows(np.sort(f, axis=1))
    after = float(np.mean(_edges(single, nv)[1] != 2))
    return _result("non_watertight", share, c.max_open_edge_share,
                   f"{_pct(share)} of {len(counts)} edges are not shared by exactly two faces "
                   f"(threshold {_pct(c.max_open_edge_share)}): {_pct(boundary)} open, "
                   f"{_pct(share - boundary)} shared by more; {_pct(after)} once doubled "
                   "faces are merged")


# ------------------------------------------------------------------------------ class level

def shape_features(vertices: np.ndarray) -> dict:
    """Per-object inputs to ``class_outliers``: sorted-extent ratios and bbox diagonal.

    ``aspect_ratios`` is (middle/longest, shortest/longest) of the axis-aligned extents; ``scale``
    is the diagonal in source units. NaN where there is no finite, non-degenerate box.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    extents = _extents(v[np.isfinite(v).all(axis=1)])
    if extents is None:
        return {"aspect_ratios": (float("nan"), float("nan")), "scale": float("nan")}
    e = np.sort(extents)[::-1]
    with np.errstate(invalid="ignore", over="ignore"):
        ratios = (float(e[1] / e[0]), float(e[2] / e[0])) if e[0] > 0 else (float("nan"),) * 2
    return {"aspect_ratios": ratios, "scale": float(np.linalg.norm(extents))}


def _feature_vector(feat: Mapping | Sequence) -> np.ndarray:
    if isinstance(feat, Mapping):
        values = [*feat["aspect_ratios"], feat["scale"]]
    else:
        values = list(feat)
    return np.asarray(values, dtype=np.float64)


def class_outliers(features: Mapping[str, Mapping | Sequence], z_threshold: float = 5.0, *,
                   min_objects: int = 30, min_mad: float = 0.01,
                   population: str = "class") -> dict[str, list[CheckResult]]:
    """Flag objects whose shape is far from their class's: [aspect_outlier, scale_outlier] each.

    The default threshold (robust z > 5 rather than the textbook 3.5) is because classes are
    multi-modal: gliders and airliners, sectionals and loveseats are all normal airplanes and
    couches, and 3.5 flagged 8% of plausible generated airplanes; broken ShapeNet models (wrong
    units, a stray part far away) sit far beyond 5. Below `min_objects` (30) a class's median
    and MAD are too unstable to call anything an outlier (8 plausible couches gave z = 12).

    ``features`` maps object id to ``shape_features`` output or a tuple (ratio, ..., scale);
    pass one population at a time: one class of one source (scales are in source units), named
    by ``population`` in the reasons. Objects with NaN features are reported but never flagged here
    (the per-object checks already flag them) and are left out of the class statistics.
    """
    ids = list(features)
    if not ids:
        return {}
    x = np.stack([_feature_vector(features[i]) for i in ids])
    with np.errstate(divide="ignore", invalid="ignore"):
        logs = np.log(np.clip(x, 1e-12, None))
    usable = np.isfinite(logs).all(axis=1)
    out: dict[str, list[CheckResult]] = {i: [] for i in ids}
    if usable.sum() < min_objects:
        for i in ids:
            for name in OUTLIER_NAMES:
                out[i].append(_result(name, 0.0, z_threshold,
                                      f"{population} has {int(usable.sum())} objects with usable "
                                      f"features; {min_objects} needed for robust statistics"))
        return out
    median = np.median(logs[usable], axis=0)
    mad = np.maximum(np.median(np.abs(logs[usable] - median), axis=0), min_mad)
    z = 0.6745 * (logs - median) / mad
    typical = np.exp(median)
    for k, i in enumerate(ids):
        if not usable[k]:
            for name in OUTLIER_NAMES:
                out[i].append(_result(name, 0.0, z_threshold,
                                      "features unavailable (empty, flat or non-finite mesh)"))
            continue
        za = np.abs(z[k, :-1])
        ratios = ", ".join(f"{r:.3g}" for r in x[k, :-1])
        medians = ", ".join(f"{r:.3g}" for r in typical[:-1])
        out[i].append(_result("aspect_outlier", za.max(), z_threshold,
                              f"aspect ratios {ratios} vs {population} median {medians}: robust "
                              f"z-score {za.max():.2f} (threshold {z_threshold})"))
        zs = z[k, -1]
        out[i].append(_result("scale_outlier", abs(zs), z_threshold,
                              f"bounding-box diagonal {x[k, -1]:.4g} vs {population} median "
                              f"{typical[-1]:.4g}: robust z-score {zs:+.2f} "
                              f"(threshold {z_threshold})"))
    return out
