"""Retrieval among three candidates: which depth images each trial shows, scores, one question.

The paper's protocol (section V): each test description is shown with its object and two other
objects of its class; in partial-view and view-transfer every candidate appears as one of its
depth images, drawn per trial from a fixed set of test images per object. The multi-view switch
averages a candidate's embedding over several of those images instead.

Beyond the paper, a clarifying question: when the top two candidates score within a margin,
ask about the attribute whose predictions separate them most (worded from the schema), answer it
from the target's mean human rating, and keep the candidate whose prediction agrees.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from dataset.core.fingerprint import keyed_rng


def test_views(view_object: np.ndarray, view_label: np.ndarray, objects: np.ndarray,
               object_ids: list[str], per_object: int, seed: int,
               labels: tuple[str, ...] | None = None) -> dict[int, np.ndarray]:
    """The fixed test images of each object: ``per_object`` of its views (of ``labels``),
    chosen by a generator seeded per object; objects without such a view are left out."""
    out = {}
    for o in objects:
        own = np.flatnonzero(view_object == o)
        if labels is not None:
            own = own[np.isin(view_label[own], labels)]
        if len(own):
            rng = keyed_rng(seed, f"views\x1f{object_ids[o]}")
            out[int(o)] = np.sort(rng.choice(own, size=min(per_object, len(own)), replace=False))
    return out


def draw_views(trials: pd.DataFrame, row_of: dict[str, int], views: dict[int, np.ndarray],
               k: int, seed: int) -> np.ndarray:
    """(trials, candidates, k) view rows: per trial and candidate, k of its test images drawn
    without replacement while it has enough (the first is the trial's single image)."""
    out = np.empty((len(trials), len(trials["candidates"].iloc[0]) if len(trials) else 0, k),
                   dtype=np.int64)
    for t, (rid, cands) in enumerate(trials[["response_id", "candidates"]].itertuples(
            index=False, name=None)):
        rng = keyed_rng(seed, f"draw\x1f{rid}")
        for c, oid in enumerate(cands):
            own = views[row_of[oid]]
            out[t, c] = rng.choice(own, size=k, replace=len(own) < k)
    return out


def cosine_scores(text_emb: np.ndarray, cand_emb: np.ndarray) -> np.ndarray:
    """(T, C) cosine similarity of each trial's sentence with each candidate."""
    t = text_emb / (np.linalg.norm(text_emb, axis=-1, keepdims=True) + 1e-12)
    c = cand_emb / (np.linalg.norm(cand_emb, axis=-1, keepdims=True) + 1e-12)
    return np.einsum("td,tcd->tc", t, c)


def model_scores(model, texts: list[str], inputs: np.ndarray) -> np.ndarray:
    """(T, C) scores of a grounding model: trial t's sentence against its candidates, whose
    object inputs (BEO vectors, true or HBEONet's) are ``inputs[t]``, (T, C, k)."""
    text_emb, _ = model.embed_texts(texts)
    emb, _ = model.embed_objects(inputs.reshape(-1, inputs.shape[-1]))
    return cosine_scores(text_emb, emb.reshape(*inputs.shape[:2], -1))


def question_wording(question: str, labels: tuple[str, ...], p_first: float,
                     p_second: float) -> str:
    """'No Arms vs. Has Arms: the one that looks "Has Arms", or the one that looks "No Arms"?'"""
    def side(p):
        return labels[-1] if p > 0.5 else labels[0]
    a, b = side(p_first), side(p_second)
    if a == b:
        a, b = labels[-1], labels[0]
    return f'{question}: the one that looks "{a}", or the one that looks "{b}"?'


def best_question(p_top2: np.ndarray) -> int:
    """The attribute whose predictions differ most between two candidates ((2, A) array),
    preferring attributes on which they fall on opposite sides of 0.5."""
    diff = np.abs(p_top2[0] - p_top2[1])
    opposite = (p_top2[0] > 0.5) != (p_top2[1] > 0.5)
    return int(np.argmax(diff + opposite.astype(float)))


def clarify(scores: np.ndarray, cand_attr: np.ndarray, target_means: np.ndarray,
            margin: float) -> dict[str, np.ndarray]:
    """Simulate one clarifying question per trial whose top two scores are within ``margin``.

    ``cand_attr`` (T, C, A) attribute probabilities predicted for each candidate;
    ``target_means`` (T, A) the target object's mean human ratings (1-5): the answer is the
    last label when the mean is above 3, the first below 3, and no answer at exactly 3.
    Returns the choice after the question, whether it was asked, and the attribute asked.
    """
    order = np.argsort(-scores, axis=1, kind="stable")
    first, second = order[:, 0], order[:, 1]
    rows = np.arange(len(scores))
    asked = scores[rows, first] - scores[rows, second] <= margin
    choice = first.copy()
    attribute = np.full(len(scores), -1)
    for t in np.flatnonzero(asked):
        pair = cand_attr[t, [first[t], second[t]]]
        a = best_question(pair)
        attribute[t] = a
        mean = target_means[t, a]
        if np.isnan(mean) or mean == 3:
            continue
        answer = 1.0 if mean > 3 else 0.0
        fit = -np.abs(pair[:, a] - answer)
        choice[t] = second[t] if fit[1] > fit[0] else first[t]
    return {"choice": choice, "asked": asked, "attribute": attribute}
