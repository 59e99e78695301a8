"""Issue 37.6: binvox files are bounded by a voxel budget before anything is allocated.

The issue's four inputs (an 8 MB dim-1024 file with one voxel, a 33 MB 256^3 file of alternating
runs, an empty 1024^3 file, a 1.1 MB full 512^3 file) each took 2-6.5 GB. They are imported here
in a child process under an address-space cap and a timeout, so a regression fails the test
instead of taking the machine down.
"""
from __future__ import annotations

import json
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO
from dataset.geometry.binvox import (MAX_BINVOX_VOXELS, MAX_SURFACE_QUADS, Binvox,
                                     binvox_to_canonical, parse_binvox, solid_surface)
from dataset.geometry.frames import SOURCE_ROTATIONS
from dataset.geometry.normalize import normalize

CAR = "02958343"
CAP_BYTES = 1536 * 2**20   # the child's address space: the old code needed 2-6.5 GB for these
TIMEOUT_S = 180


def _head(dims: str) -> bytes:
    return f"#binvox 1\ndim {dims}\ntranslate 0 0 0\nscale 1\ndata\n".encode()


def _runs(value: int, n: int) -> bytes:
    """``n`` voxels of ``value`` as binvox (value, count) pairs of at most 255."""
    full, rest = divmod(n, 255)
    return np.tile(np.array([value, 255], np.uint8), full).tobytes() + (
        bytes([value, rest]) if rest else b"")


def issue_inputs() -> dict[str, bytes]:
    return {
        "one_voxel_1024": _head("1024 1024 1024") + bytes([1, 1]) + _runs(0, 1024**3 - 1),
        "alternating_256": _head("256 256 256") + np.tile(np.array([0, 1, 1, 1], np.uint8),
                                                          256**3 // 2).tobytes(),
        "empty_1024": _head("1024 1024 1024") + _runs(0, 1024**3),
        "full_512": _head("512 512 512") + _runs(1, 512**3),
    }


_CHILD = textwrap.dedent("""
    import json, resource, sys, time
    from dataset.core.executor import LocalExecutor
    from dataset.core.store import Store
    from dataset.sources.meshes import import_meshes
    t = time.perf_counter()
    report = import_meshes(Store(sys.argv[2]), sys.argv[1], "shapenet", executor=LocalExecutor(1))
    # VmHWM, not ru_maxrss: Linux carries the forking process's high-water mark into
    # ru_maxrss across exec, so a child of a grown pytest would read pytest's size
    hwm = [line for line in open("/proc/self/status") if line.startswith("VmHWM:")]
    print(json.dumps({"errors": report.errors, "ingested": report.ingested,
                      "seconds": time.perf_counter() - t,
                      "peak_kib": int(hwm[0].split()[1]) if hwm else
                      resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
""")


def _capped_import(root: Path, store: Path) -> dict:
    def cap():
        resource.setrlimit(resource.RLIMIT_AS, (CAP_BYTES, CAP_BYTES))
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(root), str(store)], cwd=REPO,
                          capture_output=True, text=True, timeout=TIMEOUT_S, preexec_fn=cap)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_37_6_issue_inputs_are_refused_by_name_within_a_memory_cap(tmp_path):
    root = tmp_path / "ShapeNet"
    for name, data in issue_inputs().items():
        (root / CAR / name).mkdir(parents=True)
        (root / CAR / name / "model.binvox").write_bytes(data)
    out = _capped_import(root, tmp_path / "store")
    reasons = {Path(p).parent.name: r for p, r in out["errors"]}
    assert out["ingested"] == 0 and sorted(reasons) == sorted(issue_inputs()), out
    budget = f"over the budget of at most {MAX_BINVOX_VOXELS:,} voxels"
    for name, dims in (("one_voxel_1024", "1024"), ("empty_1024", "1024"), ("full_512", "512")):
        assert f"dim ({dims}, {dims}, {dims}) declares" in reasons[name], reasons[name]
        assert budget in reasons[name]
    assert "16,908,288 boundary faces, over the limit" in reasons["alternating_256"]
    assert all(str(root) in p for p, _ in out["errors"])   # each refusal names its file
    assert out["seconds"] < 60 and out["peak_kib"] < 1024 * 1024, out


def test_37_6_budget_checked_from_the_header_before_the_runs():
    # 512^3 declared, but only two bytes of runs: refused for its dim, not for its runs.
    with pytest.raises(ValueError, match=r"big\.binvox: dim \(512, 512, 512\) declares "
                                         r"134,217,728 voxels, over the budget"):
        parse_binvox(_head("512 512 512") + bytes([1, 255]), "big.binvox")
    # The largest grid within the budget (a non-cube one) is read.
    bv = parse_binvox(_head("1024 128 128") + _runs(1, MAX_BINVOX_VOXELS))
    assert bv.dims == (1024, 128, 128) and bv.grid.all()


def test_37_6_more_runs_than_voxels_and_empty_grids_are_refused_before_decoding():
    zero_runs = _head("2 2 2") + bytes([1, 8]) + bytes([0, 0]) * 100
    with pytest.raises(ValueError, match="101 runs for the 8 voxels"):
        parse_binvox(zero_runs, "z.binvox")
    empty = _head("4 4 4") + _runs(0, 64)
    assert not parse_binvox(empty).grid.any()
    with pytest.raises(ValueError, match="e.binvox: binvox grid has no occupied voxel"):
        parse_binvox(empty, "e.binvox", allow_empty=False)


def test_37_6_surface_faces_are_counted_before_they_are_built():
    grid = np.zeros((16, 16, 16), bool)
    grid[::2, ::2, ::2] = True                      # 512 isolated voxels: 3,072 faces
    bv = Binvox(grid, np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="3,072 boundary faces, over the limit of 3,000"):
        solid_surface(bv, max_quads=3000)
    v, f = solid_surface(bv, max_quads=3072)
    assert len(f) == 2 * 3072 and len(v) == 8 * 512
    assert MAX_SURFACE_QUADS >= 6 * 256**2           # a full 256^3 cube is within


def _resample_reference(bv: Binvox, transform: np.ndarray, resolution: int) -> np.ndarray:
    """The resampling as it was before slabs: one float64 copy of the grid, three einsums."""
    from dataset.geometry.binvox import _axis_map, _axis_overlap
    affine, offset = _axis_map(transform, "shapenet")
    nz = np.abs(affine) > 1e-12 * np.abs(affine).max()
    weights, src = [], []
    for a in range(3):
        s = int(np.flatnonzero(nz[a])[0])
        n = bv.grid.shape[s]
        mapped = affine[a, s] * (bv.translate[s] + np.arange(n + 1) * bv.scale / n) + offset[a]
        weights.append(_axis_overlap(np.minimum(mapped[:-1], mapped[1:]),
                                     np.maximum(mapped[:-1], mapped[1:]), resolution))
        src.append(s)
    occ = bv.grid.astype(np.float64).transpose(src)
    frac = np.einsum("ai,bj,ck,ijk->abc", *weights, occ)
    return frac > 1e-6


@pytest.mark.parametrize("shape", [(40, 6, 30), (5, 33, 9), (12, 12, 12)])
def test_37_6_slab_resampling_matches_the_whole_grid_computation(shape):
    rng = np.random.default_rng(sum(shape))
    grid = rng.random(shape) < 0.3
    grid.flat[0] = True
    bv = Binvox(grid, np.array([-0.4, 0.1, 0.2]), 1.3)
    v, _ = solid_surface(bv)
    _, transform = normalize(v @ SOURCE_ROTATIONS["shapenet"].T)
    for resolution in (7, 16, 32):
        assert np.array_equal(binvox_to_canonical(bv, transform, "shapenet", resolution),
                              _resample_reference(bv, transform, resolution))
    with pytest.raises(ValueError, match="resolution 512: a binvox is resampled onto grids of 1 "
                                         "to 256"):
        binvox_to_canonical(bv, transform, "shapenet", 512)
