"""The embedded default data set, and AMT-proxy shapes for the real crowd annotations.

`build_demo` goes from nothing to the snapshot `demo-v1`: procedural meshes whose parameters
carry the six attributes, curation checks, voxels, depth views, shaded turntables, simulated
annotators (ids kept), splits and agreement. Every step is resumable: rerunning skips objects
already generated, annotated, voxelized or rendered.

`build_amt_proxy` pairs the paper's real ratings and sentences with generated shapes whose
attribute-linked parameters follow each object's mean human ratings, so the realistic benchmark
has geometry that carries the same attributes. A real ShapeNet mesh imported later for the same
id replaces the proxy (see `dataset.sources.meshes`).
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd

from dataset.curation import jobs
from dataset.core import progress
from dataset.core.errors import GroundingError, Refused
from dataset import snapshot
from dataset.snapshot.agreement import compute_and_store
from dataset.sources.amt import import_amt
from dataset.core.executor import LocalExecutor
from dataset.sources.meshes import prepare_mesh, store_prepared, update_class_outliers
from dataset.curation.splits import assign_missing
from dataset.core.store import Store
from dataset.synthetic.annotators import WorkerPool, object_rng, simulate_annotations
from dataset.synthetic.shapes import generate, generate_from_scores

DEMO_VERSION = "demo-v1"
AMT_PROXY_VERSION = "amt-proxy-v1"


@dataclass(frozen=True)
class DemoPreset:
    objects_per_class: dict
    resolution: int
    render: jobs.RenderConfig
    turntable: int
    annotators_per_object: int = 10
    seed: int = 0


PRESETS = {
    # for the test suite: seconds
    "tiny": DemoPreset({"couch": 24, "car": 24, "airplane": 24}, 32,
                       jobs.RenderConfig(n_views=8, width=64, height=64), 4),
    # the README's main job: minutes on 2 cores
    "default": DemoPreset({"couch": 160, "car": 160, "airplane": 160}, 64,
                          jobs.RenderConfig(n_views=16, width=128, height=128), 12),
    # the paper's scale, for machines that can afford it
    "paper": DemoPreset({"couch": 1250, "car": 3405, "airplane": 4044}, 64,
                        jobs.RenderConfig(n_views=600, width=128, height=128), 12),
}


# The AMT-proxy benchmark: 8,699 objects, so fewer and smaller depth views than the demo
# (HBEONet sees 64x64 crops either way); 20 views leave about 5 side-rear and 7 frontal views
# per object for view transfer.
AMT_PROXY_PRESET = DemoPreset({}, 64, jobs.RenderConfig(n_views=20, width=96, height=96), 12)


def restrict_classes(preset: DemoPreset, classes: list[str] | tuple[str, ...] | None
                     ) -> DemoPreset:
    """The preset with only `classes` (in the preset's order); the preset itself for None.

    Why: the paper's scale is one class at a time on most machines (couches alone are 750k
    views); the objects kept are the very ones the whole preset builds (same ids, same seeds),
    so a class built alone and later joined by the others is the same data. An unknown or
    repeated class is refused, naming the known ones.
    """
    if classes is None:
        return preset
    known = list(preset.objects_per_class)
    names = [c.strip() for c in classes if c.strip()]
    bad = [c for c in names if c not in known]
    expected = f"expected a comma-separated list of {', '.join(known)}"
    if bad or not names:
        raise Refused(f"build-demo --classes: unknown class {', '.join(map(repr, bad))}; {expected}"
                      if bad else f"build-demo --classes: no class given; {expected}")
    if len(set(names)) != len(names):
        raise Refused(f"build-demo --classes: a class is named twice in {','.join(names)!r}; "
                      f"{expected}, each at most once")
    return replace(preset, objects_per_class={c: n for c, n in preset.objects_per_class.items()
                                              if c in names})


def _generated_work(arg: tuple[str, int]) -> dict:
    class_name, seed = arg
    shape = generate(class_name, seed)
    return _prepared(shape)


def _proxy_work(arg: tuple[str, dict, int]) -> dict:
    class_name, targets, seed = arg
    return _prepared(generate_from_scores(class_name, targets, seed, realism="real"))


def _prepared(shape) -> dict:
    m = shape.mesh
    prepared = prepare_mesh(np.asarray(m.vertices), np.asarray(m.faces), np.eye(3))
    prepared["params"] = shape.params
    prepared["scores"] = shape.scores
    return prepared


def _write_meshes(store: Store, outcomes, classes: dict[str, str], source: str) -> list:
    """Store prepared meshes in small transactions; returns the errors."""
    errors, batch = [], []
    stored = 0

    def flush():
        nonlocal stored
        if not batch:
            return
        now = datetime.now(timezone.utc).replace(tzinfo=None)
        blobs = [store.put_blob(r["packed"]) for _, r in batch]
        with store.write() as con:
            for (oid, r), blob in zip(batch, blobs):
                store_prepared(con, oid, classes[oid], source, f"{source}:{oid}", r, blob, now,
                               params=r["params"], true_scores=r["scores"])
        stored += len(batch)
        batch.clear()
        progress.record(f"{source} meshes", f"{stored} of {len(classes)} objects stored")

    for out in outcomes:
        if out.ok:
            batch.append((out.key, out.result))
            if len(batch) >= 32:
                flush()
        else:
            errors.append((out.key, out.error))
    flush()
    return errors


def demo_object_id(class_name: str, index: int) -> str:
    return f"demo-{class_name}-{index:05d}"


def generate_objects(store: Store, preset: DemoPreset, executor=None) -> list:
    store.ensure_schema()
    have = set(store.df("SELECT object_id FROM objects WHERE mesh_checksum IS NOT NULL")
               ["object_id"])
    todo = [(demo_object_id(c, i), c, preset.seed * 1_000_003 + i)
            for c, n in preset.objects_per_class.items() for i in range(n)]
    todo = [t for t in todo if t[0] not in have]
    classes = {oid: c for oid, c, _ in todo}
    executor = executor or LocalExecutor()
    outs = executor.map(_generated_work, ((oid, (c, s)) for oid, c, s in todo),
                        total=len(todo), desc="generate shapes")
    return _write_meshes(store, outs, classes, "procedural")


#: Simulated responses per transaction: the paper preset's 87k responses in one transaction were
#: all lost to an interrupt (issue 35); per 2,000 an interrupt loses at most one chunk's worth
#: (about 2.5 s of work) and the commits cost little next to the simulation.
CROWD_CHUNK = 2_000


def simulate_crowd(store: Store, preset: DemoPreset, chunk: int = CROWD_CHUNK) -> int:
    """Ten simulated workers per generated object that has no responses yet.

    Written in transactions of about `chunk` responses over whole objects, so an interrupt
    keeps every committed chunk and a rerun simulates only the objects still without
    responses. An object's responses come from its own random stream and ids, so they are the
    same whichever run writes them, and a chunk written twice inserts nothing new (INSERT OR
    IGNORE on the response ids).
    """
    rows = store.df("SELECT object_id, class, CAST(true_scores AS VARCHAR) AS s FROM objects "
                    "WHERE source = 'procedural' AND true_scores IS NOT NULL AND object_id NOT IN "
                    "(SELECT DISTINCT object_id FROM sentences) ORDER BY object_id")
    if rows.empty:
        return 0
    pool = WorkerPool(seed=preset.seed)
    per_chunk = max(1, chunk // max(1, preset.annotators_per_object))
    total, written = len(rows) * preset.annotators_per_object, 0
    objects = list(rows.itertuples(index=False))
    for start in range(0, len(objects), per_chunk):
        written += _simulate_chunk(store, preset, pool, objects[start:start + per_chunk])
        progress.record("simulated annotations",
                        f"{written:,} of {total:,} new responses stored (whole objects)")
    return written


def _simulate_chunk(store: Store, preset: DemoPreset, pool: WorkerPool, objects: list) -> int:
    """Simulate and store the responses of `objects` in one transaction; returns how many."""
    now = datetime.now(timezone.utc).replace(tzinfo=None)
    ratings, sentences, workers = [], [], set()
    for oid, cls, s in objects:
        anns = simulate_annotations(cls, json.loads(s), pool, n=preset.annotators_per_object,
                                    rng=object_rng(preset.seed, oid))
        for k, a in enumerate(anns):
            rid = hashlib.sha1(f"{oid}\x1f{a.worker_id}\x1f{k}".encode()).hexdigest()[:20]
            workers.add(a.worker_id)
            sentences.append((rid, oid, a.worker_id, a.description, now, "simulated"))
            ratings += [(rid, oid, a.worker_id, attr, int(v), now, "simulated")
                        for attr, v in a.ratings.items()]
    with store.write() as con:
        con.executemany("INSERT OR IGNORE INTO annotators (annotator_id, role, note) VALUES "
                        "(?, 'annotator', 'simulated worker')", [[w] for w in sorted(workers)])
        con.register("new_sent", pd.DataFrame(sentences, columns=[
            "response_id", "object_id", "annotator_id", "text", "submitted_at", "batch"]))
        con.register("new_rat", pd.DataFrame(ratings, columns=[
            "response_id", "object_id", "annotator_id", "attribute", "value", "submitted_at",
            "batch"]))
        con.execute("INSERT OR IGNORE INTO sentences BY NAME SELECT * FROM new_sent")
        con.execute("INSERT OR IGNORE INTO ratings BY NAME SELECT * FROM new_rat")
    return len(sentences)


def build_demo(store: Store, preset: str | DemoPreset = "default", executor=None,
               version: str = DEMO_VERSION, log=print,
               classes: list[str] | None = None) -> dict:
    """From nothing to the snapshot `version`; returns timings and counts. `classes` builds
    only those classes of the preset (`restrict_classes`)."""
    p = restrict_classes(PRESETS[preset] if isinstance(preset, str) else preset, classes)
    executor = executor or LocalExecutor()
    t = {"start": time.perf_counter()}
    errors = generate_objects(store, p, executor)
    update_class_outliers(store, sorted(p.objects_per_class))
    t["meshes"] = time.perf_counter()
    responses = simulate_crowd(store, p)
    t["annotations"] = time.perf_counter()
    errors += _derive_and_snapshot(store, p, executor, version,
                                   "embedded default (procedural demo)", t, log)
    return {"seconds": _step_seconds(t), "total_seconds": round(t["snapshot"] - t["start"], 1),
            "new_responses": responses, "errors": errors}


def _derive_and_snapshot(store: Store, p: DemoPreset, executor, version: str, note: str,
                         t: dict, log) -> list:
    """Voxels, depth views, turntables, splits, agreement, then the snapshot (each resumable:
    jobs skip finished objects, an existing snapshot is left as it is)."""
    errors = []
    for step, fn in (("voxels", lambda: jobs.voxelize_all(store, p.resolution, executor)),
                     ("renders", lambda: jobs.render_all(store, p.render, executor)),
                     ("turntables", lambda: jobs.render_shaded_all(
                         store, jobs.ShadedConfig(k=p.turntable), executor))):
        errors += fn()["errors"]
        t[step] = time.perf_counter()
    assign_missing(store, seed=p.seed)
    compute_and_store(store)
    existing = {m["version"] for m in snapshot.list_versions(store)}
    if version in existing:
        log(f"snapshot {version} already exists; left as it is")
    else:
        snapshot.create(store, version, note=note, seed=p.seed)
    progress.record("snapshot", f"{version} published")
    t["snapshot"] = time.perf_counter()
    return errors


def _step_seconds(t: dict) -> dict:
    steps = [s for s in ("meshes", "annotations", "voxels", "renders", "turntables", "snapshot")
             if s in t]
    times, prev = {}, t["start"]
    for s in steps:
        times[s] = round(t[s] - prev, 2)
        prev = t[s]
    return times


def build_amt_proxy(store: Store, directory: str | Path, executor=None, strict: bool = False,
                    seed: int = 0, version: str = AMT_PROXY_VERSION, log=print) -> dict:
    """The realistic benchmark in one command: the paper's real annotations, a generated proxy
    shape for every annotated object without a real mesh, then voxels, depth views, splits
    (the files' own), agreement and the snapshot ``version``. Rerunning resumes."""
    t = {"start": time.perf_counter()}
    report = import_amt(directory, store, strict=strict)
    if report.rows_valid == 0 and not store.df("SELECT 1 FROM ratings WHERE batch LIKE 'amt:%' LIMIT 1").shape[0]:
        first = "; ".join(str(b) for b in report.bad_rows[:3]) or "no <class>_<split>.csv files"
        raise GroundingError(f"build-amt-proxy: no annotation rows could be read from {directory} "
                             f"({first}); expected the AMT folder of car_train.csv and the like")
    means = store.df("""
        SELECT r.object_id, o.class, r.attribute, avg(r.value) AS mean
        FROM ratings r JOIN objects o USING (object_id)
        WHERE o.mesh_checksum IS NULL AND r.batch LIKE 'amt:%'
        GROUP BY ALL ORDER BY ALL""")
    targets: dict[str, dict] = {}
    classes: dict[str, str] = {}
    for oid, cls, attr, m in means.itertuples(index=False):
        targets.setdefault(oid, {})[attr] = float(m)
        classes[oid] = cls
    executor = executor or LocalExecutor()
    seeds = {oid: int(hashlib.sha256(f"{seed}\x1f{oid}".encode()).hexdigest()[:8], 16)
             for oid in targets}
    outs = executor.map(_proxy_work, ((oid, (classes[oid], tg, seeds[oid]))
                                      for oid, tg in targets.items()),
                        total=len(targets), desc="proxy shapes")
    errors = _write_meshes(store, outs, classes, "proxy")
    update_class_outliers(store, sorted(set(classes.values())) or
                          sorted(set(store.df("SELECT DISTINCT class FROM objects")["class"])))
    t["meshes"] = time.perf_counter()
    errors += _derive_and_snapshot(store, replace(AMT_PROXY_PRESET, seed=seed), executor, version,
                                   "AMT-proxy: the paper's real annotations, generated proxy shapes",
                                   t, log)
    return {"import": report, "proxies": len(targets) - len(errors), "errors": errors,
            "seconds": _step_seconds(t), "total_seconds": round(t["snapshot"] - t["start"], 1)}


# ----------------------------------------------------------------------------- the plan
# What `build-demo` will do, printed before it starts (``dataset.core.plan``). Wall seconds with
# 2 workers on this 2-core machine (shared, load 4 to 6), measured 2026-12-25: the default
# preset from nothing (480 objects, 65 s) and 120 of its objects; the depth, voxel and turntable
# rates are the jobs' own (``dataset.curation.jobs``). Estimates, as the plan says.
MESH_SECONDS = 0.05           # generate, prepare, check and store one mesh (0.040-0.062 s
                              # measured; issue 35 saw 0.075 s on a busier machine)
MESH_BYTES = 17_300           # its packed blob (16,976-17,225 B measured)
#: Bytes per depth pixel of each class's renders, beside a view's fixed bytes
#: (``jobs.DEPTH_VIEW_BYTES``), from 128² views (16-600 per object): cars 2,039-2,153 B per
#: view, couches 2,792-2,860, airplanes 1,004-1,090; the plan weighs them by the preset's objects
#: (the paper's mix: about 1,700 B per view).
DEPTH_BYTES_PER_PIXEL = {"couch": 0.148, "car": 0.109, "airplane": 0.045}
RESPONSE_SECONDS = 0.0008     # one simulated response (a sentence, six ratings), stored (0.5-1.2 ms)
RESPONSE_BYTES = 450          # its rows in store.duckdb
SNAPSHOT_SECONDS = 0.004      # per object: splits, agreement, the Parquet snapshot (1.4-6.7 ms)
SNAPSHOT_BYTES = (1_000, 150, 30)   # per object, response and depth view (Parquet files)
NEW_STORE_BYTES = 8_000_000   # store.duckdb with the schema and its first rows (7.4 MB tiny)
RATES = ("wall times measured with 2 workers on this 2-core machine at load 4-6, scaled by "
         "workers/2 up to the cores; a busier machine takes up to twice as long; "
         "dataset/demo.py, dataset/curation/jobs.py")


def _depth_bytes_per_pixel(p: DemoPreset) -> float | None:
    n = sum(p.objects_per_class.values())
    if not n or set(p.objects_per_class) - set(DEPTH_BYTES_PER_PIXEL):
        return None
    return sum(DEPTH_BYTES_PER_PIXEL[c] * k for c, k in p.objects_per_class.items()) / n


def plan_demo(store: Store, preset: str | DemoPreset = "default", workers: int | None = None,
              version: str = DEMO_VERSION, name: str | None = None,
              classes: list[str] | None = None):
    """What `build_demo` has left to do in `store`: meshes, responses, grids, views, the
    snapshot; with bytes and seconds. Reads the store without writing it (``plan.peek``).
    `classes` plans only those classes, as `build_demo` builds them."""
    from dataset.core import plan as planning
    p = restrict_classes(PRESETS[preset] if isinstance(preset, str) else preset, classes)
    if classes is not None and name is None:
        name = f"{preset if isinstance(preset, str) else 'custom'} --classes {','.join(p.objects_per_class)}"
    ids = [demo_object_id(c, i) for c, n in p.objects_per_class.items() for i in range(n)]
    speed = planning.speedup(workers)
    with planning.peek(store) as con:
        have = {oid for (oid,) in planning.query(
            con, "SELECT object_id FROM objects WHERE mesh_checksum IS NOT NULL")}
        new = sum(oid not in have for oid in ids)
        unrated = planning.query(con, "SELECT count(*) FROM objects WHERE source = 'procedural' "
                                 "AND true_scores IS NOT NULL AND object_id NOT IN "
                                 "(SELECT DISTINCT object_id FROM sentences)")
        responses = (new + (unrated[0][0] if unrated else 0)) * p.annotators_per_object
        steps = [planning.Step("meshes", new, bytes=new * MESH_BYTES,
                               seconds=new * MESH_SECONDS / speed
                               + jobs.POOL_START_SECONDS * bool(new),
                               basis=f"{MESH_BYTES:,} B per mesh"),
                 planning.Step("crowd", responses, "responses", bytes=responses * RESPONSE_BYTES,
                               seconds=responses * RESPONSE_SECONDS,
                               basis=f"in chunks of {CROWD_CHUNK:,}"),
                 jobs.plan_voxelize(store, con, p.resolution, workers=workers, new_objects=new),
                 jobs.plan_render(store, con, p.render, workers=workers, new_objects=new,
                                  bytes_per_pixel=_depth_bytes_per_pixel(p)),
                 jobs.plan_shaded(store, con, jobs.ShadedConfig(k=p.turntable), workers=workers,
                                  new_objects=new)]
    if not (store.snapshots_dir / version).is_dir():
        per_object, per_response, per_view = SNAPSHOT_BYTES
        steps.append(planning.Step(
            f"snapshot {version}", len(ids),
            bytes=len(ids) * (per_object + per_response * p.annotators_per_object
                              + per_view * p.render.n_views),
            seconds=len(ids) * SNAPSHOT_SECONDS))
    if not store.db_path.exists():
        steps.append(planning.Step("store database", 1, "file", bytes=NEW_STORE_BYTES,
                                   basis=f"new {store.db_path.name}"))
    return planning.Plan(f"build-demo --preset {name or preset}", store.root, len(ids),
                         tuple(steps), RATES)
