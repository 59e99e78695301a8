"""Issue 27 point 2: a trained run scored on another snapshot without retraining, every table
split by object source, and the real probe with intervals from a bootstrap over objects.

A full-view-only run (no HBEONet stage) is trained on a copy of the tiny demo, then scored on a
second snapshot where three test objects per class are marked real (source 'shapenet') and one
training object is left out, so every row of the stored coefficients would be misplaced."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from conftest import run_cli
from dataset import snapshot
from dataset.core.store import Store
from evaluation import results
from training import config as C
from training import run
from training.runs import open_run

FULL_ONLY = {"conditions": ["full"], "beo": {"n_components": 6},
             "joint": {"max_epochs": 6, "patience": 3, "variants": ["wordmean:cosine"]},
             "monolithic": {"enabled": False}}
N_REAL, N_TEST = 3, 6


@pytest.fixture(scope="module")
def full_only(tiny_demo, tmp_path_factory):
    """(store, run id, the other snapshot's objects) with a full-view-only run on demo-v2."""
    from evaluation.evaluate import evaluate_run
    src, _ = tiny_demo
    store = Store(tmp_path_factory.mktemp("cross") / "store")
    shutil.copytree(src.root, store.root)
    with store.write() as con:   # six test objects per class in both snapshots
        con.execute("UPDATE splits SET split = 'test' WHERE object_id IN (SELECT object_id FROM "
                    "(SELECT object_id, row_number() OVER (PARTITION BY class ORDER BY object_id) "
                    f"AS k FROM objects) WHERE k <= {N_TEST})")
    snapshot.create(store, "demo-v2", note="six test objects per class")
    cfg = C.resolve("demo", {**FULL_ONLY, "snapshot": "demo-v2"})
    manifest = run.train(cfg, snapshot.load("demo-v2", store), log=lambda *a: None)
    assert not any(s.startswith("hbeonet") for st in manifest["classes"].values() for s in st)
    evaluate_run(store, open_run(store, manifest["run_id"]), log=lambda *a: None)  # its own
    with store.write() as con:
        con.execute("UPDATE objects SET source = 'shapenet' WHERE object_id IN (SELECT object_id "
                    "FROM (SELECT object_id, row_number() OVER (PARTITION BY class ORDER BY "
                    f"object_id) AS k FROM objects) WHERE k <= {N_REAL})")
        con.execute("UPDATE objects SET status = 'rejected', status_reason = 'left out' WHERE "
                    "object_id IN (SELECT object_id FROM (SELECT object_id, row_number() OVER "
                    "(PARTITION BY class ORDER BY object_id DESC) AS k FROM objects) WHERE k = 1)")
    snapshot.create(store, "real-v1", note="three real test objects per class")
    return store, manifest["run_id"], snapshot.load("real-v1", store).table("objects")


def test_27_2_full_view_only_run_scores_on_another_snapshot(full_only):
    """`python -m evaluation run --run R --snapshot real-v1`: published as real-v1@R beside
    the run's own results (which stay), rows split by source, the real probe present."""
    store, run_id, objects = full_only
    proc = run_cli("evaluation", "run", "--run", run_id[:8], "--snapshot", "real-v1", store=store)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rid = f"real-v1@{run_id}"
    m = results.read(store, "metrics", rid)
    assert not m.empty and set(m["run_id"]) == {rid}
    assert results.read(store, "runs", rid)["snapshot"].tolist() == ["real-v1"]
    assert not results.read(store, "metrics", run_id).empty      # the run's own is kept
    assert results.resolve_run(store, run_id) == run_id          # and its id stays unique
    top1 = m[(m["metric"] == "top1") & (m["model"] == "joint:wordmean:cosine")]
    conds = set(top1["condition"])
    assert {"full-view", "full-view:source=real", "full-view:source=procedural",
            "full-view:real-probe"} <= conds, conds
    for cls, g in top1.groupby("class"):
        by = g.set_index("condition")
        n = by["n"]
        assert n["full-view:source=real"] + n["full-view:source=procedural"] == n["full-view"]
        # every description of a real object against the one pair of the other two real ones
        assert n["full-view:real-probe"] == n["full-view:source=real"]
        whole = by.loc["full-view"]
        parts = by.loc[["full-view:source=real", "full-view:source=procedural"]]
        assert whole["value"] == pytest.approx((parts["value"] * parts["n"]).sum() / whole["n"])
    iou = m[(m["metric"] == "iou") & (m["model"] == "beo")]
    assert {"full-view", "full-view:source=real", "full-view:source=procedural"} <= set(iou["condition"])
    acc = m[(m["metric"] == "accuracy:depth") & (m["condition"] == "full-view:source=real")]
    assert len(acc) == 3 and acc["value"].between(0, 1).all()
    trials = results.read(store, "trials", rid)
    probe = trials[trials["condition"] == "full-view:real-probe"]
    real = set(objects.loc[objects["source"] == "shapenet", "object_id"])
    assert len(probe) and all(set(c) <= real for c in probe["candidates"])


def test_27_2_cross_snapshot_coefficients_are_the_run_models_on_the_new_objects(full_only):
    """On another snapshot the BEO coefficients are computed with the run's BEO (the stored
    ones are in the training snapshot's rows); on its own they are the stored ones."""
    from evaluation.evaluate import snapshot_inputs
    from training.data import load_class
    from training.object.fit import transform_in_batches
    store, run_id, _ = full_only
    r = open_run(store, run_id)
    own = load_class(r.snapshot(), "car")
    other = load_class(snapshot.load("real-v1", store), "car")
    assert len(other.object_ids) == len(own.object_ids) - 1
    coeffs, nets = snapshot_inputs(r, "car", other, own=False)
    assert nets == {} and coeffs.shape == (len(other.object_ids), r.coefficients("car").shape[1])
    np.testing.assert_allclose(coeffs, transform_in_batches(r.beo("car"), other), rtol=1e-5)
    stored, _ = snapshot_inputs(r, "car", own, own=True)
    np.testing.assert_array_equal(stored, r.coefficients("car"))
    # the same object has the same coefficients whichever snapshot it is read from
    i, j = own.object_ids.index(other.object_ids[0]), 0
    np.testing.assert_allclose(coeffs[j], stored[i], rtol=1e-4, atol=1e-5)


def test_27_2_real_probe_intervals_are_the_object_bootstrap(full_only):
    """The probe's interval is the cluster bootstrap over the trials' objects, recomputed here
    from the published trials; the plain rows keep Wilson's."""
    from evaluation.metrics import cluster_bootstrap, wilson_interval
    store, run_id, _ = full_only
    rid = f"real-v1@{run_id}"
    if results.read(store, "metrics", rid).empty:
        run_cli("evaluation", "run", "--run", run_id, "--snapshot", "real-v1", store=store, check=True)
    m = results.read(store, "metrics", rid)
    t = results.read(store, "trials", rid)
    model = "joint:wordmean:cosine"
    for cond, boot in (("full-view:real-probe", True), ("full-view", False)):
        row = m[(m["class"] == "couch") & (m["condition"] == cond) & (m["model"] == model)
                & (m["metric"] == "top1")].iloc[0]
        tr = t[(t["class"] == "couch") & (t["condition"] == cond) & (t["model"] == model)]
        hits = tr["correct"].to_numpy(bool)
        expect = (cluster_bootstrap(hits, np.array([list(c) for c in tr["candidates"]]))
                  if boot else wilson_interval(int(hits.sum()), len(hits)))
        assert (row["ci_low"], row["ci_high"]) == pytest.approx(expect), cond


def test_27_2_unknown_snapshot_is_named(full_only):
    store, run_id, _ = full_only
    proc = run_cli("evaluation", "run", "--run", run_id, "--snapshot", "nope-v9", store=store)
    assert proc.returncode == 2 and "nope-v9" in proc.stderr and "Traceback" not in proc.stderr


def test_27_2_a_partial_view_run_predicts_the_new_snapshots_views(full_only):
    """With an HBEONet, the new snapshot's views are HBEONet's own predictions (the stored ones
    are the training snapshot's views), and the partial-view probe is scored. (Couches only:
    what is checked is one class's; the other two would triple the training and scoring.)"""
    from evaluation.evaluate import snapshot_inputs
    from training.data import load_class
    from training.object.hbeonet import predict
    store, _, _ = full_only
    cfg = C.resolve("demo", {**FULL_ONLY, "snapshot": "demo-v2", "conditions": ["partial"],
                             "classes": ["couch"], "hbeonet": {"max_epochs": 1}})
    manifest = run.train(cfg, snapshot.load("demo-v2", store), log=lambda *a: None)
    r = open_run(store, manifest["run_id"])
    other = load_class(snapshot.load("real-v1", store), "couch")
    coeffs, nets = snapshot_inputs(r, "couch", other, own=False)
    assert set(nets) == {"all"} and len(nets["all"]) == len(other.depth)
    np.testing.assert_allclose(nets["all"], predict(r.hbeonet("couch"), other.depth), rtol=1e-4,
                               atol=1e-5)
    proc = run_cli("evaluation", "run", "--run", r.run_id, "--snapshot", "real-v1", store=store)
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = results.read(store, "metrics", f"real-v1@{r.run_id}")
    assert set(m["class"]) == {"couch"}
    conds = set(m.loc[m["metric"] == "top1", "condition"])
    assert {"partial-view:real-probe", "partial-view:source=real"} <= conds, conds
    assert "partial-view:source=real" in set(m.loc[m["metric"] == "iou", "condition"])


def test_27_2_another_split_is_scored_and_published_apart(full_only):
    """`--split train` scores the training split's objects as the test split's (the shared
    real cars are all in AMT's train split), published as real-v1:train@R."""
    from training.data import load_class
    store, run_id, _ = full_only
    proc = run_cli("evaluation", "run", "--run", run_id, "--snapshot", "real-v1", "--split", "train",
                   store=store)
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = results.read(store, "metrics", f"real-v1:train@{run_id}")
    row = m[(m["class"] == "couch") & (m["condition"] == "full-view") & (m["metric"] == "top1")
            & (m["model"] == "joint:wordmean:cosine")]
    couch = load_class(snapshot.load("real-v1", store), "couch")
    assert row["n"].tolist() == [len(couch.sentences_in("train"))]
