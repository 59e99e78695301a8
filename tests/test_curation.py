"""Scored curation checks (dataset/curation/checks.py): each fires on a mesh built to trip it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from dataset.curation.checks import (CHECK_NAMES, CurationConfig, class_outliers, run_checks,
                              shape_features)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
FIXTURE = (SHARED / "fixtures/shapenet/v2/02691156/a0d3a490ee1b74762a4947824596dce3"
           / "models/model_normalized.obj")


def checks(vertices, faces, **config) -> dict:
    results = run_checks(vertices, faces, CurationConfig(**config))
    assert [r.name for r in results] == list(CHECK_NAMES)
    return {r.name: r for r in results}


def flagged(vertices, faces, **config) -> set[str]:
    return {name for name, r in checks(vertices, faces, **config).items() if r.flagged}


@pytest.fixture
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3)  # 1280 faces, closed, one piece


def test_clean_meshes_are_quiet(sphere):
    assert flagged(sphere.vertices, sphere.faces) == set()
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    assert flagged(box.vertices, box.faces, min_faces=12) == set()


def test_empty():
    result = checks(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    assert result["empty"].flagged and "0 vertices and 0 faces" in result["empty"].reason
    assert "not measurable" in result["degenerate_faces"].reason
    assert checks(np.zeros((3, 3)), [])["empty"].flagged  # vertices but no faces


def test_invalid_indices(sphere):
    faces = np.vstack([sphere.faces, [[0, 1, 99999]]])
    result = checks(sphere.vertices, faces)
    bad = result["invalid_indices"]
    assert bad.flagged and "1 of 1281 faces" in bad.reason
    assert not result["non_watertight"].flagged  # the bad face is left out, the rest is closed


def test_non_finite_reports_without_crashing(sphere):
    v = sphere.vertices.copy()
    v[:5] = np.nan
    v[5] = np.inf
    result = checks(v, sphere.faces)
    assert result["non_finite"].flagged and "6 of 642 vertices" in result["non_finite"].reason
    assert not result["zero_extent"].flagged  # computed from the finite vertices
    assert result["degenerate_faces"].score > 0  # faces at NaN corners have no area
    all_nan = checks(np.full((3, 3), np.nan), [[0, 1, 2]])
    assert all_nan["non_finite"].score == 1.0 and all_nan["zero_extent"].flagged


def test_zero_extent_flat_mesh():
    plane = trimesh.creation.box(extents=(1.0, 1.0, 0.0))
    result = checks(plane.vertices, plane.faces, min_faces=1)["zero_extent"]
    assert result.flagged and "along 1 axes (z)" in result.reason
    assert checks(np.zeros((3, 3)), [[0, 1, 2]])["zero_extent"].score == 3


def test_face_count_bounds(sphere):
    box = trimesh.creation.box()
    low = checks(box.vertices, box.faces)["face_count_low"]
    assert low.flagged and low.reason == "12 faces (minimum 50)"
    assert "face_count_high" in flagged(sphere.vertices, sphere.faces, max_faces=1000)
    assert "face_count_high" not in flagged(sphere.vertices, sphere.faces)


def test_degenerate_faces(sphere):
    collapsed = np.repeat(sphere.faces[:, :1], 3, axis=1)[:750]  # (a, a, a): zero area
    sliver = np.array([[0, 1, 1]] * 3)
    result = checks(sphere.vertices, np.vstack([sphere.faces, collapsed, sliver]))
    share = result["degenerate_faces"]
    assert share.flagged and share.reason.startswith("37% of faces are degenerate")


def test_duplicate_faces(sphere):
    doubled = checks(sphere.vertices, np.vstack([sphere.faces, sphere.faces]))["duplicate_faces"]
    assert doubled.flagged and doubled.score == pytest.approx(0.5)
    # Rotated copies are the same face; reversed copies (double-sided) are reported, not scored.
    rotated = np.vstack([sphere.faces, np.roll(sphere.faces, 1, axis=1)])
    assert checks(sphere.vertices, rotated)["duplicate_faces"].flagged
    two_sided = checks(sphere.vertices, np.vstack([sphere.faces, sphere.faces[:, ::-1]]))
    assert not two_sided["duplicate_faces"].flagged
    assert "50% counting reversed copies" in two_sided["duplicate_faces"].reason


def test_duplicates_found_across_unwelded_vertices(sphere):
    soup = sphere.vertices[sphere.faces].reshape(-1, 3)  # every corner its own vertex
    faces = np.arange(len(soup)).reshape(-1, 3)
    result = checks(np.vstack([soup, soup]), np.vstack([faces, faces + len(soup)]))
    assert result["duplicate_faces"].score == pytest.approx(0.5)


def test_fragmented():
    rng = np.random.default_rng(1)
    parts = [trimesh.creation.icosphere(subdivisions=1).apply_translation(rng.uniform(-9, 9, 3) * 3)
             for _ in range(30)]
    debris = trimesh.util.concatenate(parts)
    result = checks(debris.vertices, debris.faces)["fragmented"]
    assert result.flagged and result.reason.startswith("30 connected components")
    assert result.score == pytest.approx(2 / 3, abs=0.01)
    # A few large parts (body and wheels) are not fragmentation.
    assert not checks(debris.vertices, debris.faces, top_components=30)["fragmented"].flagged


def test_unwelded_soup_is_not_fragmented(sphere):
    soup = sphere.vertices[sphere.faces].reshape(-1, 3)
    result = checks(soup, np.arange(len(soup)).reshape(-1, 3))
    fragmented = result["fragmented"]
    assert not fragmented.flagged and "1 connected components" in fragmented.reason
    assert not result["non_watertight"].flagged


def test_non_watertight(sphere):
    open_half = sphere.faces[sphere.triangles_center[:, 2] > 0]
    result = checks(sphere.vertices, open_half)["non_watertight"]
    assert result.flagged and "open" in result.reason
    two_sided = checks(sphere.vertices, np.vstack([sphere.faces, sphere.faces[:, ::-1]]))
    assert two_sided["non_watertight"].flagged  # every edge shared by four faces
    assert "0% once doubled faces are merged" in two_sided["non_watertight"].reason


def test_bad_shapes_are_a_programming_error():
    with pytest.raises(ValueError, match=r"expected vertices \(V, 3\)"):
        run_checks(np.zeros((4, 2)), [[0, 1, 2]])


def test_real_shapenet_model_flags_only_non_watertight():
    if not FIXTURE.is_file():
        pytest.skip(f"ShapeNet fixture not found at {FIXTURE} (../shared is absent in this clone)")
    from dataset.sources.mesh_io import load_mesh

    mesh = load_mesh(FIXTURE, SHARED)
    assert flagged(mesh.vertices, mesh.faces) == {"non_watertight"}


# ------------------------------------------------------------------------------ class level

def test_shape_features():
    box = trimesh.creation.box(extents=(1.0, 4.0, 2.0))
    feats = shape_features(box.vertices)
    assert feats["aspect_ratios"] == pytest.approx((0.5, 0.25))
    assert feats["scale"] == pytest.approx(np.sqrt(21))
    assert np.isnan(shape_features(np.zeros((0, 3)))["scale"])
    assert np.isnan(shape_features(np.zeros((4, 3)))["aspect_ratios"][0])


def _airplanes(n: int = 30) -> dict[str, dict]:
    rng = np.random.default_rng(7)
    return {f"plane{i:02d}": {"aspect_ratios": (0.8 * rng.uniform(0.9, 1.1),
                                                0.2 * rng.uniform(0.9, 1.1)),
                              "scale": rng.uniform(0.95, 1.05)} for i in range(n)}


def test_class_outliers_flag_only_the_planted_ones():
    feats = _airplanes()
    feats["pencil"] = {"aspect_ratios": (0.05, 0.04), "scale": 1.0}  # far too thin
    feats["giant"] = (0.8, 0.2, 120.0)  # tuple form; in centimetres instead of unit scale
    result = class_outliers(feats)
    hits = {(oid, r.name) for oid, rs in result.items() for r in rs if r.flagged}
    assert hits == {("pencil", "aspect_outlier"), ("giant", "scale_outlier")}
    giant = {r.name: r for r in result["giant"]}["scale_outlier"]
    assert giant.score > 3.5 and "+" in giant.reason and "120" in giant.reason


def test_class_outliers_skip_unusable_and_small_classes():
    feats = _airplanes()
    feats["broken"] = shape_features(np.full((3, 3), np.nan))
    result = class_outliers(feats)
    assert not any(r.flagged for r in result["broken"])
    assert "features unavailable" in result["broken"][0].reason
    few = class_outliers(dict(list(_airplanes().items())[:5]) | {"x": (0.01, 0.01, 999.0)})
    assert not any(r.flagged for rs in few.values() for r in rs)
    assert "30 needed" in few["x"][0].reason
    assert class_outliers({}) == {}


def test_identical_scales_do_not_make_rounding_an_outlier():
    feats = {f"m{i}": (0.5, 0.2, 1.0) for i in range(40)}  # ShapeNet v2: every diagonal is 1
    feats["rounded"] = (0.5, 0.2, 1.0 + 1e-6)
    feats["unnormalized"] = (0.5, 0.2, 1.5)
    hits = {oid for oid, rs in class_outliers(feats).items() for r in rs if r.flagged}
    assert hits == {"unnormalized"}
