"""Discovery, defensive loading and storage encoding of meshes (dataset/sources/mesh_io.py)."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from dataset.sources import mesh_io
from dataset.core.codec import mesh_checksum, pack_mesh, unpack_mesh
from dataset.geometry.weld import weld
from dataset.sources.mesh_io import MeshLoadError, discover, load_mesh

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MODEL_ID = "a0d3a490ee1b74762a4947824596dce3"
FIXTURE = SHARED / "fixtures/shapenet/v2/02691156" / MODEL_ID / "models/model_normalized.obj"
AIRPLANE = "02691156"


@pytest.fixture(scope="module")
def fixture_bytes() -> bytes:
    if not FIXTURE.is_file():
        pytest.skip(f"ShapeNet fixture not found at {FIXTURE} (../shared is absent in this clone)")
    return FIXTURE.read_bytes()


def write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def load_error(path: Path, root: Path, **kw) -> str:
    with pytest.raises(MeshLoadError) as info:
        load_mesh(path, root, **kw)
    message = str(info.value)
    assert message.startswith(str(path)), message  # every message names the file
    return message


def export(mesh: trimesh.Trimesh | trimesh.Scene, file_type: str, **kw) -> bytes:
    data = mesh.export(file_type=file_type, **kw)
    return data.encode() if isinstance(data, str) else data


# ---------------------------------------------------------------------------------- discovery

def test_shapenet_v2_tree_discovered_and_loaded(tmp_path, fixture_bytes):
    path = write(tmp_path / AIRPLANE / MODEL_ID / "models/model_normalized.obj", fixture_bytes)
    (sources,) = list(discover(tmp_path, "shapenet"))
    assert (sources.object_id, sources.class_name, sources.path, sources.layout) == (
        MODEL_ID, "airplane", path, "shapenet_v2")
    mesh = load_mesh(sources.path, tmp_path)
    assert mesh.faces.shape == (9402, 3) and mesh.faces.dtype == np.int64
    assert mesh.vertices.dtype == np.float64 and np.isfinite(mesh.vertices).all()
    # Welding undoes trimesh's per-normal splits: about the file's own 1626 positions remain.
    assert len(mesh.vertices) == len(np.unique(mesh.vertices, axis=0)) <= 1626
    assert np.allclose(np.linalg.norm(np.ptp(mesh.vertices, axis=0)), 1.0, atol=1e-6)
    # A synset folder works as the root too.
    assert [s.object_id for s in discover(tmp_path / AIRPLANE, "shapenet")] == [MODEL_ID]


def test_shapenet_v1_tree(tmp_path, fixture_bytes):
    write(tmp_path / AIRPLANE / MODEL_ID / "model.obj", fixture_bytes)
    (source,) = discover(tmp_path, "shapenet", "airplane")
    assert source.layout == "shapenet_v1" and source.path.name == "model.obj"
    assert load_mesh(source.path, tmp_path).faces.shape == (9402, 3)


def test_shapenet_unknown_synset_and_empty_model_dir_reported(tmp_path):
    cube = export(trimesh.creation.box(), "obj")
    write(tmp_path / AIRPLANE / "good" / "model.obj", cube)
    write(tmp_path / "03001627" / "chair1" / "model.obj", cube)  # chairs: not in the schema
    (tmp_path / AIRPLANE / "hollow").mkdir()
    skipped: list[tuple[Path, str]] = []
    found = list(discover(tmp_path, "shapenet", on_skip=lambda p, r: skipped.append((p, r))))
    assert [s.object_id for s in found] == ["good"]
    reasons = {p.name: r for p, r in skipped}
    assert "unknown synset 03001627" in reasons["03001627"]
    assert "neither model.obj" in reasons["hollow"]
    assert list(discover(tmp_path, "shapenet", "car")) == []  # a class filter, not an error


def test_shapenet_bad_roots(tmp_path):
    with pytest.raises(ValueError, match="no ShapeNet synset folders"):
        discover(tmp_path, "shapenet")
    (tmp_path / AIRPLANE).mkdir()
    with pytest.raises(ValueError, match="is not class 'car'"):
        discover(tmp_path / AIRPLANE, "shapenet", "car")
    with pytest.raises(ValueError, match="not a directory"):
        discover(tmp_path / "missing", "shapenet")
    with pytest.raises(ValueError, match="unknown layout 'zip'"):
        discover(tmp_path, "zip")


def test_files_layout_ids_and_class(tmp_path, fixture_bytes):
    write(tmp_path / "plane.obj", fixture_bytes)
    write(tmp_path / "nested" / "plane.obj", fixture_bytes)
    write(tmp_path / "twin.obj", export(trimesh.creation.box(), "obj"))
    write(tmp_path / "twin.stl", export(trimesh.creation.box(), "stl"))
    write(tmp_path / "notes.txt", "not a mesh")
    write(tmp_path / ".hidden" / "x.obj", "v 0 0 0")
    with pytest.raises(ValueError, match="needs class_name"):
        discover(tmp_path, "files")
    with pytest.raises(KeyError, match="unknown class"):
        discover(tmp_path, "files", "spaceship")
    found = list(discover(tmp_path, "files", "airplane"))
    assert sorted(s.object_id for s in found) == ["nested/plane", "plane", "twin.obj", "twin.stl"]
    assert {s.class_name for s in found} == {"airplane"} and {s.layout for s in found} == {"files"}
    ids = [s.object_id for s in discover(tmp_path, "files", "airplane")]
    assert ids == [s.object_id for s in found]  # stable order


def test_files_layout_does_not_follow_symlinked_folders(tmp_path):
    outside = tmp_path / "outside"
    write(outside / "cube.obj", export(trimesh.creation.box(), "obj"))
    root = tmp_path / "root"
    root.mkdir()
    (root / "link").symlink_to(outside, target_is_directory=True)
    skipped = []
    assert list(discover(root, "files", "car", on_skip=lambda p, r: skipped.append(r))) == []
    assert skipped == ["symlinked folder not followed"]


def test_same_geometry_same_checksum_across_layouts(tmp_path, fixture_bytes):
    a = write(tmp_path / AIRPLANE / MODEL_ID / "models/model_normalized.obj", fixture_bytes)
    b = write(tmp_path / "loose" / "plane.obj", fixture_bytes)
    ma, mb = load_mesh(a, tmp_path), load_mesh(b, tmp_path)
    assert mesh_checksum(ma.vertices, ma.faces) == mesh_checksum(mb.vertices, mb.faces)


# ---------------------------------------------------------------------------------- good files

@pytest.mark.parametrize("file_type", ["obj", "off", "ply", "stl", "glb"])
def test_formats_load_to_the_same_welded_mesh(tmp_path, file_type):
    sphere = trimesh.creation.icosphere()
    path = write(tmp_path / f"sphere.{file_type}", export(sphere, file_type))
    mesh = load_mesh(path, tmp_path)
    # STL stores every triangle's corners separately; welding restores the 642 vertices.
    assert mesh.vertices.shape == (642, 3) and mesh.faces.shape == (1280, 3)
    assert np.isclose(trimesh.Trimesh(mesh.vertices, mesh.faces).area, sphere.area)


def test_scene_is_flattened_in_world_coordinates(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box(), node_name="a")
    scene.add_geometry(trimesh.creation.box(), node_name="b",
                       transform=trimesh.transformations.translation_matrix([10, 0, 0]))
    mesh = load_mesh(write(tmp_path / "two.glb", export(scene, "glb")), tmp_path)
    assert mesh.faces.shape == (24, 3)
    assert np.allclose(mesh.vertices.min(axis=0), [-0.5, -0.5, -0.5])
    assert np.allclose(mesh.vertices.max(axis=0), [10.5, 0.5, 0.5])


def test_gltf_with_buffers_inside_root(tmp_path):
    files = trimesh.creation.box().scene().export(file_type="gltf")
    for name, data in files.items():
        write(tmp_path / name, data)
    assert load_mesh(tmp_path / "model.gltf", tmp_path).faces.shape == (12, 3)


def test_obj_groups_quads_and_negative_indices(tmp_path):
    text = ("o a\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n"
            "o b\nv 0 0 1\nv 1 0 1\nv 0 1 1\nf -3 -2 -1\n")
    mesh = load_mesh(write(tmp_path / "groups.obj", text), tmp_path)
    assert mesh.faces.shape == (3, 3) and mesh.vertices.shape == (7, 3)


def test_relative_path_is_relative_to_root(tmp_path):
    write(tmp_path / "sub" / "cube.stl", export(trimesh.creation.box(), "stl"))
    assert load_mesh(Path("sub/cube.stl"), tmp_path).faces.shape == (12, 3)


# ----------------------------------------------------------------------------------- bad files

def test_truncated_mid_line(tmp_path, fixture_bytes):
    path = write(tmp_path / "cut.obj", fixture_bytes[: len(fixture_bytes) // 2])
    assert "truncated" in load_error(path, tmp_path)


def test_truncated_at_a_line_end(tmp_path, fixture_bytes):
    lines = fixture_bytes.split(b"\n")
    path = write(tmp_path / "cut.obj", b"\n".join(lines[:8000]) + b"\n")
    message = load_error(path, tmp_path)
    assert "only 2924 of the 5996 faces" in message and "truncated" in message


def test_unterminated_partial_face_line(tmp_path):
    path = write(tmp_path / "cut.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2")
    assert "incomplete statement" in load_error(path, tmp_path)


def test_truncated_vertex_section_has_no_faces(tmp_path, fixture_bytes):
    lines = fixture_bytes.split(b"\n")
    path = write(tmp_path / "cut.obj", b"\n".join(lines[:1000]) + b"\n")
    assert "no triangle faces found (only PointCloud)" in load_error(path, tmp_path)


@pytest.mark.parametrize("file_type, expected", [
    ("stl", "declares 1280 triangles"),
    ("ply", "PLY is unexpected length"),
    ("off", "only 214 triangles read from 1280 faces declared in the header"),
    ("glb", "could not be read as GLB"),
])
def test_truncated_binary_and_header_formats(tmp_path, file_type, expected):
    data = export(trimesh.creation.icosphere(), file_type)
    path = write(tmp_path / f"cut.{file_type}", data[: len(data) * 2 // 3])
    assert expected in load_error(path, tmp_path)


def test_truncated_ascii_ply_and_stl(tmp_path):
    sphere = trimesh.creation.icosphere()
    ply = export(sphere, "ply", encoding="ascii")
    assert "faces declared in the header" in load_error(
        write(tmp_path / "cut.ply", ply[: len(ply) * 2 // 3]), tmp_path)
    stl = export(sphere, "stl_ascii")
    assert "does not end with 'endsolid'" in load_error(
        write(tmp_path / "cut.stl", stl[: len(stl) * 2 // 3]), tmp_path)


def test_corrupt_face_index(tmp_path):
    path = write(tmp_path / "bad.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\n")
    assert "refers to a vertex that does not exist" in load_error(path, tmp_path)


def test_vertex_with_two_coordinates(tmp_path):
    path = write(tmp_path / "bad.obj", "v 0 0 0\nv 1 0 0\nv 0 1\nf 1 2 3\n")
    assert "expected 3" in load_error(path, tmp_path)


def test_empty_file(tmp_path):
    assert "empty file (0 bytes)" in load_error(write(tmp_path / "e.obj", b""), tmp_path)


def test_whitespace_only_file(tmp_path):
    assert "not an OBJ file" in load_error(write(tmp_path / "w.obj", "\n\n  \n"), tmp_path)


def test_text_renamed_obj(tmp_path):
    path = write(tmp_path / "readme.obj", "Dear curator,\nthis is a letter.\n")
    assert "no vertex ('v') or face ('f') statements" in load_error(path, tmp_path)


def test_png_renamed_obj(tmp_path):
    path = write(tmp_path / "image.obj", b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    assert "content is a PNG image, not OBJ mesh data" in load_error(path, tmp_path)


@pytest.mark.parametrize("file_type, expected", [
    ("off", "could not be read as OFF"),
    ("ply", "could not be read as PLY (ValueError: Not a ply file!)"),
    ("stl", "does not start with 'solid' (ASCII STL)"),
    ("glb", "could not be read as GLB (ValueError: incorrect header on GLB file)"),
    ("gltf", "not valid glTF JSON"),
])
def test_text_renamed_other_formats(tmp_path, file_type, expected):
    assert expected in load_error(write(tmp_path / f"t.{file_type}", "hello world\n"), tmp_path)


def test_point_cloud_has_no_faces(tmp_path):
    cloud = trimesh.PointCloud(np.random.default_rng(0).random((20, 3)))
    path = write(tmp_path / "cloud.ply", export(cloud, "ply"))
    assert "no triangle faces found" in load_error(path, tmp_path)


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_non_finite_vertices(tmp_path, bad):
    path = write(tmp_path / "nan.obj", f"v {bad} 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert "1 of 3 vertices have NaN or infinite coordinates" in load_error(path, tmp_path)



def test_vertices_beyond_any_unit_are_refused(tmp_path):
    """Regression: finite but enormous coordinates (1e300) were accepted, and the shape's
    measures (extent, area) overflowed to Infinity when stored."""
    path = write(tmp_path / "far.obj", "v 1e300 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert "coordinates reach 1e+300; at most 1e+09 model units" in load_error(path, tmp_path)
    ok = write(tmp_path / "mm.obj", "v 4500 0 0\nv 0 1800 0\nv 0 0 1400\nf 1 2 3\n")
    from dataset.sources.mesh_io import load_mesh
    assert load_mesh(ok, tmp_path).vertices.max() == 4500          # a model in millimetres

def test_enormous_file_refused_before_loading(tmp_path, monkeypatch):
    path = write(tmp_path / "big.stl", export(trimesh.creation.icosphere(), "stl"))

    def must_not_load(*args, **kwargs):
        raise AssertionError("trimesh was called for a file over the size limit")

    monkeypatch.setattr(mesh_io.trimesh, "load_scene", must_not_load)
    message = load_error(path, tmp_path, max_bytes=10_000)
    assert "file is 64,084 bytes (0.1 MiB), over the limit of 10,000 bytes" in message


def test_symlink_outside_root(tmp_path):
    outside = write(tmp_path / "outside" / "cube.stl", export(trimesh.creation.box(), "stl"))
    root = tmp_path / "root"
    root.mkdir()
    (root / "cube.stl").symlink_to(outside)
    message = load_error(root / "cube.stl", root)
    assert f"resolves to {outside}, outside the import root {root}" in message


def test_dotdot_path_outside_root(tmp_path):
    write(tmp_path / "cube.stl", export(trimesh.creation.box(), "stl"))
    (tmp_path / "root").mkdir()
    assert "outside the import root" in load_error(tmp_path / "root/../cube.stl",
                                                    tmp_path / "root")


def test_gltf_buffer_outside_root(tmp_path):
    files = trimesh.creation.box().scene().export(file_type="gltf")
    doc = json.loads(files.pop("model.gltf"))
    for i, buffer in enumerate(doc["buffers"]):
        write(tmp_path / "secret" / f"b{i}.bin", files[buffer["uri"]])
        buffer["uri"] = f"../secret/b{i}.bin"
    path = write(tmp_path / "root" / "model.gltf", json.dumps(doc))
    assert "outside the import root" in load_error(path, tmp_path / "root")


def test_missing_broken_link_and_unsupported(tmp_path):
    assert "file does not exist" in load_error(tmp_path / "nope.obj", tmp_path)
    (tmp_path / "dangling.obj").symlink_to(tmp_path / "gone.obj")
    assert "broken symbolic link" in load_error(tmp_path / "dangling.obj", tmp_path)
    path = write(tmp_path / "mesh.dae", "<COLLADA/>")
    assert "unsupported extension '.dae'" in load_error(path, tmp_path)


# ------------------------------------------------------------------------ checksum and packing

def test_checksum_is_stable_and_canonical():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    f = np.array([[0, 1, 2]])
    # Golden value: a change here invalidates every content address already stored.
    golden = "042fb5912cd621bfc1a6fd1aaf0f1a3180673b479711cbbde1c7bd0f54b3527f"
    assert mesh_checksum(v, f) == golden
    assert mesh_checksum(v.astype(np.float32), f.astype(np.int32)) == golden
    assert mesh_checksum(np.where(v == 0, -0.0, v), f) == golden
    assert mesh_checksum(v[::1].copy(order="F"), f) == golden
    moved = v.copy()
    moved[2, 2] = 1e-12
    assert mesh_checksum(moved, f) != golden
    assert mesh_checksum(v, f[:, ::-1]) != golden
    with pytest.raises(ValueError, match=r"expected vertices \(V, 3\)"):
        mesh_checksum(v[:, :2], f)


def test_checksum_same_across_loads(tmp_path, fixture_bytes):
    path = write(tmp_path / "plane.obj", fixture_bytes)
    a, b = load_mesh(path, tmp_path), load_mesh(path, tmp_path)
    assert mesh_checksum(a.vertices, a.faces) == mesh_checksum(b.vertices, b.faces)


def test_pack_unpack_round_trip(tmp_path, fixture_bytes):
    mesh = load_mesh(write(tmp_path / "plane.obj", fixture_bytes), tmp_path)
    packed = pack_mesh(mesh.vertices, mesh.faces)
    assert len(packed) < mesh.vertices.nbytes + mesh.faces.nbytes
    v, f = unpack_mesh(packed)
    assert v.dtype == np.float64 and f.dtype == np.int64
    assert np.array_equal(v, mesh.vertices) and np.array_equal(f, mesh.faces)
    assert mesh_checksum(v, f) == mesh_checksum(mesh.vertices, mesh.faces)


def test_unpack_rejects_garbage():
    with pytest.raises(ValueError, match="not a packed mesh"):
        unpack_mesh(b"definitely not npz")
    v = np.zeros((3, 3))
    with pytest.raises(ValueError, match="outside its vertex array"):
        unpack_mesh(pack_mesh(v, np.array([[0, 1, 5]])))


def test_weld_merges_only_identical_positions():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 1, 1e-12]], dtype=float)
    wv, wf = weld(v, np.array([[0, 1, 2], [3, 2, 4]]))
    assert len(wv) == 4 and wf.tolist() == [[0, 1, 2], [1, 2, 3]]


def test_max_bytes_counts_from_the_file_not_the_link(tmp_path):
    target = write(tmp_path / "real.stl", export(trimesh.creation.icosphere(), "stl"))
    os.symlink(target, tmp_path / "link.stl")
    assert "limit" in load_error(tmp_path / "link.stl", tmp_path, max_bytes=1000)
    shutil.copy(target, tmp_path / "copy.stl")
    assert load_mesh(tmp_path / "copy.stl", tmp_path).faces.shape == (1280, 3)


def test_meshes_packed_before_zstd_still_unpack():
    import io

    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    f = np.array([[0, 1, 2]], dtype=np.int64)
    buf = io.BytesIO()
    np.savez_compressed(buf, version=np.array(1), vertices=v, faces=f)  # the earlier blob format
    v2, f2 = unpack_mesh(buf.getvalue())
    assert np.array_equal(v2, v) and np.array_equal(f2, f)
    assert pack_mesh(v, f)[:4] == b"\x28\xb5\x2f\xfd"  # new blobs are zstd frames


# ------------------------------------------------------------------ issue 26.6: silent repairs

@pytest.mark.parametrize("face", ["f 0 2 3", "f 1 2 0", "f 1/0 2/1 3/1", "f 1//0 2//1 3//1"])
def test_26_6_obj_face_index_0_is_refused_with_its_line(tmp_path, face):
    path = write(tmp_path / "zero.obj", f"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\n{face}\n")
    message = load_error(path, tmp_path)
    assert f"line 6: face {face!r} uses index 0" in message


def test_26_6_obj_indices_with_zeros_inside_them_still_load(tmp_path):
    verts = "".join(f"v {i} {i % 3} {i % 7}\n" for i in range(12))
    path = write(tmp_path / "ok.obj", verts + "f 10 11 12\nf 1 2 10\nf -1 -2 -3\n")
    assert load_mesh(path, tmp_path).faces.shape == (3, 3)


def test_26_6_ply_body_with_more_faces_than_declared_is_refused(tmp_path):
    data = export(trimesh.creation.icosphere(), "ply", encoding="ascii")
    path = write(tmp_path / "short.ply", data.replace(b"element face 1280", b"element face 1000"))
    message = load_error(path, tmp_path)
    assert "declares 642 vertex, 1000 face records (1642 lines) but the body has 1922" in message
    assert "after the last declared element 'face', would be dropped" in message
    binary = export(trimesh.creation.icosphere(), "ply")
    path = write(tmp_path / "short_bin.ply", binary.replace(b"element face 1280",
                                                            b"element face 1000"))
    assert "could not be read as PLY" in load_error(path, tmp_path)
