"""Issue 27, the measurement: study `real-cars` (real shapes vs their own proxies, same trials)
on a tiny AMT proxy store.

The store is ``build-amt-proxy`` run on a slice of ../shared/amt: every sentence of the shared
real cars (all in the train split) and of a few other cars per split, so the real cars' ids hold
proxies, as in ``amt-proxy-v1``. A full-view-only run with the study's variant is trained on it
in seconds; skipped without ../shared/real and ../shared/amt."""
from __future__ import annotations

import csv
import shutil

import numpy as np
import pandas as pd
import pytest

from conftest import AMT_DIR, SHARED
from dataset.core.executor import LocalExecutor
from dataset.core.store import Store

NEEDS_SHARED = pytest.mark.skipif(not (SHARED / "real").is_dir() or not AMT_DIR.is_dir(),
                                  reason=f"shared real data not found at {SHARED} (real/ and amt/)")
VARIANT = "wordmean:infonce:soft"
TINY = {"snapshot": "amt-proxy-v1", "classes": ["car"], "conditions": ["full"],
        "beo": {"n_components": 6},
        "joint": {"max_epochs": 4, "patience": 2, "variants": [VARIANT, "wordmean:cosine"]},
        "monolithic": {"enabled": False}}
OTHERS = {"train": 4, "dev": 3, "test": 3}   # cars besides the real ones, per split


@pytest.fixture(scope="module")
def tiny_amt(tmp_path_factory):
    """(store, run id, shared real cars) of a full-view run on a 16-car AMT proxy store."""
    from dataset.demo import build_amt_proxy
    from evaluation.studies.proxy_realism import load_real
    from dataset import snapshot
    from training import config as C
    from training import run
    reals = [r for r in load_real(SHARED) if r.class_name == "car"]
    real_ids = {r.object_id for r in reals}
    root = tmp_path_factory.mktemp("real-cars")
    amt = root / "amt"
    amt.mkdir()
    for split, n in OTHERS.items():
        rows = list(csv.reader(open(AMT_DIR / f"car_{split}.csv", newline="")))
        others = sorted({r[0] for r in rows} - real_ids)[:n]
        keep = real_ids | set(others) if split == "train" else set(others)
        with open(amt / f"car_{split}.csv", "w", newline="") as f:
            csv.writer(f).writerows(r for r in rows if r[0] in keep)
    store = Store(root / "store")
    result = build_amt_proxy(store, amt, LocalExecutor(2), log=lambda *a: None)
    assert result["errors"] == []
    cfg = C.resolve("demo", TINY)
    manifest = run.train(cfg, snapshot.load("amt-proxy-v1", store), log=lambda *a: None)
    return store, manifest["run_id"], reals


@NEEDS_SHARED
def test_study_prints_the_issue_table_on_the_same_trials(tiny_amt, capsys, tmp_path):
    from evaluation.studies import names
    from evaluation.studies.common import page_header
    from evaluation.studies.real_cars import main
    store, run_id, reals = tiny_amt
    assert "real-cars" in names()
    assert main(["--run", run_id[:10], "--shared", str(SHARED), "--per-object",
                 "--docs", str(tmp_path / "studies")], store=store) == 0
    out = capsys.readouterr().out
    page = (tmp_path / "studies" / "real-cars.md").read_text()
    assert page.startswith(page_header("real-cars")) and "# Real cars vs their proxies" in page
    assert f"study real-cars --run {run_id[:10]} --shared" in page
    assert "[Real cars vs their proxies](real-cars.md)" in (tmp_path / "studies" / "index.md").read_text()
    n_sent = 10 * len(reals)          # ten AMT sentences per object
    n_trials = n_sent * (len(reals) - 1) * (len(reals) - 2) // 2
    assert f"same {n_trials} trials" in out, out[:400]
    for label in ("top-1 among 3 %, full-view wordmean:infonce:soft, real probe",
                  "object-side attribute accuracy", "voxel IoU real vs own proxy",
                  "voxel IoU real vs other real", "rank of own proxy by BEO distance",
                  "VBPCA reconstruction IoU", "rms z vs training objects, components 1-",
                  "over 1 run(s)", "per object, run"):
        assert label in out, label
    assert f"of {len(reals) + sum(OTHERS.values())}" in out   # rank among every proxy


@NEEDS_SHARED
def test_real_side_equals_proxy_side_when_the_real_shapes_are_the_proxies(tiny_amt):
    """Known answer: given each proxy's own voxels as its "real" shape, every real figure is the
    proxy figure (same trials, same model), the own proxy ranks first at IoU 1."""
    from evaluation.studies.proxy_realism import RealObject
    from evaluation.studies.real_cars import measure, real_objects
    from training.data import load_class
    from training.runs import open_run
    store, run_id, _ = tiny_amt
    r = open_run(store, run_id)
    data = load_class(r.snapshot(), "car", max_views=1)
    reals, missing = real_objects(SHARED, "car", data)
    assert missing == []
    res = measure(r, data, reals, r.sentence_vectors())
    row = {o: i for i, o in enumerate(data.object_ids)}
    fake = [RealObject(o.object_id, "car", o.source, data.voxels[row[o.object_id]]) for o in reals]
    same = measure(r, data, fake, r.sentence_vectors())
    s = same.summary
    assert s["top1"]["real"]["value"] == pytest.approx(s["top1"]["proxy"]["value"])
    assert s["top1"]["proxy"] == res.summary["top1"]["proxy"]      # the proxy side is fixed
    assert s["attribute_accuracy"]["real"] == s["attribute_accuracy"]["proxy"]
    assert s["iou_own_proxy"]["real"]["value"] == 1.0 and s["own_proxy_rank"]["real"]["value"] == 1
    assert s["iou_best_proxy"]["real"]["value"] == 1.0 and s["own_proxy_iou_rank"]["real"]["value"] == 1
    assert s["shape_familiar"]["real"] == s["shape_familiar"]["proxy"]
    for key in ("rms_z_leading", "rms_z_rest"):
        assert s[key]["real"]["value"] == pytest.approx(s[key]["proxy"]["value"], rel=1e-3,
                                                      nan_ok=True), key
    assert res.summary["rms_z_leading"]["real"]["value"] > 0
    assert s["reconstruction_iou"]["real"]["value"] == pytest.approx(
        s["reconstruction_iou"]["proxy"]["value"], abs=1e-3)
    # the real shapes measured: IoU and ranks in range, the interval around the value
    t = res.summary["top1"]["real"]
    assert t["ci"][0] <= t["value"] <= t["ci"][1] and t["n"] == res.trials
    assert 0 < res.summary["iou_own_proxy"]["real"]["value"] < 1
    assert 1 <= res.summary["own_proxy_rank"]["real"]["value"] <= res.pool
    assert 1 <= res.summary["own_proxy_iou_rank"]["real"]["value"] <= res.pool
    assert res.summary["iou_best_proxy"]["real"]["value"] >= res.summary["iou_own_proxy"]["real"]["value"]


@NEEDS_SHARED
def test_study_refuses_what_it_cannot_measure(tiny_amt, tmp_path, capsys):
    from evaluation.studies.real_cars import main
    store, run_id, _ = tiny_amt
    with pytest.raises(FileNotFoundError, match="no real/ folder"):
        main(["--run", run_id, "--shared", str(tmp_path)], store=store)
    with pytest.raises(ValueError, match="has no full-view minilm:cosine model"):
        main(["--run", run_id, "--shared", str(SHARED), "--variant", "minilm:cosine"], store=store)
    with pytest.raises(ValueError, match="names a run twice"):
        main(["--run", f"{run_id},{run_id[:8]}", "--shared", str(SHARED)], store=store)
    with pytest.raises(ValueError, match="no 'couch' models"):
        main(["--run", run_id, "--shared", str(SHARED), "--class", "couch"], store=store)
    # fewer than three shared cars in the snapshot: named, not a crash in the trial sampler
    real = tmp_path / "few" / "real"
    shutil.copytree(SHARED / "real" / "remeshed", real / "remeshed")
    with pytest.raises(ValueError, match=r"2 shared real car object\(s\) are in the run's snapshot"):
        main(["--run", run_id, "--shared", str(tmp_path / "few")], store=store)


@NEEDS_SHARED
def test_held_out_real_cars_are_scored_as_unseen(tiny_amt, tmp_path, capsys):
    """A run with the shared real cars in ``holdout``: its page (``--page``) says both columns
    are out-of-sample and lists their split as held out; mixed with a run that trained on them,
    the study refuses (one summary would average in-sample and out-of-sample figures)."""
    from dataset import snapshot
    from evaluation.studies.real_cars import main
    from training import config as C
    from training import run
    store, run_id, reals = tiny_amt
    cfg = C.resolve("demo", {**TINY, "holdout": [r.object_id for r in reals]})
    held = run.train(cfg, snapshot.load("amt-proxy-v1", store), log=lambda *a: None)["run_id"]
    assert main(["--run", held, "--shared", str(SHARED), "--per-object", "--docs",
                 str(tmp_path), "--page", "real-cars-holdout"], store=store) == 0
    page = (tmp_path / "real-cars-holdout.md").read_text()
    assert "splits ['holdout']" in page and "both columns are out-of-sample" in page
    assert "in-sample" not in page and not (tmp_path / "real-cars.md").exists()
    with pytest.raises(ValueError, match="mixes runs that held the real objects out"):
        main(["--run", f"{run_id},{held}", "--shared", str(SHARED)], store=store)
    with pytest.raises(SystemExit):
        main(["--run", held, "--shared", str(SHARED), "--docs", str(tmp_path), "--page", "../x"],
             store=store)
    assert "--page '../x': expected a page name" in capsys.readouterr().err


def test_summary_is_the_mean_and_spread_over_runs():
    from evaluation.studies.real_cars import METRICS, RunResult, summary_table

    def result(run_id: str, top1: float, rank: float) -> RunResult:
        summary = {k: {"real": {"value": 0.5, "n": 6}} for k, _ in METRICS}
        summary["top1"] = {"real": {"value": top1, "ci": (0, 100), "n": 9},
                           "proxy": {"value": 2 * top1, "ci": (0, 100), "n": 9}}
        summary["own_proxy_rank"] = {"real": {"value": rank, "n": 6}}
        return RunResult(run_id, summary, pd.DataFrame(), 9, 100)

    table = summary_table([result("a", 40.0, 10), result("b", 50.0, 30), result("c", 60.0, 20)],
                          VARIANT).set_index("metric")
    top = table.loc[f"top-1 among 3 %, full-view {VARIANT}, real probe"]
    assert top["real shapes"] == "50.0 (sd 10.0, 40.0-60.0)"
    assert top["their proxies"] == "100.0 (sd 20.0, 80.0-120.0)"
    assert table.loc["rank of own proxy by BEO distance (median)", "real shapes"] == "20 (sd 10, 10-30)"
    assert table.loc["voxel IoU real vs own proxy", "their proxies"] == ""
    one = summary_table([result("a", 40.0, 10)], VARIANT)
    assert one.iloc[0]["real shapes"] == "40.0"


def test_best_and_rank_known_answer():
    """IoU of a grid with each of three: 1/2, 1 (itself), 0; the best is 1, and the row with
    IoU 1/2 is second, the one with 0 third; chunks do not change the answer."""
    from evaluation.studies.real_cars import best_and_rank
    g = np.zeros((2, 2, 2), bool)
    g[0, 0, :] = True                            # two voxels
    half = np.zeros_like(g)
    half[0, 0, 0] = True                         # one of them: IoU 1/2
    far = np.zeros_like(g)
    far[1, 1, 1] = True                          # none: IoU 0
    vox = np.stack([half, g, far])
    for chunk in (1, 2, 256):
        assert best_and_rank(vox, g, 0, chunk) == (1.0, 2)
        assert best_and_rank(vox, g, 1, chunk) == (1.0, 1)
        assert best_and_rank(vox, g, 2, chunk) == (1.0, 3)


def test_band_rms_z_known_answer():
    """Two objects, three components: the training mean 0 and sd (1, 2, 0). Components 1-2 of
    (1, 2, 5) and (-1, -6, 5) have z (1, 1) and (-1, -3): rms sqrt((1+1+1+9)/4) = sqrt(3); the
    third has no training spread and is left out, so a band of it alone is NaN."""
    from evaluation.studies.real_cars import band_rms_z, component_bands
    c = np.array([[1.0, 2.0, 5.0], [-1.0, -6.0, 5.0]])
    mu, sd = np.zeros(3), np.array([1.0, 2.0, 0.0])
    assert band_rms_z(c, mu, sd, slice(0, 2)) == pytest.approx(np.sqrt(3))
    assert band_rms_z(c, mu, sd, slice(0, 3)) == pytest.approx(np.sqrt(3))
    assert np.isnan(band_rms_z(c, mu, sd, slice(2, 3)))
    assert band_rms_z(c, mu + 1.0, np.array([2.0, 4.0, 1.0]), slice(0, 1)) == pytest.approx(
        np.sqrt((0.0 + 1.0) / 2))                 # z 0 and -1
    assert component_bands(300) == (slice(0, 10), slice(10, 300))
    assert component_bands(6) == (slice(0, 6), slice(6, 6))


def test_compare_table_is_the_paired_difference_over_objects():
    """Known answer: 4 real objects, the 4 trials of one target each; the runs hit every real
    trial and the baseline half of them, both hit every proxy trial: real +50 points, proxy
    +0, gap +50, and the interval from the bootstrap over objects contains them. Other trials
    are refused."""
    from evaluation.studies.real_cars import RunResult, compare_table
    cand = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 0], [3, 0, 1]])
    target = np.zeros(4, dtype=int)

    def res(run_id, real):
        return RunResult(run_id, {}, pd.DataFrame(), 4, 10,
                         {"real": np.array(real, bool), "proxy": np.ones(4, bool)}, cand, target)
    table = compare_table([res("a", [1, 1, 1, 1]), res("b", [1, 1, 1, 1])],
                          [res("c", [1, 0, 1, 0]), res("d", [1, 0, 1, 0])]).set_index("top-1 among 3 %")
    assert table.loc["real shapes", "difference"] == "+50.0"
    assert table.loc["real shapes", "runs (2)"] == "100.0" and table.loc["real shapes", "baseline (2)"] == "50.0"
    assert table.loc["their proxies", "difference"] == "+0.0"
    assert table.loc["their proxies", "95% interval (objects)"] == "[+0.0, +0.0]"
    assert table.loc["gap (real minus proxy)", "difference"] == "+50.0"
    lo, hi = (float(x) for x in table.loc["real shapes", "95% interval (objects)"].strip("[]").split(","))
    assert lo <= 50.0 <= hi and lo >= 0.0
    other = RunResult("e", {}, pd.DataFrame(), 4, 10, {"real": np.ones(4, bool), "proxy": np.ones(4, bool)},
                      cand[::-1], target)
    with pytest.raises(ValueError, match="scored other real-probe trials"):
        compare_table([res("a", [1, 1, 1, 1])], [other])


@NEEDS_SHARED
def test_baseline_must_be_other_runs(tiny_amt, capsys):
    from evaluation.studies.real_cars import main
    store, run_id, _ = tiny_amt
    with pytest.raises(ValueError, match="--baseline names a run of --run"):
        main(["--run", run_id, "--baseline", run_id, "--shared", str(SHARED)], store=store)
