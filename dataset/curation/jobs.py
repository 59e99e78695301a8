"""Resumable per-object jobs over stored meshes: voxel grids, depth views, shaded turntables.

An item is done when the store holds its output for the object's *current* mesh checksum and
the same configuration, so a rerun skips finished objects by content hash and redoes only those
whose mesh changed (e.g. a proxy replaced by a real ShapeNet model). Workers receive the packed
mesh bytes, so they need no access to the store (a Ray cluster needs no shared disk).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from dataset.core.codec import npz_bytes, pack_voxels, unpack_mesh
from dataset.core import progress
from dataset.core.executor import LocalExecutor, worker_threads
from dataset.core.store import Store


@dataclass(frozen=True)
class RenderConfig:
    """Depth views per object. Depth is z-depth in unit-cube units; background is 0.0."""
    n_views: int = 24
    width: int = 128
    height: int = 128
    fov_deg: float = 34.0  # at the nearest distance the unit cube's half-diagonal still fits
    elevation_range: tuple[float, float] = (-10.0, 60.0)
    distance: tuple[float, float] | float = (2.2, 2.8)
    roll_jitter_deg: float = 0.0
    jitter: float = 0.5
    seed: int = 0

    def config_hash(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ShadedConfig:
    """A turntable for people: K Lambert-shaded views, starting at the front."""
    k: int = 12
    size: int = 192
    elevation_deg: float = 20.0

    def config_hash(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


def _seed_for(object_id: str, seed: int) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}\x1f{object_id}".encode()).digest()[:8], "little")


def _voxel_work(arg: tuple[bytes, int]) -> tuple[bytes, int]:
    from dataset.geometry.voxelize import voxelize
    packed_mesh, resolution = arg
    v, f = unpack_mesh(packed_mesh)
    vox = voxelize(v, f, resolution, nthreads=worker_threads())
    return pack_voxels(vox), int(vox.sum())


def _depth_work(arg: tuple[bytes, str, RenderConfig]) -> tuple[bytes, dict]:
    from dataset.geometry.render import camera_arrays, render_depth, sample_views
    packed_mesh, object_id, cfg = arg
    v, f = unpack_mesh(packed_mesh)
    cams = sample_views(cfg.n_views, seed=_seed_for(object_id, cfg.seed),
                        elevation_range=cfg.elevation_range, distance=cfg.distance,
                        roll_jitter_deg=cfg.roll_jitter_deg, jitter=cfg.jitter,
                        width=cfg.width, height=cfg.height, fov_deg=cfg.fov_deg)
    depth = render_depth(v, f, cams, dtype=np.float16, nthreads=worker_threads())
    cam = camera_arrays(cams)
    return npz_bytes({"depth": depth, **cam}), {k: cam[k].tolist() for k in
                                           ("azimuth_deg", "elevation_deg", "distance", "roll_deg")}


def _shaded_work(arg: tuple[bytes, ShadedConfig]) -> bytes:
    from dataset.geometry.render import render_shaded
    packed_mesh, cfg = arg
    v, f = unpack_mesh(packed_mesh)
    return npz_bytes({"images": render_shaded(v, f, k=cfg.k, size=cfg.size,
                                              elevation_deg=cfg.elevation_deg, nthreads=worker_threads())})


def _todo_sql(kind: str, config_hash: str | int,
              class_name: str | None) -> tuple[str, list]:
    """The query `_todo` and the plans read: every object with a mesh, and its current output."""
    if kind == "voxels":
        from dataset.geometry.binvox import BINVOX_METHOD  # a model's own grid counts as current
        from dataset.geometry.voxelize import VOXEL_METHOD
        out = ("LEFT JOIN voxels x ON x.object_id = o.object_id AND x.mesh_checksum = "
               f"o.mesh_checksum AND x.method IN ('{VOXEL_METHOD}', '{BINVOX_METHOD}') "
               "AND x.resolution = ?")
    else:
        out = ("LEFT JOIN renders x ON x.object_id = o.object_id AND "
               f"x.mesh_checksum = o.mesh_checksum AND x.kind = '{kind}' AND x.config_hash = ?")
    where = ["o.mesh_checksum IS NOT NULL", "o.status <> 'rejected'"]
    params: list = [config_hash]
    if class_name:
        where.append("o.class = ?")
        params.append(class_name)
    return (f"SELECT o.object_id, o.mesh_checksum, m.blob, x.blob AS out_blob "
            f"FROM objects o JOIN meshes m ON m.checksum = o.mesh_checksum {out} "
            f"WHERE {' AND '.join(where)} ORDER BY o.object_id", params)


def _todo(store: Store, kind: str, config_hash: str | int, class_name: str | None,
          object_ids: list[str] | None) -> list[tuple[str, str, str]]:
    """(object, mesh checksum, mesh blob) of objects lacking a current output.

    An output whose blob file is gone counts as lacking: reading a corrupt blob moves it aside
    (`Store.get_blob`), so rerunning the job is how a corrupt grid or render is repaired.
    """
    rows = store.df(*_todo_sql(kind, config_hash, class_name))
    if object_ids is not None:
        rows = rows[rows["object_id"].isin(set(object_ids))]
    return [(oid, checksum, blob) for oid, checksum, blob, done in rows.itertuples(index=False)
            if not isinstance(done, str) or not store.blob_path(done).exists()]


def _insert(con, table: str, rows: list[dict], replace_objects: bool = False) -> None:
    """One statement per table per batch: row-at-a-time inserts cost more than the rendering."""
    if not rows:
        return
    frame = pd.DataFrame(rows)
    con.register("batch_rows", frame)
    if replace_objects:
        con.execute(f"DELETE FROM {table} WHERE object_id IN "
                    f"(SELECT DISTINCT object_id FROM batch_rows)")
    con.execute(f"INSERT OR REPLACE INTO {table} BY NAME SELECT * FROM batch_rows")
    con.unregister("batch_rows")


def _run(store: Store, todo, make_arg, work, rows_for, executor, desc: str,
         batch_size: int = 64, batch_seconds: float = 2.0) -> dict:
    """Stream `work` over `todo`; `rows_for(oid, checksum, result)` stores blobs and returns
    {table: [row, …]}, committed every `batch_size` objects or `batch_seconds`, whichever comes
    first: few enough transactions to stay cheap, few enough results at risk in a crash."""
    executor = executor or LocalExecutor()
    meta = {oid: checksum for oid, checksum, _ in todo}
    items = ((oid, make_arg(oid, store.get_blob(blob))) for oid, _, blob in todo)
    stats = {"todo": len(todo), "done": 0, "errors": []}
    batch: dict[str, list] = {}
    pending = 0
    last = time.monotonic()
    progress.record(desc, f"0 of {len(todo)} objects stored")

    def flush():
        nonlocal pending, last
        last = time.monotonic()
        if pending:
            os.sync()  # the batch's blobs are on disk before the rows pointing at them
            with store.write() as con:
                for table, rows in batch.items():
                    _insert(con, table, rows, replace_objects=(table == "views"))
            stats["done"] += pending
            batch.clear()
            pending = 0
            progress.record(desc, f"{stats['done']} of {len(todo)} objects stored")

    for out in executor.map(work, items, total=len(todo), desc=desc):
        if out.ok:
            for table, rows in rows_for(out.key, meta[out.key], out.result).items():
                batch.setdefault(table, []).extend(rows)
            pending += 1
            if pending >= batch_size or time.monotonic() - last >= batch_seconds:
                flush()
        else:
            stats["errors"].append((out.key, out.error))
    flush()
    return stats


def voxelize_all(store: Store, resolution: int = 64, executor=None, class_name: str | None = None,
                 object_ids: list[str] | None = None) -> dict:
    """Solid occupancy grids for every object whose current mesh has none at `resolution`."""
    from dataset.geometry.voxelize import VOXEL_METHOD
    todo = _todo(store, "voxels", resolution, class_name, object_ids)

    def rows_for(oid, checksum, result):
        packed, occupied = result
        return {"voxels": [dict(object_id=oid, mesh_checksum=checksum, resolution=resolution,
                                blob=store.put_blob(packed, sync=False), occupied=occupied,
                                method=VOXEL_METHOD)]}

    return _run(store, todo, lambda oid, m: (m, resolution), _voxel_work, rows_for, executor,
                f"voxelize {resolution}³")


def render_all(store: Store, config: RenderConfig = RenderConfig(), executor=None,
               class_name: str | None = None, object_ids: list[str] | None = None) -> dict:
    """Depth views (with intrinsics, poses and view labels) for objects lacking them."""
    from dataset.geometry.render import view_label
    h = config.config_hash()
    todo = _todo(store, "depth", h, class_name, object_ids)

    def rows_for(oid, checksum, result):
        data, cams = result
        render = dict(object_id=oid, mesh_checksum=checksum, kind="depth", config_hash=h,
                      n_views=config.n_views, width=config.width, height=config.height,
                      blob=store.put_blob(data, sync=False))
        views = [dict(object_id=oid, view_index=i, azimuth=az, elevation=el, distance=d,
                      roll=r, view_label=view_label(az))
                 for i, (az, el, d, r) in enumerate(zip(cams["azimuth_deg"], cams["elevation_deg"],
                                                        cams["distance"], cams["roll_deg"]))]
        return {"renders": [render], "views": views}

    return _run(store, todo, lambda oid, m: (m, oid, config), _depth_work, rows_for, executor,
                "depth views")


def render_shaded_all(store: Store, config: ShadedConfig = ShadedConfig(), executor=None,
                      class_name: str | None = None, object_ids: list[str] | None = None) -> dict:
    """Shaded turntables for the annotation app."""
    h = config.config_hash()
    todo = _todo(store, "shaded", h, class_name, object_ids)

    def rows_for(oid, checksum, data):
        return {"renders": [dict(object_id=oid, mesh_checksum=checksum, kind="shaded",
                                 config_hash=h, n_views=config.k, width=config.size,
                                 height=config.size, blob=store.put_blob(data, sync=False))]}

    return _run(store, todo, lambda oid, m: (m, config), _shaded_work, rows_for, executor,
                "shaded turntables")


# ----------------------------------------------------------------------------- plans
# What each job will store and how long it takes, for the plan printed before it starts
# (``dataset.core.plan``). Seconds: wall time with 2 workers on this 2-core machine (shared, load
# 4 to 6), measured 2026-12-25 on the procedural demo: the default preset from nothing (480
# objects: 64³ grids, 16 views of 128², 12 turntable views of 192²; 65 s in all) and 120 of its
# objects, then 40 objects per class at 500-600 views of 128² (0.27 ms per car view, 0.4 per
# airplane, 1.0 per couch). Bytes: from the store's own blobs of the same kind and size when it
# has some (the class's own first), else these constants, measured in the same runs. Estimates.
VOXEL_SECONDS = (0.010, 0.006)        # per object: fixed + this x (resolution / 64)³ (64³: 0.014
                                      # to 0.025 s measured; the cubic part is assumed above 64)
DEPTH_SECONDS_PER_OBJECT = 0.010      # unpacking the mesh, building the ray-casting scene
DEPTH_SECONDS_PER_IMAGE = 0.0006      # per 128² depth image, scaled by the pixels
SHADED_SECONDS_PER_IMAGE = 0.005      # per 192² shaded image, scaled by the pixels (4.2-6.4 ms)
DEPTH_BYTES_PER_PIXEL = 0.150         # couches, the largest (2,792-2,860 B per 128² view; cars
                                      # 2,040-2,150, airplanes 1,000-1,090)
DEPTH_VIEW_BYTES = 360                # per view whatever its size: its pose and camera arrays
                                      # (the tiny demo's 64² views: 775 B, the default's 128²: 2,012)
SHADED_BYTES_PER_PIXEL = 0.045        # 1,634 B per 192² shaded view
VIEW_ROW_BYTES = 150                  # the `views` table's row per depth view, in store.duckdb
POOL_START_SECONDS = 1.5              # starting the worker pool, once per job with work to do


def _plan_todo(store: Store, con, kind: str, config_hash: str | int,
               class_name: str | None) -> int:
    from dataset.core.plan import query
    sql, params = _todo_sql(kind, config_hash, class_name)
    return sum(1 for *_, done in query(con, sql, params)
               if not isinstance(done, str) or not store.blob_path(done).exists())


def _measured(store: Store, con, sql: str, params: list) -> float | None:
    """Mean bytes per unit of up to 256 of the store's blobs that `sql` selects (blob, units)."""
    from dataset.core.plan import blob_bytes, query
    return blob_bytes(store, query(con, sql + " LIMIT 256", params))


def plan_voxelize(store: Store, con, resolution: int, class_name: str | None = None,
                  workers: int | None = None, new_objects: int = 0):
    """The voxel step of a plan: objects lacking a current grid (+ `new_objects` not yet stored)."""
    from dataset.core.plan import Step, speedup
    n = _plan_todo(store, con, "voxels", resolution, class_name) + new_objects
    per = VOXEL_SECONDS[0] + VOXEL_SECONDS[1] * (resolution / 64) ** 3
    grid = math.ceil(resolution ** 3 / 8)   # packed bits, one per cell (exact)
    return Step(f"voxels {resolution}³", n, bytes=n * grid,
                seconds=n * per / speedup(workers) + POOL_START_SECONDS * bool(n),
                basis=f"{grid:,} B per grid (packed bits)")


def plan_render(store: Store, con, config: RenderConfig, class_name: str | None = None,
                workers: int | None = None, new_objects: int = 0,
                bytes_per_pixel: float | None = None):
    """The depth-view step of a plan: objects lacking these views, their images and bytes
    (`bytes_per_pixel`: the caller's figure for its shapes, where the store has no views yet)."""
    from dataset.core.plan import Step, speedup
    n = _plan_todo(store, con, "depth", config.config_hash(), class_name) + new_objects
    pixels = config.width * config.height
    sql = ("SELECT r.blob, r.n_views FROM renders r JOIN objects o USING (object_id) WHERE "
           "r.kind = 'depth' AND r.width = ? AND r.height = ?")
    size = [config.width, config.height]
    # a class's own views first: shapes compress differently (car 2,080 B, couch 2,853 B)
    measured = (class_name and _measured(store, con, sql + " AND o.class = ?",
                                         [*size, class_name])) or _measured(store, con, sql, size)
    per_image = measured or (bytes_per_pixel or DEPTH_BYTES_PER_PIXEL) * pixels + DEPTH_VIEW_BYTES
    basis = (f"{per_image:,.0f} B per {config.width}x{config.height} image, "
             + ("measured from this store's renders" if measured else
                "measured on the demo" if bytes_per_pixel else
                "measured on the demo's couches, the largest"))
    images = n * config.n_views
    seconds = n * DEPTH_SECONDS_PER_OBJECT + images * DEPTH_SECONDS_PER_IMAGE * pixels / 128**2
    return Step("depth views", n, images=images,
                bytes=math.ceil(images * (per_image + VIEW_ROW_BYTES)),
                seconds=seconds / speedup(workers) + POOL_START_SECONDS * bool(n), basis=basis)


def plan_shaded(store: Store, con, config: ShadedConfig, class_name: str | None = None,
                workers: int | None = None, new_objects: int = 0):
    """The turntable step of a plan."""
    from dataset.core.plan import Step, speedup
    n = _plan_todo(store, con, "shaded", config.config_hash(), class_name) + new_objects
    pixels = config.size ** 2
    measured = _measured(store, con, "SELECT blob, n_views FROM renders WHERE kind = 'shaded' "
                         "AND width = ?", [config.size])
    per_image = measured or SHADED_BYTES_PER_PIXEL * pixels
    images = n * config.k
    return Step("turntables", n, images=images, bytes=math.ceil(images * per_image),
                seconds=images * SHADED_SECONDS_PER_IMAGE * pixels / 192**2 / speedup(workers)
                + POOL_START_SECONDS * bool(n),
                basis=f"{per_image:,.0f} B per {config.size}² image"
                      + (", measured from this store" if measured else ""))
