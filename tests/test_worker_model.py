"""The worker model (annotation.workers): known answers, spammers, biased workers, the anonymous
public data (where it must be the plain mean), snapshots binarized from it, and the study."""
from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from annotation.agreement import object_stats
from annotation.binarize import binarize
from annotation.workers import fit_worker_model
from conftest import AMT_DIR, require_shared, run_cli


def _frame(rows):
    return pd.DataFrame(rows, columns=["object_id", "annotator_id", "attribute", "value"])


def test_noise_free_biases_and_true_ratings_are_recovered():
    """rating = true + bias exactly: the model finds each bias and each true rating."""
    rng = np.random.default_rng(0)
    truth = {(f"o{i}", a): float(rng.uniform(2.0, 4.0)) for i in range(40) for a in ("x", "y")}
    biases = {"w0": 0.0, "w1": 0.0, "w2": 0.0, "w3": 0.0, "hi": 0.8, "lo": -0.6}
    rows = [(o, w, a, t + b) for (o, a), t in truth.items() for w, b in biases.items()]
    m = fit_worker_model(_frame(rows))
    assert m.converged
    got = m.workers.set_index("worker_id")["bias"]
    for w, b in biases.items():
        assert got[w] == pytest.approx(b, abs=0.02), w
    est = m.objects.set_index(["object_id", "attribute"])["mean"]
    assert np.max(np.abs(est[list(truth)].to_numpy() - np.array(list(truth.values())))) < 0.02
    # the plain mean is off by the mean bias (0.2 / 6) everywhere; the model is not
    assert np.allclose(m.objects["raw_mean"] - m.objects["mean"], 0.2 / 6, atol=0.02)


def test_one_sided_biased_minority_does_not_move_the_level():
    """30 % of workers read one point high: the median anchor keeps the majority unbiased (a mean
    anchor would put the honest at -0.3 and move every true rating up by 0.3)."""
    rng = np.random.default_rng(1)
    workers = [f"w{i}" for i in range(10)]
    bias = {w: (1.0 if i < 3 else 0.0) for i, w in enumerate(workers)}
    rows = []
    for i in range(60):
        t = float(rng.uniform(1.5, 3.5))
        for w in workers:
            rows.append((f"o{i}", w, "x", float(np.clip(t + bias[w] + rng.normal(0, 0.3), 1, 5))))
    m = fit_worker_model(_frame(rows))
    b = m.workers.set_index("worker_id")["bias"]
    assert np.all(np.abs(b[workers[3:]]) < 0.1)
    assert np.all(np.abs(b[workers[:3]] - 1.0) < 0.15)
    assert abs(float((m.objects["raw_mean"] - m.objects["mean"]).mean()) - 0.3) < 0.05


def test_spammers_lose_weight_and_labels_get_better():
    rng = np.random.default_rng(2)
    honest, spam = [f"h{i}" for i in range(6)], [f"s{i}" for i in range(4)]
    rows, truth = [], []
    for i in range(150):
        t = float(rng.uniform(1.2, 4.8))
        truth.append((f"o{i}", "x", int(t > 3)))
        rows += [(f"o{i}", w, "x", int(np.clip(np.rint(t + rng.normal(0, 0.8)), 1, 5))) for w in honest]
        rows += [(f"o{i}", w, "x", int(rng.integers(1, 6))) for w in spam]
    ratings = _frame(rows)
    m = fit_worker_model(ratings)
    rel = m.workers.set_index("worker_id")["reliability"]
    assert rel[spam].max() < 0.5 * rel[honest].min()
    t = pd.DataFrame(truth, columns=["object_id", "attribute", "true"])

    def acc(stats):
        got = binarize(stats, "random", 0).merge(t, on=["object_id", "attribute"])
        return float((got["label"] == got["true"]).mean())
    assert acc(m.objects) > acc(object_stats(ratings.assign(**{"class": "c"}))) + 0.03
    # the posterior probability agrees with the label it gives
    assert ((m.objects["p_above_3"] > 0.5) == (m.objects["mean"] > 3)).all()


def _assert_model_is_the_mean(ratings: pd.DataFrame, **kw) -> None:
    m = fit_worker_model(ratings, **kw)
    assert not m.workers["estimated"].any()
    assert (m.workers["bias"] == 0).all() and (m.workers["reliability"] == 1).all()
    plain = object_stats(ratings)
    both = plain.merge(m.objects, on=["object_id", "attribute"], suffixes=("_plain", ""))
    assert len(both) == len(plain) == len(m.objects)
    assert np.allclose(both["mean"], both["mean_plain"], rtol=0, atol=1e-12)
    for rule in ("random", "drop"):
        a, b = binarize(plain, rule, 3), binarize(m.objects, rule, 3)
        pd.testing.assert_frame_equal(a, b, check_column_type=False)


def test_anonymous_and_one_object_coders_reduce_to_the_mean():
    """The public data's single anonymous id, or one coder per response (each on one object), carry
    no worker information: the estimate is the plain mean, ties included."""
    rng = np.random.default_rng(3)
    rows = [(f"o{i}", f"r{i}-{k}", a, int(rng.integers(1, 6)))
            for i in range(50) for k in range(4) for a in ("x", "y")]
    per_response = _frame(rows).assign(**{"class": "c"})
    assert (object_stats(per_response)["mean"] == 3).any()  # ties are exercised
    _assert_model_is_the_mean(per_response)
    _assert_model_is_the_mean(per_response.assign(annotator_id="amt:anonymous"))
    # a named id that did rate several objects is estimated unless declared anonymous
    named = per_response.assign(annotator_id=per_response["annotator_id"].str[-1])
    assert fit_worker_model(named).workers["estimated"].all()
    _assert_model_is_the_mean(named, anonymous=set(named["annotator_id"]))


def test_real_amt_snapshot_labels_are_the_same_with_the_model(tmp_path):
    """On the public AMT data (one anonymous id) `--labels model` gives the mean's labels."""
    require_shared(AMT_DIR)
    from dataset import snapshot
    from dataset.core.store import Store
    from dataset.sources.amt import import_amt
    src = tmp_path / "amt"
    src.mkdir()
    shutil.copy(AMT_DIR / "couch_dev.csv", src / "couch_dev.csv")
    store = Store(tmp_path / "store")
    import_amt(src, store)
    mean = snapshot.create(store, "mean-v1", labels="mean")
    model = snapshot.create(store, "model-v1", labels="model")
    assert mean["rules"]["labels"] == "mean" and model["rules"]["labels"] == "model"
    assert "worker-model" in model["rules"]["binarize"]
    a, b = snapshot.load("mean-v1", store), snapshot.load("model-v1", store)
    pd.testing.assert_frame_equal(a.table("labels"), b.table("labels"))
    workers = b.table("worker_estimates")
    assert list(workers["worker_id"]) == ["amt:anonymous"] and not workers["estimated"].any()
    assert "worker_estimates" not in a.tables


def test_snapshot_cli_labels_model_on_simulated_workers(tiny_demo, tmp_path):
    """The demo's workers have ids: `snapshot create --labels model` records the rule, freezes the
    estimates and its labels are the model's."""
    src, _ = tiny_demo
    from dataset import snapshot
    from dataset.core.store import Store
    shutil.copytree(src.root, tmp_path / "store")
    store = Store(tmp_path / "store")
    p = run_cli("dataset", "snapshot", "create", "wm-v1", "--labels", "model", store=store)
    assert p.returncode == 0, p.stderr
    snap = snapshot.load("wm-v1", store)
    assert snap.manifest["rules"]["labels"] == "model"
    est = snap.table("model_stats")
    expect = binarize(est, snap.manifest["rules"]["tie_rule"], snap.manifest["rules"]["tie_seed"])
    pd.testing.assert_frame_equal(snap.table("labels"), expect)
    assert snap.table("worker_estimates")["estimated"].any()
    bad = run_cli("dataset", "snapshot", "create", "wm-v2", "--labels", "median", store=store)
    assert bad.returncode != 0 and "--labels" in bad.stderr


@pytest.mark.parametrize("rows, match", [
    ([("o1", "w", "x", 6)], "row 0: value 6"),
    ([("o1", "w", "x", 3), ("o2", "w", "x", 0)], "row 1: value 0"),
    ([("o1", "w", "x", float("nan"))], "row 0: value nan"),
    ([("o1", None, "x", 3)], "row 0: annotator_id is missing"),
])
def test_bad_input_is_refused_naming_the_row(rows, match):
    with pytest.raises(ValueError, match=match):
        fit_worker_model(_frame(rows))


def test_missing_column_and_empty_input_are_refused():
    with pytest.raises(ValueError, match="lack column"):
        fit_worker_model(pd.DataFrame({"object_id": ["o"], "value": [3]}))
    with pytest.raises(ValueError, match="no ratings"):
        fit_worker_model(_frame([]))
    with pytest.raises(ValueError, match="row 1: class is missing"):
        fit_worker_model(_frame([("o1", "w", "x", 3), ("o2", "w", "x", 4)]).assign(**{"class": ["c", None]}))


def test_bad_worker_pool_injects_exactly_the_share():
    from dataset.synthetic.annotators import WorkerPool
    from evaluation.studies.worker_model import bad_worker_pool
    base = WorkerPool(300, seed=4).workers
    pool, spam = bad_worker_pool(4, 0.2, "mixed")
    moved = [(a, b) for a, b in zip(base, pool.workers) if a.bias != b.bias]
    assert len(spam) == 30 and len(moved) == 30
    assert not spam & {b.worker_id for _, b in moved}
    assert all(abs(abs(b.bias - a.bias) - 1.0) < 1e-12 for a, b in moved)
    up, none = bad_worker_pool(4, 0.1, "biased-up")
    shifts = [b.bias - a.bias for a, b in zip(base, up.workers) if a.bias != b.bias]
    assert not none and len(shifts) == 30 and np.allclose(shifts, 1.0)
    with pytest.raises(ValueError, match="kind"):
        bad_worker_pool(4, 0.1, "none")


def test_study_model_beats_mean_with_30_percent_spammers(tmp_path):
    """A small run of the maintained study command: the table is written, and at 30 % spammers
    the model's labels are more accurate than the mean's."""
    from evaluation.studies.worker_model import main, run_one
    r = run_one(0, 0.3, "spammer", n_objects=60)
    assert r["acc_model"] > r["acc_mean"] + 0.01 and r["mae_model"] < r["mae_mean"]
    assert main(["--seeds", "0", "1", "--shares", "0", "0.1", "--kinds", "biased",
                 "--objects", "20", "--out", str(tmp_path / "out")]) == 0
    table = (tmp_path / "out" / "table.md").read_text()
    assert "| biased | 10% | 2 |" in table and "| none | 0% | 2 |" in table


def test_flags_find_the_injected_workers_and_spare_the_rest():
    """20 % bad workers, half uniform spammers, half ±1: the model's flags name most of them and
    few of the demo pool's ordinary workers."""
    from annotation.workers import flag_workers
    from dataset.synthetic.annotators import WorkerPool
    from evaluation.studies.worker_model import bad_worker_pool, simulate_crowd
    ratings, _ = simulate_crowd(1, 0.2, "mixed", n_objects=200)
    pool, spam = bad_worker_pool(1, 0.2, "mixed")
    base = {w.worker_id: w for w in WorkerPool(300, seed=1).workers}
    shifted = {w.worker_id for w in pool.workers if w.bias != base[w.worker_id].bias}
    ordinary = {w for w, x in base.items() if x.careless_rate == 0} - spam - shifted
    f = flag_workers(fit_worker_model(ratings).workers)
    f = f[f["estimated"]].set_index("worker_id")["flag"]

    def share(ids):
        got = f[f.index.isin(ids)]
        assert len(got) >= 20
        return float((got != "").mean())
    assert share(spam) > 0.9 and f[f.index.isin(spam)].str.contains("weigh").all()
    assert share(shifted) > 0.6 and share(ordinary) < 0.05


def test_study_runs_through_the_evaluation_study_command(tmp_path):
    out = tmp_path / "wm"
    p = run_cli("evaluation", "study", "worker-model", "--seeds", "0", "1", "--shares", "0.1",
                "--kinds", "spammer", "--objects", "10", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "| spammer | 10% | 2 |" in p.stdout and (out / "runs.csv").is_file()
    bad = run_cli("evaluation", "study", "worker-model", "--objects", "0")
    assert bad.returncode != 0 and "--objects" in bad.stderr
