"""Benchmark the geometry layer: voxelization and depth rendering throughput.

    python bench/bench_geometry.py [--views 20] [--size 224] [--repeats 5]

(a) 64^3 solid voxelization, ours vs trimesh ``voxelized(pitch).fill()``
    (goal: >= 20x faster);
(b) depth images/s end to end (``render_views_to_file``: BVH build, rays, cast,
    float16 .npz written to a temp dir) vs a bare ``cast_rays`` of prepared
    full-image rays on a prebuilt scene (goal: >= 0.8x). The end-to-end path only
    casts rays inside each view's projected bounding box; the "no-cull" column
    is the same pipeline casting every pixel, i.e. the pure pipeline overhead.
Timings are medians of interleaved repeats, because the CPU is shared.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dataset.geometry import normalize, render_views_to_file, sample_views, to_canonical, voxelize  # noqa: E402
from dataset.geometry.render import build_scene, camera_arrays, camera_rays, cast_depth, save_npz  # noqa: E402

FIXTURE = (Path(__file__).resolve().parents[1].parent / "shared" / "fixtures/shapenet/v2/02691156"
           / "a0d3a490ee1b74762a4947824596dce3/models/model_normalized.obj")


def _soup(mesh: trimesh.Trimesh, seed: int = 0) -> trimesh.Trimesh:
    tri = mesh.triangles[np.random.default_rng(seed).permutation(len(mesh.faces))]
    return trimesh.Trimesh(tri.reshape(-1, 3), np.arange(3 * len(tri)).reshape(-1, 3), process=False)


def meshes() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Normalized test meshes: the real fixture plus primitives, soups and booleans."""
    out: dict[str, trimesh.Trimesh] = {}
    if FIXTURE.exists():
        m = trimesh.load(FIXTURE, force="mesh", process=False)
        m.vertices = to_canonical(m.vertices, "shapenet")
        out["shapenet plane (soup)"] = m
    else:
        print(f"note: fixture absent ({FIXTURE}), primitives only")
    rng = np.random.default_rng(0)
    out["icosphere s4"] = trimesh.creation.icosphere(subdivisions=4)
    bumpy = trimesh.creation.icosphere(subdivisions=5)
    bumpy.vertices *= 1.0 + 0.1 * rng.standard_normal((len(bumpy.vertices), 1))
    out["perturbed icosphere s5"] = bumpy
    boxes = [trimesh.creation.box(extents=e).apply_translation(t) for e, t in
             [((1.0, 0.3, 0.2), (0, 0, 0)), ((0.2, 0.9, 0.2), (0.2, 0, 0.1)), ((0.3, 0.3, 0.8), (-0.3, 0.2, 0))]]
    out["box union (manifold)"] = trimesh.boolean.union(boxes, engine="manifold")
    out["torus"] = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    out["icosphere s5 soup"] = _soup(trimesh.creation.icosphere(subdivisions=5))
    result = {}
    for name, m in out.items():
        v, _ = normalize(np.asarray(m.vertices))
        result[name] = (v, np.asarray(m.faces))
    return result


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def bench_voxels(data, repeats: int) -> None:
    print("\n(a) 64^3 solid voxelization")
    print(f"{'mesh':26s} {'faces':>7s} {'ours ms':>9s} {'trimesh ms':>11s} {'speed-up':>9s} {'filled':>7s}")
    ratios = []
    for name, (v, f) in data.items():
        tm = trimesh.Trimesh(v, f, process=False)
        ours, theirs = [], []
        for i in range(repeats):
            ours.append(_time(lambda: voxelize(v, f, 64)))
            if i < 2:  # trimesh is slow; two runs are enough for a median-of-two
                theirs.append(_time(lambda: tm.voxelized(1.0 / 64).fill()))
        o, t = statistics.median(ours), statistics.median(theirs)
        ratios.append(t / o)
        print(f"{name:26s} {len(f):7d} {o * 1e3:9.1f} {t * 1e3:11.1f} {t / o:8.1f}x {int(voxelize(v, f).sum()):7d}")
    print(f"{'geometric mean speed-up':26s} {'':7s} {'':9s} {'':11s} {np.exp(np.mean(np.log(ratios))):8.1f}x"
          "   (goal >= 20x)")


def _write_uncull(v, f, cams, path) -> None:
    """render_views_to_file without projected-box culling: every pixel gets a ray."""
    depth = cast_depth(build_scene(v, f), cams, None, np.float16)
    save_npz(path, {"depth": depth, **camera_arrays(cams)})


def bench_depth(data, views: int, size: int, repeats: int) -> None:
    print(f"\n(b) depth rendering, {views} views of {size}x{size} per object")
    print(f"{'mesh':26s} {'bare img/s':>11s} {'e2e img/s':>10s} {'ratio':>6s} "
          f"{'no-cull img/s':>14s} {'ratio':>6s} {'KiB/obj':>8s}")
    tot_bare = tot_e2e = tot_full = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, (v, f)) in enumerate(data.items()):
            cams = sample_views(views, seed=k, width=size, height=size)
            scene = build_scene(v, f)
            rays = o3d.core.Tensor.from_numpy(camera_rays(cams))
            scene.cast_rays(rays)  # builds the BVH, so "bare" is the cast alone
            out = Path(tmp) / f"obj{k}.npz"
            bare, e2e, full = [], [], []
            for _ in range(repeats):
                bare.append(_time(lambda: scene.cast_rays(rays)))
                e2e.append(_time(lambda: render_views_to_file(v, f, cams, out)))
                full.append(_time(lambda: _write_uncull(v, f, cams, Path(tmp) / "full.npz")))
            b, e, u = statistics.median(bare), statistics.median(e2e), statistics.median(full)
            tot_bare += b
            tot_e2e += e
            tot_full += u
            print(f"{name:26s} {views / b:11.1f} {views / e:10.1f} {b / e:6.2f} {views / u:14.1f} {b / u:6.2f} "
                  f"{out.stat().st_size / 1024:8.1f}")
    n = views * len(data)
    print(f"{'all objects':26s} {n / tot_bare:11.1f} {n / tot_e2e:10.1f} {tot_bare / tot_e2e:6.2f} "
          f"{n / tot_full:14.1f} {tot_bare / tot_full:6.2f}   (goal >= 0.8)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    data = meshes()
    print(f"open3d {o3d.__version__}, trimesh {trimesh.__version__}, {len(data)} meshes")
    bench_voxels(data, args.repeats)
    bench_depth(data, args.views, args.size, args.repeats)


if __name__ == "__main__":
    main()
