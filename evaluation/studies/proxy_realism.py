"""Study `proxy-realism`: how close AMT proxy shapes are to the real objects they stand for.

For every real object in ``<shared>/real`` (ShapeNet v2 models, voxelized from their mesh or,
for binvox-only models, resampled from ``solid.binvox``; the remeshed cars from their mesh) it
builds the proxy ``build-amt-proxy`` would build from the object's mean AMT ratings (same seed
rule) and compares solid 64^3 grids in the canonical frame:

* ``own IoU``: voxel IoU of the real object with its own proxy;
* ``real-real IoU``: mean IoU of a real object with the *other* real objects of its class, the
  bar a proxy has to clear to carry more than "a car";
* ``own rank``: where the own proxy ranks (1 = nearest) by IoU with the real object, among
  itself and the proxies of ``--pool`` other annotated objects of the class (every split,
  a fixed hash-ordered sample), built the same way.

Rows: ``before`` (procedural proportions, what ``amt-proxy-v1`` holds), ``after, in-sample``
(the frozen table fitted on these very cars) and ``after, leave-one-out`` (for each real car a
table fitted on the other ones; its own proxy and the whole pool are built with it). Only the
leave-one-out row is an honest estimate for cars not in the fit; all shared cars are in the
train split. The study also refits the in-sample table and says whether it matches the frozen
one. BEO-space distances need a trained model and are not computed here.

Run: ``python -m evaluation.studies.proxy_realism --shared ../shared [--pool 100]``
(about two seconds per pool object and table on one core; ``--pool 0`` skips ranks).
"""
from __future__ import annotations

import csv
import hashlib
import io
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

RESOLUTION = 64
MAX_FILE_BYTES = 256 * 2**20
MAX_POOL = 4000


@dataclass(frozen=True)
class RealObject:
    object_id: str
    class_name: str
    source: str      # "mesh", "binvox" or "remeshed"
    grid: np.ndarray


def _voxel_mesh(path: Path, root: Path, resolution: int = RESOLUTION) -> np.ndarray:
    from dataset.geometry.frames import to_canonical
    from dataset.geometry.normalize import normalize
    from dataset.geometry.voxelize import voxelize
    from dataset.sources.mesh_io import load_mesh
    mesh = load_mesh(path, root, max_bytes=MAX_FILE_BYTES)
    normalized, _ = normalize(to_canonical(mesh.vertices, "shapenet"))
    return voxelize(normalized, mesh.faces, resolution)


def _voxel_binvox(path: Path, root: Path, resolution: int = RESOLUTION) -> np.ndarray:
    """ShapeNet's solid grid as the store's import makes it (``meshes._ingest_binvox``): placed
    on the model's own bounding box (the binvox header and, when beside it,
    ``model_normalized.json``'s proportions: where the mesh path would centre it) and sampled on
    the voxelizer's lattice (``binvox_to_grid``), so a binvox-only car reaches the BEO with the
    mesh path's placement and occupancy (issue 39.1), not max-pooled and box-of-voxels placed."""
    from dataset.core.safefile import read_checked
    from dataset.geometry.binvox import (binvox_bounds, binvox_to_grid, box_transform,
                                         model_extents, read_binvox)
    from dataset.geometry.frames import SOURCE_ROTATIONS
    bv = read_binvox(path, root, MAX_FILE_BYTES)   # its errors name the file
    if not np.asarray(bv.grid).any():
        raise ValueError(f"{path}: binvox grid is empty")
    meta = path.with_name("model_normalized.json")
    extents = (model_extents(read_checked(meta, root, 1 << 20), meta) if meta.is_file()
               else None)
    transform = box_transform(binvox_bounds(bv, extents), SOURCE_ROTATIONS["shapenet"])
    return binvox_to_grid(bv, transform, "shapenet", resolution)


def load_real(shared: Path, resolution: int = RESOLUTION) -> list[RealObject]:
    """Every real shape under ``shared/real`` whose class is in the schema, as solid
    ``resolution``^3 grids made as the store makes them (``import-meshes``' frame and
    normalization, then the voxelize job; a binvox-only model resampled as its import does)."""
    from dataset.core.schema import load_schema
    real = (shared / "real").resolve()
    synsets = {c.shapenet_synset: c.name for c in load_schema().values()}
    out = []
    for syn_dir in sorted((real / "shapenet").glob("*")):
        cls = synsets.get(syn_dir.name)
        for model in sorted(syn_dir.glob("*")) if cls else []:
            obj = model / "models" / "model_normalized.obj"
            if obj.is_file():
                out.append(RealObject(model.name, cls, "mesh", _voxel_mesh(obj, real, resolution)))
            elif (model / "models" / "model_normalized.solid.binvox").is_file():
                out.append(RealObject(model.name, cls, "binvox", _voxel_binvox(
                    model / "models" / "model_normalized.solid.binvox", real, resolution)))
    for syn_dir in sorted((real / "remeshed").glob("*")):
        cls = synsets.get(syn_dir.name)
        for obj in sorted(syn_dir.glob("*.obj")) if cls else []:
            out.append(RealObject(obj.stem, cls, "remeshed", _voxel_mesh(obj, real, resolution)))
    return out


def mean_ratings(shared: Path, class_name: str) -> dict[str, dict[str, float]]:
    """Mean AMT rating per object and attribute, from every split's CSV of the class."""
    from dataset.core.safefile import read_checked
    from dataset.core.schema import get_class
    cls = get_class(class_name)
    names = [a.name for a in sorted(cls.attributes, key=lambda a: a.column)]
    sums: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    amt = (shared / "amt").resolve()
    for path in sorted(amt.glob(f"{cls.amt_file_prefix}_*.csv")):
        text = read_checked(path, amt, MAX_FILE_BYTES).decode("utf-8")
        for line, row in enumerate(csv.reader(io.StringIO(text)), 1):
            try:
                values = np.array([int(v) for v in row[1:7]], dtype=float)
                if len(row) != 8 or values.min() < 1 or values.max() > 5:
                    raise ValueError
            except ValueError:
                raise ValueError(f"{path}:{line}: expected object_id, six ratings 1..5, "
                                 f"description") from None
            sums[row[0]] = sums.get(row[0], 0.0) + values
            counts[row[0]] = counts.get(row[0], 0) + 1
    return {oid: dict(zip(names, (s / counts[oid]).tolist())) for oid, s in sums.items()}


def proxy_seed(object_id: str, seed: int = 0) -> int:
    """The proxy seed ``dataset.demo.build_amt_proxy`` gives an object."""
    return int(hashlib.sha256(f"{seed}\x1f{object_id}".encode()).hexdigest()[:8], 16)


def proxy_grid(class_name: str, targets: dict[str, float], object_id: str,
               realism: str | None, seed: int = 0) -> np.ndarray:
    from dataset.geometry.normalize import normalize
    from dataset.geometry.voxelize import voxelize
    from dataset.synthetic.shapes import generate_from_scores
    shape = generate_from_scores(class_name, targets, proxy_seed(object_id, seed), realism=realism)
    normalized, _ = normalize(np.asarray(shape.mesh.vertices))
    return voxelize(normalized, np.asarray(shape.mesh.faces), RESOLUTION)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(int((a | b).sum()), 1))


def pool_ids(ratings: dict[str, dict], exclude: set[str], n: int) -> list[str]:
    """A fixed sample of ``n`` annotated objects not in ``exclude`` (ordered by id hash)."""
    rest = sorted((oid for oid in ratings if oid not in exclude),
                  key=lambda o: hashlib.sha256(o.encode()).hexdigest())
    return rest[:n]


def evaluate(reals: Sequence[RealObject], ratings: dict[str, dict], pool: list[str],
             tables: dict[str, str | None], peers: Sequence[str] = ()) -> dict[str, dict]:
    """Per real object: own IoU, own rank among the pool's proxies and among the proxies of
    ``peers`` (the other real objects), under ``tables`` (real id -> realism name)."""
    cache: dict[tuple[str, str | None], np.ndarray] = {}

    def grid(oid: str, realism: str | None) -> np.ndarray:
        key = (oid, realism)
        if key not in cache:
            cache[key] = proxy_grid(reals[0].class_name, ratings[oid], oid, realism)
        return cache[key]

    out = {}
    for r in reals:
        realism = tables[r.object_id]
        own = iou(r.grid, grid(r.object_id, realism))
        others = [iou(r.grid, grid(o, realism)) for o in pool]
        rivals = [iou(r.grid, grid(o, realism)) for o in peers if o != r.object_id]
        out[r.object_id] = {"own": own, "rank": 1 + sum(x > own for x in others) if pool else None,
                            "peer_rank": 1 + sum(x > own for x in rivals) if rivals else None}
    return out


def _tables_of(class_name: str) -> list[str]:
    """The frozen tables fitted for a class: the default and its siblings (same prefix)."""
    from dataset.synthetic import proportions
    default = proportions.DEFAULT_TABLES.get(class_name)
    if default is None:
        return []
    prefix = default.rsplit("-", 1)[0]
    return sorted(n for n in proportions.RECIPES if n.startswith(prefix + "-")
                  and (n == default or n not in proportions.SUPERSEDED))


def run(shared: Path, n_pool: int = 100, log=print) -> dict:
    """All numbers of the study, as plain data (see ``format_report``)."""
    from dataset.synthetic import proportions
    if not 0 <= n_pool <= MAX_POOL:
        raise ValueError(f"--pool must be within 0..{MAX_POOL}, got {n_pool}")
    if not (shared / "real").is_dir() or not (shared / "amt").is_dir():
        raise FileNotFoundError(f"{shared} has no real/ and amt/ folders (the shared data)")
    reals = load_real(shared)
    result: dict = {"classes": {}, "pool": n_pool}
    for cls in sorted({r.class_name for r in reals}):
        objs = [r for r in reals if r.class_name == cls]
        ratings = mean_ratings(shared, cls)
        missing = [r.object_id for r in objs if r.object_id not in ratings]
        if missing:
            raise ValueError(f"real {cls} objects without AMT ratings: {missing}")
        pool = pool_ids(ratings, {r.object_id for r in objs}, n_pool)
        rr = {r.object_id: float(np.mean([iou(r.grid, o.grid) for o in objs if o is not r]))
              if len(objs) > 1 else None for r in objs}
        ids = [r.object_id for r in objs]
        rows = {"before": evaluate(objs, ratings, pool, {r.object_id: None for r in objs}, ids)}
        log(f"{cls}: before done")
        default = proportions.DEFAULT_TABLES.get(cls)
        entry = {"objects": objs, "real_real": rr, "rows": rows, "table": default, "refits": {}}
        if default is not None and len(objs) < 3:   # a leave-one-out fit needs two left
            entry["table"] = None
            log(f"{cls}: {len(objs)} real object(s), too few to refit {default}; before only")
        elif default is not None:
            profiles = {r.object_id: proportions.car_profile(r.grid) for r in objs}
            leans = {r.object_id: proportions.lean_inputs(ratings[r.object_id]) for r in objs}

            def refit(ids: list[str], recipe: str) -> dict:
                return proportions.fit([profiles[o] for o in ids],
                                       [leans[o] for o in ids] if recipe == "fitted slopes"
                                       else None)

            for name in _tables_of(cls):
                recipe = proportions.RECIPES[name]
                again = refit([r.object_id for r in objs], recipe)
                frozen = proportions.table(name)
                if name in proportions.SUPERSEDED:   # fitted on grids no longer made
                    entry.setdefault("superseded", {})[name] = proportions.SUPERSEDED[name]
                else:
                    entry["refits"][name] = all(
                        np.allclose(again[part][k], frozen[part][k], atol=1e-4)
                        for part in ("stats", "slopes") for k in proportions.CAR_FEATURES)
                label = f"{name} ({recipe}{', default' if name == default else ''})"
                rows[f"{label}, in-sample"] = evaluate(objs, ratings, pool,
                                                       {r.object_id: name for r in objs}, ids)
                loo = {}
                for r in objs:
                    held = f"{name}-without-{r.object_id}"
                    if held not in proportions.TABLES:
                        proportions.register(held, refit([o.object_id for o in objs if o is not r],
                                                         recipe))
                    loo[r.object_id] = evaluate([r], ratings, pool, {r.object_id: held},
                                                ids)[r.object_id]
                rows[f"{label}, leave-one-out"] = loo
                log(f"{cls}: {name} done")
        result["classes"][cls] = entry
    return result


def format_report(result: dict) -> str:
    """Markdown tables: the summary per class and row, then per object."""
    lines = ["# Proxy realism", "",
             f"Voxel IoU at {RESOLUTION}^3, canonical frame; rank among the own proxy and "
             f"{result['pool']} other annotated objects' proxies (1 = nearest; a proxy that "
             f"knew nothing of its object would rank {result['pool'] // 2 + 1} on average), and "
             "among the other real objects' proxies (same table).", "",
             "| class | proxies | n | own IoU (mean) | real-real IoU (mean) | own IoU > real-real "
             "| own rank in pool (median) | own rank among real objects' proxies (mean) |",
             "|---|---|---|---|---|---|---|---|"]
    per_obj = ["", "| class | object | source | row | own IoU | real-real IoU | own rank | "
               "rank among real |", "|---|---|---|---|---|---|---|---|"]
    for cls, e in result["classes"].items():
        rr = e["real_real"]
        rr_vals = [v for v in rr.values() if v is not None]
        for row, res in e["rows"].items():
            own = [v["own"] for v in res.values()]
            ranks = [v["rank"] for v in res.values() if v["rank"] is not None]
            beats = sum(1 for o, v in res.items() if rr[o] is not None and v["own"] > rr[o])
            rr_text = f"{np.mean(rr_vals):.3f} | {beats} of {len(own)}" if rr_vals else "– | –"
            rank_text = f"{np.median(ranks):.0f} of {result['pool'] + 1}" if ranks else "–"
            peer = [v["peer_rank"] for v in res.values() if v["peer_rank"] is not None]
            peer_text = f"{np.mean(peer):.1f} of {len(e['objects'])}" if peer else "–"
            lines.append(f"| {cls} | {row} | {len(own)} | {np.mean(own):.3f} | {rr_text} | "
                         f"{rank_text} | {peer_text} |")
            for o in e["objects"]:
                v = res[o.object_id]
                per_obj.append(f"| {cls} | {o.object_id[:12]} | {o.source} | {row} | "
                               f"{v['own']:.3f} | "
                               + (f"{rr[o.object_id]:.3f}" if rr[o.object_id] is not None else "–")
                               + f" | {v['rank'] if v['rank'] is not None else '–'} | "
                               f"{v['peer_rank'] if v['peer_rank'] is not None else '–'} |")
        if e["table"] is None:
            lines.append(f"| {cls} | after | – | no real-shape table for {cls} (too few real "
                         f"shapes); proxies keep procedural proportions | | | | |")
        for name, same in e["refits"].items():
            lines.append(f"| {cls} | table `{name}` | | refit on these objects "
                         f"{'matches' if same else 'DIFFERS FROM'} the frozen table | | | | |")
        for name, newer in e.get("superseded", {}).items():
            lines.append(f"| {cls} | table `{name}` | | fitted on the binvox grids before issue "
                         f"39.1 (no refit can match); superseded by `{newer}` | | | | |")
    return "\n".join(lines + per_obj) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    from dataset.core.cli import command_parser, run_command

    def _main(args_list: list[str]) -> int:
        p = command_parser("python -m evaluation.studies.proxy_realism",
                           __doc__.split("\n")[0], store=False)
        p.add_argument("--shared", type=Path, default=Path("../shared"),
                       help="the shared data folder (with real/ and amt/)")
        p.add_argument("--pool", type=int, default=100,
                       help=f"other annotated objects whose proxies rank against the own one "
                            f"(0..{MAX_POOL}; 0 skips ranks)")
        p.add_argument("--out", type=Path, default=None, help="also write the report here (.md)")
        args = p.parse_args(args_list)
        report = format_report(run(args.shared, args.pool,
                                   log=lambda m: print(m, file=sys.stderr)))
        print(report, end="")
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(report)
        return 0

    return run_command(_main, argv, "evaluation.studies.proxy_realism")


if __name__ == "__main__":
    sys.exit(main())
