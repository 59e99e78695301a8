"""The scene protocol: each partial-view trial's three candidates in ONE depth frame (issue 36.3).

The per-image partial-view protocol (``evaluation.evaluate.build_condition``) shows each
candidate alone, as one of its test renders. Here the same trials (same descriptions, same
candidate triples, same order: ``scene_trials``) are rendered as a robot sees them: the three
test meshes standing on a floor in one 640 x 480 Kinect-like frame, seeded per description, with
the occlusion between them bounded and measured (``dataset.geometry.scene``). The frame goes
through the scene query's own path: ``evaluation.scenes.segment.find_candidates`` (floor removed,
clusters, class size range), each kept cluster cut, filled and scaled to scene units as
``evaluation.ground.load_depth`` does for a masked file, then the run's HBEONet and grounding
model rank the clusters (``Grounder.rank``).

A rendered object is *found* when a kept cluster covers it with mask IoU >= ``MATCH_IOU`` (its
best such cluster is its match). A trial is a hit when the top-ranked cluster is the target's
match; a trial whose target is not found is *lost to segmentation* (a miss whatever the ranking).
Rows, all under the plan's condition of ``results.metrics`` (``ScenePlan.condition``: ``SCENE``
for the default layout, ``scene:<its settings>`` for another, so a run keeps one set of rows per
layout):

* per grounding model (the partial-view names, with ``+mirror``): ``top1``, ``top2`` (the
  scene query's answer: clusters that do not look like the class are set aside first, as
  ``rank_scene`` does), ``top1_ranking_all`` (the best cluster, none set aside),
  ``set_aside`` (share of kept clusters set aside), ``target_set_aside`` (share of found
  targets set aside) and ``top1_per_image``, the same model's single-image partial-view top-1
  on the same trials (the paired figure the scene one is compared with);
* model ``segmentation``: ``recall`` (rendered objects found, over every candidate of every
  trial), ``target_recall``, ``lost_to_segmentation``, ``mask_iou`` (mean best IoU), ``occlusion``
  and ``occlusion_max`` (measured), ``clusters`` (kept clusters per frame), ``seconds`` per trial.

``results.trials`` gets one row per trial and model with the trial's candidate ids: ``scores`` are
each candidate's matched cluster's score (NaN when not found) and ``chosen`` the candidate whose
cluster the query answers (-1 when that cluster matches no candidate, a fragment, or when every
cluster was set aside).

Scale: the meshes are unit-cube normalized (longest side 1); a scene stands them at the class's
nominal size, the geometric mean of the schema's ``size_m`` range (couch 1.64 m, car 2.91 m),
each jittered by +-10 % (``SceneConfig.size_jitter``).

Cost, measured on the demo couch run (240 trials, 4 models): render + segmentation 0.6-0.9 s a
frame on a lightly loaded 2-core machine, 4.4-5.1 s at a load of 25-30, and one ``Grounder.rank``
per model (0.1 s lightly loaded, 0.7-3.4 s at that load; the +mirror models run HBEONet twice):
about 50 minutes for one seed on the loaded machine, against about a minute for the per-image
conditions. So the scene condition runs only when asked (``python -m evaluation run --scenes``),
on at most ``ScenePlan.max_trials`` trials per class (a seeded subset of the partial-view trials).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields

import numpy as np
import pandas as pd

from dataset.core.fingerprint import keyed_rng
from dataset.geometry.scene import Scene, SceneConfig, render_scene

SCENE = "scene"          # the condition name in results.*
MATCH_IOU = 0.5          # a cluster finds a rendered object at this mask IoU
MAX_SCENE_TRIALS = 100_000
#: ``ScenePlan.noise``: no noise, or a ``dataset.geometry.sensor.SensorNoise`` preset
NOISE = ("none", "kinect_v1", "kinect_v2", "realsense_d435")
#: a noisy scene's sensor reads this far at least: three couches side by side fill a Kinect's
#: 62.7° view from about 5 m, past the Kinect's own 4.5 m
NOISE_MIN_RANGE_M = 12.0
TRIAL_COLUMNS = ["response_id", "object_id", "class", "text", "candidates", "target_index"]


@dataclass(frozen=True)
class ScenePlan:
    """What the scene condition scores: how many trials per class at most (a seeded subset of
    the partial-view trials; 0 = all), the layout's settings, the seed of the layouts, and
    the sensor noise laid over each frame (``NOISE``: a ``SensorNoise`` preset with its clutter
    and occluder blobs off, since the scene brings its own floor and occluders, and its range
    reaching ``NOISE_MIN_RANGE_M`` at least)."""
    max_trials: int = 300
    config: SceneConfig = field(default_factory=SceneConfig)
    seed: int = 0
    noise: str = "none"

    def __post_init__(self):
        if isinstance(self.max_trials, bool) or not isinstance(self.max_trials, int) \
                or not 0 <= self.max_trials <= MAX_SCENE_TRIALS:
            raise ValueError(f"scene trials: expected a whole number from 0 (all) to "
                             f"{MAX_SCENE_TRIALS}, got {self.max_trials!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"scene seed: expected a whole number >= 0, got {self.seed!r}")
        if self.noise not in NOISE:
            raise ValueError(f"scene noise: expected one of {NOISE}, got {self.noise!r}")

    @property
    def condition(self) -> str:
        """The condition name its rows get in ``results.*``: ``SCENE`` for the default layout
        without noise, else ``SCENE`` and every setting that differs from the default, derived
        from the fields (``scene:min_occlusion=0.1,spacing=0.4-0.9,stagger`` for an occlusion band),
        so each layout of a run keeps its own rows and a page tells them apart. The number of
        trials is not part of it: it draws a subset of the same trials."""
        base, parts = SceneConfig(), []
        for f in fields(SceneConfig):
            v = getattr(self.config, f.name)
            if v != getattr(base, f.name):
                parts.append(f.name if v is True else
                             f"{f.name}={'-'.join(f'{x:g}' for x in v)}" if isinstance(v, tuple)
                             else f"{f.name}={v:g}" if isinstance(v, (int, float)) else
                             f"{f.name}={v}")
        if self.noise != "none":
            parts.append(f"noise={self.noise}")
        if self.seed:
            parts.append(f"seed={self.seed}")
        return SCENE + (":" + ",".join(sorted(parts)) if parts else "")


def is_scene(condition: str) -> bool:
    """Whether a ``results.*`` condition is a scene condition (``ScenePlan.condition``)."""
    return condition == SCENE or condition.startswith(SCENE + ":")


def scene_groups(metrics: pd.DataFrame):
    """(class, condition, rows) of every scene condition in ``metrics``, per class the default
    layout first, then the others by name: how the report and the pages walk them."""
    m = metrics[metrics["condition"].map(lambda c: is_scene(str(c)))]
    for cls in sorted(m["class"].unique()):
        mc = m[m["class"] == cls]
        for cond in sorted(mc["condition"].unique(), key=lambda c: (":" in c, c)):
            yield cls, cond, mc[mc["condition"] == cond]


def layout_label(condition: str) -> str:
    """How a page names a scene condition's layout: "default", or its settings."""
    return condition[len(SCENE) + 1:] if condition.startswith(SCENE + ":") else "default"


def nominal_size_m(class_name: str) -> float:
    """The longest side (metres) a scene gives the class's unit-cube meshes: the geometric mean
    of the schema's ``size_m`` range, the middle of it on the scale sizes vary on."""
    from dataset.core.schema import get_class
    spec = get_class(class_name)
    if spec.size_m is None:
        raise ValueError(f"class {class_name!r} states no size_m in dataset/core/attributes.json: "
                         f"a scene cannot size its meshes in metres")
    lo, hi = spec.size_m
    return float(math.sqrt(lo * hi))


def scene_trials(partial_trials: pd.DataFrame, max_trials: int = 0, seed: int = 0
                 ) -> pd.DataFrame:
    """The partial-view trials a scene condition scores: the same rows (response id,
    description, candidate triple, target index), in the same order; all of them, or a
    subset of ``max_trials`` drawn by ``seed`` (the run's trial seed, so every layout seed
    scores the same subset), still in the partial-view order."""
    missing = [c for c in TRIAL_COLUMNS if c not in partial_trials.columns]
    if missing:
        raise ValueError(f"partial-view trials lack columns {missing}")
    t = partial_trials[TRIAL_COLUMNS].reset_index(drop=True)
    if max_trials and len(t) > max_trials:
        keep = keyed_rng(seed, "scene-trials").choice(len(t), max_trials, replace=False)
        t = t.iloc[np.sort(keep)].reset_index(drop=True)
    return t.copy()


def load_meshes(snap, object_ids) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The normalized canonical-frame meshes of ``object_ids``, by the snapshot's mesh
    checksums, each blob verified; an object without one is named in the error."""
    from dataset.core.codec import unpack_mesh
    want = sorted(set(object_ids))
    objs = snap.table("objects").set_index("object_id")
    missing = [o for o in want if o not in objs.index or not isinstance(objs.at[o, "mesh_checksum"], str)]
    if missing:
        raise ValueError(f"snapshot {snap.version}: no mesh for {len(missing)} scene object(s), "
                         f"e.g. {missing[0]}")
    checksums = sorted({objs.at[o, "mesh_checksum"] for o in want})
    marks = ", ".join("?" * len(checksums))
    blobs = dict(snap.store.rows(f"SELECT checksum, blob FROM meshes WHERE checksum IN ({marks})",
                                 checksums)[1])
    out = {}
    for o in want:
        c = objs.at[o, "mesh_checksum"]
        if c not in blobs:
            raise ValueError(f"store {snap.store.root}: mesh {c} of object {o} is gone (the "
                             f"snapshot references it; re-import the mesh)")
        out[o] = unpack_mesh(snap.blob(blobs[c], o, "mesh"))
    return out


def render_trial(response_id: str, candidates: list[str], meshes: dict, size_m: float,
                 plan: ScenePlan) -> Scene:
    """One trial's frame, its layout drawn from (plan seed, response id) only: the same
    description always gets the same scene, whatever else is scored."""
    rng = keyed_rng(plan.seed, f"scene\x1f{response_id}")
    scene = render_scene([meshes[c] for c in candidates], size_m, rng, plan.config)
    if plan.noise != "none":
        from dataclasses import replace

        from dataset.geometry.sensor import SensorNoise, corrupt_depth
        preset = getattr(SensorNoise, plan.noise)()
        params = replace(preset, scene_scale_m=1.0, clutter_prob=0.0, occluders=0.0,
                         max_range_m=max(preset.max_range_m, NOISE_MIN_RANGE_M))
        scene.depth = corrupt_depth(scene.depth, scene.camera.intrinsics(), params,
                                    keyed_rng(plan.seed, f"noise\x1f{response_id}"))
    return scene


def match_clusters(cluster_masks: list[np.ndarray], object_masks: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(match, iou): per rendered object, the cluster covering it best with IoU >=
    ``MATCH_IOU`` (-1: not found) and that best IoU (0 without clusters)."""
    n = len(object_masks)
    if not cluster_masks:
        return np.full(n, -1), np.zeros(n)
    c = np.stack(cluster_masks).reshape(len(cluster_masks), -1).astype(np.float32)
    o = object_masks.reshape(n, -1).astype(np.float32)
    inter = o @ c.T
    union = o.sum(1)[:, None] + c.sum(1)[None] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    best = iou.argmax(axis=1)
    top = iou[np.arange(n), best]
    return np.where(top >= MATCH_IOU, best, -1), top


def cluster_images(depth_m: np.ndarray, candidates: list, intrinsics) -> list[np.ndarray]:
    """Each kept candidate as the scene query makes it (``query.candidate_image``: its pixels
    cut and filled, divided by its size in its own axes, in scene units); then cropped to its
    box, which leaves HBEONet's input as it was (``preprocess_depth`` crops to the object and
    reads everything around it as background) and makes ranking 6x cheaper."""
    from evaluation.scenes.query import candidate_image
    from evaluation.scenes.segment import Intrinsics
    intr = Intrinsics(*intrinsics)
    out = []
    for i, c in enumerate(candidates):
        obj = candidate_image(depth_m, c.mask, intr, c.scale_m, where=f"cluster {i}")[0]
        rows, cols = np.flatnonzero(obj.any(axis=1)), np.flatnonzero(obj.any(axis=0))
        out.append(np.ascontiguousarray(obj[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]))
    return out


@dataclass
class Frame:
    """One scored trial's segmentation: which cluster found each candidate, and the clusters."""
    match: np.ndarray        # (3,) cluster index per candidate, -1 = not found
    iou: np.ndarray          # (3,) best IoU per candidate
    occlusion: np.ndarray    # (3,) measured
    images: list             # the kept clusters in scene units
    seconds: float


def segment_trial(response_id: str, candidates: list[str], class_name: str, meshes: dict,
                  size_m: float, plan: ScenePlan) -> Frame:
    """Render one trial's frame and cut it into candidates as the scene query does."""
    from evaluation.ground import QueryError
    from evaluation.scenes.segment import Intrinsics, find_candidates
    t0 = time.perf_counter()
    scene = render_trial(response_id, candidates, meshes, size_m, plan)
    try:
        found = find_candidates(scene.depth, Intrinsics(*scene.intrinsics), class_name,
                                seed=plan.seed)
    except QueryError:   # nothing off the floor: every candidate is lost
        found = []
    kept = [c for c in found if c.reason is None]
    match, iou = match_clusters([c.mask for c in kept], scene.masks)
    images = cluster_images(scene.depth, kept, scene.intrinsics) if kept else []
    return Frame(match, iou, scene.occlusion, images, time.perf_counter() - t0)


def grounders(run, class_name: str, vectors, mirror: bool) -> dict[str, object]:
    """The run's partial-view grounders by the evaluation's model names (each variant, and
    ``+mirror`` when the run scores it), built from the run's own models, each with the run's
    familiarity reference as ``Grounder.load`` gives it (none when the run cannot build one:
    then no cluster is set aside)."""
    from dataset.core.errors import GroundingError
    from dataset.core.schema import get_class
    from evaluation import familiarity
    from evaluation.evaluate import model_name
    from evaluation.ground import Grounder
    spec = get_class(class_name)
    net = run.hbeonet(class_name)
    try:
        ref = familiarity.reference(run, class_name, net)
    except (GroundingError, KeyError, FileNotFoundError, ValueError):
        ref = None
    out = {}
    for variant in run.config.joint.variants:
        model = run.grounding(class_name, "partial", variant, "all", vectors)
        for m in ((False, True) if mirror else (False,)):
            g = Grounder(class_name, net, model, spec.attribute_names, spec.attributes,
                         run.config.eval.question_margin, m)
            g.familiarity = ref
            out[model_name(variant) + ("+mirror" if m else "")] = g
    return out


def answer(grounder, text: str, images: list) -> tuple[int | None, list[int], np.ndarray,
                                                       np.ndarray]:
    """(best, order, scores, unfamiliar) of one phrase over a frame's kept clusters, by the
    scene query's rule (``evaluation.scenes.query.rank_scene``): clusters ranked by the
    grounder, those that do not look like the class set aside, ``best`` the top familiar one
    (None when every one is unfamiliar)."""
    r = grounder.rank(text, images)
    unfamiliar = np.array(r.unfamiliar if r.unfamiliar is not None else [False] * len(images))
    best = next((i for i in r.order if not unfamiliar[i]), None)
    return best, list(r.order), np.asarray(r.scores, dtype=np.float64), unfamiliar


@dataclass
class _Tally:
    """One model's answers over the scene trials, filled a frame at a time."""
    n: int
    scores: np.ndarray = None
    chosen: np.ndarray = None
    hits: dict = None
    aside: list = field(default_factory=list)
    target_aside: list = field(default_factory=list)
    seconds: float = 0.0

    def __post_init__(self):
        self.scores = np.full((self.n, 3), np.nan)
        self.chosen = np.full(self.n, -1)
        self.hits = {k: np.zeros(self.n, bool) for k in ("top1", "top2", "top1_ranking_all")}

    def add(self, t: int, frame: Frame, target: int, answered) -> None:
        best, order, s, unfamiliar = answered
        familiar = [i for i in order if not unfamiliar[i]]
        self.aside.extend(bool(u) for u in unfamiliar)
        for c in np.flatnonzero(frame.match >= 0):
            self.scores[t, c] = s[frame.match[c]]
        first = np.flatnonzero(frame.match == best) if best is not None else []
        self.chosen[t] = int(first[0]) if len(first) else -1
        tm = frame.match[target]
        if tm >= 0:
            self.target_aside.append(bool(unfamiliar[tm]))
            self.hits["top1"][t] = best == tm
            self.hits["top2"][t] = tm in familiar[:2]
            self.hits["top1_ranking_all"][t] = order[0] == tm


def score_scenes(out, trial_rows: list, run, snap, data, partial, plan: ScenePlan, log=print
                 ) -> None:
    """Score the scene condition of one class on the partial-view condition ``partial`` (an
    ``evaluate.Condition``) and add its rows to ``out`` (``evaluate.Rows``) and ``trial_rows``
    (the module's docstring lists them). Each frame is ranked by every model as soon as it is
    segmented, so memory does not grow with the trials."""
    from evaluation import metrics
    cls, cond = data.class_name, plan.condition
    trials = scene_trials(partial.trials, plan.max_trials, run.config.eval.seed)
    if trials.empty:
        log(f"[{cls}] scene: no partial-view trials; not scored")
        return
    size_m = nominal_size_m(cls)
    meshes = load_meshes(snap, [c for cands in trials["candidates"] for c in cands])
    models = grounders(run, cls, run.sentence_vectors(progress=False), run.config.eval.mirror)
    target = trials["target_index"].to_numpy()
    n = len(trials)
    tallies = {name: _Tally(n) for name in models}
    match, iou, occ = np.full((n, 3), -1), np.zeros((n, 3)), np.zeros((n, 3))
    clusters, seconds = np.zeros(n), np.zeros(n)
    for t, (rid, cands, text) in enumerate(trials[["response_id", "candidates", "text"]]
                                           .itertuples(index=False, name=None)):
        f = segment_trial(rid, cands, cls, meshes, size_m, plan)
        match[t], iou[t], occ[t], clusters[t], seconds[t] = (f.match, f.iou, f.occlusion,
                                                             len(f.images), f.seconds)
        if f.images:
            for name, g in models.items():
                t0 = time.perf_counter()
                tallies[name].add(t, f, int(target[t]), answer(g, text, f.images))
                tallies[name].seconds += time.perf_counter() - t0
        if (t + 1) % 50 == 0:
            log(f"[{cls}] scene: {t + 1}/{n} frames segmented and ranked")
    found = match >= 0
    target_found = found[np.arange(n), target]
    seg = "segmentation"
    for metric, hits in (("recall", found.ravel()), ("target_recall", target_found),
                         ("lost_to_segmentation", ~target_found)):
        a = metrics.accuracy_with_ci(hits)
        out.add(cls, cond, seg, metric, a["value"], a["n"], (a["ci_low"], a["ci_high"]))
    for metric, v in (("mask_iou", iou.ravel()), ("occlusion", occ.ravel()),
                      ("occlusion_max", occ.max(axis=1)), ("clusters", clusters),
                      ("seconds", seconds)):
        out.add(cls, cond, seg, metric, float(v.mean()), len(v))
    per_image = _per_image_hits(trial_rows, partial.name, trials)
    for name, tally in tallies.items():
        out.accuracy(cls, cond, name, {1: tally.hits["top1"], 2: tally.hits["top2"]})
        a = metrics.accuracy_with_ci(tally.hits["top1_ranking_all"])
        out.add(cls, cond, name, "top1_ranking_all", a["value"], a["n"],
                (a["ci_low"], a["ci_high"]))
        for metric, v in (("set_aside", tally.aside), ("target_set_aside", tally.target_aside)):
            if v:
                out.add(cls, cond, name, metric, float(np.mean(v)), len(v))
        out.add(cls, cond, name, "seconds", tally.seconds / n, n)
        if name in per_image:
            a = metrics.accuracy_with_ci(per_image[name])
            out.add(cls, cond, name, "top1_per_image", a["value"], a["n"],
                    (a["ci_low"], a["ci_high"]))
        trial_rows.append(pd.DataFrame({
            "class": cls, "condition": cond, "model": name,
            "response_id": trials["response_id"].to_numpy(), "text": trials["text"].to_numpy(),
            "candidates": list(trials["candidates"]), "target_index": target,
            "scores": [list(map(float, s)) for s in tally.scores], "chosen": tally.chosen,
            "correct": tally.chosen == target}))
        image = f" (per image {per_image[name].mean():.3f})" if name in per_image else ""
        log(f"[{cls}] scene {name}: top-1 {tally.hits['top1'].mean():.3f}{image}, ranking "
            f"{tally.seconds / n:.2f}s a frame")
    log(f"[{cls}] scene: {n} trials, recall {found.mean():.3f}, target lost "
        f"{(~target_found).mean():.3f}, {seconds.mean():.2f}s per frame (render + segment)")


def _per_image_hits(trial_rows: list, condition: str, trials: pd.DataFrame) -> dict[str, np.ndarray]:
    """Per model, the single-image partial-view hits of ``trials`` (by response id, in their
    order), from the evaluation's own trial rows of ``condition``."""
    out = {}
    for frame in trial_rows:
        if frame.empty or frame["condition"].iloc[0] != condition:
            continue
        by_id = dict(zip(frame["response_id"], frame["correct"]))
        if all(r in by_id for r in trials["response_id"]):
            out[str(frame["model"].iloc[0])] = np.array([bool(by_id[r]) for r in
                                                         trials["response_id"]])
    return out
