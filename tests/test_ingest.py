"""Mesh ingest into the store: ShapeNet and loose-file layouts, re-ingest, bad files."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from conftest import AMT_DIR, FIXTURE_V2, REPO, require_shared, run_cli
from dataset.sources.amt import import_amt
from dataset.core.executor import LocalExecutor
from dataset.sources.meshes import import_meshes
from dataset.core.codec import unpack_mesh

SYNSET, MODEL = "02691156", "a0d3a490ee1b74762a4947824596dce3"
ONE = LocalExecutor(1)


@pytest.fixture
def shapenet_tree(tmp_path):
    require_shared(FIXTURE_V2)
    root = tmp_path / "ShapeNetCore.v2"
    shutil.copytree(FIXTURE_V2, root)
    return root


def test_shapenet_layout(store, shapenet_tree):
    report = import_meshes(store, shapenet_tree, "shapenet", executor=ONE)
    assert (report.found, report.ingested, report.errors) == (1, 1, [])
    row = store.df("SELECT * FROM objects").iloc[0]
    assert (row.object_id, row["class"], row.source) == (MODEL, "airplane", "shapenet")
    assert row.status == "accepted" and row.source_path.endswith("model_normalized.obj")
    blob = store.df("SELECT blob FROM meshes").iloc[0, 0]
    v, f = unpack_mesh(store.get_blob(blob))
    extent = v.max(0) - v.min(0)
    assert np.allclose((v.max(0) + v.min(0)) / 2, 0, atol=1e-9)
    # ShapeNet's extents are 0.856 (x, wingspan), 0.127 (y, up), 0.501 (z, length); in the
    # canonical frame the fuselage runs along x, the wings along y, and up is z.
    assert np.allclose(extent, [0.501 / 0.8562, 1.0, 0.1266 / 0.8562], atol=0.01)
    checks = store.df("SELECT check_name, flagged FROM curation_checks")
    assert set(checks[checks.flagged].check_name) == {"non_watertight"}


def test_reingest_is_idempotent(store, shapenet_tree):
    import_meshes(store, shapenet_tree, "shapenet", executor=ONE)
    before = {t: store.df(f"SELECT count(*) FROM {t}").iloc[0, 0]
              for t in ("objects", "meshes", "curation_checks")}
    blobs = sorted(p.name for p in store.blobs_dir.rglob("*") if p.is_file())
    report = import_meshes(store, shapenet_tree, "shapenet", executor=ONE)
    assert report.unchanged == 1 and report.ingested == 0
    after = {t: store.df(f"SELECT count(*) FROM {t}").iloc[0, 0] for t in before}
    assert before == after
    assert blobs == sorted(p.name for p in store.blobs_dir.rglob("*") if p.is_file())


def test_files_layout_and_same_mesh_stored_once(store, shapenet_tree, tmp_path):
    loose = tmp_path / "loose"
    loose.mkdir()
    src = shapenet_tree / SYNSET / MODEL / "models" / "model_normalized.obj"
    shutil.copy(src, loose / "plane_a.obj")
    report = import_meshes(store, loose, "files", class_name="airplane", executor=ONE)
    assert report.ingested == 1
    import_meshes(store, shapenet_tree, "shapenet", executor=ONE)
    objs = store.df("SELECT object_id, source, mesh_checksum FROM objects ORDER BY 1")
    assert list(objs.object_id) == [MODEL, "plane_a"]
    assert objs.mesh_checksum.nunique() == 1  # same content, one mesh row and one blob
    assert store.df("SELECT count(*) FROM meshes").iloc[0, 0] == 1


def test_mesh_attaches_to_annotated_object(store, shapenet_tree):
    require_shared(AMT_DIR)
    tmp_amt = shapenet_tree.parent / "amt"
    tmp_amt.mkdir()
    rows = [ln for ln in (AMT_DIR / "plane_train.csv").read_text().splitlines() if ln.startswith(MODEL)]
    (tmp_amt / "plane_train.csv").write_text("\n".join(rows) + "\n")
    import_amt(tmp_amt, store)
    report = import_meshes(store, shapenet_tree, "shapenet", executor=ONE)
    assert report.attached_to_annotated == 1
    assert store.df("SELECT count(*) FROM objects").iloc[0, 0] == 1
    row = store.df("SELECT source, mesh_checksum FROM objects").iloc[0]
    assert row.source == "shapenet" and row.mesh_checksum
    assert store.df("SELECT count(*) FROM sentences").iloc[0, 0] == 10


def test_bad_files_reported_and_rest_imported(store, tmp_path):
    root = tmp_path / "meshes"
    root.mkdir()
    trimesh.creation.box().export(root / "good.obj")
    good = (root / "good.obj").read_text()
    (root / "truncated.obj").write_text(good[: len(good) // 2])
    (root / "empty.obj").write_bytes(b"")
    (root / "notamesh.stl").write_text("hello, I am a shopping list\n")
    (root / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\n"
                                  "f 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    (root / "huge.ply").write_bytes(b"ply\n" + b"0" * 3_000_000)
    outside = tmp_path / "outside.obj"
    trimesh.creation.icosphere().export(outside)
    os.symlink(outside, root / "escape.obj")
    report = import_meshes(store, root, "files", class_name="couch", max_bytes=2_000_000,
                           executor=ONE)
    reasons = {os.path.basename(p): r for p, r in report.errors}
    assert set(reasons) == {"truncated.obj", "empty.obj", "notamesh.stl", "nan.obj", "huge.ply",
                            "escape.obj"}, report.summary()
    assert "empty" in reasons["empty.obj"]
    assert "larger than" in reasons["huge.ply"] or "limit" in reasons["huge.ply"]
    assert "outside" in reasons["escape.obj"]
    assert "NaN" in reasons["nan.obj"] or "finite" in reasons["nan.obj"]
    assert list(store.df("SELECT object_id FROM objects").object_id) == ["good"]
    assert store.df("SELECT count(*) FROM meshes").iloc[0, 0] == 1
    assert "6 files refused" in report.summary()


def test_cli_import_and_curate_listing(store, shapenet_tree):
    proc = run_cli("dataset", "import-meshes", str(shapenet_tree), "--layout", "shapenet",
                   "--workers", "1", store=store, check=True)
    assert "1 ingested" in proc.stdout
    out = run_cli("dataset", "curate", "--list", "flagged", "--class", "airplane", store=store,
                  check=True).stdout
    assert "non_watertight" in out and MODEL in out
    bad = run_cli("dataset", "import-meshes", str(shapenet_tree), "--layout", "files",
                  store=store)
    assert bad.returncode != 0 and "class" in bad.stderr


def test_curator_decisions(store, shapenet_tree):
    from dataset.curation.decisions import decide
    import_meshes(store, shapenet_tree, "shapenet", executor=ONE)
    with pytest.raises(ValueError, match="needs a reason"):
        decide(store, [MODEL], "rejected", "alice")
    with pytest.raises(KeyError, match="unknown object ids"):
        decide(store, ["nope"], "accepted", "alice")
    assert decide(store, [MODEL], "rejected", "alice", "wing missing") == 1
    row = store.df("SELECT status, status_reason, status_by FROM objects").iloc[0]
    assert tuple(row) == ("rejected", "wing missing", "alice")
    # the same file again is skipped and the curator's decision stands
    import_meshes(store, shapenet_tree, "shapenet", executor=ONE)
    assert store.df("SELECT status FROM objects").iloc[0, 0] == "rejected"
    with store.write() as con:
        con.execute("INSERT INTO annotators (annotator_id, role) VALUES ('bob', 'annotator')")
    with pytest.raises(PermissionError, match="not a curator"):
        decide(store, [MODEL], "accepted", "bob")
    out = run_cli("dataset", "curate", "--accept", MODEL, "--curator", "alice", store=store,
                  check=True).stdout
    assert "accepted 1 objects as alice" in out


@pytest.mark.parametrize("form", ["relative", "relative/", "./relative", ".", "..", "absolute",
                                  "absolute/"])
def test_every_form_of_the_import_root_works(store, tmp_path, form):
    base = tmp_path / "work"
    meshes = base / "my_meshes"
    meshes.mkdir(parents=True)
    trimesh.creation.box().export(meshes / "box.obj")
    trimesh.creation.icosphere().export(meshes / "ball.obj")
    cwd = {"relative": base, "relative/": base, "./relative": base, ".": meshes,
           "..": meshes / "sub", "absolute": tmp_path, "absolute/": tmp_path}[form]
    cwd.mkdir(exist_ok=True)
    arg = {"relative": "my_meshes", "relative/": "my_meshes/", "./relative": "./my_meshes",
           ".": ".", "..": "..", "absolute": str(meshes), "absolute/": f"{meshes}/"}[form]
    here = os.getcwd()
    os.chdir(cwd)
    try:
        report = import_meshes(store, arg, "files", class_name="couch", executor=ONE)
    finally:
        os.chdir(here)
    assert report.errors == [] and report.ingested == 2, report.summary()
    rows = store.df("SELECT object_id, source_path FROM objects ORDER BY 1")
    assert list(rows.object_id) == ["ball", "box"]
    assert list(rows.source_path) == [str(meshes / "ball.obj"), str(meshes / "box.obj")]
    # the same files by another path form are recognised as unchanged
    again = import_meshes(store, meshes, "files", class_name="couch", executor=ONE)
    assert (again.unchanged, again.ingested) == (2, 0)


def test_cli_relative_shapenet_root(store, shapenet_tree):
    proc = subprocess.run([sys.executable, "-m", "dataset", "--store", str(store.root),
                           "import-meshes", shapenet_tree.name, "--layout", "shapenet",
                           "--workers", "1"], cwd=shapenet_tree.parent, capture_output=True,
                          text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "1 ingested" in proc.stdout and "refused" not in proc.stdout


def test_cli_exit_code_says_files_were_refused(store, tmp_path):
    root = tmp_path / "meshes"
    root.mkdir()
    trimesh.creation.box().export(root / "good.obj")
    (root / "empty.obj").write_bytes(b"")
    proc = run_cli("dataset", "import-meshes", str(root), "--layout", "files", "--class", "couch",
                   "--workers", "1", store=store)
    assert proc.returncode == 3, proc.stderr
    assert "1 files refused" in proc.stdout and "empty.obj" in proc.stdout
    (root / "empty.obj").unlink()
    ok = run_cli("dataset", "import-meshes", str(root), "--layout", "files", "--class", "couch",
                 "--workers", "1", store=store)
    assert ok.returncode == 0, ok.stdout


def test_mesh_of_another_class_is_not_attached(store, tmp_path):
    amt = tmp_path / "amt"
    amt.mkdir()
    (amt / "car_train.csv").write_text("".join(f"sedan1,3,2,1,3,3,3,a car {i}\n" for i in range(10)))
    import_amt(amt, store)
    root = tmp_path / "meshes"
    root.mkdir()
    trimesh.creation.box().export(root / "sedan1.obj")
    trimesh.creation.icosphere().export(root / "sofa1.obj")
    report = import_meshes(store, root, "files", class_name="couch", executor=ONE)
    assert report.ingested == 1
    assert [(os.path.basename(p), r) for p, r in report.errors] == [
        ("sedan1.obj", "object 'sedan1' is already stored as a car; refusing to attach a couch "
                       "mesh to it (check --class, or give the file another name)")]
    objs = dict(store.df("SELECT object_id, class FROM objects").values)
    assert objs == {"sedan1": "car", "sofa1": "couch"}
    assert store.df("SELECT mesh_checksum FROM objects WHERE object_id = 'sedan1'").iloc[0, 0] is None


# -------------------------------------------- issue 37.7: one id, two synsets; linked folders

CAR_SYNSET, COUCH_SYNSET = "02958343", "04256520"


def _v1_model(root, synset: str, model: str, mesh: trimesh.Trimesh) -> None:
    (root / synset / model).mkdir(parents=True)
    mesh.export(root / synset / model / "model.obj")


def test_37_7_same_id_in_two_synsets_is_refused_in_both(store, tmp_path):
    root = tmp_path / "ShapeNet"
    _v1_model(root, CAR_SYNSET, "m1", trimesh.creation.box((4, 1.4, 1.8)))
    _v1_model(root, COUCH_SYNSET, "m1", trimesh.creation.box((2, 0.9, 0.9)))
    _v1_model(root, CAR_SYNSET, "m2", trimesh.creation.box((4, 1.5, 1.8)))
    proc = run_cli("dataset", "import-meshes", str(root), "--layout", "shapenet", "--workers", "1",
                   store=store)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "1 ingested" in proc.stdout and "2 files refused" in proc.stdout, proc.stdout
    for mine, cls, other, other_cls in ((CAR_SYNSET, "car", COUCH_SYNSET, "couch"),
                                        (COUCH_SYNSET, "couch", CAR_SYNSET, "car")):
        assert (f"{root / mine / 'm1' / 'model.obj'}: object id 'm1' ({cls} here) is also in "
                f"this import as {other}/m1/model.obj ({other_cls})") in proc.stdout, proc.stdout
    assert dict(store.df("SELECT object_id, class FROM objects").values) == {"m2": "car"}


def test_37_7_symlinked_synset_folder_is_skipped(store, tmp_path):
    root = tmp_path / "ShapeNet"
    _v1_model(root, CAR_SYNSET, "m1", trimesh.creation.box((4, 1.4, 1.8)))
    (root / COUCH_SYNSET).symlink_to(root / CAR_SYNSET, target_is_directory=True)
    report = import_meshes(store, root, "shapenet", executor=ONE)
    assert (report.found, report.ingested, report.errors) == (1, 1, []), report.summary()
    assert report.skipped == [(str(root / COUCH_SYNSET), "symlinked folder not followed")]
    assert dict(store.df("SELECT object_id, class FROM objects").values) == {"m1": "car"}


@pytest.mark.parametrize("linked", ["model", "models"])
def test_37_7_symlinked_model_folder_is_skipped(store, tmp_path, linked):
    root = tmp_path / "ShapeNet"
    _v1_model(root, CAR_SYNSET, "m1", trimesh.creation.box((4, 1.4, 1.8)))
    if linked == "model":
        (root / CAR_SYNSET / "m1copy").symlink_to(root / CAR_SYNSET / "m1")
        skipped = root / CAR_SYNSET / "m1copy"
    else:  # ShapeNet v2's models/ folder linked to another model's
        (root / CAR_SYNSET / "m1" / "models").mkdir()
        (root / CAR_SYNSET / "m1" / "model.obj").rename(
            root / CAR_SYNSET / "m1" / "models" / "model_normalized.obj")
        (root / CAR_SYNSET / "m1copy").mkdir()
        (root / CAR_SYNSET / "m1copy" / "models").symlink_to(root / CAR_SYNSET / "m1" / "models")
        skipped = root / CAR_SYNSET / "m1copy" / "models"
    report = import_meshes(store, root, "shapenet", executor=ONE)
    assert (report.found, report.ingested, report.errors) == (1, 1, []), report.summary()
    assert report.skipped == [(str(skipped), "symlinked folder not followed")]
    assert list(store.df("SELECT object_id FROM objects").object_id) == ["m1"]
