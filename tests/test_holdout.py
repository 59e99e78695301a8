"""A run's ``holdout``: objects of the snapshot that no stage trains or early-stops on, so a study
can score them as unseen (issue 27: the shared real cars are all in AMT's train split, and a
real-probe figure on them was in-sample for the proxies)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from dataset import snapshot
from dataset.core.store import Store
from training import config as C
from training import run
from training.data import HOLDOUT, ClassData, hold_out, load_class, unknown_holdout
from training.runs import open_run

TINY = {"snapshot": "demo-v1", "classes": ["couch"], "conditions": ["full"],
        "beo": {"n_components": 4},
        "joint": {"max_epochs": 2, "patience": 1, "variants": ["wordmean:cosine"]},
        "monolithic": {"enabled": False}}


def small(split: list[str]) -> ClassData:
    n = len(split)
    return ClassData("couch", [f"o{i}" for i in range(n)], np.array(split), np.zeros((n, 2, 2, 2), bool),
                     np.arange(n), np.array(["front"] * n), np.zeros((n, 2)),
                     np.zeros((n, 4, 4), np.float16), [], np.zeros((n, 6), np.float32), None,
                     np.zeros((n, 6), np.float32))


def test_hold_out_moves_train_and_dev_objects_only():
    data = small(["train", "dev", "test", "train"])
    out = hold_out(data, ["o0", "o1", "o2", "elsewhere"])
    assert list(out.split) == [HOLDOUT, HOLDOUT, "test", "train"]
    assert list(data.split) == ["train", "dev", "test", "train"]     # the input is not changed
    assert list(out.objects_in("train")) == [3] and list(out.objects_in(HOLDOUT)) == [0, 1]
    assert hold_out(data, []) is data and hold_out(data, ["nope"]) is data
    assert unknown_holdout(["o1", "x", "a", "x"], ["o0", "o1"]) == ["a", "x"]


@pytest.fixture(scope="module")
def store(tiny_demo, tmp_path_factory):
    src, _ = tiny_demo
    store = Store(tmp_path_factory.mktemp("holdout") / "store")
    shutil.copytree(src.root, store.root)
    return store


def test_a_held_out_run_trains_without_them_and_says_so(store):
    snap = snapshot.load("demo-v1", store)
    couch = load_class(snap, "couch")
    held = [couch.object_ids[i] for i in couch.objects_in("train")[:3]]
    base = run.train(C.resolve("demo", TINY), snap, log=lambda *a: None)
    logs: list[str] = []
    cfg = C.resolve("demo", {**TINY, "holdout": held})
    m = run.train(cfg, snap, log=logs.append)
    assert m["run_id"] != base["run_id"]
    assert "[couch] held out of training: 3 objects" in logs
    ours, theirs = m["classes"]["couch"], base["classes"]["couch"]
    # every stage is its own (the holdout is in each fingerprint); the BEO fit saw 3 fewer objects
    assert all(ours[s]["fingerprint"] != theirs[s]["fingerprint"] for s in ours)
    assert ours["beo"]["info"]["train_objects"] == theirs["beo"]["info"]["train_objects"] - 3
    # the run reads its data back with them held out; their coefficients exist, like any object's
    r = open_run(store, m["run_id"])
    data = r.class_data("couch")
    assert sorted(np.asarray(data.object_ids)[data.objects_in(HOLDOUT)]) == sorted(held)
    assert np.isfinite(r.coefficients("couch")).all() and len(r.coefficients("couch")) == len(data.object_ids)
    assert len(open_run(store, base["run_id"]).class_data("couch").objects_in(HOLDOUT)) == 0
    # the run without a holdout keeps the fingerprints it had before the setting existed
    again = run.train(C.resolve("demo", TINY), snap, log=lambda *a: None)
    assert all(s["reused"] for s in again["classes"]["couch"].values())


def test_an_unknown_holdout_id_is_refused_before_training(store):
    snap = snapshot.load("demo-v1", store)
    with pytest.raises(ValueError, match=r"holdout: 1 id\(s\) are no object of the classes "
                                         r"\['couch'\] in snapshot demo-v1: \['not-an-object'\]"):
        run.train(C.resolve("demo", {**TINY, "holdout": ["not-an-object"]}), snap,
                  log=lambda *a: None)


def test_a_holdout_that_empties_dev_is_refused(store):
    snap = snapshot.load("demo-v1", store)
    couch = load_class(snap, "couch")
    dev = [couch.object_ids[i] for i in couch.objects_in("dev")]
    with pytest.raises(ValueError, match="couch: the holdout leaves no dev objects"):
        run.train(C.resolve("demo", {**TINY, "holdout": dev}), snap, log=lambda *a: None)


def test_the_evaluation_scores_held_out_objects_only_when_asked(store):
    """The evaluation reads the run's data as it trained (review finding: it loaded the
    snapshot without the holdout, so held-out objects counted as train and dev); with
    split='holdout' it scores exactly them."""
    from evaluation import results
    from evaluation.evaluate import evaluate_run, evaluation_id
    snap = snapshot.load("demo-v1", store)
    couch = load_class(snap, "couch")
    held = [couch.object_ids[i] for i in couch.objects_in("train")[:4]]
    m = run.train(C.resolve("demo", {**TINY, "holdout": held}), snap, log=lambda *a: None)
    r = open_run(store, m["run_id"])
    evaluate_run(store, r, log=lambda *a: None, split=HOLDOUT)
    rows = results.read(store, "metrics", evaluation_id(r, snap, HOLDOUT))
    assert evaluation_id(r, snap, HOLDOUT) == f"demo-v1:holdout@{r.run_id}"
    iou = rows[(rows["condition"] == "full-view") & (rows["model"] == "beo") & (rows["metric"] == "iou")]
    assert int(iou["n"].iloc[0]) == 4
    # on the test split, the beo's explained variance on train counts the train objects it fit
    evaluate_run(store, r, log=lambda *a: None)
    rows = results.read(store, "metrics", r.run_id)
    ev = rows[(rows["metric"] == "explained_variance_train")]
    assert int(ev["n"].iloc[0]) == len(couch.objects_in("train")) - 4
