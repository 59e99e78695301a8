"""Score a training run on its snapshot's test split, as the paper does, and publish the tables.

    python -m evaluation run --run RUN_ID      (training.run does this as its last stage)

Per class:
  * the object side: explained variance of the BEO subspace, voxel IoU of full-view
    back-projection and of HBEONet predictions (partial-view, view-transfer), each against the
    nearest-neighbour baseline, overall and per view label;
  * retrieval among three (``evaluation.protocol``): every test description, its object and two
    distractors, one test image per candidate per trial (full-view uses the true voxels' BEO
    projection); top-1 and top-2 with Wilson intervals per condition and model: each grounding
    variant, its multi-view average, attribute-only matching, the monolithic CNN, chance, the
    label-fit yardsticks, and one clarifying question;
  * attribute F1 from depth and from language, per attribute (weighted and positive-class).
Results go to ``results.runs``, ``results.metrics`` and ``results.trials``.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
import pandas as pd

from evaluation import baselines, metrics, results
from evaluation.protocol import REAL, object_sources, real_probe_trials, sample_trials, source_groups
from evaluation.retrieval import clarify, cosine_scores, draw_views, test_views
from training.config import CONDITION_NAMES, FRONTAL, TRANSFER_TEST, VIEW_LABELS
from training.data import HOLDOUT

SPLITS = ("test", "dev", "train", HOLDOUT)   # what ``evaluate_run(split=...)`` may score
NN_CHUNK = 2048   # training views per step of the nearest-neighbour search (~67 MB at 64²)


def model_name(variant: str) -> str:
    """'wordmean:cosine' -> 'joint:wordmean:cosine' (the paper's recipe is the first)."""
    return f"joint:{variant}"


@dataclass
class Rows:
    """Accumulates metric rows for one run."""
    run_id: str
    rows: list

    def add(self, cls, condition, model, metric, value, n, ci=(np.nan, np.nan), attribute=None):
        self.rows.append({"run_id": self.run_id, "class": cls, "condition": condition,
                          "model": model, "metric": metric, "attribute": attribute,
                          "value": float(value), "ci_low": float(ci[0]), "ci_high": float(ci[1]),
                          "n": int(n)})

    def accuracy(self, cls, condition, model, hits_by_k: dict[int, np.ndarray], clusters=None):
        """Top-k rows; with ``clusters`` (the objects each trial shows) the interval is the
        bootstrap over objects (the real probe's trials share objects)."""
        for k, hits in hits_by_k.items():
            a = metrics.accuracy_with_ci(hits, clusters)
            self.add(cls, condition, model, f"top{k}", a["value"], a["n"],
                     (a["ci_low"], a["ci_high"]))


# ----------------------------------------------------------------------------- object side

def snapshot_inputs(run, cls: str, data, own: bool, beo=None) -> tuple[np.ndarray, dict]:
    """Every object's BEO coefficients and HBEONet's coefficients for every view of ``data``,
    with the HBEONets the run trained ('all', 'frontal'; none for a full-view-only run).

    On the run's own snapshot (``own``) they are the stages' stored outputs; on any other they
    are computed with the run's models, since the stored ones are in the training snapshot's
    row order and a new snapshot's objects (real shapes, say) were never projected."""
    from training.object.fit import transform_in_batches
    from training.object.hbeonet import predict
    from training.runs import hbeonet_stage
    have = [k for k in ("all", "frontal") if run.has(cls, hbeonet_stage(k))]
    if own:
        coeffs = run.coefficients(cls)
        if len(coeffs) == len(data.object_ids):
            return coeffs, {k: run.predictions(cls, k) for k in have}
    beo = beo if beo is not None else run.beo(cls)
    return (transform_in_batches(beo, data),
            {k: predict(run.hbeonet(cls, k), data.depth) for k in have})


def _split_by_source(out: Rows, cls: str, condition: str, model: str, metric: str,
                     values: np.ndarray, sources: np.ndarray | None) -> None:
    """Mean ``values`` per source group (rows '<condition>:source=<group>')."""
    for group, sel in source_groups(sources):
        if sel.any():
            out.add(cls, f"{condition}:source={group}", model, metric, values[sel].mean(), sel.sum())


def object_metrics(out: Rows, data, beo, coeffs, nets: dict, cfg, log,
                   sources: np.ndarray | None = None, split: str = "test",
                   shape_ref=None) -> None:
    """The object side's rows: the BEO subspace, reconstruction IoU (and, given the run's
    ``shape_ref``, each test object's shape familiarity: 'full-view' rows of model
    'familiarity'), HBEONet's and the nearest neighbour's IoU per condition."""
    from evaluation import familiarity
    from training.loader import Preprocess, stream_inputs
    from training.object.preprocess import preprocess_depth
    cls = data.class_name
    test, train = data.objects_in(split), data.objects_in("train")
    flat = data.voxels.reshape(len(data.voxels), -1)
    out.add(cls, "subspace", "beo", "n_components", beo.n_components_, 1)
    out.add(cls, "subspace", "beo", "explained_variance_train",
            metrics.explained_variance(beo, flat[train].astype(np.float32)), len(train))
    held = test if len(test) >= 2 else np.union1d(test, data.objects_in("dev"))
    if len(held) >= 2:
        out.add(cls, "subspace", "beo", "explained_variance_test",
                metrics.explained_variance(beo, flat[held].astype(np.float32)), len(held))
    iou = _iou_of(beo, coeffs[test], data.voxels[test])
    out.add(cls, "full-view", "beo", "iou", iou.mean(), len(iou))
    _split_by_source(out, cls, "full-view", "beo", "iou", iou,
                     None if sources is None else sources[test])
    if shape_ref is not None and len(iou):
        score = familiarity.shape_scores(shape_ref, iou)
        familiar = 1.0 - familiarity.unfamiliar(score, shape_ref.threshold)
        for metric, v in (("familiarity", score), ("familiar", familiar)):
            out.add(cls, "full-view", "familiarity", metric, v.mean(), len(v))
            _split_by_source(out, cls, "full-view", "familiarity", metric, v,
                             None if sources is None else sources[test])
    hb = cfg.hbeonet.hbeonet(cfg.seed)
    prep = lambda rows: preprocess_depth(data.depth[rows], hb.image_size, hb.margin,  # noqa: E731
                                         hb.depth_scale)
    for condition, key, train_labels, test_labels in (
            ("partial-view", "all", None, None), ("view-transfer", "frontal", FRONTAL, TRANSFER_TEST)):
        if key not in nets:
            continue
        # The same fixed test images as retrieval; the database is what HBEONet trained on.
        fixed = test_views(data.view_object, data.view_label, test, data.object_ids,
                           cfg.eval.views_per_object, cfg.eval.seed, test_labels)
        te = np.concatenate(list(fixed.values())) if fixed else np.zeros(0, np.int64)
        tr = data.views_of("train", train_labels, cfg.hbeonet.max_views, cfg.seed)
        if len(te) == 0 or len(tr) == 0:
            continue
        truth = data.view_object[te]
        iou_hb = _iou_of(beo, nets[key][te], data.voxels[truth])
        # streamed: the database is every training view (525,000 at 600 views per object)
        database = stream_inputs(data.views(), Preprocess(hb.image_size, hb.margin,
                                                          hb.depth_scale), tr, NN_CHUNK)
        nn_object = data.view_object[tr][baselines.nearest_neighbour(database, prep(te))]
        iou_nn = metrics.voxel_iou(data.voxels[truth].reshape(len(te), -1),
                                   data.voxels[nn_object].reshape(len(te), -1))
        for model, v in (("hbeonet", iou_hb), ("nearest-neighbour", iou_nn)):
            out.add(cls, condition, model, "iou", v.mean(), len(v))
            _split_by_source(out, cls, condition, model, "iou", v,
                             None if sources is None else sources[truth])
            for label in VIEW_LABELS:
                sel = data.view_label[te] == label
                if sel.any():
                    out.add(cls, f"{condition}:{label}", model, "iou", v[sel].mean(), sel.sum())
    log(f"[{cls}] object side scored")


def shape_familiarity(run, cls: str, log, data=None):
    """The run's full-view familiarity reference (``familiarity.shape_reference``; ``data``:
    the run's own snapshot's class data, when that is what is evaluated), or None with the
    reason logged (no dev objects, or the run's snapshot gone)."""
    from dataset.core.errors import GroundingError
    from evaluation import familiarity as F
    try:
        return F.shape_reference(run, cls, _iou_of, data)
    except (GroundingError, KeyError, FileNotFoundError, ValueError) as exc:
        log(f"[{cls}] no full-view familiarity rows: {exc}")
        return None


def familiarity_metrics(out: Rows, run, data, log, sources: np.ndarray | None = None,
                        split: str = "test") -> None:
    """Issue 27.5: each test object's familiarity (``evaluation.familiarity``: its fixed test
    views' mean score) and the share of objects whose views are all under the run's dev
    threshold, as 'partial-view' rows of model 'familiarity' (split by source: real objects
    should read as familiar as the generated ones). A run whose reference cannot be built
    (no dev renders in its snapshot) gets no rows, and the log says why."""
    from dataset.core.errors import GroundingError
    from evaluation import familiarity as F
    cls, cfg = data.class_name, run.config
    try:
        ref = F.reference(run, cls)
    except (GroundingError, KeyError, FileNotFoundError, ValueError) as exc:  # a missing snapshot too
        log(f"[{cls}] no familiarity rows: {exc}")
        return
    fixed = test_views(data.view_object, data.view_label, data.objects_in(split), data.object_ids,
                       cfg.eval.views_per_object, cfg.eval.seed)
    if not fixed:
        return
    objects = np.array(list(fixed))
    views = np.concatenate([fixed[o] for o in objects])
    scores = F.image_scores(ref, run.hbeonet(cls), data.depth[views].astype(np.float32))
    owner = np.repeat(np.arange(len(objects)), [len(fixed[o]) for o in objects])
    mean = np.bincount(owner, scores) / np.bincount(owner)
    familiar = (np.bincount(owner, F.unfamiliar(scores, ref.threshold)) == 0).astype(float)
    src = None if sources is None else sources[objects]
    for metric, v in (("familiarity", mean), ("familiar", familiar)):
        out.add(cls, "partial-view", "familiarity", metric, v.mean(), len(v))
        _split_by_source(out, cls, "partial-view", "familiarity", metric, v, src)


def _iou_of(beo, coefficients: np.ndarray, truth: np.ndarray, batch: int = 128) -> np.ndarray:
    """Per-row IoU of back-projected coefficients with the true grids, in batches (memory)."""
    out = []
    for i in range(0, len(coefficients), batch):
        recon = beo.inverse_transform(coefficients[i:i + batch])
        out.append(metrics.voxel_iou(truth[i:i + batch].reshape(len(recon), -1), recon))
    return np.concatenate(out) if out else np.zeros(0)


# ----------------------------------------------------------------------------- grounding

@dataclass
class Condition:
    """What one condition shows the models: trials, and each candidate's test inputs."""
    name: str
    trials: pd.DataFrame
    drawn: np.ndarray | None          # (T, C, k) view rows, None for full-view
    object_rows: np.ndarray           # (T, C) object rows of the candidates
    distinct: np.ndarray              # (T,) the target's binarized labels differ from each
                                      # distractor's (elsewhere, label-based scorers must tie)
    source: np.ndarray | None = None  # (T,) the target's source group (real/proxy/procedural)
    probe: bool = False               # the real probe: intervals by a bootstrap over objects


def build_condition(condition: str, data, cfg, descriptions: pd.DataFrame,
                    split: str = "test", sources: np.ndarray | None = None,
                    protocol: str = "paper") -> Condition | None:
    """The trials of one condition over a split's objects (the test split; the dev split when
    choosing hyper-parameters, as ``bench/dev_sweep.py`` does). ``sources`` (per object row,
    ``object_sources``) labels each trial with its target's source; ``protocol='real-probe'``
    keeps the real objects only and draws every pair of distractors among them
    (``protocol.real_probe_trials``), named '<condition>:real-probe'."""
    objects = data.objects_in(split)
    if protocol == "real-probe":
        objects = objects[sources[objects] == REAL] if sources is not None else objects[:0]
    elif protocol != "paper":
        raise ValueError(f"protocol must be 'paper' or 'real-probe', got {protocol!r}")
    ids = data.object_ids
    if condition == "full":
        views = None
        pool_rows = objects
    else:
        labels = None if condition == "partial" else TRANSFER_TEST
        views = test_views(data.view_object, data.view_label, objects, ids,
                           cfg.eval.views_per_object, cfg.eval.seed, labels)
        pool_rows = np.array(sorted(views))
    pool = pd.DataFrame({"object_id": [ids[o] for o in pool_rows], "class": data.class_name})
    desc = descriptions[descriptions["object_id"].isin(set(pool["object_id"]))]
    if len(pool) < 3 or desc.empty:
        return None
    if protocol == "real-probe":
        trials = real_probe_trials(desc, pool, seed=cfg.eval.seed)
        if trials.empty:
            return None
    else:
        trials = sample_trials(desc, pool, seed=cfg.eval.seed)
    row_of = {o: i for i, o in enumerate(ids)}
    object_rows = np.array([[row_of[c] for c in cands] for cands in trials["candidates"]])
    drawn = None if views is None else draw_views(trials, row_of, views,
                                                  max(1, cfg.eval.multiview), cfg.eval.seed)
    target = trials["target_index"].to_numpy()
    probe = protocol == "real-probe"
    return Condition(CONDITION_NAMES[condition] + (":real-probe" if probe else ""), trials, drawn,
                     object_rows, distinct_labels(data.labels, object_rows, target),
                     None if sources is None else sources[object_rows[np.arange(len(target)), target]],
                     probe)


def distinct_labels(labels: np.ndarray, object_rows: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per trial: does every distractor differ from the target in some binarized label?

    Where one does not, nothing that ranks by binarized labels can separate them (the label-fit
    yardstick ties), so ``top1_distinct_labels`` scores every model on the other trials only."""
    y = np.nan_to_num(np.asarray(labels, dtype=np.float64)[object_rows], nan=-1.0)  # (T, C, A)
    own = y[np.arange(len(y)), target][:, None, :]
    differs = (y != own).any(axis=-1)
    differs[np.arange(len(y)), target] = True
    return differs.all(axis=1)


def descriptions_of(data, split: str) -> pd.DataFrame:
    """A split's sentences as the trial sampler wants them (response_id, object_id, class, text)."""
    s = data.sentences_in(split)
    return pd.DataFrame({"response_id": s["response_id"].to_numpy(),
                         "object_id": [data.object_ids[o] for o in s["object"]],
                         "class": data.class_name, "text": s["text"].to_numpy()})


def _embed_rows(model, inputs: np.ndarray, rows: np.ndarray):
    """Embeddings and attribute probabilities of ``inputs[rows]`` for any-shaped ``rows``."""
    uniq, inverse = np.unique(rows, return_inverse=True)
    emb, attr = model.embed_objects(inputs[uniq])
    shape = rows.shape
    return emb[inverse].reshape(*shape, -1), attr[inverse].reshape(*shape, -1)


def attribute_only_variant(variants) -> int | None:
    """Index of the variant whose attribute heads the "attribute-only" baseline matches: the
    first with binarized targets. A ``:soft`` head predicts a rescaled mean rating (0.6 for
    "somewhat"), and the agreement score, sum log(p q + (1-p)(1-q)), then prefers extreme
    candidates to matching ones (a car run with only ':soft' scored 40.5, near chance).
    None when every variant is ':soft': no row rather than a misleading one."""
    from training.config import parse_variant
    return next((i for i, v in enumerate(variants) if not parse_variant(v).soft), None)


def score_views(out: Rows, trial_rows: list, data, cond: Condition, name: str, model,
                inputs: np.ndarray, text_emb) -> tuple[np.ndarray, np.ndarray]:
    """Retrieval rows of one grounding model on one set of object inputs: the trial's single
    image (or the true coefficients), and averaged over the drawn views (``+multiview``).
    Returns the single-image scores and attribute probabilities of the candidates."""
    target = cond.trials["target_index"].to_numpy()
    rows = cond.object_rows if cond.drawn is None else cond.drawn
    emb, attr = _embed_rows(model, inputs, rows)
    single_emb = emb if cond.drawn is None else emb[:, :, 0]
    single_attr = attr if cond.drawn is None else attr[:, :, 0]
    scores = cosine_scores(text_emb, single_emb)
    _record(out, trial_rows, data.class_name, cond, name, scores, target)
    if cond.drawn is not None and cond.drawn.shape[2] > 1:
        _record(out, trial_rows, data.class_name, cond, name + "+multiview",
                cosine_scores(text_emb, emb.mean(axis=2)), target)
    return scores, single_attr


def score_grounding(out: Rows, trial_rows: list, data, cond: Condition, key: str, model,
                    inputs: np.ndarray, text_emb, text_attr, target_means, cfg, attr_only: bool,
                    mirrored: np.ndarray | None = None):
    """One grounding model in one condition: single image, multi-view, attributes, question;
    with ``mirrored`` inputs (``training.object.hbeonet.mirror_averaged``) the same again as
    ``+mirror``."""
    cls, name = data.class_name, key
    target = cond.trials["target_index"].to_numpy()
    scores, single_attr = score_views(out, trial_rows, data, cond, name, model, inputs, text_emb)
    if mirrored is not None:
        score_views(out, trial_rows, data, cond, name + "+mirror", model, mirrored, text_emb)
    if attr_only:
        _record(out, trial_rows, cls, cond, "attribute-only",
                baselines.attribute_agreement(text_attr, single_attr), target)
    q = clarify(scores, single_attr, target_means, cfg.eval.question_margin)
    hits = q["choice"] == target
    a = metrics.accuracy_with_ci(hits, cond.object_rows if cond.probe else None)
    out.add(cls, cond.name, name, "top1_after_question", a["value"], a["n"],
            (a["ci_low"], a["ci_high"]))
    out.add(cls, cond.name, name, "question_rate", q["asked"].mean(), len(hits))


def _record(out: Rows, trial_rows: list, cls: str, cond: Condition, model: str,
            scores: np.ndarray, target: np.ndarray, ties: str = "against",
            rng: np.random.Generator | None = None) -> None:
    """Top-1/top-2 rows and one trials row per trial; ``chosen`` agrees with the top-1 hit
    under the same tie rule (the target when it is a hit, else the best other candidate)."""
    hits = {k: metrics.topk_hits(scores, target, k, ties, rng) for k in (1, 2)}
    out.accuracy(cls, cond.name, model, hits, cond.object_rows if cond.probe else None)
    for group, sel in source_groups(cond.source):
        out.accuracy(cls, f"{cond.name}:source={group}", model, {k: h[sel] for k, h in hits.items()},
                     cond.object_rows[sel] if cond.probe else None)
    if cond.distinct.any():
        a = metrics.accuracy_with_ci(hits[1][cond.distinct],
                                     cond.object_rows[cond.distinct] if cond.probe else None)
        out.add(cls, cond.name, model, "top1_distinct_labels", a["value"], a["n"],
                (a["ci_low"], a["ci_high"]))
    others = np.asarray(scores, dtype=np.float64).copy()
    others[np.arange(len(others)), target] = -np.inf
    chosen = np.where(hits[1], target, others.argmax(axis=1))
    t = cond.trials
    trial_rows.append(pd.DataFrame({
        "class": cls, "condition": cond.name, "model": model,
        "response_id": t["response_id"].to_numpy(), "text": t["text"].to_numpy(),
        "candidates": list(t["candidates"]), "target_index": target,
        "scores": [list(map(float, s)) for s in scores], "chosen": chosen,
        "correct": chosen == target}))


def attribute_scores(out: Rows, data, condition: str, model, name: str, inputs: np.ndarray,
                     rows: np.ndarray, input_object: np.ndarray, text_attr: np.ndarray,
                     text_object: np.ndarray, sources: np.ndarray | None = None) -> None:
    """F1 per attribute of the object branch (on test inputs) and the text branch; with
    ``sources`` (per object row) the object branch again per source group, and its accuracy
    over every known (object, attribute) label ('accuracy:depth')."""
    _, p_obj = model.embed_objects(inputs[rows])
    groups = [(CONDITION_NAMES[condition], np.ones(len(input_object), bool))]
    if sources is not None:
        groups += [(f"{CONDITION_NAMES[condition]}:source={g}", sel)
                   for g, sel in source_groups(sources[input_object])]
    for cond_name, sel in groups:
        sides = [("depth", p_obj[sel], input_object[sel])]
        if cond_name == groups[0][0]:   # the language side does not depend on the objects' source
            sides.append(("language", text_attr, text_object))
        for side, p, objs in sides:
            for a, attr in enumerate(data.attributes):
                y = data.labels[objs, a]
                known = ~np.isnan(y)
                if not known.any():
                    continue
                f = metrics.attribute_f1(y[known], p[known, a] > 0.5)
                for metric in ("f1_weighted", "f1_positive"):
                    out.add(data.class_name, cond_name, name, f"{metric}:{side}", f[metric], f["n"],
                            attribute=attr)
        y = data.labels[input_object[sel]]
        known = ~np.isnan(y)
        if sources is not None and known.any():
            right = (p_obj[sel] > 0.5) == (y > 0.5)
            out.add(data.class_name, cond_name, name, "accuracy:depth", right[known].mean(),
                    known.sum())


def sentence_attribute_probabilities(data, texts: list[str], vectors) -> dict[str, np.ndarray]:
    """P(attribute | sentence) for ``texts`` from logistic regression on the training split's
    sentences and their objects' binarized labels: per feature set (frozen MiniLM when
    ``vectors`` is given, TF-IDF always), a (len(texts), A) array, 0.5 where an attribute has
    one label only. The language side of the label-fit yardstick."""
    from sklearn.feature_extraction.text import TfidfVectorizer
    from sklearn.linear_model import LogisticRegression
    train = data.sentences_in("train")
    train_texts = list(train["text"])
    y = data.labels[train["object"].to_numpy()]
    feats = {}
    if vectors is not None:  # only when a MiniLM variant ran, so the vectors are cached
        feats["minilm"] = (vectors.encode(train_texts), vectors.encode(texts))
    tfidf = TfidfVectorizer(min_df=2, ngram_range=(1, 2), sublinear_tf=True)
    feats["tfidf"] = (tfidf.fit_transform(train_texts), tfidf.transform(texts))
    out = {}
    for name, (xtr, xte) in feats.items():
        p = np.full((len(texts), len(data.attributes)), 0.5)
        for a in range(len(data.attributes)):
            known = ~np.isnan(y[:, a])
            if len(np.unique(y[known, a])) < 2:
                continue
            lr = LogisticRegression(max_iter=2000, C=1.0).fit(xtr[known], y[known, a].astype(int))
            p[:, a] = lr.predict_proba(xte)[:, 1]
        out[name] = p
    return out


def yardsticks(out: Rows, trial_rows: list, data, cond: Condition, vectors, seed: int) -> None:
    """Rank candidates by how well their true labels fit P(attribute | sentence) from logistic
    regression on frozen MiniLM embeddings, and on TF-IDF (the issue's yardstick)."""
    probabilities = sentence_attribute_probabilities(data, list(cond.trials["text"]), vectors)
    labels = data.labels[cond.object_rows]            # (T, C, A) true binarized labels
    target = cond.trials["target_index"].to_numpy()
    for name, p in probabilities.items():
        # Binary labels tie often (a third of AMT airplane trials have a distractor with the
        # target's six labels), so ties are broken at random; the ":ties-win" row counts them
        # as hits, the convention that reproduces the figures (78.2 for airplanes).
        fit = baselines.label_fit(p, labels)
        _record(out, trial_rows, data.class_name, cond, f"yardstick:{name}-lr+true-labels",
                fit, target, "random", np.random.default_rng(seed))
        _record(out, trial_rows, data.class_name, cond,
                f"yardstick:{name}-lr+true-labels:ties-win", fit, target, "for")


def human_baseline(out: Rows, trials: pd.DataFrame, cls: str) -> None:
    """People's top-1 on test-split trials, as a full-view row (they see the object turn)."""
    human = trials[(trials["class"] == cls) & (trials["split"] == "test")]
    if len(human):
        a = metrics.accuracy_with_ci(human["correct"].to_numpy(dtype=bool))
        out.add(cls, CONDITION_NAMES["full"], "human", "top1", a["value"], a["n"],
                (a["ci_low"], a["ci_high"]))


def evaluate_class(run, snap, data, vectors, log=print, result_id: str | None = None,
                   split: str = "test", scenes=None) -> tuple[list, list]:
    """Every row of one class of ``run`` (a ``training.runs.Run``) scored on ``snap``'s test
    split (any snapshot: see ``snapshot_inputs``); models are read through the run API only.
    Rows are split by the target's source where the split has several (real / proxy /
    procedural), and a snapshot with three or more real test objects of the class adds the
    real probe of each condition ('<condition>:real-probe'). ``split`` scores another split's
    objects as the test split's (the shared real cars are all in AMT's train split).
    ``scenes`` (an ``evaluation.scenes.protocol.ScenePlan``) adds the scene condition: the
    partial-view trials rendered as one frame each, segmented and ranked."""
    from training.object.hbeonet import mirror_averaged
    from training.object.preprocess import preprocess_depth
    from training.runs import mono_stage
    cfg, cls = run.config, data.class_name
    out, trial_rows = Rows(result_id or run.run_id, []), []
    beo = run.beo(cls)
    coeffs, nets = snapshot_inputs(run, cls, data, snap.version == run.snapshot_version, beo)
    sources = object_sources(snap.table("objects"), data.object_ids)
    own = data if snap.version == run.snapshot_version else None
    object_metrics(out, data, beo, coeffs, nets, cfg, log, sources, split,
                   shape_familiarity(run, cls, log, own))
    if "all" in nets:
        familiarity_metrics(out, run, data, log, sources, split)
    stages = run.stages(cls)

    test_sent = data.sentences_in(split)
    descriptions = descriptions_of(data, split)
    means = data.ratings
    hb = cfg.hbeonet.hbeonet(cfg.seed)
    conditions = [(c, build_condition(c, data, cfg, descriptions, split, sources))
                  for c in cfg.conditions]
    conditions += [(c, build_condition(c, data, cfg, descriptions, split, sources, "real-probe"))
                   for c in cfg.conditions]
    conditions = [(c, cond) for i, (c, cond) in enumerate(conditions)
                  if cond is not None or i < len(cfg.conditions)]   # a probe only where real
    attr_only_at = attribute_only_variant(cfg.joint.variants)
    for condition, cond in conditions:
        if cond is None:
            log(f"[{cls}] {condition}: too few test objects or descriptions; not scored")
            continue
        t = cond.trials
        row_of = {o: i for i, o in enumerate(data.object_ids)}
        target_rows = np.array([row_of[o] for o in t["object_id"]])
        target_means = means[target_rows]
        n = len(t)
        for k, chance in ((1, 1 / 3), (2, 2 / 3)):
            out.add(cls, cond.name, "chance", f"top{k}", chance, n, (chance, chance))
        # Test inputs for attribute F1: every test object (full) or every test image.
        if cond.drawn is None:
            attr_rows = data.objects_in(split)
            attr_objects = attr_rows
        else:
            attr_rows = np.unique(cond.drawn)
            attr_objects = data.view_object[attr_rows]
        for j, (source, suffix) in enumerate(_sources(condition, stages, cfg)):
            inputs = coeffs if source is None else nets[source]
            mirrored = None
            if cfg.eval.mirror and source is not None:
                mirrored = mirror_averaged(run.hbeonet(cls, source), data.depth, inputs,
                                           cond.drawn)
            for i, variant in enumerate(cfg.joint.variants):
                model = run.grounding(cls, condition, variant, source or "all", vectors)
                name = model_name(variant) + suffix
                text_emb, text_attr = model.embed_texts(list(t["text"]))
                score_grounding(out, trial_rows, data, cond, name, model, inputs, text_emb,
                                text_attr, target_means, cfg,
                                attr_only=(j == 0 and i == attr_only_at), mirrored=mirrored)
                _, all_attr = model.embed_texts(list(test_sent["text"]))
                if not cond.probe:
                    attribute_scores(out, data, condition, model, name, inputs, attr_rows,
                                     attr_objects, all_attr, test_sent["object"].to_numpy(),
                                     sources)
        mono_views = "frontal" if condition == "transfer" else "all"
        if run.has(cls, mono_stage(mono_views)):
            mono = run.monolithic(cls, mono_views, vectors)
            views = cond.drawn if cond.drawn is not None else conditions_views(data, cfg, cond, split)
            images = preprocess_depth(data.depth[np.unique(views)], hb.image_size, hb.margin,
                                      hb.depth_scale)
            emb, _ = mono.embed_objects(images)
            lookup = np.searchsorted(np.unique(views), views)
            cand = emb[lookup]                              # (T, C, k, d)
            cand = cand[:, :, 0] if cond.drawn is not None else cand.mean(axis=2)
            text_emb, _ = mono.embed_texts(list(t["text"]))
            _record(out, trial_rows, cls, cond, "monolithic", cosine_scores(text_emb, cand),
                    t["target_index"].to_numpy())
        if condition == "full" and not cond.probe and "human_trials" in snap.tables:
            human_baseline(out, snap.table("human_trials"), cls)
        if condition == "full":
            uses_minilm = any(v.startswith("minilm") for v in cfg.joint.variants)
            yardsticks(out, trial_rows, data, cond, vectors if uses_minilm else None,
                       cfg.eval.seed)
        log(f"[{cls}] {cond.name}: {n} trials scored")
    if scenes is not None:
        from evaluation.scenes.protocol import score_scenes
        partial = next((cond for c, cond in conditions if c == "partial" and cond is not None
                        and not cond.probe), None)
        if partial is None:
            log(f"[{cls}] scene: needs the partial-view condition's trials; not scored")
        else:
            score_scenes(out, trial_rows, run, snap, data, partial, scenes, log)
    return out.rows, trial_rows


def _sources(condition: str, stages: dict, cfg) -> list[tuple[str | None, str]]:
    """(HBEONet, model-name suffix) of each grounding model trained for a condition.

    View-transfer has one per ``joint.transfer_hbeonet`` entry whose stages the run holds (a
    run from before the switch holds the frontal one only): the all-view HBEONet's models keep
    the plain name, the frontal one's are '+frontal-hbeonet'."""
    from training.config import TRANSFER_NETS
    from training.runs import joint_stage
    if condition == "full":
        return [(None, "")]
    if condition == "partial":
        return [("all", "")]
    first = cfg.joint.variants[0]
    return [(net, "" if net == "all" else "+frontal-hbeonet") for net in TRANSFER_NETS
            if joint_stage(condition, first, net) in stages]


def conditions_views(data, cfg, cond: Condition, split: str = "test") -> np.ndarray:
    """Full-view for a depth-only model: every test image of each candidate, averaged."""
    test = data.objects_in(split)
    views = test_views(data.view_object, data.view_label, test, data.object_ids,
                       cfg.eval.views_per_object, cfg.eval.seed)
    k = max(len(v) for v in views.values())
    rows = np.empty(cond.object_rows.shape + (k,), dtype=np.int64)
    for idx in np.ndindex(cond.object_rows.shape):
        own = views[int(cond.object_rows[idx])]
        rows[idx] = np.resize(own, k)   # pad by repeating: the mean is over its own images
    return rows


def evaluation_id(run, snap, split: str = "test") -> str:
    """The id a run's results are published under: the run's own on its own snapshot's test
    split, else '<snapshot>@<run id>' ('<snapshot>:<split>@<run id>' for another split; never a
    prefix of the run id, so ``--run <id>`` stays unique), so scoring a run elsewhere never
    replaces its own results."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    where = snap.version if split == "test" else f"{snap.version}:{split}"
    return run.run_id if where == run.snapshot_version else f"{where}@{run.run_id}"


def kept_scene_layouts(store, run_id: str, table: str, frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` (this evaluation's rows of a result table) with the run's published rows of
    every scene condition it did not score appended: a run's tables are replaced whole, and an
    evaluation without ``--scenes``, or of another layout, dropped the scene rows it did not
    recompute (a layout costs minutes a seed; nothing stored may be lost). The run and its
    snapshot are immutable, and each scene condition is scored whole with its own paired
    per-image figure, so kept rows stay consistent."""
    from evaluation.scenes.protocol import is_scene
    before = results.read(store, table, run_id)
    if before.empty or "condition" not in before.columns:
        return frame
    scored = set(frame["condition"]) if "condition" in frame.columns else set()
    keep = before[before["condition"].map(lambda c: is_scene(str(c)) and c not in scored)]
    return frame if keep.empty else pd.concat([frame, keep], ignore_index=True)


def evaluate_run(store, run, snap=None, log=print, split: str = "test", scenes=None) -> dict:
    """Evaluate every class of a training run (a ``training.runs.Run``) on its snapshot (or
    ``snap``: any snapshot, nothing retrained, published as ``evaluation_id``), publish the
    result tables all together and print them; ``scenes`` (a ``ScenePlan``) adds the scene
    condition (``evaluation.scenes.protocol``; off by default: ~0.7 s a trial)."""
    from dataset.core.progress import deferred_interrupt
    from evaluation import report
    from training.data import hold_out, load_class
    t0 = time.perf_counter()
    snap = snap or run.snapshot()
    manifest, run_id = run.manifest, evaluation_id(run, snap, split)
    vectors = run.sentence_vectors()
    rows, trials = [], []
    for cls in run.classes:
        # the run's held-out objects are in HOLDOUT on any snapshot (same ids, same objects):
        # never scored as train or dev, and scored as the test split's with split=HOLDOUT
        data = hold_out(load_class(snap, cls), run.config.holdout)
        r, tr = evaluate_class(run, snap, data, vectors, log, run_id, split, scenes)
        rows += r
        trials += tr
    metrics_frame = pd.DataFrame(rows, columns=results.METRIC_COLUMNS)
    trials_frame = pd.concat(trials, ignore_index=True) if trials else pd.DataFrame()
    trials_frame.insert(0, "run_id", run_id)
    wall = manifest.get("train_wall_seconds", 0.0) + (time.perf_counter() - t0)
    runs = pd.DataFrame([{"run_id": run_id, "snapshot": snap.version,
                          "config": json.dumps(manifest["config"], default=str),
                          "code_version": manifest["code_version"],
                          "started": pd.Timestamp(manifest["started"]),
                          "wall_seconds": round(wall, 1),
                          "stages": json.dumps({c: {n: {"seconds": s["seconds"], "reused": s["reused"]}
                                                    for n, s in st.items()}
                                                for c, st in manifest["classes"].items()})}])
    # all three tables or none: Ctrl-C waits for the last rename; the run's other scene
    # layouts are read and kept under the run's lock, so a concurrent evaluation's survive
    with results.publishing(store, run_id), deferred_interrupt():
        metrics_frame, trials_frame = (kept_scene_layouts(store, run_id, t, f) for t, f in
                                       (("metrics", metrics_frame), ("trials", trials_frame)))
        results.write_all(store, run_id, {"metrics": metrics_frame, "trials": trials_frame,
                                          "runs": runs})
    log(f"evaluation: {time.perf_counter() - t0:.1f}s")
    print(report.text_report(metrics_frame, runs.iloc[0]))
    print(f"\nrun {run_id}: results in SQL as results.runs / results.metrics / results.trials "
          f"(e.g. python -m dataset sql \"SELECT * FROM results.metrics WHERE run_id = "
          f"'{run_id}' AND metric = 'top1'\")")
    return {"metrics": metrics_frame, "trials": trials_frame, "runs": runs}
