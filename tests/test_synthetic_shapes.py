"""Procedural shape families: determinism, mesh validity, score mapping, targets, and that the
count/presence attributes can be read back from the mesh alone by simple geometric probes."""
from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
import time

import numpy as np
import open3d as o3d
import pytest
from scipy import ndimage

from dataset.core.schema import get_class
from dataset.synthetic.shapes import (
    GeneratedShape, build, family, generate, generate_from_scores, scores_for,
)

CLASSES = ("couch", "car", "airplane")
N_PROBE = 100


@pytest.fixture(scope="module")
def shapes() -> dict[str, list[GeneratedShape]]:
    out, t0 = {}, time.perf_counter()
    for cls in CLASSES:
        out[cls] = [generate(cls, seed) for seed in range(N_PROBE)]
    out["_seconds_per_object"] = (time.perf_counter() - t0) / (N_PROBE * len(CLASSES))
    return out


def _digest(mesh) -> str:
    h = hashlib.sha256(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def _round_half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


# --------------------------------------------------------------------------------------------
# Mesh-only probes


def _scene(mesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene


def heightmap(mesh, step: float) -> np.ndarray:
    """Top-down height of the first surface hit on an (x, y) grid; -inf where nothing is."""
    lo, hi = mesh.bounds
    gx, gy = np.meshgrid(np.arange(lo[0] - step, hi[0] + step, step),
                         np.arange(lo[1] - step, hi[1] + step, step), indexing="ij")
    top = hi[2] + 1.0
    rays = np.zeros(gx.shape + (6,), np.float32)
    rays[..., 0], rays[..., 1], rays[..., 2], rays[..., 5] = gx, gy, top, -1.0
    t = _scene(mesh).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(t), top - t, -np.inf)


def couch_probe(mesh, step: float = 0.01) -> tuple[int, bool]:
    """(seat cushions, has arms). The seat level is the lowest height with a large flat
    patch; cushions are the separate flat tops there (gaps between cushions dip below it);
    arms are flat-ish areas 0.165..0.36 m above the seat that are not the backrest's edge."""
    h = heightmap(mesh, step)
    level = None
    for z in np.arange(0.2, 0.8, 0.005):
        flat = ndimage.binary_opening(np.abs(h - z) < 0.008, iterations=3)
        lab, k = ndimage.label(flat)
        if k and np.bincount(lab.ravel())[1:].max() * step ** 2 >= 0.06:
            level = z
            break
    assert level is not None, "no seat level found"
    tops = ndimage.binary_opening(np.abs(h - level) < 0.012, iterations=2)
    lab, _ = ndimage.label(tops)
    seats = int((np.bincount(lab.ravel())[1:] * step ** 2 >= 0.04).sum())
    high = h >= level + 0.36
    near_back = ndimage.binary_dilation(high, iterations=int(0.12 / step))
    band = (h >= level + 0.165) & (h < level + 0.36) & ~near_back
    band = ndimage.binary_opening(band, iterations=2)
    return seats, bool(band.sum() * step ** 2 >= 0.02)


def car_roof_light_probe(mesh, step: float = 0.025) -> bool:
    """A protrusion on the highest roof: height above a grey opening of the height map (which
    erases anything narrower than 0.4 m) within the roof region."""
    h = heightmap(mesh, step)
    h = np.where(np.isfinite(h), h, 0.0)
    k = int(round(0.4 / step))
    base = ndimage.grey_opening(h, size=(k, k))
    roof = ndimage.binary_dilation(base >= base.max() - 0.06, iterations=2)
    bump = (h - base > 0.06) & roof
    return bool(bump.sum() * step ** 2 >= 0.015)


def airplane_probe(mesh, h_rel: float = 0.0065) -> tuple[int, bool]:
    """(engines, has propeller). Solid occupancy from rays along X (parity, the mesh being
    watertight); eroding by 0.016 S (S = largest horizontal extent) removes wings, fins,
    pylons, struts and wheels, leaving the fuselage (largest blob) and one blob per engine
    pod. A propeller is a thin plate facing X (normals along X, < 0.009 S thick, free space
    behind) met first from the front; one at the very nose on the centre line is a nose
    engine, which merges with the fuselage and so is counted separately."""
    lo, hi = mesh.bounds
    S = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    h = h_rel * S
    ys = np.arange(lo[1] + h / 2, hi[1], h)
    zs = np.arange(lo[2] + h / 2, hi[2], h)
    gy, gz = np.meshgrid(ys, zs, indexing="ij")
    start = lo[0] - 1.0
    rays = np.zeros(gy.shape + (6,), np.float32)
    rays[..., 0], rays[..., 1], rays[..., 2], rays[..., 3] = start, gy, gz, 1.0
    res = _scene(mesh).list_intersections(o3d.core.Tensor(rays.reshape(-1, 6)))
    split = res["ray_splits"].numpy().astype(np.int64)
    x = res["t_hit"].numpy() + start
    nxa = np.abs(np.asarray(mesh.face_normals)[res["primitive_ids"].numpy().astype(np.int64), 0])
    ray = np.repeat(np.arange(len(split) - 1), np.diff(split))
    order = np.lexsort((x, ray))
    ray, x, nxa = ray[order], x[order], nxa[order]
    counts = np.diff(split)
    pos = np.arange(len(x)) - split[ray]
    even = counts[ray] % 2 == 0
    ent, ext = (pos % 2 == 0) & even, (pos % 2 == 1) & even
    nx = int(np.ceil((hi[0] - lo[0]) / h)) + 2
    i0 = np.clip(np.ceil((x[ent] - lo[0]) / h - 0.5).astype(int), 0, nx)
    i1 = np.clip(np.floor((x[ext] - lo[0]) / h - 0.5).astype(int) + 1, 0, nx)
    keep = i1 > i0
    diff = np.zeros((nx + 1, len(counts)), np.int32)
    np.add.at(diff, (i0[keep], ray[ent][keep]), 1)
    np.add.at(diff, (i1[keep], ray[ent][keep]), -1)
    occ = (np.cumsum(diff, axis=0)[:nx] > 0).reshape(nx, len(ys), len(zs))
    core = ndimage.distance_transform_edt(occ) * h > 0.016 * S
    lab, _ = ndimage.label(core)
    vols = np.sort(np.bincount(lab.ravel())[1:])[::-1] * h ** 3 / S ** 3
    pods = int((vols[1:] > 2e-6).sum())
    last = split[1:] - 1
    has = counts >= 2
    prev, prev2 = np.maximum(last - 1, 0), np.maximum(last - 2, 0)
    seg = np.where(has, x[last] - x[prev], np.inf)
    behind = np.where(counts >= 3, x[prev] - x[prev2], np.inf)
    thin = has & (nxa[last] > 0.95) & (nxa[prev] > 0.95) & (seg < 0.009 * S) & (behind > 0.01 * S)
    thin = thin.reshape(len(ys), len(zs))
    front_x = np.where(has, x[last], -np.inf).reshape(len(ys), len(zs))
    has_prop = thin.sum() * h * h / S ** 2 >= 0.0008
    yc = (lo[1] + hi[1]) / 2.0
    nose = thin & (front_x >= hi[0] - 0.08 * S) & (np.abs(ys - yc)[:, None] < 0.12 * S)
    nose_engine = nose.sum() * h * h / S ** 2 >= 0.0004
    return pods + int(nose_engine), bool(has_prop)


# --------------------------------------------------------------------------------------------
# API, determinism


@pytest.mark.parametrize("cls", CLASSES)
def test_generated_shape_fields(cls, shapes):
    g = shapes[cls][0]
    assert isinstance(g, GeneratedShape)
    assert (g.class_name, g.seed) == (cls, 0)
    assert json.loads(json.dumps(g.params)) == g.params
    assert list(g.scores) == get_class(cls).attribute_names
    for s in shapes[cls]:
        assert all(1.0 <= v <= 5.0 for v in s.scores.values()), s.scores
        assert s.scores == scores_for(cls, s.params)


@pytest.mark.parametrize("cls", CLASSES)
def test_same_seed_same_bytes_different_seed_differs(cls, shapes):
    again = generate(cls, 3)
    first = shapes[cls][3]
    assert again.mesh.vertices.tobytes() == first.mesh.vertices.tobytes()
    assert again.mesh.faces.tobytes() == first.mesh.faces.tobytes()
    assert again.params == first.params and again.scores == first.scores
    digests = {_digest(s.mesh) for s in shapes[cls][:20]}
    assert len(digests) == 20


def test_deterministic_across_processes(shapes):
    code = ("import hashlib, numpy as np\n"
            "from dataset.synthetic.shapes import generate\n"
            "for c in ('couch', 'car', 'airplane'):\n"
            "    m = generate(c, 7).mesh\n"
            "    h = hashlib.sha256(np.ascontiguousarray(m.vertices, dtype=np.float64).tobytes())\n"
            "    h.update(np.ascontiguousarray(m.faces, dtype=np.int64).tobytes())\n"
            "    print(h.hexdigest())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == [_digest(shapes[c][7].mesh) for c in CLASSES]


@pytest.mark.parametrize("cls", CLASSES)
def test_rebuild_from_json_params_is_identical(cls, shapes):
    for g in shapes[cls][:5]:
        mesh = build(cls, json.loads(json.dumps(g.params)))
        assert _digest(mesh) == _digest(g.mesh)


def test_bad_inputs_are_rejected():
    with pytest.raises(KeyError):
        generate("bicycle", 0)
    with pytest.raises(ValueError):
        generate("car", -1)
    with pytest.raises(KeyError):
        generate_from_scores("car", {"wheels": 3.0}, 0)


def test_generation_is_fast(shapes):
    assert shapes["_seconds_per_object"] < 0.3


# --------------------------------------------------------------------------------------------
# Mesh quality and frame


@pytest.mark.parametrize("cls", CLASSES)
def test_meshes_are_clean_single_solids(cls, shapes):
    for g in shapes[cls]:
        m = g.mesh
        assert np.isfinite(m.vertices).all()
        assert m.is_watertight and m.is_winding_consistent, g.seed
        assert m.body_count == 1, g.seed
        assert m.volume > 0
        assert m.nondegenerate_faces().all(), g.seed
        assert len(np.unique(np.sort(m.faces, axis=1), axis=0)) == len(m.faces)
        assert 250 <= len(m.faces) <= 30000, (g.seed, len(m.faces))
        assert abs(m.bounds[0][2]) < 1e-6  # rests on z = 0


def test_canonical_frame(shapes):
    for g in shapes["car"][:30]:
        ext = g.mesh.extents
        assert ext[0] > ext[1] > 0.5 * ext[2]          # long along X, wide along Y
    for g in shapes["airplane"][:30]:
        v = g.mesh.vertices
        top = v[v[:, 2] > v[:, 2].max() - 0.05 * g.mesh.extents[2]]
        assert top[:, 0].mean() < g.mesh.centroid[0]   # the fin is at the rear (-X)
        assert abs(v[:, 1].min() + v[:, 1].max()) < 1e-6  # left/right symmetric
    straight = [g for g in shapes["couch"] if g.params["layout"] == "straight"]
    for g in straight[:30]:
        v = g.mesh.vertices
        top = v[v[:, 2] > v[:, 2].max() - 0.1]
        assert top[:, 0].mean() < g.mesh.bounds.mean(axis=0)[0]  # the back is at -X


# --------------------------------------------------------------------------------------------
# Scores


@pytest.mark.parametrize("cls", CLASSES)
def test_sampled_scores_cover_the_scale(cls):
    fam = family(cls)
    names = get_class(cls).attribute_names
    values = {n: [] for n in names}
    for seed in range(400):
        sc = scores_for(cls, fam.sample_params(np.random.default_rng(seed)))
        for n in names:
            values[n].append(sc[n])
    for n, v in values.items():
        v = np.asarray(v)
        levels = set(np.floor(v + 0.5).astype(int))
        assert levels == {1, 2, 3, 4, 5}, (n, levels)
        assert (np.abs(v - np.round(v)) > 0.15).mean() > 0.15, n   # intermediate values


@pytest.mark.parametrize("cls", CLASSES)
def test_generate_from_scores_reproduces_generated_scores(cls, shapes):
    names = get_class(cls).attribute_names
    counts = [a.name for a in get_class(cls).attributes if a.kind == "count"]
    errors = []
    for g in shapes[cls][:25]:
        proxy = generate_from_scores(cls, g.scores, seed=1000 + g.seed)
        for n in names:
            errors.append(abs(proxy.scores[n] - g.scores[n]))
        for n in counts:
            assert _round_half_up(proxy.scores[n]) == _round_half_up(g.scores[n])
        assert proxy.mesh.is_watertight
    errors = np.asarray(errors)
    assert (errors <= 0.05).mean() >= 0.95 and errors.max() <= 0.6


def _built_counts(cls: str, params: dict) -> dict[str, int]:
    """Count attributes as scale levels (1..5) straight from what was built."""
    if cls == "couch":
        return {"seats": min(params["n_seats"], 5)}
    if cls == "car":
        return {"seats": params["seat_category"]}
    return {"engines": 1 + min(params["n_engines"], 4), "seats": 1 + min(params["seat_count"], 4)}


@pytest.mark.parametrize("cls", CLASSES)
def test_generate_from_scores_builds_the_target_counts(cls):
    names = get_class(cls).attribute_names
    rng = np.random.default_rng(11)
    for i in range(30):
        targets = {n: float(rng.uniform(1.0, 5.0)) for n in names}
        g = generate_from_scores(cls, targets, seed=i)
        for n, level in _built_counts(cls, g.params).items():
            assert level == _round_half_up(targets[n]), (n, targets[n], g.params)
            assert _round_half_up(g.scores[n]) == level
    partial = generate_from_scores(cls, {names[0]: 1.0}, seed=0)
    assert partial.scores[names[0]] <= 1.5


def test_generate_from_scores_follows_independent_attributes():
    rng = np.random.default_rng(5)
    direct = {"couch": ("arms", "plush_understuffed", "simple_ornate"),
              "car": ("curvy_boxy", "fast_slow", "luxury_economy", "emergency"),
              "airplane": ("rounded_angular", "commercial_military", "historical_modern")}
    for cls, attrs in direct.items():
        for i in range(10):
            targets = {a: float(rng.uniform(1.0, 5.0)) for a in attrs}
            got = generate_from_scores(cls, targets, seed=i).scores
            for a in attrs:
                tol = 0.21 if a == "emergency" else 0.01  # emergency has a 3.4..3.6 gap
                assert abs(got[a] - targets[a]) <= tol, (cls, a, targets[a], got[a])


# --------------------------------------------------------------------------------------------
# Attributes recoverable from the mesh alone


def _accuracy(pairs: list[tuple[object, object]]) -> float:
    return float(np.mean([a == b for a, b in pairs]))


def test_couch_seats_and_arms_from_mesh(shapes):
    seats, arms = [], []
    for g in shapes["couch"]:
        n, has_arms = couch_probe(g.mesh)
        seats.append((n, g.params["n_seats"]))
        arms.append((has_arms, g.scores["arms"] >= 3.0))
    assert len({b for _, b in seats}) >= 5
    assert {b for _, b in arms} == {True, False}
    assert _accuracy(seats) >= 0.9
    assert _accuracy(arms) >= 0.9


def test_car_emergency_light_from_mesh(shapes):
    pairs = [(car_roof_light_probe(g.mesh), g.scores["emergency"] < 3.5) for g in shapes["car"]]
    assert sum(b for _, b in pairs) >= 8 and sum(not b for _, b in pairs) >= 8
    assert _accuracy(pairs) >= 0.9


def test_airplane_engines_and_propeller_from_mesh(shapes):
    engines, props = [], []
    for g in shapes["airplane"]:
        n, prop = airplane_probe(g.mesh)
        engines.append((min(n, 4), _round_half_up(g.scores["engines"]) - 1))
        props.append((prop, g.scores["propeller_jet"] < 3.0))
    assert len({b for _, b in engines}) == 5
    assert {b for _, b in props} == {True, False}
    assert _accuracy(engines) >= 0.9
    assert _accuracy(props) >= 0.9


@pytest.mark.parametrize("cls", CLASSES)
def test_generated_meshes_pass_the_curation_checks(cls):
    from dataset.curation.checks import run_checks
    for seed in range(150):
        m = generate(cls, seed).mesh
        flagged = [c.reason for c in run_checks(m.vertices, m.faces) if c.flagged]
        assert not flagged, (seed, flagged)
