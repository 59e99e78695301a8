import math

import numpy as np
import pytest
import trimesh

from dataset.core.codec import load_npz, npz_bytes
from dataset.geometry.render import (
    Camera,
    camera_arrays,
    render_depth,
    render_shaded,
    sample_views,
    view_label,
)

BOX = trimesh.creation.box()  # unit cube centred at the origin
N = 65  # odd, so the centre pixel's ray is the optical axis
C = N // 2


def _cam(az, el=0.0, d=2.0, roll=0.0, fov=40.0):
    return Camera(az, el, d, roll, N, N, fov)


@pytest.mark.parametrize("az, el", [(0, 0), (90, 0), (180, 0), (270, 0), (0, 90), (123, -90), (-90, 0)])
@pytest.mark.parametrize("d", [1.5, 3.0])
def test_cube_depth_on_axes_is_distance_minus_half(az, el, d):
    depth = render_depth(BOX.vertices, BOX.faces, [_cam(az, el, d, roll=17.0)])
    assert depth.shape == (1, N, N) and depth.dtype == np.float32
    assert depth[0, C, C] == pytest.approx(d - 0.5, abs=1e-5)


def test_depth_is_z_depth_not_ray_length():
    depth = render_depth(BOX.vertices, BOX.faces, [_cam(0, d=2.0, fov=60)])[0]
    face = depth[depth > 0]
    # The whole visible front face is the plane x = 0.5: constant z-depth.
    np.testing.assert_allclose(face, 1.5, atol=1e-5)
    assert face.size > 0.2 * N * N


def test_cube_edge_and_background():
    d = 2.0
    depth = render_depth(BOX.vertices, BOX.faces, [_cam(45, d=d)])[0]
    assert depth[C, C] == pytest.approx(d - math.sqrt(0.5), abs=1e-4)  # the vertical edge
    assert depth[0, 0] == 0.0 and depth[-1, -1] == 0.0


def test_image_orientation_follows_the_canonical_frame():
    # A marker cube on the object's left (+Y) and above (+Z), seen from the front.
    marker = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    marker.apply_translation((0.0, 0.3, 0.2))
    depth = render_depth(marker.vertices, marker.faces, [_cam(0, d=2.0)])[0]
    v, u = np.argwhere(depth > 0).mean(axis=0)
    assert u > C + 5  # left side of the object appears on the image's right
    assert v < C - 5  # up is up (image rows grow downward)
    # Positive roll turns the picture counter-clockwise: the marker moves from upper right to upper left.
    depth = render_depth(marker.vertices, marker.faces, [_cam(0, d=2.0, roll=90)])[0]
    v, u = np.argwhere(depth > 0).mean(axis=0)
    assert u < C - 5 and v < C - 5


def test_backprojection_lands_on_the_cube_surface():
    cams = [_cam(30, 25, 2.5, roll=10), _cam(200, -40, 2.0)]
    depth = render_depth(BOX.vertices, BOX.faces, cams)
    for cam, img in zip(cams, depth):
        v, u = np.nonzero(img)
        pix = np.stack([u + 0.5, v + 0.5, np.ones_like(u, dtype=float)])
        pts_cam = np.linalg.inv(cam.intrinsics()) @ pix * img[v, u]
        e = cam.extrinsic()
        pts = (e[:3, :3].T @ (pts_cam - e[:3, 3:4])).T
        np.testing.assert_allclose(np.abs(pts).max(axis=1), 0.5, atol=1e-4)


def test_extrinsic_is_a_proper_look_at_pose():
    for cam in sample_views(20, seed=4, elevation_range=(-90, 90), roll_jitter_deg=30):
        e = cam.extrinsic()
        np.testing.assert_allclose(e[:3, :3] @ e[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(e[:3, :3]) == pytest.approx(1.0)
        np.testing.assert_allclose(e[:3, :3] @ cam.position() + e[:3, 3], 0.0, atol=1e-12)
        np.testing.assert_allclose(e[:3, 3], [0.0, 0.0, cam.distance], atol=1e-12)  # origin on axis
    k = _cam(0, fov=90).intrinsics()
    assert k[0, 0] == pytest.approx(N / 2) and k[0, 2] == N / 2 and k[1, 2] == N / 2


def test_batch_equals_single_views():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    mesh = trimesh.util.concatenate([mesh, trimesh.creation.box(extents=(0.8, 0.2, 0.1))])
    cams = sample_views(6, seed=1, width=48, height=40, roll_jitter_deg=20)
    batch = render_depth(mesh.vertices, mesh.faces, cams)
    assert batch.shape == (6, 40, 48)
    singles = np.stack([render_depth(mesh.vertices, mesh.faces, [c])[0] for c in cams])
    np.testing.assert_array_equal(batch, singles)
    assert not np.array_equal(batch[0], batch[1])  # different views really differ


def test_mixed_image_sizes_rejected():
    with pytest.raises(ValueError, match="image size"):
        render_depth(BOX.vertices, BOX.faces, [Camera(0, width=10, height=10), Camera(0, width=12, height=10)])


@pytest.mark.parametrize(
    "az, label",
    [(0, "front"), (22.5, "front"), (22.6, "front-side"), (-30, "front-side"), (67.5, "front-side"),
     (90, "side"), (270, "side"), (112.5, "side"), (130, "side-rear"), (210, "side-rear"), (200, "rear"),
     (157.6, "rear"), (180, "rear"), (190, "rear"), (337.5, "front"), (360 + 45, "front-side")],
)
def test_view_label(az, label):
    assert view_label(az) == label


def test_sample_views_cover_the_sphere_band():
    cams = sample_views(40, seed=7, elevation_range=(-10, 60), distance=(2.0, 3.0), roll_jitter_deg=5)
    assert len(cams) == 40
    el = np.array([c.elevation_deg for c in cams])
    assert el.min() >= -10 and el.max() <= 60 and el.std() > 10
    assert all(2.0 <= c.distance <= 3.0 and abs(c.roll_deg) <= 5 for c in cams)
    labels = [view_label(c.azimuth_deg) for c in cams]
    assert set(labels) == {"front", "front-side", "side", "side-rear", "rear"}
    # Even coverage: no 45-degree azimuth sector is empty.
    sectors = np.bincount((np.array([c.azimuth_deg for c in cams]) // 45).astype(int), minlength=8)
    assert sectors.min() >= 2
    assert sample_views(40, seed=7, elevation_range=(-10, 60), distance=(2.0, 3.0), roll_jitter_deg=5) == cams
    assert sample_views(40, seed=8) != sample_views(40, seed=7)


def test_npz_blob_roundtrip():
    cams = sample_views(4, seed=2, width=32, height=32)
    ref = render_depth(BOX.vertices, BOX.faces, cams)
    data = load_npz(npz_bytes({"depth": ref.astype(np.float16), **camera_arrays(cams)}))
    np.testing.assert_allclose(data["depth"], ref, rtol=1e-3)
    assert data["intrinsics"].shape == (4, 3, 3) and data["extrinsics"].shape == (4, 4, 4)
    np.testing.assert_allclose(data["azimuth_deg"], [c.azimuth_deg for c in cams], rtol=1e-6)
    np.testing.assert_allclose(data["extrinsics"][2], cams[2].extrinsic(), atol=1e-6)
    f16 = render_depth(BOX.vertices, BOX.faces, cams, dtype=np.float16)
    assert f16.dtype == np.float16 and np.array_equal(f16, ref.astype(np.float16))


def test_render_shaded_turntable():
    imgs = render_shaded(BOX.vertices * 0.5, BOX.faces, k=4, size=40)
    assert imgs.shape == (4, 40, 40) and imgs.dtype == np.uint8
    assert (imgs[:, 0, 0] == 255).all()  # light background
    centre = imgs[:, 20, 20]
    assert (centre < 250).all() and (centre > 40).all()
    # Head-on view of a face is brighter than a grazing one.
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    img = render_shaded(sphere.vertices, sphere.faces, k=1, size=64, elevation_deg=0)[0]
    assert int(img[32, 32]) > int(img[32, 32 - 13]) + 10


def test_culling_to_the_projected_box_changes_nothing():
    from dataset.geometry.render import build_scene, cast_depth

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    mesh = trimesh.util.concatenate([mesh, trimesh.creation.box(extents=(0.1, 0.9, 0.05))])
    v = mesh.vertices + [0.05, -0.02, 0.1]
    cams = sample_views(12, seed=3, width=50, height=40, roll_jitter_deg=40, distance=(0.9, 3.0))
    cams.append(Camera(10, 5, 0.2, 0, 50, 40))  # camera inside the bounding box
    cams.append(Camera(0, 0, 2.0, 0, 50, 40, fov_deg=10))  # object overfills the image
    scene = build_scene(v, mesh.faces)
    full = cast_depth(scene, cams)
    culled = cast_depth(scene, cams, (v.min(0), v.max(0)))
    np.testing.assert_array_equal(culled, full)
    assert (full > 0).any(axis=(1, 2)).all()
    np.testing.assert_array_equal(render_depth(v, mesh.faces, cams), full)
