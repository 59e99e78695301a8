import itertools
from pathlib import Path

import numpy as np
import pytest

from dataset.geometry.frames import SOURCE_ROTATIONS, axes_matrix, to_canonical
from dataset.geometry.normalize import normalize

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PLANE = SHARED / "fixtures/shapenet/v2/02691156/a0d3a490ee1b74762a4947824596dce3/models/model_normalized.obj"


def _plane_vertices() -> np.ndarray:
    if not PLANE.exists():
        pytest.skip(f"ShapeNet fixture not found at {PLANE} (../shared is absent in a fresh clone)")
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.load(PLANE, force="mesh", process=False)
    return normalize(to_canonical(mesh.vertices, "shapenet"))[0]


def test_shapenet_mapping_is_y_up_minus_z_front():
    rot = SOURCE_ROTATIONS["shapenet"]
    # source +Y (up) -> canonical +Z, source -Z (front) -> canonical +X, source -X -> canonical +Y.
    np.testing.assert_array_equal(rot @ [0, 1, 0], [0, 0, 1])
    np.testing.assert_array_equal(rot @ [0, 0, -1], [1, 0, 0])
    np.testing.assert_array_equal(rot @ [-1, 0, 0], [0, 1, 0])


def test_all_axis_pairs_give_proper_rotations():
    specs = [s + a for s in "+-" for a in "xyz"]
    count = 0
    for up, front in itertools.product(specs, specs):
        if up[1] == front[1]:
            with pytest.raises(ValueError, match="perpendicular"):
                axes_matrix(up, front)
            continue
        r = axes_matrix(up, front)
        np.testing.assert_allclose(r @ r.T, np.eye(3))
        assert np.linalg.det(r) == pytest.approx(1.0)  # never a mirror
        # the named source axes land on canonical up / front
        u = np.zeros(3); u["xyz".index(up[1])] = 1 if up[0] == "+" else -1
        f = np.zeros(3); f["xyz".index(front[1])] = 1 if front[0] == "+" else -1
        np.testing.assert_array_equal(r @ u, [0, 0, 1])
        np.testing.assert_array_equal(r @ f, [1, 0, 0])
        count += 1
    assert count == 24


def test_bad_specs_and_sources_rejected():
    with pytest.raises(ValueError):
        axes_matrix("up", "-z")
    with pytest.raises(ValueError):
        axes_matrix("+-y", "-z")
    with pytest.raises(ValueError, match="unknown source"):
        to_canonical(np.zeros((1, 3)), "blender")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        to_canonical(np.zeros((3,)), "procedural")


def test_procedural_is_identity_and_unsigned_axis_means_plus():
    v = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_array_equal(to_canonical(v, "procedural"), v)
    np.testing.assert_array_equal(axes_matrix("y", "z"), axes_matrix("+y", "+z"))


def test_fixture_airplane_nose_points_plus_x_and_fin_up():
    v = _plane_vertices()
    # Wingspan is the longest extent and runs across (Y); the fuselage runs along X.
    ext = v.max(0) - v.min(0)
    assert ext[1] == pytest.approx(1.0) and ext[0] < 0.7 and ext[2] < 0.2
    # The vertical fin is the highest geometry and sits at the rear (negative X).
    top = v[v[:, 2] > v[:, 2].max() - 0.03]
    assert top[:, 0].mean() < 0.7 * v[:, 0].min()  # rear 15% of the fuselage
    assert np.abs(top[:, 1]).max() < 0.1  # on the centreline, not a wingtip
    # The nose is a narrow point on the centreline at +X.
    nose = v[v[:, 0] > v[:, 0].max() - 0.03]
    assert np.abs(nose[:, 1]).max() < 0.05
    # Swept wings: wingtips lie behind the wing roots (toward -X).
    tips = v[np.abs(v[:, 1]) > 0.45]
    roots = v[(np.abs(v[:, 1]) > 0.08) & (np.abs(v[:, 1]) < 0.12) & (np.abs(v[:, 2]) < 0.03)]
    assert tips[:, 0].max() < roots[:, 0].max()
