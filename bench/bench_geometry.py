"""Benchmark the geometry layer: voxelization and depth rendering throughput.

    python bench/bench_geometry.py [--views 20] [--size 128] [--repeats 5] [--copies 40] [--voxels-only]
                                   [--quick]

(a) 64^3 solid voxelization, ours vs trimesh ``voxelized(pitch).fill()``
    (goal: >= 20x faster), and IoU with ShapeNet's own binvox on the real fixture (>= 0.90);
(b) depth images/s end to end through the store (``dataset render``: mesh blob read,
    BVH build, rays, cast, float16 .npz blob written, rows committed) vs a bare
    ``cast_rays`` of prepared full-image rays on prebuilt scenes of the same views
    (goal: >= 0.8x). The pipeline only casts rays inside each view's projected
    bounding box of the mesh (same pixels, same depths; tested).
Timings are medians of interleaved repeats, because the CPU is shared.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

from harness import Bench

from dataset.geometry.frames import to_canonical
from dataset.geometry.normalize import normalize
from dataset.geometry.render import build_scene, camera_rays, sample_views
from dataset.geometry.voxelize import voxelize

FIXTURE = (Path(__file__).resolve().parents[1].parent / "shared" / "fixtures/shapenet/v2/02691156"
           / "a0d3a490ee1b74762a4947824596dce3/models/model_normalized.obj")


def _soup(mesh: trimesh.Trimesh, seed: int = 0) -> trimesh.Trimesh:
    tri = mesh.triangles[np.random.default_rng(seed).permutation(len(mesh.faces))]
    return trimesh.Trimesh(tri.reshape(-1, 3), np.arange(3 * len(tri)).reshape(-1, 3), process=False)


def meshes() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Normalized test meshes: the real fixture, generated objects, primitives, soups, booleans."""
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
    from dataset.synthetic.shapes import generate  # the embedded default's own meshes
    for cls in ("couch", "car", "airplane"):
        out[f"procedural {cls}"] = generate(cls, 0).mesh
    result = {}
    for name, m in out.items():
        v, _ = normalize(np.asarray(m.vertices))
        result[name] = (v, np.asarray(m.faces))
    return result


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def bench_voxels(bench: Bench, data, repeats: int) -> None:
    print("\n(a) 64^3 solid voxelization")
    print(f"{'mesh':26s} {'faces':>7s} {'ours ms':>9s} {'trimesh ms':>11s} {'speed-up':>9s} {'filled':>7s}")
    ratios, ours_all, theirs_all = [], [], []
    for name, (v, f) in data.items():
        tm = trimesh.Trimesh(v, f, process=False)
        ours, theirs = [], []
        for i in range(repeats):
            ours.append(_time(lambda: voxelize(v, f, 64)))
            if i < 2:  # trimesh is slow; two runs are enough for a median-of-two
                theirs.append(_time(lambda: tm.voxelized(1.0 / 64).fill()))
        o, t = statistics.median(ours), statistics.median(theirs)
        ratios.append(t / o)
        ours_all.append(o)
        theirs_all.append(t)
        print(f"{name:26s} {len(f):7d} {o * 1e3:9.1f} {t * 1e3:11.1f} {t / o:8.1f}x {int(voxelize(v, f).sum()):7d}")
    print(f"{'geometric mean speed-up':26s} {'':7s} {'':9s} {'':11s} {np.exp(np.mean(np.log(ratios))):8.1f}x")
    geo = lambda xs: float(np.exp(np.mean(np.log(xs))))  # noqa: E731  (of ratios = ratio of these)
    bench.compare("trimesh voxelized().fill() (geometric mean)", geo(theirs_all), geo(ours_all),
                  "ours", goal=20, lower_is_better=False)


def bench_iou() -> None:
    """Agreement with ShapeNet's own solid binvox on the real fixture (the issue's >= 0.90)."""
    from dataset.geometry.binvox import binvox_in_frame, binvox_to_canonical, read_binvox
    from evaluation.metrics import iou
    solid = FIXTURE.with_name("model_normalized.solid.binvox")
    if not solid.exists():
        print(f"\n(a') IoU skipped: {solid} absent")
        return
    m = trimesh.load(FIXTURE, force="mesh", process=False)
    verts, transform = normalize(to_canonical(m.vertices, "shapenet"))
    bv = read_binvox(solid)
    ref, lower, size = binvox_in_frame(bv, transform)
    on_lattice = iou(voxelize(verts, m.faces, 64, lower=lower, size=size), ref)
    centred = iou(voxelize(verts, m.faces, 64), binvox_to_canonical(bv, transform))
    print(f"\n(a') IoU with ShapeNet solid.binvox (128^3 pooled to 64^3, canonical frame): "
          f"{on_lattice:.4f} on its lattice (goal >= 0.90), {centred:.4f} resampled onto our centred grid")


def _store_with(data, root: Path):
    """A scratch store holding the benchmark meshes as ordinary objects."""
    from dataset.sources.meshes import prepare_mesh, store_prepared
    from dataset.core.store import Store
    store = Store(root)
    now = datetime.now(timezone.utc).replace(tzinfo=None)
    with store.write() as con:
        for k, (v, f) in enumerate(data.values()):
            prepared = prepare_mesh(v, f, np.eye(3))
            store_prepared(con, f"bench{k}", "couch", "files", "-", prepared,
                           store.put_blob(prepared["packed"]), now)
    return store


BARE_OBJECTS = 36


def bench_depth(bench: Bench, data, views: int, size: int, repeats: int, copies: int = 40) -> None:
    """The real job (`dataset render`: blob read, BVH, rays, cast, npz, blob write, rows).

    Each mesh appears `copies` times (as distinct objects with their own views) so the job has
    a realistic size, by default the 360 objects the embedded demo renders: a job's own fixed
    costs (forking the pool, DuckDB connections for the to-do query and each commit, the sync:
    ~0.15-0.2 s) are a sixth of a 36-object job but little of a real one. Bare casts use the
    first 36 objects only: holding every object's prepared rays would make the baseline
    memory-bound. This CPU's speed drifts by
    +-20% within seconds, so every e2e run is bracketed by two bare runs and the ratio is taken
    per run; the median and range print."""
    data = {f"{name} #{c}": vf for c in range(copies) for name, vf in data.items()}
    from dataset.core.executor import LocalExecutor
    from dataset.curation.jobs import RenderConfig, _seed_for, render_all
    cfg = RenderConfig(n_views=views, width=size, height=size)
    print(f"\n(b) depth rendering, {views} views of {size}x{size} per object, {len(data)} objects, "
          f"{repeats} repeats")
    with tempfile.TemporaryDirectory() as tmp:
        store = _store_with(data, Path(tmp) / "store")
        scenes = []  # bare rays stay in memory (8 MB per object at 20 views): the first 36 objects
        for k, (v, f) in enumerate(list(data.values())[:BARE_OBJECTS]):
            ids = store.df("SELECT object_id FROM objects WHERE object_id = ?", [f"bench{k}"])
            cams = sample_views(views, seed=_seed_for(ids.iloc[0, 0], cfg.seed),
                                elevation_range=cfg.elevation_range, distance=cfg.distance,
                                jitter=cfg.jitter, width=size, height=size, fov_deg=cfg.fov_deg)
            scene = build_scene(v, f)
            rays = o3d.core.Tensor.from_numpy(camera_rays(cams))
            scene.cast_rays(rays)  # builds the BVH, so "bare" is the cast alone
            scenes.append((scene, rays))

        def bare() -> float:
            """Seconds per image."""
            return _time(lambda: [s.cast_rays(r) for s, r in scenes]) / (views * len(scenes))

        executors = {"in-process": LocalExecutor(1), "process pool (default)": LocalExecutor()}
        bares, e2e, ratios = [], {k: [] for k in executors}, {k: [] for k in executors}
        for _ in range(repeats):
            for name, ex in executors.items():
                with store.write() as con:
                    con.execute("DELETE FROM renders")
                before = bare()
                e = _time(lambda ex=ex: render_all(store, cfg, ex))
                after = bare()
                bares += [before, after]
                n = views * len(data)
                e2e[name].append(e)
                ratios[name].append((before + after) / 2 / (e / n))
        kib = store.df("SELECT blob FROM renders").blob.map(
            lambda d: store.blob_path(d).stat().st_size).mean() / 1024
    print(f"{'bare cast_rays (Embree, all cores)':40s} {1 / statistics.median(bares):9.1f} img/s"
          f"   (on the first {len(scenes)} objects)")
    for name, times in e2e.items():
        r = ratios[name]
        print(f"{'end to end through the store, ' + name:40s} {n / statistics.median(times):9.1f} img/s   "
              f"ratio {statistics.median(r):.2f} (runs {min(r):.2f}-{max(r):.2f})   (goal >= 0.8)")
    print(f"{kib:.0f} KiB per object (float16 depth + cameras, zstd level 1)")
    e2e_per_image = statistics.median(e2e["process pool (default)"]) / n
    bench.compare("bare cast_rays per image", statistics.median(bares), e2e_per_image,
                  "end to end through the store (process pool)", goal=0.8, lower_is_better=False)
    bench.note(kib_per_object=kib, objects=len(data), views=views, size=size)


def main(argv: list[str] | None = None) -> None:
    bench = Bench("bench_geometry", __doc__)
    ap = bench.parser
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--copies", type=int, default=40,
                    help="objects per benchmark mesh in the render job (40 x 9 meshes = the demo's 360)")
    ap.add_argument("--voxels-only", action="store_true", help="run (a) and (a') only, skip the render job")
    args = bench.parse(argv)
    data = meshes()
    if args.quick:  # three small meshes, one repeat, a render job of a few objects
        data = {k: data[k] for k in ("icosphere s4", "torus", "procedural couch")}
        args.repeats, args.views, args.size, args.copies = 1, 4, 64, 2
    print(f"open3d {o3d.__version__}, trimesh {trimesh.__version__}, {len(data)} meshes")
    bench_voxels(bench, data, args.repeats)
    bench_iou()
    if not args.voxels_only:
        bench_depth(bench, data, args.views, args.size, args.repeats, args.copies)
    bench.finish()


if __name__ == "__main__":
    main()
