"""Human baseline: the protocol's retrieval trials shown to people, answers stored once."""
from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np
import pandas as pd

from app.services.common import TOKEN_RE, load_snapshot, new_token
from app.services.results import results_table
from dataset.core.accounts import Principal
from dataset.core.schema import get_class
from dataset.core.store import Store

BASELINE_SPLITS = ("test", "dev", "train", "all")


@dataclass
class Trial:
    """One retrieval trial shown to one participant; the target stays on the server."""
    token: str
    snapshot: str
    split: str
    seed: int
    class_name: str
    response_id: str
    text: str
    candidates: list[str]
    target_index: int
    shown_at: float
    number: int = 1  # this trial's place among the participant's trials ("trial 3 of 20")
    total: int = 1   # the participant's trials in this snapshot, class and split


@dataclass
class TrialResult:
    stored: bool
    duplicate: bool = False
    correct: bool | None = None
    error: str | None = None


def baseline_trials(store: Store, version: str, class_name: str, split: str = "test",
                    seed: int = 0) -> pd.DataFrame:
    """The protocol's trials for one class of a snapshot: the models' trials on the same split.

    Descriptions and distractors come from `split` (the paper's is `test`; `all` pools every
    split, for stores too small to have three test objects of a class).
    """
    from evaluation.protocol import sample_trials
    if split not in BASELINE_SPLITS:
        raise ValueError(f"split must be one of {BASELINE_SPLITS}, got {split!r}")
    get_class(class_name)
    snap = load_snapshot(store, version)
    objects = snap.table("objects")[["object_id", "class"]]
    objects = objects[objects["class"] == class_name]
    if split != "all":
        splits = snap.table("splits")
        objects = objects[objects["object_id"].isin(splits.loc[splits["split"] == split,
                                                                "object_id"])]
    desc = snap.table("sentences").merge(objects, on="object_id")
    if objects["object_id"].nunique() < 3:
        raise ValueError(f"snapshot {version} has {objects['object_id'].nunique()} {class_name} "
                         f"objects in split {split!r}; a trial needs 3")
    return sample_trials(desc[["response_id", "object_id", "class", "annotator_id", "text"]],
                         objects, seed=seed)


def next_trial(store: Store, principal: Principal | None, version: str, class_name: str,
               split: str = "test", seed: int = 0) -> Trial | None:
    """A description this participant neither wrote nor answered yet, or None when done."""
    if principal is None:
        raise PermissionError("sign in first")
    trials = baseline_trials(store, version, class_name, split, seed)
    who = principal.annotator_id
    answered = set(store.df("SELECT response_id FROM human_trials WHERE participant_id = ? AND "
                            "snapshot = ?", [who, version])["response_id"])
    theirs = trials[trials["annotator_id"] != who]
    todo = theirs[~theirs["response_id"].isin(answered)]
    if todo.empty:
        return None
    import hashlib
    order = todo["response_id"].map(lambda r: hashlib.sha256(f"{who}\x1f{r}".encode()).hexdigest())
    t = todo.loc[order.sort_values().index[0]]
    return Trial(new_token("trial"), version, split, seed, class_name, t["response_id"],
                 t["text"], list(t["candidates"]), int(t["target_index"]), time.time(),
                 number=len(theirs) - len(todo) + 1, total=len(theirs))


def candidate_turntables(store: Store, trial: Trial) -> list[np.ndarray | None]:
    """The three candidates' turntables, read from the snapshot's verified render blobs."""
    from dataset.core.codec import load_npz
    snap = load_snapshot(store, trial.snapshot)
    r = snap.table("renders")
    r = r[r["kind"] == "shaded"].set_index("object_id")["blob"]
    return [load_npz(snap.blob(r[o]))["images"] if o in r.index else None
            for o in trial.candidates]


def submit_trial(store: Store, principal: Principal | None, trial: Trial | None,
                 chosen_index: int | None, now: float | None = None) -> TrialResult:
    """Store one answer; the trial's token makes a double submit store one row."""
    if principal is None:
        return TrialResult(False, error="sign in first")
    if trial is None or not TOKEN_RE.match(str(trial.token)) or not trial.token.startswith("trial-"):
        return TrialResult(False, error="this trial is no longer valid; reload the page")
    if chosen_index is None or not isinstance(chosen_index, (int, np.integer)) \
            or not 0 <= int(chosen_index) < len(trial.candidates):
        return TrialResult(False, error=f"pick one of the {len(trial.candidates)} objects")
    chosen = int(chosen_index)
    now = time.time() if now is None else now
    shown = datetime.fromtimestamp(trial.shown_at, timezone.utc).replace(tzinfo=None)
    answered = datetime.fromtimestamp(now, timezone.utc).replace(tzinfo=None)
    correct = chosen == trial.target_index
    who = principal.annotator_id
    with store.write() as con:
        if con.execute("SELECT 1 FROM human_trials WHERE trial_id = ?", [trial.token]).fetchall():
            return TrialResult(False, duplicate=True)
        if con.execute("SELECT 1 FROM human_trials WHERE participant_id = ? AND snapshot = ? AND "
                       "response_id = ?", [who, trial.snapshot, trial.response_id]).fetchall():
            return TrialResult(False, error="you have already answered this description")
        con.execute("INSERT INTO human_trials VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    [trial.token, who, trial.snapshot, trial.split, trial.seed, trial.class_name,
                     trial.response_id, list(trial.candidates), trial.target_index,
                     trial.candidates[trial.target_index], chosen, trial.candidates[chosen],
                     correct, shown, answered])
    return TrialResult(True, correct=correct)


def _metrics(store: Store, keep=None) -> pd.DataFrame | None:
    metrics = results_table(store, "metrics")
    if metrics is None or metrics.empty or keep is None:
        return metrics
    return metrics[metrics["model"].map(keep)]


def _human(store: Store, version: str | None, split: str | None) -> pd.DataFrame:
    from evaluation.human import accuracy_by_class
    where, params = [], []
    if version:
        where.append("snapshot = ?")
        params.append(version)
    if split:
        where.append("split = ?")
        params.append(split)
    return accuracy_by_class(store.df("SELECT class, correct FROM human_trials "
                                      + ("WHERE " + " AND ".join(where) if where else ""), params))


def baseline_table(store: Store, version: str | None = None, split: str | None = None) -> pd.DataFrame:
    """Human accuracy ± s.e. per class beside the best *real* model's top-1 (Table II's layout).

    Yardsticks are left out: comparing people with a ranking that reads the true ratings (and
    counts ties as wins) would make every person look worse than "the model".
    """
    from evaluation.human import side_by_side   # keeps real models only (is_model)
    return side_by_side(_human(store, version, split), _metrics(store),
                        results_table(store, "runs"))


def yardstick_table(store: Store) -> pd.DataFrame:
    """The best label-fit yardstick's top-1 per class and condition (latest run), shown apart
    from the models: it ranks candidates by their true human ratings, so it is a ceiling for
    the language side, not a model people are compared with."""
    from evaluation.human import model_top1
    yard = _metrics(store, lambda m: str(m).startswith("yardstick:"))
    best = model_top1(yard, results_table(store, "runs"))
    return best.rename(columns={"model": "yardstick"})
