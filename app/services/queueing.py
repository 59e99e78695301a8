"""The app's annotation queue: which policy picks a worker's next object, gold items mixed in at
a set rate, and the model scores the ``active`` policy reads.

The one owner of the queue's configuration (``queue_settings``): ``$GBEO_QUEUE_POLICY`` (one of
``annotation.queue.POLICIES``; default ``least-annotated``, the app's order before policies
existed) and ``$GBEO_GOLD_RATE`` (the share of a worker's objects that are gold, 0..1 in ASCII
decimals, default 0.1). A bad value is refused with an error naming the variable, never
silently replaced.

Which of a worker's objects are gold, and which gold object comes, is drawn from the server
secret STORE/secrets/gold.key (``gold_key``; made on first use, outside every console's reach):
the rate is documented, so a schedule computed from public constants let anyone predict a
worker's gold positions from the code alone.

The choosing itself is ``annotation.queue.choose`` and ``annotation.gold.gold_due`` (pure);
this module only gathers their inputs: the candidates (``annotation.NEXT_OBJECT_SQL``'s rules),
and for ``active`` the latest trained run's uncertainty about each object: the mean binary
entropy of its full-view grounding model's object-side attribute probabilities, with the BEO
coefficients as the features of the diversity term. Those are computed once per run id and
kept (a new run gets a new key); torch and the models load only when ``active`` is chosen.
Objects the run has not seen have no score (NaN: after the scored ones). Without a run,
``active`` orders as ``least-annotated`` and says so once in the log.
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import math
import os
import re
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from annotation.gold import gold_due
from annotation.queue import POLICIES, attribute_entropy, choose
from dataset.core.errors import GroundingError

POLICY_ENV = "GBEO_QUEUE_POLICY"
GOLD_RATE_ENV = "GBEO_GOLD_RATE"
REDUNDANCY_ENV = "GBEO_QUEUE_REDUNDANCY"
DEFAULT_POLICY = "least-annotated"
DEFAULT_GOLD_RATE = 0.1
GOLD_KEY_FILE = "gold.key"  # STORE/secrets/: the gold schedule and the order among gold objects
_RATE = re.compile(r"[0-9]+(?:\.[0-9]*)?|\.[0-9]+", re.ASCII)  # 0.1, 1, .25: ASCII digits only
FULL_VIEW = "full"          # the grounding model whose object side scores an object's voxels

log = logging.getLogger("app.queue")


class QueueConfigError(ValueError):
    """A queue setting that cannot be used; the message names the variable and what it takes."""


@dataclass(frozen=True)
class QueueSettings:
    policy: str = DEFAULT_POLICY
    gold_rate: float = DEFAULT_GOLD_RATE
    redundancy: bool = False    # adaptive redundancy: settled objects count as fully annotated


def queue_settings(environ: Mapping[str, str] | None = None) -> QueueSettings:
    """The queue's settings from the environment (``environ``: for tests), validated."""
    env = os.environ if environ is None else environ
    raw_policy = env.get(POLICY_ENV)
    policy = DEFAULT_POLICY if raw_policy is None or not raw_policy.strip() else raw_policy.strip()
    if policy not in POLICIES:
        raise QueueConfigError(f"{POLICY_ENV}={raw_policy!r}: the annotation queue's policy must "
                               f"be one of {', '.join(POLICIES)} (unset: {DEFAULT_POLICY})")
    raw_rate = env.get(GOLD_RATE_ENV)
    if raw_rate is None or not raw_rate.strip():
        rate = DEFAULT_GOLD_RATE
    else:  # float() would take '０.１', '٠.١', '0_1' and ' 0.1\u3000': only ASCII decimals here
        text = raw_rate.strip(" \t")
        rate = float(text) if _RATE.fullmatch(text) else math.nan
        if not math.isfinite(rate) or not 0.0 <= rate <= 1.0:
            raise QueueConfigError(f"{GOLD_RATE_ENV}={raw_rate!r}: the share of gold objects must "
                                   f"be a number within 0..1 in ASCII digits, e.g. 0.1 (unset: "
                                   f"{DEFAULT_GOLD_RATE})")
    raw_red = (env.get(REDUNDANCY_ENV) or "").strip().lower()
    if raw_red not in ("", "on", "off"):
        raise QueueConfigError(f"{REDUNDANCY_ENV}={env.get(REDUNDANCY_ENV)!r}: adaptive redundancy "
                               f"is 'on' or 'off' (unset: off)")
    return QueueSettings(policy, rate, raw_red == "on")


SETTLED_SQL = """
SELECT r.object_id, o.class, r.response_id, min(r.submitted_at) AS at, r.attribute, r.value
FROM ratings r JOIN objects o USING (object_id)
WHERE r.object_id IN (SELECT unnest($ids)) AND r.annotator_id NOT IN (SELECT annotator_id FROM bans)
GROUP BY ALL
"""


def settled_objects(con, object_ids: list[str]) -> set[str]:
    """The objects among ``object_ids`` whose binarized labels are settled by their ratings so
    far (``annotation.redundancy``, the default ``StoppingRule``; banned workers left out), in
    the order the responses came."""
    from annotation.redundancy import StoppingRule, is_settled, ratings_cube
    from dataset.core.schema import get_class
    if not object_ids:
        return set()
    r = con.execute(SETTLED_SQL, {"ids": list(object_ids)}).df()
    out: set[str] = set()
    for cls, g in r.groupby("class"):
        attrs = list(get_class(cls).attribute_names)
        g = g[g["attribute"].isin(attrs)]
        resp = g[["object_id", "response_id", "at"]].drop_duplicates(["object_id", "response_id"])
        resp = resp.sort_values(["object_id", "at", "response_id"])
        resp["order"] = resp.groupby("object_id").cumcount()
        g = g.merge(resp[["object_id", "response_id", "order"]], on=["object_id", "response_id"])
        ids = sorted(g["object_id"].unique())
        row = {o: i for i, o in enumerate(ids)}
        cube = ratings_cube(g["object_id"].map(row).to_numpy(), g["order"].to_numpy(),
                            g["attribute"].map(attrs.index).to_numpy(),
                            g["value"].to_numpy(float), len(ids), len(attrs))
        out |= {o for o, s in zip(ids, is_settled(cube, StoppingRule())) if s}
    return out


# --------------------------------------------------------------------- the active policy's scores

@dataclass
class ModelScores:
    """One run's view of the objects it trained on: uncertainty and BEO features by object."""
    run_id: str
    uncertainty: dict[str, float] = field(default_factory=dict)
    features: dict[str, np.ndarray] = field(default_factory=dict)


_SCORES: dict[tuple[str, str], ModelScores] = {}
_LOCK = threading.Lock()
_TOLD: set[tuple[str, str]] = set()


def _say_once(key: tuple[str, str], message: str) -> None:
    if key not in _TOLD:
        _TOLD.add(key)
        log.warning(message)


def _compute_scores(run) -> ModelScores:
    from training.data import class_object_ids
    out = ModelScores(run.run_id)
    snap = None
    for cls in run.classes:
        try:
            coeffs = np.asarray(run.coefficients(cls), dtype=np.float64)
            if snap is None:
                snap = run.snapshot()
            ids = class_object_ids(snap, cls)
            if len(ids) != len(coeffs):
                raise ValueError(f"{len(coeffs)} coefficient rows for {len(ids)} objects of "
                                 f"snapshot {snap.version}")
            model = run.grounding(cls, condition=FULL_VIEW,
                                  vectors=run.sentence_vectors(cache=False, progress=False))
            _, probs = model.embed_objects(coeffs.astype(np.float32))
        except (OSError, KeyError, ValueError, RuntimeError, GroundingError) as exc:
            _say_once((run.run_id, cls), f"annotation queue: run {run.run_id[:12]} gives no "
                                         f"{cls} scores ({exc}); those objects are ordered as "
                                         f"least-annotated")
            continue
        entropy = attribute_entropy(probs)
        for oid, h, x in zip(ids, entropy, coeffs):
            out.uncertainty[oid] = float(h)
            out.features[oid] = x
    return out


def model_scores(store) -> ModelScores | None:
    """The latest trained run's scores (cached per run id), or None without a run."""
    from training.runs import open_run
    root = str(Path(store.root).resolve())
    try:
        run = open_run(store, "latest")
    except FileNotFoundError as exc:
        _say_once((root, ""), f"annotation queue: policy active has no trained run to ask "
                              f"({exc}); ordering as least-annotated until there is one")
        return None
    key = (root, run.run_id)
    with _LOCK:
        if key not in _SCORES:
            _SCORES[key] = _compute_scores(run)
        return _SCORES[key]


# ------------------------------------------------------------------------------ choosing

def _active_pick(c: pd.DataFrame, allowed: np.ndarray, scores: ModelScores, target: int,
                 who: str) -> int:
    """The active policy over candidates of several classes: per class (BEO spaces differ by
    class) ``choose('active')`` with that class's features, then among the classes' picks the
    one the model is least sure of (scored picks under ``target`` first, by entropy; the rest
    in least-annotated order)."""
    ids = c["object_id"].tolist()
    u = np.array([scores.uncertainty.get(o, np.nan) for o in ids])
    n = c["n"].to_numpy(dtype=np.int64)
    picks = []
    for cls in sorted(set(c.loc[allowed, "class"])):
        rows = np.flatnonzero(c["class"].to_numpy() == cls)
        have = [scores.features.get(ids[i]) for i in rows]
        width = max((len(x) for x in have if x is not None), default=0)
        feats = np.array([x if x is not None and len(x) == width else np.zeros(width)
                          for x in have]) if width else None
        known = np.array([x is not None and len(x) == width for x in have])
        got = choose("active", [ids[i] for i in rows], 1, counts=n[rows], target=target,
                     uncertainty=np.where(known, u[rows], np.nan), features=feats,
                     annotated=known & (n[rows] >= target), exclude=~allowed[rows],
                     seed=0, worker=who)
        if len(got):
            picks.append(int(rows[got[0]]))
    if len(picks) == 1:
        return picks[0]
    scored = [i for i in picks if np.isfinite(u[i]) and n[i] < target]
    if scored:
        return max(scored, key=lambda i: (u[i], -i))
    order = choose("least-annotated", [ids[i] for i in picks], 1, counts=n[picks],
                   target=target, seed=0, worker=who)
    return picks[int(order[0])]


def gold_key(store) -> bytes:
    """The gold schedule's secret: STORE/secrets/gold.key (32 random bytes, made once).

    Kept apart from session.key, so signing everyone out (deleting that key) does not reshuffle
    the gold schedule. A broken file raises ``credentials.SecretsError`` naming it and the fix.
    """
    from dataset.core.credentials import secret_key
    return secret_key(store.root, GOLD_KEY_FILE)


def _gold_order_seed(key: bytes) -> str:
    """The seed of the order among gold objects: secret too, or the next gold object would be
    computable (``choose('random')`` hashes seed, worker and object id)."""
    return hmac.new(key, b"gold-order", hashlib.sha256).hexdigest()


def pick(store, candidates: pd.DataFrame, who: str, target: int, served: int, gold_served: int,
         settings: QueueSettings) -> int | None:
    """The row of ``candidates`` (object_id, class, n responses, mine, gold) to serve ``who``
    next, or None when every candidate is theirs already.

    A gold object comes when ``gold_due`` (keyed by ``gold_key``) says the schedule has one
    due (``served`` objects so far, ``gold_served`` of them gold; a worker behind it, as when
    gold is first marked or refilled, gets one per stretch of 1/rate, never a run), else the
    policy chooses among the other objects; when one kind runs out the other is served. Never
    one of ``mine``. The key is read whenever a gold object is open, whatever comes next."""
    if candidates.empty:
        return None
    ids = candidates["object_id"].tolist()
    mine = candidates["mine"].to_numpy(dtype=bool)
    gold = candidates["gold"].to_numpy(dtype=bool)
    n = candidates["n"].to_numpy(dtype=np.int64)
    gold_open, plain_open = ~mine & gold, ~mine & ~gold
    if not (gold_open.any() or plain_open.any()):
        return None
    if gold_open.any():
        key = gold_key(store)
        if not plain_open.any() or gold_due(who, served, gold_served, settings.gold_rate, key=key):
            return int(choose("random", ids, 1, exclude=~gold_open, seed=_gold_order_seed(key),
                              worker=who)[0])
    policy = settings.policy
    if policy == "active":
        scores = model_scores(store)
        if scores is not None:
            return _active_pick(candidates, plain_open, scores, target, who)
        policy = "least-annotated"
    return int(choose(policy, ids, 1, counts=n, target=target, exclude=~plain_open, seed=0,
                      worker=who)[0])
