"""Study `real-cars`: a trained run on the shared real cars against their own proxies, on the
same trials (issue 27's table).

    python -m evaluation --store STORE study real-cars --run R[,R2,R3] --shared ../shared \
        [--class car] [--variant wordmean:infonce:soft]

The real shapes are ``../shared/real``'s (``proxy_realism.load_real``: voxelized, or for a
binvox-only model resampled, as the store's import and voxelize job make them, at the run's
grid); each must be an object of the run's snapshot, where its id holds its proxy (the AMT
proxy store builds one for every annotated object). Per run, nothing retrained:

* ``top-1 among 3``: the run's full-view grounding model (``--variant``) on the real probe's
  trials (``protocol.real_probe_trials``: every sentence of a real car against every pair of
  other real cars), the candidates given once as the real shapes' BEO vectors (the run's BEO
  ``transform`` of their voxels) and once as their proxies' (the run's stored coefficients),
  with the bootstrap over objects (``metrics.cluster_bootstrap``);
* ``attribute accuracy``: the grounding model's object-side attribute probabilities
  (``embed_objects``) > 0.5 against the snapshot's binarized human labels, over every known
  (object, attribute) label of the real cars;
* ``voxel IoU``: a real car with its own proxy, and with each other real car (the bar);
* ``own proxy rank``: the own proxy's place (1 = nearest) among all the class's objects of the
  snapshot by Euclidean distance of BEO coefficients to the real car's;
* ``best proxy IoU`` and ``own proxy rank by IoU``: the best voxel IoU of the real car with any
  of the class's proxies (what the proxy generator's family can reach for this shape at all)
  and the own proxy's place by IoU among them (whether the ratings picked that shape);
* ``rms z``: how far the BEO coefficients of the real shapes (and of their proxies) lie from the
  run's training objects, per band of components (the leading 10, the rest): the root mean
  square of their z-scores against the training objects' mean and spread, about 1 for a shape
  drawn like them; where a real shape leaves the proxies' distribution;
* ``VBPCA reconstruction IoU``: voxel IoU of the back-projected BEO vector with its grid, and
  the share of shapes the run calls familiar by it (``familiarity.shape_reference``: within the
  99th percentile of its dev objects' reconstruction error).

Several runs (seeds): each run's row, then the mean and the spread (sd, min-max) over runs.
``--baseline R,R``: other runs (another setting, same seeds) scored on the same trials, and
the paired difference of top-1 (real, proxy, and the gap between them) with its interval by the
bootstrap over objects (``compare_table``).
The shared cars are all in AMT's train split: a run that trained on them saw their sentences and
proxies, so its proxy column is an in-sample figure; a run that holds them out (``holdout``,
``experiments/amt-proxy-real-cars-holdout.toml``) scores both columns out-of-sample. The page
says which, and states the sample status of every split it scores (train, dev, test, held out:
``SPLIT_STATUS``). Runs that cannot be paired (some holding the real objects out and some not,
within ``--run`` or between ``--run`` and ``--baseline``) are refused from the snapshots' split
tables and the runs' ``holdout`` before anything is scored (``check_pairing``, exit 2).
"""
from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from evaluation.studies.common import docs_folder, markdown, print_table
from dataset.core.errors import Refused
from training.data import HOLDOUT

VARIANT = "wordmean:infonce:soft"
CONDITION = "full"


@dataclass
class RunResult:
    """What one run measures: summary (metric -> {real, proxy}) and per-object rows."""
    run_id: str
    summary: dict
    objects: pd.DataFrame
    trials: int
    pool: int
    hits: dict | None = None              # side -> per-trial top-1 hits (bool)
    candidates: np.ndarray | None = None  # (trials, 3) the trials' real objects, local indices
    targets: np.ndarray | None = None     # (trials,) the target's place among them


def _top1(hits: np.ndarray, clusters: np.ndarray, seed: int) -> dict:
    from evaluation import metrics
    a = metrics.accuracy_with_ci(hits, clusters, seed=seed)
    return {"value": 100 * a["value"], "ci": (100 * a["ci_low"], 100 * a["ci_high"]), "n": a["n"]}


def measure(run, data, reals, vectors, variant: str = VARIANT, own: bool = True) -> RunResult:
    """Every figure of one run on one class's real objects ``reals`` (``RealObject``s whose ids
    are objects of ``data``: the class data of the run's snapshot (``own``), or of another
    snapshot, whose objects' BEO vectors are then computed with the run's BEO)."""
    from evaluation import familiarity, metrics
    from evaluation.evaluate import _iou_of, descriptions_of, snapshot_inputs
    from evaluation.protocol import real_probe_trials
    from evaluation.retrieval import cosine_scores
    cls, cfg = data.class_name, run.config
    beo = run.beo(cls)
    proxy_coeffs, _ = snapshot_inputs(run, cls, data, own, beo)
    row_of = {o: i for i, o in enumerate(data.object_ids)}
    ids = [r.object_id for r in reals]
    rows = np.array([row_of[o] for o in ids])
    grids = np.stack([r.grid for r in reals])
    if grids.shape[1:] != data.voxels.shape[1:]:
        raise ValueError(f"real grids are {grids.shape[1:]}, the snapshot's {data.voxels.shape[1:]}")
    real_coeffs = beo.transform(grids.reshape(len(grids), -1).astype(np.float32)).astype(np.float32)
    own_coeffs = np.asarray(proxy_coeffs[rows], dtype=np.float32)

    # Retrieval: every sentence of a real car, every pair of other real cars, in all splits
    # (a run's held-out objects too).
    desc = pd.concat([descriptions_of(data, s) for s in sorted(set(data.split))], ignore_index=True)
    desc = desc[desc["object_id"].isin(set(ids))].sort_values("response_id")
    pool = pd.DataFrame({"object_id": ids, "class": cls})
    trials = real_probe_trials(desc, pool, seed=cfg.eval.seed)
    if trials.empty:
        raise ValueError(f"{cls}: no real-probe trials (need 3 real objects with sentences)")
    local = {o: i for i, o in enumerate(ids)}
    cand = np.array([[local[c] for c in cs] for cs in trials["candidates"]])
    target = trials["target_index"].to_numpy()
    model = run.grounding(cls, CONDITION, variant, "all", vectors)
    text_emb, _ = model.embed_texts(list(trials["text"]))
    out: dict[str, dict] = {}
    hits, p_attr = {}, {}
    for side, coeffs in (("real", real_coeffs), ("proxy", own_coeffs)):
        emb, p_attr[side] = model.embed_objects(coeffs)
        hits[side] = metrics.topk_hits(cosine_scores(text_emb, emb[cand]), target, 1)
        out.setdefault("top1", {})[side] = _top1(hits[side], cand, cfg.eval.seed)

    labels = data.labels[rows]
    known = ~np.isnan(labels)
    for side in ("real", "proxy"):
        right = (p_attr[side] > 0.5) == (labels > 0.5)
        out.setdefault("attribute_accuracy", {})[side] = {"value": 100 * right[known].mean(),
                                                          "n": int(known.sum())}
        p_attr[side] = np.where(known, right, np.nan)

    own_iou = np.array([metrics.iou(g, data.voxels[r]) for g, r in zip(grids, rows)])
    peer_iou = np.array([np.mean([metrics.iou(g, h) for j, h in enumerate(grids) if j != i])
                         if len(grids) > 1 else np.nan for i, g in enumerate(grids)])
    out["iou_own_proxy"] = {"real": {"value": float(own_iou.mean()), "n": len(own_iou)}}
    out["iou_other_real"] = {"real": {"value": float(np.nanmean(peer_iou)), "n": len(peer_iou)}}
    best_iou, iou_rank = np.array([best_and_rank(data.voxels, g, r) for g, r in zip(grids, rows)]).T
    out["iou_best_proxy"] = {"real": {"value": float(best_iou.mean()), "n": len(best_iou)}}
    out["own_proxy_iou_rank"] = {"real": {"value": float(np.median(iou_rank)), "n": len(iou_rank)}}

    all_coeffs = np.asarray(proxy_coeffs, dtype=np.float32)
    rank = np.empty(len(reals), dtype=np.int64)
    for i, (c, r) in enumerate(zip(real_coeffs, rows)):
        d = np.linalg.norm(all_coeffs - c, axis=1)
        rank[i] = 1 + int(np.sum(d < d[r]))
    out["own_proxy_rank"] = {"real": {"value": float(np.median(rank)), "n": len(rank)}}

    mu, sd = training_spread(run, cls, data if own else None)
    for key, band in zip(BAND_KEYS, component_bands(len(mu))):
        out[key] = {side: {"value": band_rms_z(c, mu, sd, band), "n": len(c)}
                    for side, c in (("real", real_coeffs), ("proxy", own_coeffs))}

    recon = {side: metrics.voxel_iou(truth.reshape(len(truth), -1),
                                     beo.inverse_transform(c))
             for side, c, truth in (("real", real_coeffs, grids), ("proxy", own_coeffs,
                                                                   data.voxels[rows]))}
    out["reconstruction_iou"] = {s: {"value": float(v.mean()), "n": len(v)} for s, v in recon.items()}
    try:
        shape_ref = familiarity.shape_reference(run, cls, _iou_of, data if own else None)
    except familiarity.FamiliarityError as exc:   # no dev objects: no threshold to judge by
        print(f"  note: no shape familiarity for run {run.run_id}: {exc}", file=sys.stderr)
        shape_ref = None
    shape = {side: (familiarity.shape_scores(shape_ref, v) if shape_ref is not None
                    else np.full(len(v), np.nan)) for side, v in recon.items()}
    out["shape_familiar"] = {side: {"value": 100 * float(np.mean(
                                        ~familiarity.unfamiliar(v, shape_ref.threshold)))
                                    if shape_ref is not None else float("nan"), "n": len(v)}
                             for side, v in shape.items()}

    as_target = cand[np.arange(len(cand)), target]
    per_object = pd.DataFrame({
        "object": [o[:12] for o in ids], "source": [r.source for r in reals],
        "split": data.split[rows], "IoU own proxy": own_iou.round(3),
        "IoU other real (mean)": peer_iou.round(3), "IoU best proxy": best_iou.round(3),
        "own proxy rank": rank, "own proxy rank by IoU": iou_rank.astype(int),
        "recon IoU real": recon["real"].round(3), "recon IoU proxy": recon["proxy"].round(3),
        "shape familiarity real": shape["real"].round(2),
        "attr acc real %": (100 * np.nanmean(p_attr["real"], axis=1)).round(1),
        "attr acc proxy %": (100 * np.nanmean(p_attr["proxy"], axis=1)).round(1),
        "top-1 as target real %": [round(100 * hits["real"][as_target == i].mean(), 1)
                                   for i in range(len(ids))],
        "top-1 as target proxy %": [round(100 * hits["proxy"][as_target == i].mean(), 1)
                                    for i in range(len(ids))]})
    return RunResult(run.run_id, out, per_object, len(trials), len(all_coeffs), hits, cand, target)


#: The leading BEO components (the coarse shape) and the rest, as the z-score rows band them.
LEADING = 10
BAND_KEYS = ("rms_z_leading", "rms_z_rest")


def component_bands(n: int, leading: int = LEADING) -> tuple[slice, slice]:
    """The first ``leading`` of ``n`` coefficients and the rest (the rest empty when n <= it)."""
    return slice(0, min(leading, n)), slice(min(leading, n), n)


def training_spread(run, cls: str, data=None) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of each BEO coefficient over the run's training objects
    (their stored coefficients; ``data``: the run's class data when already loaded)."""
    data = data if data is not None else run.class_data(cls, max_views=1)
    train = np.asarray(run.coefficients(cls), dtype=np.float64)[data.objects_in("train")]
    if len(train) < 2:
        raise ValueError(f"run {run.run_id}: {len(train)} {cls} training object(s); the "
                         f"coefficients' spread needs 2")
    return train.mean(axis=0), train.std(axis=0)


def band_rms_z(coeffs: np.ndarray, mu: np.ndarray, sd: np.ndarray, band: slice) -> float:
    """Root mean square z-score of ``coeffs`` (objects x components) over a band of components,
    against the training objects' ``mu`` and ``sd``: about 1 for objects drawn like the training
    ones, above 1 for shapes that leave their distribution there. A component with no spread in
    training is left out (its z-score is undefined); a band with none left is NaN."""
    z = (np.asarray(coeffs, dtype=np.float64)[:, band] - mu[band]) / np.where(sd[band] > 0, sd[band], np.nan)
    z = z[:, sd[band] > 0]
    return float(np.sqrt(np.mean(z ** 2))) if z.size else float("nan")


def best_and_rank(voxels: np.ndarray, grid: np.ndarray, own: int, chunk: int = 256
                  ) -> tuple[float, int]:
    """(the best voxel IoU of ``grid`` with any of ``voxels`` (N, R, R, R), the place of row
    ``own`` by IoU, 1 = best): what the proxy family can reach for this real shape at all, and
    whether ratings picked that shape. In chunks of ``chunk`` grids (bounded memory)."""
    g = np.asarray(grid, bool).reshape(-1)
    flat = np.asarray(voxels).reshape(len(voxels), -1)
    from evaluation import metrics
    iou = np.concatenate([metrics.voxel_iou(block, np.broadcast_to(g, block.shape))
                          for block in (flat[i:i + chunk] for i in range(0, len(flat), chunk))])
    return float(iou.max()), 1 + int(np.sum(iou > iou[own]))


METRICS = (("top1", "top-1 among 3 %, full-view " + "{variant}" + ", real probe"),
           ("attribute_accuracy", "object-side attribute accuracy % vs binarized human labels"),
           ("iou_own_proxy", "voxel IoU real vs own proxy"),
           ("iou_other_real", "voxel IoU real vs other real (mean)"),
           ("iou_best_proxy", "voxel IoU real vs best proxy of all (mean)"),
           ("own_proxy_rank", "rank of own proxy by BEO distance (median)"),
           ("own_proxy_iou_rank", "rank of own proxy by voxel IoU (median)"),
           ("reconstruction_iou", "VBPCA reconstruction IoU"),
           ("rms_z_leading", f"BEO coefficients' rms z vs training objects, components 1-{LEADING}"),
           ("rms_z_rest", f"BEO coefficients' rms z vs training objects, components {LEADING + 1} on"),
           ("shape_familiar", "familiar shape % (reconstruction within the dev threshold)"))


def _cell(entry: dict | None, key: str, pool: int | None = None) -> str:
    if entry is None:
        return ""
    v = entry["value"]
    if key == "top1":
        return f"{v:.1f} ({entry['ci'][0]:.1f}-{entry['ci'][1]:.1f})"
    if key in ("attribute_accuracy", "shape_familiar"):
        return f"{v:.1f}"
    if key in BAND_KEYS:
        return f"{v:.2f}"
    if key in ("own_proxy_rank", "own_proxy_iou_rank"):
        return f"{v:.0f} of {pool}"
    return f"{v:.3f}"


def run_table(results: list[RunResult], variant: str) -> pd.DataFrame:
    """One row per (run, metric): real and proxy side by side."""
    rows = []
    for r in results:
        for key, label in METRICS:
            e = r.summary[key]
            rows.append({"run": r.run_id, "metric": label.format(variant=variant),
                         "real shapes": _cell(e.get("real"), key, r.pool),
                         "their proxies": _cell(e.get("proxy"), key, r.pool)})
    return pd.DataFrame(rows)


def summary_table(results: list[RunResult], variant: str) -> pd.DataFrame:
    """Mean over runs, with sd and min-max (one run: its value, no spread)."""
    rows = []
    fmt = {"top1": "{:.1f}", "attribute_accuracy": "{:.1f}", "shape_familiar": "{:.1f}",
           "rms_z_leading": "{:.2f}", "rms_z_rest": "{:.2f}",
           "own_proxy_rank": "{:.0f}",
           "own_proxy_iou_rank": "{:.0f}"}
    for key, label in METRICS:
        row = {"metric": label.format(variant=variant)}
        for side, col in (("real", "real shapes"), ("proxy", "their proxies")):
            vals = np.array([r.summary[key][side]["value"] for r in results
                             if side in r.summary[key]])
            if not len(vals):
                row[col] = ""
                continue
            f = fmt.get(key, "{:.3f}")
            text = f.format(vals.mean())
            if len(vals) > 1:
                text += (f" (sd {f.format(vals.std(ddof=1))}, {f.format(vals.min())}-"
                         f"{f.format(vals.max())})")
            row[col] = text
        rows.append(row)
    return pd.DataFrame(rows)


def compare_table(results: list[RunResult], baseline: list[RunResult], seed: int = 0
                  ) -> pd.DataFrame:
    """Top-1 of the runs against the baseline runs on the same real-probe trials, paired: per
    trial, the mean hit over each group's runs (seeds), their difference, and the interval of
    its mean by the bootstrap over objects (``metrics.cluster_bootstrap``: a trial depends on its
    three real objects); for the real shapes, their proxies and the gap between them (real minus
    proxy: a change of gap above 0 narrows it)."""
    from evaluation import metrics
    ref = results[0]
    for r in results[1:] + baseline:
        if not (np.array_equal(r.candidates, ref.candidates) and np.array_equal(r.targets, ref.targets)):
            raise ValueError(f"run {r.run_id} scored other real-probe trials than {ref.run_id} "
                             f"(another snapshot, holdout or eval seed): no paired comparison")

    def mean_hits(group, side):
        return np.mean([r.hits[side].astype(np.float64) for r in group], axis=0)

    per = {(g, side): mean_hits(group, side) for g, group in (("runs", results), ("base", baseline))
           for side in ("real", "proxy")}
    rows = []
    for label, a, b in (("real shapes", per["runs", "real"], per["base", "real"]),
                        ("their proxies", per["runs", "proxy"], per["base", "proxy"]),
                        ("gap (real minus proxy)", per["runs", "real"] - per["runs", "proxy"],
                         per["base", "real"] - per["base", "proxy"])):
        lo, hi = metrics.cluster_bootstrap(a - b, ref.candidates, seed=seed)
        rows.append({"top-1 among 3 %": label, f"runs ({len(results)})": f"{100 * a.mean():.1f}",
                     f"baseline ({len(baseline)})": f"{100 * b.mean():.1f}",
                     "difference": f"{100 * (a - b).mean():+.1f}",
                     "95% interval (objects)": f"[{100 * lo:+.1f}, {100 * hi:+.1f}]"})
    return pd.DataFrame(rows)


def real_objects(shared: Path, cls: str, data):
    """The shared real objects of ``cls`` that are objects of ``data`` (ids outside it are named
    and left out); at least three are needed for a trial among three."""
    from evaluation.studies.proxy_realism import load_real
    real_dir = shared / "real"
    if not real_dir.is_dir():
        raise FileNotFoundError(f"{shared} has no real/ folder (the shared data: ../shared)")
    reals = [r for r in load_real(shared, data.resolution) if r.class_name == cls]
    known = set(data.object_ids)
    missing = [r.object_id for r in reals if r.object_id not in known]
    reals = [r for r in reals if r.object_id in known]
    if len(reals) < 3:
        raise ValueError(f"{len(reals)} shared real {cls} object(s) are in the run's snapshot "
                         f"(need 3; not in it: {missing})")
    return reals, missing


class PairingRefused(Refused, ValueError):
    """Runs that cannot be scored together, refused before any is scored (exit 2)."""


#: What each split a real object can be in means for its figures (the page says it per split).
SPLIT_STATUS = {
    "train": "trained on: the run saw these sentences with these proxies, so their proxy "
             "figures are in-sample",
    "dev": "not trained on, but read for early stopping and the familiarity reference: "
           "out-of-sample for the weights, not for the run's choices",
    "test": "never read by any stage: out-of-sample",
    HOLDOUT: "held out of training (the run's `holdout`): no stage read their sentences or "
             "proxies: out-of-sample",
}


def split_status(splits: pd.Series) -> str:
    """One line per split among the scored real objects: its count and its sample status."""
    counts = splits.value_counts()
    order = [s for s in SPLIT_STATUS if s in counts] + sorted(set(counts.index) - set(SPLIT_STATUS))
    return "Sample status of each split scored:\n\n" + "\n".join(
        f"- {s} ({int(counts[s])} real object(s)): {SPLIT_STATUS.get(s, 'unknown split')}"
        for s in order)


def shared_real_ids(shared: Path, cls: str) -> list[str]:
    """The ids ``proxy_realism.load_real`` gives for ``cls``, from the folder names alone (no
    shape is read): what the pairing check needs before anything is scored."""
    from dataset.core.schema import load_schema
    real = shared / "real"
    if not real.is_dir():
        raise FileNotFoundError(f"{shared} has no real/ folder (the shared data: ../shared)")
    synsets = [c.shapenet_synset for c in load_schema().values() if c.name == cls]
    ids = []
    for syn in synsets:
        for model in sorted((real / "shapenet" / syn).glob("*")):
            if ((model / "models" / "model_normalized.obj").is_file() or
                    (model / "models" / "model_normalized.solid.binvox").is_file()):
                ids.append(model.name)
        ids += [o.stem for o in sorted((real / "remeshed" / syn).glob("*.obj"))]
    return ids


def holds_out(run, cls: str, ids: list[str]) -> bool:
    """Whether ``run`` held any of ``ids`` out of training, as ``training.data.hold_out`` would
    (a train or dev object of its snapshot's ``cls`` named in its ``holdout``), read from the
    snapshot's split table only."""
    held = set(ids) & set(run.config.holdout)
    if not held:
        return False
    snap = run.snapshot()
    objects = snap.table("objects")
    in_class = set(objects.object_id[objects["class"] == cls])
    splits = snap.table("splits")
    return bool(((splits.object_id.isin(held & in_class)) & (splits.split != "test")).any())


def check_pairing(runs: list, baseline: list, cls: str, ids: list[str]) -> None:
    """Refuse (``PairingRefused``, exit 2) runs that cannot share a page or a paired
    comparison, before any is scored: a baseline run among the runs, runs of which some held the
    real objects out and some did not, or a baseline that holds them out differently (one
    side's figures in-sample, the other's out-of-sample)."""
    if {r.run_id for r in runs} & {r.run_id for r in baseline}:
        raise PairingRefused("--baseline names a run of --run: compare different runs")
    held = {holds_out(r, cls, ids) for r in runs}
    if len(held) > 1:
        raise PairingRefused("--run mixes runs that held the real objects out of training with "
                             "runs that did not: score them separately (--page names the second "
                             "page)")
    base_held = {holds_out(r, cls, ids) for r in baseline}
    if baseline and base_held != held:
        raise PairingRefused("--baseline runs and --run runs hold the real objects out "
                             "differently: a paired comparison needs both out-of-sample or both "
                             "in-sample")


def familiarity_note(runs: list, cls: str) -> str:
    """What the familiar-shape row is measured against (``reference_set.shape_note``: the
    runs' dev objects, generated or real), from the first run's metadata; runs whose reference
    sets differ are each named (issue 39.3: a run fitted on generated shapes alone calls every
    real shape unfamiliar, and the page has to say so)."""
    from evaluation.reference_set import of_run_or_none, shape_note
    refs = [(r.run_id, of_run_or_none(r, cls)) for r in runs]
    if len({str(ref) for _, ref in refs}) == 1:
        return shape_note(refs[0][1])
    return "\n\n".join(f"Run {rid}: {shape_note(ref)}" for rid, ref in refs)


def _open_runs(store, text: str, flag: str, args) -> list:
    """The runs named in ``text`` (a ``flag``'s comma-separated ids), each checked to have the
    class and the full-view model the study scores: refused before anything is scored."""
    from training.runs import joint_stage, open_run
    names = [r.strip() for r in text.split(",") if r.strip()]
    if not names:
        raise ValueError(f"{flag} names no run")
    runs = [open_run(store, n) for n in names]
    if len({r.run_id for r in runs}) < len(runs):
        raise ValueError(f"{flag} names a run twice: {[r.run_id for r in runs]}")
    for run in runs:
        if args.cls not in run.classes:
            raise ValueError(f"run {run.run_id} has no {args.cls!r} models; it has {run.classes}")
        if not run.has(args.cls, joint_stage(CONDITION, args.variant)):
            raise ValueError(f"run {run.run_id} has no full-view {args.variant} model for "
                             f"{args.cls}; it has {sorted(run.stages(args.cls))}")
    return runs


def _measure_runs(runs: list, args, data_of: dict, notes: list) -> list[RunResult]:
    """``measure`` for each of ``runs`` (``_open_runs``), the class data loaded once per
    (snapshot, holdout) into ``data_of``."""
    results = []
    for run in runs:
        key = (run.snapshot_version, tuple(sorted(run.config.holdout)))
        if key not in data_of:
            data = run.class_data(args.cls, max_views=1)
            data_of[key] = (data, *real_objects(args.shared, args.cls, data))
            if data_of[key][2]:
                notes.append(f"snapshot {run.snapshot_version} lacks shared real {args.cls} ids "
                             f"{data_of[key][2]}; left out")
        data, reals, _ = data_of[key]
        print(f"run {run.run_id} (seed {run.config.seed}, snapshot {run.snapshot_version}): "
              f"scoring {len(reals)} real {args.cls}s", file=sys.stderr)
        results.append(measure(run, data, reals, run.sentence_vectors(), args.variant))
    return results


def main(argv: list[str] | None = None, store=None) -> int:
    from dataset.core.cli import command_parser
    from dataset.core.store import Store
    p = command_parser("python -m evaluation study real-cars", __doc__.strip().split("\n")[0])
    p.add_argument("--run", default="latest", help="trained run(s), comma-separated (seeds)")
    p.add_argument("--shared", type=Path, default=Path("../shared"),
                   help="the shared data folder (with real/)")
    p.add_argument("--class", dest="cls", default="car")
    p.add_argument("--variant", default=VARIANT, help="the full-view grounding variant")
    p.add_argument("--per-object", action="store_true", help="also print each object's figures")
    p.add_argument("--docs", type=docs_folder, default=None,
                   help="also write the generated page here (docs/studies/real-cars.md)")
    p.add_argument("--page", default="real-cars",
                   help="the page's name under --docs (e.g. real-cars-holdout)")
    p.add_argument("--baseline", default=None,
                   help="runs to compare --run against on the same trials, paired (comma-separated)")
    args = p.parse_args(argv)
    if not re.fullmatch(r"[a-z0-9][a-z0-9-]{0,63}", args.page):
        p.error(f"--page {args.page!r}: expected a page name of lowercase letters, digits and "
                f"dashes (written as DOCS/NAME.md)")
    store = store if store is not None else (Store(args.store) if args.store else Store())
    data_of, notes = {}, []
    # Every check on the request first (issue 39.4: a pairing refused after minutes of scoring).
    runs = _open_runs(store, args.run, "--run", args)
    base_runs = _open_runs(store, args.baseline, "--baseline", args) if args.baseline else []
    check_pairing(runs, base_runs, args.cls, shared_real_ids(args.shared, args.cls))
    results = _measure_runs(runs, args, data_of, notes)
    baseline = _measure_runs(base_runs, args, data_of, notes)
    first = results[0]
    head = (f"real {args.cls}s vs their own proxies, same {first.trials} trials "
            f"({len(first.objects)} real objects: "
            + ", ".join(f"{o} {s}" for o, s in zip(first.objects["object"], first.objects["source"]))
            + f"; splits {sorted(set(first.objects['split']))}); top-1 interval: 95% bootstrap "
              f"over objects")
    splits = {s for r in results for s in r.objects["split"]}
    held = {bool((r.objects["split"] == HOLDOUT).any()) for r in results}
    if len(held) > 1:
        raise ValueError("--run mixes runs that held the real objects out of training with runs "
                         "that did not: score them separately (--page names the second page)")
    if baseline and {bool((r.objects["split"] == HOLDOUT).any()) for r in baseline} != held:
        raise ValueError("--baseline runs and --run runs hold the real objects out differently: "
                         "a paired comparison needs both out-of-sample or both in-sample")
    if HOLDOUT in splits and splits != {HOLDOUT}:
        head += ("\n\nSome real objects were held out of training and others were not (see the "
                 "split column): the proxy column mixes out-of-sample and in-sample figures.")
    if splits == {HOLDOUT}:
        head += ("\n\nEvery real object was held out of training (the runs' `holdout`): no stage "
                 "saw their sentences or proxies, so both columns are out-of-sample figures.")
    elif splits == {"train"}:
        head += ("\n\nEvery real object is in the train split: the model was trained on these "
                 "sentences with these proxies, so the proxy column is an in-sample figure and the "
                 "gap to the real column is what the shapes alone cost.")
    head += "\n\n" + split_status(pd.concat([r.objects["split"] for r in results[:1]]))
    head += "\n\n" + familiarity_note(runs, args.cls)
    beo_side = ("iou_own_proxy", "own_proxy_rank", "reconstruction_iou")
    if len(results) > 1 and all(len({str(r.summary[k]) for r in results}) == 1 for k in beo_side):
        head += ("\n\nThe BEO-side figures (IoU, rank, reconstruction) are the same in every run: "
                 "the runs' BEO subspaces agree (VBPCA starts from PCA, not from the seed); only "
                 "the grounding model differs by seed.")
    parts = [(f"{head}\n\nper run", run_table(results, args.variant))]
    parts.append((f"\nover {len(results)} run(s): mean (sd, min-max)",
                  summary_table(results, args.variant)))
    if baseline:
        parts.append((f"\nagainst the baseline runs {', '.join(r.run_id for r in baseline)}, on "
                      f"the same trials: per trial the mean hit over each group's runs; interval: "
                      f"95% bootstrap over objects", compare_table(results, baseline)))
    if args.per_object:
        for r in results:
            parts.append((f"\nper object, run {r.run_id}", r.objects))
    for title, table in parts:
        print_table(title, table)
    for note in notes:
        print(f"  note: {note}")
    if args.docs is not None:
        from evaluation.studies.common import study_command, write_page
        title = f"Real {args.cls}s vs their proxies" + (f" ({args.page})" if args.page != "real-cars" else "")
        body = f"Command: `{study_command('real-cars', argv)}`.\n\n" + "\n\n".join(
            f"{t.strip()}\n\n{markdown(tb)}" for t, tb in parts)
        body += "".join(f"\n\nNote: {n}" for n in notes) + "\n"
        print(f"wrote {write_page(args.docs, args.page, 'real-cars', title, body)}",
              file=sys.stderr)
    return 0
