"""Issue 27.5, "know when not to answer": the familiarity score (``evaluation.familiarity``),
its dev-chosen threshold, and the warning in the API, the CLI and the study.

The score is checked against hand-computed values; the warning on a tiny run trained on a copy
of the tiny demo (couch only): a large unmasked depth image (a render on a background plane
three times its size, the way a whole frame looks to the query) is flagged, a test render is
not."""
from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from conftest import SHARED, run_cli
from dataset import snapshot
from dataset.core.store import Store
from evaluation import familiarity as F
from evaluation.ground import Grounder
from evaluation.studies.familiarity import box_room, on_plane
from training import config as C
from training import run
from training.data import load_class
from training.runs import open_run

TINY = {"snapshot": "demo-v1", "classes": ["couch"], "conditions": ["partial"],
        "beo": {"n_components": 6}, "hbeonet": {"max_epochs": 4},
        "joint": {"max_epochs": 4, "patience": 2, "variants": ["wordmean:cosine"]},
        "monolithic": {"enabled": False}}
WARNING = "this does not look like a couch I know"


def test_score_known_answer():
    """score = (cosine distance to the k-th nearest bank row) / dev median, on unit rows."""
    bank = F.unit_rows(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
    q = np.array([[2.0, 0.0], [0.0, -3.0]])
    # query 0 is bank row 0 (distance 0), then row 2 (1 - cos 45 deg), then row 1 (1)
    # query 1 (pointing -y): cosines 0, -1, -0.707 with rows 0, 1, 2 -> distances 1, 2, 1.707
    np.testing.assert_allclose(F.knn_distance(bank, q, 1), [0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(F.knn_distance(bank, q, 2), [1 - np.sqrt(0.5), 1 + np.sqrt(0.5)],
                               atol=1e-6)
    np.testing.assert_allclose(F.knn_distance(bank, q, 3), [1.0, 2.0], atol=1e-6)
    assert F.knn_distance(bank, q, 10)[1] == pytest.approx(2.0)   # k capped at the bank's size
    ref = F.Reference(bank, k=2, dev_median=0.5, threshold=1.0)
    np.testing.assert_allclose(F.score(ref, q), [(1 - np.sqrt(0.5)) / 0.5, (1 + np.sqrt(0.5)) / 0.5],
                               atol=1e-6)
    # an all-zero feature row is at distance 1 from every bank row, not NaN
    assert F.knn_distance(bank, np.zeros((1, 2)), 1)[0] == pytest.approx(1.0)
    with pytest.raises(F.FamiliarityError, match=r"shape \(1, 3\) against a bank of 2 features"):
        F.score(ref, np.ones((1, 3)))
    with pytest.raises(F.FamiliarityError, match="empty"):
        F.knn_distance(np.zeros((0, 2), np.float32), q)


def test_knn_distance_blocks_agree_with_one_pass(monkeypatch):
    """The blocked computation (bounded memory) gives the brute-force answer."""
    rng = np.random.default_rng(3)
    bank, q = F.unit_rows(rng.normal(size=(300, 8))), rng.normal(size=(70, 8))
    brute = np.sort(1 - F.unit_rows(q) @ bank.T, axis=1)[:, 4]
    monkeypatch.setattr(F, "BATCH", 16)
    np.testing.assert_allclose(F.knn_distance(bank, q, 5), brute, atol=1e-6)


def test_reference_threshold_is_the_dev_quantile():
    """The dev median scales the score to 1, and the threshold is an observed dev score at the
    99th percentile: of 300 dev scores, the 298th smallest (two are above it, under 1 %)."""
    rng = np.random.default_rng(0)
    train, dev = rng.normal(size=(400, 6)), rng.normal(size=(300, 6))
    train[:, 5] = dev[:, 5] = 0.0                 # the familiar features never use the 6th axis
    ref = F.fit_reference(train, dev)
    assert ref.n_train == 400 and ref.n_dev == 300 and ref.k == F.K
    s = F.score(ref, dev)
    assert np.median(s) == pytest.approx(1.0)
    assert ref.threshold == np.sort(s)[297] and int((s > ref.threshold).sum()) == 2
    far = np.eye(6)[5:]                           # along it: at distance 1 from every bank row
    assert F.score(ref, far)[0] > ref.threshold
    assert F.knn_distance(ref.bank, far)[0] == pytest.approx(1.0)
    with pytest.raises(F.FamiliarityError, match="dev renders"):
        F.fit_reference(train, dev[:0])
    with pytest.raises(F.FamiliarityError, match="2 training views"):
        F.fit_reference(train[:1], dev)


def test_a_reference_is_read_back_as_written(tmp_path):
    rng = np.random.default_rng(1)
    ref = F.fit_reference(rng.normal(size=(50, 4)), rng.normal(size=(20, 4)), k=3)
    (tmp_path / "r.npz").write_bytes(ref.to_bytes())
    back = F.Reference.from_file(tmp_path / "r.npz")
    np.testing.assert_array_equal(back.bank, ref.bank)
    assert (back.k, back.dev_median, back.threshold, back.n_train, back.n_dev) == \
        (3, ref.dev_median, ref.threshold, 50, 20)
    # a reference of another version (or a damaged file) is not read back
    with np.load(tmp_path / "r.npz") as z:
        scalars = z["scalars"].copy()
    scalars[-1] = F.VERSION - 1
    np.savez(tmp_path / "old.npz", bank=ref.bank, scalars=scalars, settings=F.settings())
    assert F.Reference.from_file(tmp_path / "old.npz") is None


def test_a_reference_built_with_other_settings_is_not_reused(tmp_path, monkeypatch):
    """The cache is keyed by the settings a reference was built with (review finding: a new K
    or LAYER silently reused the old bank), and a reference with a non-finite median is
    rebuilt; non-finite features get a clear error instead of a NaN bank."""
    rng = np.random.default_rng(2)
    ref = F.fit_reference(rng.normal(size=(30, 4)), rng.normal(size=(10, 4)))
    (tmp_path / "r.npz").write_bytes(ref.to_bytes())
    assert F.Reference.from_file(tmp_path / "r.npz") is not None
    for name, value in (("K", F.K + 1), ("LAYER", F.LAYER - 1), ("MAX_TRAIN_VIEWS", 5)):
        with monkeypatch.context() as m:
            m.setattr(F, name, value)
            assert F.Reference.from_file(tmp_path / "r.npz") is None, name
    bad = F.Reference(ref.bank, ref.k, float("nan"), ref.threshold)
    (tmp_path / "bad.npz").write_bytes(bad.to_bytes())
    assert F.Reference.from_file(tmp_path / "bad.npz") is None
    with pytest.raises(F.FamiliarityError, match="non-finite HBEONet features"):
        F.fit_reference(np.full((5, 4), np.nan), rng.normal(size=(3, 4)))


@pytest.fixture(scope="module")
def tiny_run(tiny_demo, tmp_path_factory):
    """(store, run) of a partial-view couch run trained in seconds on a copy of the tiny demo."""
    src, _ = tiny_demo
    store = Store(tmp_path_factory.mktemp("familiarity") / "store")
    shutil.copytree(src.root, store.root)
    manifest = run.train(C.resolve("demo", TINY), snapshot.load("demo-v1", store),
                         log=lambda *a: None)
    return store, open_run(store, manifest["run_id"])


@pytest.fixture(scope="module")
def couch(tiny_run):
    return load_class(tiny_run[1].snapshot(), "couch")


def test_features_are_what_the_coefficient_head_reads(tiny_run, couch):
    """``features`` reproduces HBEONet's own forward pass up to its last layer."""
    import torch

    from training.object.hbeonet import _as_input
    net = tiny_run[1].hbeonet("couch")
    x = couch.depth[:4].astype(np.float32)
    with torch.inference_mode():
        feats = F.features(net, x)
        head = net.coef_head(torch.from_numpy(feats[-1].astype(np.float32))).numpy()
        own = net.forward_standardized(_as_input(x, net.config))[0].numpy()
    np.testing.assert_allclose(head, own, rtol=1e-4, atol=1e-5)
    # and before it, one (mean, std) per channel after each conv stage
    assert [f.shape for f in feats[:-1]] == [(4, 2 * w) for w in net.config.conv_widths]


def test_warning_fires_on_a_whole_frame_not_on_a_test_render(tiny_run, couch):
    store, r = tiny_run
    g = Grounder.load(store, r.run_id, "couch")
    assert g.familiarity is not None, g.familiarity_note
    assert np.isfinite(g.familiarity.threshold) and g.familiarity.n_dev == len(couch.views_of("dev"))
    test = couch.depth[couch.views_of("test")].astype(np.float32)
    frame = on_plane(test[:1])[0]                 # a large unmasked depth image
    room = box_room(4.0, 6.0, 1.2)
    res = g.rank("a couch with arms", [test[0], frame, room])
    assert res.unfamiliar == [False, True, True], (res.familiarity, res.familiarity_threshold)
    assert res.familiarity[1] > res.familiarity_threshold > res.familiarity[0]
    assert res.warning and WARNING in res.warning and "images 1, 2" in res.warning
    # a typical test render is familiar: most of them under the dev threshold
    flags = g.rank("a couch", list(test[:8])).unfamiliar
    assert sum(flags) <= 2, flags
    assert g.rank("a couch", [test[0]]).warning is None
    # the reference is cached in the store and read back unchanged
    cached = list((store.root / "cache" / "familiarity").glob(f"{r.run_id}-couch.npz"))
    assert len(cached) == 1
    again = Grounder.load(store, r.run_id, "couch").familiarity
    assert again.threshold == g.familiarity.threshold
    np.testing.assert_array_equal(again.bank, g.familiarity.bank)
    # the bank holds the last conv stage's per-channel mean and sd of every train view
    assert again.bank.shape == (len(couch.views_of("train")), 2 * g.hbeonet.config.conv_widths[-1])


def _two_pass_features(net, images) -> np.ndarray:
    """The familiarity features as the query computed them before issue 40: the images
    preprocessed again and a second pass through the conv stages."""
    import torch

    from training.object.preprocess import preprocess_depth
    c = net.config
    h = torch.from_numpy(np.concatenate([preprocess_depth(d, c.image_size, c.margin, c.depth_scale)
                                         for d in images]))
    out = []
    with torch.inference_mode():
        for module in net.conv:
            h = module(h)
            if isinstance(module, torch.nn.MaxPool2d):
                out.append(torch.cat([h.mean((2, 3)), h.flatten(2).std(2)], 1).numpy())
        out.append(net.fc(h.flatten(1)).numpy())
    return out[F.LAYER]


def test_one_pass_query_scores_as_the_two_pass_one(tiny_run, couch, monkeypatch):
    """Issue 40: one HBEONet pass per query serves the coefficients and the familiarity
    features, each image is preprocessed once, and the scores are today's."""
    import torch

    from training.object import preprocess
    store, r = tiny_run
    g = Grounder.load(store, r.run_id, "couch")
    test = couch.depth[couch.views_of("test")].astype(np.float32)
    images = [test[0], on_plane(test[:1])[0], box_room(4.0, 6.0, 1.2)]
    want = F.score(g.familiarity, _two_pass_features(g.hbeonet, images))
    passes, prep = [], []
    hook = g.hbeonet.conv[0].register_forward_hook(lambda *a: passes.append(1))   # first conv
    real = preprocess.preprocess_depth
    monkeypatch.setattr(preprocess, "preprocess_depth",   # count the images, not the calls
                        lambda d, *a, **k: prep.append(len(d) if np.ndim(d) == 3 else 1) or real(d, *a, **k))
    try:
        res = g.rank("a couch with arms", images)
    finally:
        hook.remove()
    assert len(passes) == 1 and sum(prep) == len(images)
    np.testing.assert_allclose(res.familiarity, want, rtol=1e-5, atol=1e-6)
    # and the coefficients of that pass are the network's own forward
    c = g.hbeonet.config
    x = torch.from_numpy(np.concatenate([real(d, c.image_size, c.margin, c.depth_scale) for d in images]))
    with torch.inference_mode():
        coeffs, layers = g.hbeonet.forward_features(x)
        np.testing.assert_array_equal(coeffs.numpy(), g.hbeonet(x).numpy())
    assert len(layers) == len(c.conv_widths) + 1


def test_a_damaged_cache_is_rebuilt(tiny_run):
    store, r = tiny_run
    Grounder.load(store, r.run_id, "couch")
    path = store.root / "cache" / "familiarity" / f"{r.run_id}-couch.npz"
    expected = F.Reference.from_file(path).threshold
    path.write_bytes(b"not an npz")
    assert F.Reference.from_file(path) is None
    assert Grounder.load(store, r.run_id, "couch").familiarity.threshold == expected


def test_cli_query_prints_the_warning(tiny_run, couch, tmp_path):
    store, r = tiny_run
    test = couch.depth[couch.views_of("test")].astype(np.float32)
    np.save(tmp_path / "render.npy", test[0])
    np.save(tmp_path / "frame.npy", on_plane(test[:1])[0])
    proc = run_cli("evaluation", "query", "--run", r.run_id, "--class", "couch", "--text",
                   "a couch", str(tmp_path / "render.npy"), str(tmp_path / "frame.npy"),
                   "--units", "scene", store=store)
    assert proc.returncode == 0, proc.stderr
    warnings = [line for line in proc.stdout.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "frame.npy" in warnings[0] and WARNING in warnings[0], proc.stdout
    assert "familiarity" in proc.stdout and "UNFAMILIAR" in proc.stdout
    proc = run_cli("evaluation", "query", "--run", r.run_id, "--class", "couch", "--text",
                   "a couch", str(tmp_path / "render.npy"), "--units", "scene", "--json",
                   store=store)
    out = json.loads(proc.stdout)
    assert out["unfamiliar"] == [False] and out["warning"] is None
    assert out["familiarity"][0] <= out["familiarity_threshold"]


def test_study_prints_the_auroc_table(tiny_run, tmp_path):
    store, r = tiny_run
    args = ["study", "familiarity", "--run", r.run_id, "--class", "couch",
            "--docs", str(tmp_path / "docs")]
    if (SHARED / "real" / "depth").is_dir():
        args += ["--real", str(SHARED / "real")]
    proc = run_cli("evaluation", *args, store=store)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = {m.group(1).strip(): float(m.group(2)) for m in
            re.finditer(r"^\| ([^|]+?)\s+\| \d+\s+\| ([0-9.]+)\s+\|", proc.stdout, re.M)}
    assert rows["whole-room-like: test render on a background plane"] >= 0.9, proc.stdout
    assert rows["whole-room-like: empty box room"] >= 0.9, proc.stdout
    assert "partial-view top-1" in proc.stdout and "| all " in proc.stdout
    # the run trained couches only; the snapshot's other classes are still inputs to refuse
    # (they were left out: the study read the run's classes, not the snapshot's)
    for other in ("airplane", "car"):
        assert 0.0 <= rows[f"other class: {other} test renders"] <= 1.0, proc.stdout
    if "--real" in args:
        assert rows["real: Kinect frame, unmasked (whole room)"] >= 0.9, proc.stdout
    # the generated page holds the same tables, and the index lists it
    page = (tmp_path / "docs" / "familiarity-couch.md").read_text()
    assert page.startswith("<!-- generated by `python -m evaluation study familiarity")
    assert f"## Run {r.run_id}" in page and "AUROC, Mahalanobis, same features" in page
    assert "whole-room-like: empty box room" in page and "partial-view top-1" in page
    assert "familiarity-couch.md" in (tmp_path / "docs" / "index.md").read_text()


def test_study_without_a_run_id_is_a_usage_error(tiny_run):
    proc = run_cli("evaluation", "study", "familiarity", "--run", ",", "--class", "couch",
                   store=tiny_run[0])
    assert proc.returncode != 0 and "--run: at least one run id" in proc.stderr


@pytest.fixture(scope="module")
def evaluated(tiny_run):
    """``tiny_run`` after ``evaluate_run`` (once for the module: the Ground page lists only
    evaluated runs, and the published rows are checked)."""
    from evaluation.evaluate import evaluate_run
    store, r = tiny_run
    evaluate_run(store, r, log=lambda *a: None)
    return tiny_run


def test_ground_page_shows_the_warning(evaluated, couch, tmp_path):
    """The Ground page, in a real browser, on the tiny run published by the evaluation: a whole
    frame uploaded beside a test render gets the plain warning, naming the file."""
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    from test_app_browser import ARGS, CHROMIUM, serve
    from test_app_browser_ground import upload_on_ground
    if not CHROMIUM.exists():
        pytest.skip("Debian chromium is not installed at /usr/bin/chromium")
    from playwright.sync_api import sync_playwright

    from app.services.common import open_store
    store, r = evaluated                          # results.runs published: the page lists it
    open_store(store.root)                        # the app's own tables
    test = couch.depth[couch.views_of("test")].astype(np.float32)
    np.save(tmp_path / "render.npy", test[0])
    np.save(tmp_path / "whole-frame.npy", on_plane(test[:1])[0])
    with serve(store.root, tmp_path) as url, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, headless=True)
        try:
            page = upload_on_ground(browser, {"url": url}, "fam-w1", "a couch with arms",
                                    [tmp_path / "render.npy", tmp_path / "whole-frame.npy"])
            page.get_by_role("button", name="Rank").click()
            page.get_by_text("best match").wait_for()
            page.get_by_text(f"whole-frame.npy: {WARNING}").wait_for()
            # the page is drawn element by element: wait for both ranked images' captions
            # (regression: read after the first one, under load, it held one "familiarity")
            page.wait_for_function(
                "() => (document.body.innerText.match(/· familiarity/g) || []).length >= 2")
            body = page.inner_text("body")
            assert f"render.npy: {WARNING}" not in body
            assert body.count("· familiarity") == 2 and body.count("familiarity") >= 3, body
        finally:
            browser.close()


def test_evaluation_publishes_per_object_familiarity(evaluated):
    """``evaluate_run`` adds 'partial-view' rows of model 'familiarity': the test objects' mean
    score and the share of them whose views are all under the dev threshold; and 'full-view'
    ones for their shapes' reconstruction."""
    from evaluation import results
    store, r = evaluated
    m = results.read(store, "metrics", r.run_id)
    rows = m[(m["model"] == "familiarity") & (m["condition"] == "partial-view")].set_index("metric")
    n_test = len(load_class(r.snapshot(), "couch").objects_in("test"))
    assert rows.loc["familiar", "n"] == rows.loc["familiarity", "n"] == n_test
    assert 0.0 <= rows.loc["familiar", "value"] <= 1.0
    assert 0.0 < rows.loc["familiarity", "value"] < 10.0   # dev-typical scale (a dev render ~ 1)
    # and 'full-view' rows: the test objects' shape familiarity (BEO reconstruction error)
    shape = m[(m["model"] == "familiarity") & (m["condition"] == "full-view")].set_index("metric")
    assert shape.loc["familiar", "n"] == shape.loc["familiarity", "n"] == n_test
    assert 0.0 <= shape.loc["familiar", "value"] <= 1.0
    assert 0.0 < shape.loc["familiarity", "value"] < 10.0


def test_evaluation_without_a_reference_logs_and_goes_on(tiny_run, couch):
    """A run whose own snapshot is gone (the reference cannot be built) gets no familiarity
    rows and a log line saying why, instead of an evaluation that fails."""
    from evaluation.evaluate import Rows, familiarity_metrics
    from training.runs import Run
    store, r = tiny_run
    gone = Run(store, {**r.manifest, "snapshot": "gone-v9", "run_id": "f" * 16})
    out, logs = Rows(gone.run_id, []), []
    familiarity_metrics(out, gone, couch, logs.append)
    assert out.rows == [] and len(logs) == 1 and "no familiarity rows" in logs[0]
    assert "gone-v9" in logs[0], logs



def test_shape_reference_known_answer():
    """Full-view familiarity: score = (1 - IoU) / the dev objects' median (1 - IoU), threshold
    the 99th percentile of the dev scores (an observed one)."""
    dev = np.array([0.99, 0.98, 0.97, 0.96, 0.90])     # 1 - IoU: .01 .02 .03 .04 .10
    ref = F.fit_shape_reference(dev)
    assert ref.dev_median == pytest.approx(0.03) and ref.n_dev == 5
    np.testing.assert_allclose(F.shape_scores(ref, [0.97, 0.7, 1.0]), [1.0, 10.0, 0.0])
    assert ref.threshold == pytest.approx(0.10 / 0.03)   # the worst dev object, with 5 of them
    with pytest.raises(F.FamiliarityError, match="no dev objects"):
        F.fit_shape_reference(np.zeros(0))



def test_on_plane_takes_evenly_spaced_renders():
    """The study's whole-room-like set: at most MAX_SET renders, spread over all of them (review
    finding: the first ones were a few objects' lowest views), each centred on a plane 3x its
    size just behind the object."""
    from evaluation.studies.familiarity import MAX_SET
    renders = np.zeros((MAX_SET + 100, 4, 4), np.float32)
    renders[:, 1:3, 1:3] = np.arange(len(renders), dtype=np.float32)[:, None, None] + 1.0
    out = on_plane(renders)
    assert len(out) == MAX_SET and out[0].shape == (12, 12)
    centres = [float(o[5, 5]) for o in out]
    assert centres[0] == 1.0 and centres[-1] == float(len(renders))
    assert out[0][0, 0] == pytest.approx(1.5)       # the plane: 0.5 behind the object


def test_the_flag_rule_counts_a_nan_score_as_unfamiliar():
    """``unfamiliar``: above the threshold or not a number; at the threshold is familiar."""
    assert F.unfamiliar(np.array([1.0, 2.0, 3.0, np.nan]), 2.0).tolist() == [False, False, True, True]


def test_study_scores_a_bounded_number_of_test_renders(tiny_run, monkeypatch, capsys):
    """Regression: the study read every test render of the class at once (112,000 at 600 views
    per couch, 7 GB); it now scores at most ``MAX_TEST``, evenly spaced over the objects."""
    from evaluation.studies import familiarity as study
    store, r = tiny_run
    monkeypatch.setattr(study, "MAX_TEST", 5)
    assert study.main(["--run", r.run_id, "--class", "couch"], store=store) == 0
    out = capsys.readouterr().out
    n = re.search(r"^\| test renders \(in distribution\)\s+\| (\d+)\s+\|", out, re.M)
    assert n and int(n.group(1)) == 5, out[-3000:]
