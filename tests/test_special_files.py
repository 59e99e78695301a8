"""Issue 26.3: importers check a file's type, place and size (lstat) before any open or read.

Hang cases run the real CLI in a subprocess with a timeout, so on code that opens a FIFO the
test fails (TimeoutExpired) instead of hanging the suite.
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time

import pytest
import trimesh

from conftest import run_cli
from dataset.core.safefile import FileRefused, check_file, open_checked, read_checked
from dataset.sources.amt import import_amt
from dataset.sources.mesh_io import MeshLoadError, load_mesh

ROW = "{oid},3,2,1,3,3,3,A small sedan.\n"
HANG = 60  # seconds: far above a refusal (milliseconds), far below "forever"


def _meshes(store, root, *extra):
    return run_cli("dataset", "import-meshes", str(root), "--layout", "files", "--class", "car",
                   "--workers", "1", *extra, store=store, timeout=HANG)


def test_26_3_fifo_named_obj_is_refused_without_reading(store, tmp_path):
    root = tmp_path / "meshes"
    root.mkdir()
    trimesh.creation.box().export(root / "good.obj")
    os.mkfifo(root / "x.obj")
    proc = _meshes(store, root)
    assert proc.returncode == 3, proc.stderr
    assert "x.obj: is a FIFO (named pipe), not a regular file; not read" in proc.stdout
    assert "1 ingested" in proc.stdout


def test_26_3_symlink_to_dev_zero_is_refused(store, tmp_path):
    root = tmp_path / "meshes"
    root.mkdir()
    (root / "zero.obj").symlink_to("/dev/zero")
    proc = _meshes(store, root)
    assert proc.returncode == 3, proc.stderr
    assert "zero.obj: is a symbolic link that resolves to /dev/zero, outside the import root" \
        in proc.stdout


def test_26_3_device_inside_root_is_refused_by_type(tmp_path):
    # A root that contains /dev/zero: the link stays inside, so only the type check stops it.
    with pytest.raises(FileRefused, match="is a character device, not a regular file"):
        check_file("/dev/zero", "/dev")


def test_26_3_gltf_buffer_that_is_a_fifo_is_refused(tmp_path):
    files = trimesh.creation.box().scene().export(file_type="gltf")
    doc = json.loads(files.pop("model.gltf"))
    for i, buffer in enumerate(doc["buffers"]):
        os.mkfifo(tmp_path / f"b{i}.bin")
        buffer["uri"] = f"b{i}.bin"
    (tmp_path / "model.gltf").write_text(json.dumps(doc))
    outcome = []

    def load():
        try:
            load_mesh(tmp_path / "model.gltf", tmp_path)
        except MeshLoadError as exc:
            outcome.append(str(exc))

    worker = threading.Thread(target=load, daemon=True)
    worker.start()
    worker.join(HANG)
    hung = worker.is_alive()
    if hung:  # free the blocked reader: a writer that opens and closes gives it end-of-file
        for i in range(len(doc["buffers"])):
            with contextlib.suppress(OSError):
                os.close(os.open(tmp_path / f"b{i}.bin", os.O_WRONLY | os.O_NONBLOCK))
    assert not hung, "load_mesh blocked on a FIFO buffer"
    assert outcome and "referenced file 'b0.bin' is a FIFO" in outcome[0]


def test_26_3_sparse_3gb_file_refused_by_size_before_reading(store, tmp_path):
    root = tmp_path / "meshes"
    root.mkdir()
    with open(root / "big.obj", "wb") as f:
        f.truncate(3 * 2**30)  # sparse: no disk used, 3 GiB of zeros to whoever reads it
    t0 = time.perf_counter()
    proc = _meshes(store, root, "--max-mb", "1")
    elapsed = time.perf_counter() - t0
    assert proc.returncode == 3, proc.stderr
    assert "big.obj: file is 3,221,225,472 bytes (3072.0 MiB), over the limit of 1,048,576 " \
           "bytes; not read" in proc.stdout
    assert elapsed < 20  # the whole CLI run, start-up included; reading 3 GB took 33 s


def test_26_3_open_rechecks_the_file_it_opened(tmp_path, monkeypatch):
    (tmp_path / "a.obj").write_text("v 0 0 0\n")
    (tmp_path / "b.obj").write_text("v 1 1 1\n")
    import dataset.core.safefile as safefile
    real_check = safefile.check_file

    def swapped(path, root, max_bytes=None):  # the file is replaced right after its check
        out = real_check(path, root, max_bytes)
        os.replace(tmp_path / "b.obj", tmp_path / "a.obj")
        return out

    monkeypatch.setattr(safefile, "check_file", swapped)
    with pytest.raises(FileRefused, match="replaced between its check and its opening"):
        open_checked(tmp_path / "a.obj", tmp_path)


def test_26_3_read_checked_reads_a_regular_file(tmp_path):
    (tmp_path / "ok.csv").write_bytes(b"abc")
    assert read_checked(tmp_path / "ok.csv", tmp_path, 10) == b"abc"
    with pytest.raises(FileRefused, match="over the limit of 2 bytes"):
        read_checked(tmp_path / "ok.csv", tmp_path, 2)


def _amt(store, folder):
    return run_cli("dataset", "import-amt", str(folder), store=store, timeout=HANG)


def test_26_3_import_amt_fifo_named_csv_is_refused(store, tmp_path):
    folder = tmp_path / "amt"
    folder.mkdir()
    (folder / "car_train.csv").write_text("".join(ROW.format(oid="sedan1") for _ in range(10)))
    os.mkfifo(folder / "couch_dev.csv")
    proc = _amt(store, folder)
    assert proc.returncode == 3, proc.stderr
    assert "couch_dev.csv:0: is a FIFO (named pipe), not a regular file; not read" in proc.stdout
    assert store.df("SELECT count(*) FROM objects").iloc[0, 0] == 1


def test_26_3_import_amt_socket_is_refused_without_traceback(store, tmp_path):
    folder = tmp_path / "amt"
    folder.mkdir()
    (folder / "car_train.csv").write_text("".join(ROW.format(oid="sedan1") for _ in range(10)))
    sock = socket.socket(socket.AF_UNIX)
    try:
        sock.bind(str(folder / "car_dev.csv"))
        proc = _amt(store, folder)
    finally:
        sock.close()
    assert proc.returncode == 3, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "car_dev.csv:0: is a socket, not a regular file; not read" in proc.stdout


def test_26_3_import_amt_does_not_follow_a_link_out_of_the_folder(store, tmp_path):
    secret = tmp_path / "elsewhere" / "private.csv"
    secret.parent.mkdir()
    secret.write_text("TOPSECRET-VALUE,x,y,z,1,1,1,do not echo me\n")
    folder = tmp_path / "amt"
    folder.mkdir()
    (folder / "car_train.csv").write_text("".join(ROW.format(oid="sedan1") for _ in range(10)))
    (folder / "car_dev.csv").symlink_to(secret)
    report = import_amt(folder, store)
    assert "TOPSECRET" not in report.summary() and "TOPSECRET" not in report.to_json()
    (bad,) = report.bad_rows
    assert bad.file == "car_dev.csv" and "symbolic link" in bad.reason and "outside" in bad.reason
    assert "car_dev.csv" not in report.files


def test_26_3_import_amt_follows_a_link_inside_the_folder(store, tmp_path):
    folder = tmp_path / "amt"
    (folder / "src").mkdir(parents=True)
    (folder / "src" / "cars.csv").write_text("".join(ROW.format(oid="sedan1") for _ in range(10)))
    (folder / "car_train.csv").symlink_to(folder / "src" / "cars.csv")
    report = import_amt(folder, store)
    assert report.rows_valid == 10 and not report.bad_rows


def test_26_3_import_amt_on_a_fifo_instead_of_a_folder_is_one_line(store, tmp_path):
    os.mkfifo(tmp_path / "amt")
    proc = _amt(store, tmp_path / "amt")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "amt: is a FIFO (named pipe), not a folder" in proc.stderr


def test_26_3_fifo_as_shapenet_model_file_is_refused_by_name(store, tmp_path):
    model = tmp_path / "ShapeNet" / "02958343" / "m1" / "models"
    model.mkdir(parents=True)
    os.mkfifo(model / "model_normalized.obj")
    proc = run_cli("dataset", "import-meshes", str(tmp_path / "ShapeNet"), "--layout", "shapenet",
                   "--workers", "1", store=store, timeout=HANG)
    assert proc.returncode == 3, proc.stderr
    assert "model_normalized.obj: is a FIFO (named pipe), not a regular file; not read" \
        in proc.stdout
