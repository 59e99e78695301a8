"""The paper's retrieval protocol: one description, its object and two distractors of its class.

Every trial is drawn from a generator seeded by (seed, response id), so a trial does not depend
on which other descriptions exist or on row order: adding a sentence to a snapshot leaves every
other trial as it was, and the app's human-baseline trials and the models' trials on the same
description are the same three objects. Distractors are distinct objects of the target's class
other than the target; candidates are shuffled so the target's position carries no signal.

The real probe (``real_probe_trials``) asks the same question of a few real objects: every
description of a real object against every pair of other real objects of its class (capped),
so each real object is a target and a distractor many times. Its trials are not independent,
and its intervals come from a bootstrap over objects (``metrics.cluster_bootstrap``).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from dataset.core.fingerprint import keyed_rng

N_CANDIDATES = 3
REAL, PROXY, PROCEDURAL = "real", "proxy", "procedural"
# The objects table's ``source`` (docs/schema.md) as the three kinds the tables are split by:
# shapes made by people or sensors, proxies built from the ratings, and procedural shapes.
SOURCE_GROUPS = {"shapenet": REAL, "files": REAL, "amt": REAL, "proxy": PROXY,
                 "procedural": PROCEDURAL}


def object_sources(objects: pd.DataFrame, object_ids) -> np.ndarray:
    """The source group (``SOURCE_GROUPS``; an unknown source keeps its own name) of each id
    in ``object_ids``, from an objects table with object_id and source columns."""
    source = dict(zip(objects["object_id"], objects["source"]))
    return np.array([SOURCE_GROUPS.get(str(source.get(o)), str(source.get(o)))
                     for o in object_ids], dtype=object)


def source_groups(sources: np.ndarray | None):
    """(group, boolean selection) per source group of ``sources``, sorted; nothing when there
    is one group only (the split would repeat the whole table)."""
    if sources is None:
        return []
    groups = sorted(set(sources))
    return [] if len(groups) < 2 else [(g, sources == g) for g in groups]


def _check_columns(descriptions: pd.DataFrame, pool: pd.DataFrame) -> None:
    for name, frame, cols in (("descriptions", descriptions, {"response_id", "object_id", "class"}),
                              ("pool", pool, {"object_id", "class"})):
        missing = cols - set(frame.columns)
        if missing:
            raise ValueError(f"{name} lacks columns {sorted(missing)}")


def sample_trials(descriptions: pd.DataFrame, pool: pd.DataFrame, seed: int = 0,
                  n_candidates: int = N_CANDIDATES) -> pd.DataFrame:
    """One trial per description.

    ``descriptions`` has columns response_id, object_id, class (and any others, kept);
    ``pool`` has object_id, class: the objects a distractor may be drawn from (the test split).
    Returns the description columns plus ``candidates`` (a list of ``n_candidates`` distinct
    object ids of the description's class, the target among them) and ``target_index``.
    Descriptions whose class has fewer than ``n_candidates`` objects in the pool, or whose
    object is not in the pool, raise ValueError: a trial with fewer candidates is not the task.
    """
    _check_columns(descriptions, pool)
    by_class = {c: np.array(sorted(set(g["object_id"]))) for c, g in pool.groupby("class")}
    out_candidates, out_index = [], []
    for rid, oid, cls in descriptions[["response_id", "object_id", "class"]].itertuples(
            index=False, name=None):
        objects = by_class.get(cls, np.array([], dtype=object))
        others = objects[objects != oid]
        if len(others) == len(objects):
            raise ValueError(f"description {rid}: its object {oid} is not in the {cls} pool")
        if len(others) < n_candidates - 1:
            raise ValueError(f"class {cls} has {len(objects)} objects in the pool; a trial needs "
                             f"{n_candidates}")
        rng = keyed_rng(seed, str(rid))
        chosen = list(rng.choice(others, size=n_candidates - 1, replace=False)) + [oid]
        order = rng.permutation(n_candidates)
        candidates = [str(chosen[i]) for i in order]
        out_candidates.append(candidates)
        out_index.append(int(np.flatnonzero(order == n_candidates - 1)[0]))
    out = descriptions.reset_index(drop=True).copy()
    out["candidates"] = out_candidates
    out["target_index"] = np.array(out_index, dtype=np.int64)
    return out


def real_probe_trials(descriptions: pd.DataFrame, pool: pd.DataFrame, seed: int = 0,
                      max_pairs: int = 100, n_candidates: int = N_CANDIDATES) -> pd.DataFrame:
    """Every description against every set of ``n_candidates - 1`` other pool objects of its
    class: all of them when there are at most ``max_pairs``, else ``max_pairs`` drawn without
    replacement by a generator seeded by (seed, response id). ``pool`` holds only the probe's
    objects (the real ones); descriptions of objects outside it are dropped, as are classes with
    fewer than ``n_candidates`` pool objects. Columns as ``sample_trials``'s; candidates are
    shuffled per trial by (seed, response id, distractors)."""
    from itertools import combinations
    _check_columns(descriptions, pool)
    if max_pairs < 1:
        raise ValueError(f"max_pairs must be >= 1, got {max_pairs}")
    by_class = {c: sorted(set(g["object_id"])) for c, g in pool.groupby("class")}
    rows, out_candidates, out_index = [], [], []
    desc = descriptions.reset_index(drop=True)
    for i, (rid, oid, cls) in enumerate(desc[["response_id", "object_id", "class"]].itertuples(
            index=False, name=None)):
        objects = by_class.get(cls, [])
        if oid not in objects or len(objects) < n_candidates:
            continue
        others = [o for o in objects if o != oid]
        sets = list(combinations(others, n_candidates - 1))
        if len(sets) > max_pairs:
            pick = keyed_rng(seed, f"probe|{rid}").choice(len(sets), size=max_pairs, replace=False)
            sets = [sets[j] for j in sorted(pick)]
        for distractors in sets:
            order = keyed_rng(seed, f"probe|{rid}|{'|'.join(distractors)}").permutation(n_candidates)
            chosen = list(distractors) + [oid]
            rows.append(i)
            out_candidates.append([str(chosen[j]) for j in order])
            out_index.append(int(np.flatnonzero(order == n_candidates - 1)[0]))
    out = desc.iloc[rows].reset_index(drop=True).copy()
    out["candidates"] = out_candidates
    out["target_index"] = np.array(out_index, dtype=np.int64)
    return out
