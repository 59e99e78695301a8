"""Commands import only what they use: the store's commands run with Open3D, trimesh,
manifold3d and torch made unimportable, as on a machine without `libusb-1.0-0`."""
from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import REPO

HEAVY = ("open3d", "trimesh", "manifold3d", "torch")
# `sys.modules[name] = None` makes `import name` raise ImportError, as if it were not installed.
BLOCKED = ("import runpy, sys\n"
           f"for m in {HEAVY!r}: sys.modules[m] = None\n"
           "sys.argv = sys.argv[1:]\n"
           "runpy.run_module(sys.argv[0], run_name='__main__', alter_sys=True)\n")


def _run(module: str, *args: str, store) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKED, module, "--store", str(store.root), *args],
                          cwd=REPO, capture_output=True, text=True, timeout=120)


def test_blocking_really_blocks(store):
    proc = _run("dataset", "voxelize", store=store)
    assert proc.returncode != 0 and "open3d" in proc.stderr.lower()


@pytest.fixture
def amt_dir(tmp_path):
    d = tmp_path / "amt"
    d.mkdir()
    rows = "".join(f"obj{i},{1 + i % 5},2,3,4,5,1,\"A couch, with arms.\"\n"
                   for i in range(3) for _ in range(10))
    (d / "couch_train.csv").write_text(rows)
    return d


def test_store_commands_run_without_mesh_libraries(store, amt_dir):
    steps = [("dataset", "import-amt", str(amt_dir)),
             ("annotation", "agreement", "--class", "couch"),
             ("dataset", "curate", "--accept", "obj0", "obj1", "obj2"),
             ("dataset", "curate", "--list", "status"),
             ("dataset", "snapshot", "create", "v1"),
             ("dataset", "snapshot", "list"),
             ("dataset", "snapshot", "show", "v1"),
             ("dataset", "sql", "SELECT count(*) AS n FROM v1.ratings")]
    for module, *args in steps:
        proc = _run(module, *args, store=store)
        assert proc.returncode == 0, f"{module} {args}: {proc.stderr}"
    assert proc.stdout.split() == ["n", "180"]


def test_training_reads_voxels_and_depth_without_open3d(tiny_demo):
    store, _ = tiny_demo
    code = ("import sys\n"
            "for m in ('open3d', 'trimesh', 'manifold3d'): sys.modules[m] = None\n"
            "from dataset import snapshot\n"
            "from training.data import load_class\n"
            f"snap = snapshot.load('demo-v1', snapshot.Store({str(store.root)!r}))\n"
            "data = load_class(snap, 'couch')\n"
            "print(data.voxels.shape[0], data.depth.shape[0])\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    n_objects, n_views = map(int, proc.stdout.split())
    assert n_objects > 0 and n_views >= n_objects


# Issue 40.2: the light commands load no heavy module at all (not only without the mesh
# libraries): the child runs the command in-process and reports `sys.modules` as it exits.
HEAVY_FOR_LIGHT = ("pandas", "scipy", "torch", "open3d", "trimesh", "manifold3d", "sklearn",
                   "annotation", "numpy", "pyarrow")  # numpy, pyarrow: 0.1-0.3 s of start-up
LOADED = ("import atexit, json, runpy, sys\n"
          "atexit.register(lambda: print('LOADED=' + json.dumps(sorted({m.split('.')[0] for m in "
          "sys.modules})), file=sys.stderr))\n"
          "sys.argv = sys.argv[1:]\n"
          "runpy.run_module(sys.argv[0], run_name='__main__', alter_sys=True)\n")


def _loaded(module: str, *args: str, store) -> set[str]:
    proc = subprocess.run([sys.executable, "-c", LOADED, module, "--store", str(store.root), *args],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"{module} {args}: {proc.stderr}"
    line = [ln for ln in proc.stderr.splitlines() if ln.startswith("LOADED=")][-1]
    import json
    return set(json.loads(line.removeprefix("LOADED=")))


def test_40_2_light_commands_import_no_heavy_module(store, amt_dir):
    heavy = set(HEAVY_FOR_LIGHT)
    steps = [("import-amt", str(amt_dir)), ("curate", "--accept", "obj0", "obj1", "obj2"),
             ("curate", "--reject", "obj2", "--reason", "broken"),
             ("curate", "--list", "status"), ("curate", "--list", "flagged")]
    for args in steps:
        assert _loaded("dataset", *args, store=store) & heavy == set(), args
    assert "pandas" in _loaded("dataset", "snapshot", "create", "v1", store=store)  # it needs it
    for args in [("snapshot", "list"), ("sql", "SELECT count(*) FROM v1.ratings"),
                 ("sql", "SELECT * FROM objects", "--csv"), ("sql", "SELECT 1", "--json")]:
        assert _loaded("dataset", *args, store=store) & heavy == set(), args
