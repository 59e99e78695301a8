"""training.run on the tiny demo snapshot: every stage, results in the store, resumability."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from dataset import snapshot
from dataset.snapshot.sql import run_sql
from dataset.core.store import Store
from evaluation.evaluate import model_name
from training import config as C
from training import run, runs
from training.data import load_class
from training.language.fit import fit_joint_stage, fit_monolithic_stage
from training.object.fit import fit_hbeonet_stage
from training.object.hbeonet import mirror_averaged, predict
from training.runs import load_beo, load_grounding, open_run, run_manifest

FAST = {"beo": {"n_components": 6}, "hbeonet": {"max_epochs": 2},
        "joint": {"max_epochs": 6, "patience": 3, "variants": ["wordmean:cosine", "minilm:infonce"],
                  "transfer_hbeonet": ["all", "frontal"]},
        "monolithic": {"max_epochs": 1}}


@pytest.fixture(scope="module")
def trained(tiny_demo, tmp_path_factory):
    """One full run (train + evaluate) on a copy of the tiny demo store."""
    from evaluation.evaluate import evaluate_run
    src, _ = tiny_demo
    store = Store(tmp_path_factory.mktemp("run") / "store")
    shutil.copytree(src.root, store.root)
    cfg = C.resolve("demo", {**FAST, "snapshot": "demo-v1"})
    snap = snapshot.load("demo-v1", store)
    logs = []
    manifest = run.train(cfg, snap, log=logs.append)
    tables = evaluate_run(store, open_run(store, manifest["run_id"]), log=logs.append)
    return store, snap, cfg, manifest, tables, logs


def test_class_data_shapes(tiny_demo):
    store, _ = tiny_demo
    data = load_class(snapshot.load("demo-v1", store), "car")
    n = len(data.object_ids)
    assert data.voxels.shape == (n, 32, 32, 32)
    assert data.depth.shape[0] == len(data.view_object) == len(data.view_label) == n * 8
    assert set(data.split) <= {"train", "dev", "test"} and (data.split == "train").any()
    assert data.labels.shape == (n, 6) and len(data.sentences) == 10 * n
    assert data.attributes[0] == "long_short"


def test_every_stage_is_trained_and_saved(trained):
    store, _, cfg, manifest, _, logs = trained
    for cls, stages in manifest["classes"].items():
        expected = {"beo", "hbeonet", "hbeonet-frontal", "mono-all", "mono-frontal"} | {
            f"joint-{c}-{v.replace(':', '-')}" for c in C.CONDITIONS for v in cfg.joint.variants
        } | {f"joint-transfer-allviews-{v.replace(':', '-')}" for v in cfg.joint.variants}
        assert set(stages) == expected
        assert not any(s["reused"] for s in stages.values())
        for s in stages.values():
            stage = json.loads((Path(s["path"]) / runs.STAGE_META).read_text())
            assert stage["fingerprint"] == s["fingerprint"] and Path(s["path"]).parent.name == cls
    assert run_manifest(store, manifest["run_id"][:6])["run_id"] == manifest["run_id"]


def test_models_load_without_retraining(trained, tiny_demo):
    store, snap, _, manifest, _, _ = trained
    beo, net, meta = load_beo(store, "car", manifest["run_id"])
    assert meta["snapshot"] == "demo-v1"
    data = load_class(snap, "car")
    coeffs = beo.transform(data.X()[:4])
    assert coeffs.shape == (4, beo.components_.shape[0])
    a = predict(net, data.depth[:4])
    assert a.shape == coeffs.shape and np.allclose(a, predict(load_beo(store, "car")[1], data.depth[:4]))
    g = load_grounding(store, "car", manifest["run_id"], "full")
    e, p = g.embed_objects(coeffs)
    assert e.shape == (4, 64) and p.shape == (4, 6)


def test_mirror_switch_averages_an_image_with_its_mirror_image(trained):
    """``+mirror``: HBEONet's prediction for the drawn views, averaged with its prediction for
    the mirror image; other views keep their stored prediction."""
    store, snap, _, manifest, _, _ = trained
    r = open_run(store, manifest["run_id"])
    net = r.hbeonet("car")
    depth = load_class(snap, "car").depth[:6].astype(np.float32)
    stored = r.predictions("car")[:6]
    np.testing.assert_allclose(predict(net, depth), stored, atol=1e-5)
    out = mirror_averaged(net, depth, stored, np.array([[1, 4], [4, 4]]))
    flipped = predict(net, np.ascontiguousarray(depth[[1, 4], :, ::-1]))
    np.testing.assert_allclose(out[[1, 4]], (stored[[1, 4]] + flipped) / 2, atol=1e-5)
    assert not np.allclose(out[[1, 4]], stored[[1, 4]], atol=1e-6)   # a car is not its mirror
    np.testing.assert_array_equal(out[[0, 2, 3, 5]], stored[[0, 2, 3, 5]])
    # A left-right symmetric image is its own mirror image: the average changes nothing.
    symmetric = np.maximum(depth, depth[..., ::-1])
    plain = predict(net, symmetric)
    np.testing.assert_allclose(mirror_averaged(net, symmetric, plain, np.arange(6)), plain,
                               atol=1e-5)
    # The query's form (a list of images of any size) averages the same way.
    np.testing.assert_allclose(mirror_averaged(net, list(depth[[1, 4]])), out[[1, 4]], atol=1e-5)


def test_results_are_in_the_store_and_answer_sql(trained):
    store, _, cfg, manifest, tables, _ = trained
    rid = manifest["run_id"]
    df = run_sql(store, f"SELECT class, condition, model, value, ci_low, ci_high, n FROM "
                        f"results.metrics WHERE run_id = '{rid}' AND metric = 'top1'")
    conds = set(df["condition"])
    assert conds == {"full-view", "partial-view", "view-transfer"}
    models = set(df["model"])
    assert {"joint:wordmean:cosine", "joint:minilm:infonce", "monolithic", "attribute-only",
            "chance", "joint:wordmean:cosine+multiview"} <= models
    assert {"yardstick:minilm-lr+true-labels", "yardstick:tfidf-lr+true-labels",
            "yardstick:minilm-lr+true-labels:ties-win"} <= models
    # View-transfer both ways: the language model on the all-view HBEONet's vectors (the
    # paper's) and on the frontal HBEONet's, every variant, single image and multi-view, each
    # also with HBEONet averaged over the image and its mirror image.
    frontal = df[df["model"].str.contains("+frontal-hbeonet", regex=False)]
    assert set(frontal["condition"]) == {"view-transfer"}
    assert len(frontal) == 4 * len(cfg.joint.variants) * df["class"].nunique()
    views = ("", "+multiview", "+mirror", "+mirror+multiview")
    transfer = set(df[df["condition"] == "view-transfer"]["model"])
    assert {model_name(v) + h + s for v in cfg.joint.variants
            for h in ("", "+frontal-hbeonet") for s in views} <= transfer
    partial = set(df[df["condition"] == "partial-view"]["model"])
    assert {model_name(v) + s for v in cfg.joint.variants for s in views} <= partial
    assert not any("+mirror" in m for m in df[df["condition"] == "full-view"]["model"])
    real = df[df["model"] != "chance"]
    assert ((real["ci_low"] <= real["value"]) & (real["value"] <= real["ci_high"])).all()
    assert (df["n"] > 0).all()
    trials = run_sql(store, f"SELECT count(*) AS n, sum(CAST(correct AS INT)) AS k FROM "
                            f"results.trials WHERE run_id = '{rid}'")
    assert trials["n"].iloc[0] > 0
    # Each trial's `correct` is the top-1 hit under the same tie rule as the metric.
    agree = run_sql(store, f"""
        SELECT m.model, m.condition, m.class, m.value, avg(CAST(t.correct AS DOUBLE)) AS rate
        FROM results.metrics m JOIN results.trials t USING (run_id, class, condition, model)
        WHERE m.run_id = '{rid}' AND m.metric = 'top1' GROUP BY ALL""")
    assert len(agree) > 10 and np.allclose(agree["value"], agree["rate"])
    runs = run_sql(store, "SELECT run_id, snapshot, code_version, wall_seconds FROM results.runs")
    assert list(runs["run_id"]) == [rid] and runs["wall_seconds"].iloc[0] > 0
    f1 = tables["metrics"][tables["metrics"]["metric"] == "f1_weighted:depth"]
    # classes x (full, partial, transfer on two HBEONets) x variants x attributes
    assert len(f1) == 3 * 4 * 2 * 6
    iou = tables["metrics"][tables["metrics"]["metric"] == "iou"]
    assert {"beo", "hbeonet", "nearest-neighbour"} <= set(iou["model"])


def test_second_identical_run_trains_nothing(trained):
    store, snap, cfg, manifest, _, _ = trained
    logs = []
    again = run.train(cfg, snap, log=logs.append)
    assert again["run_id"] == manifest["run_id"]
    assert all(s["reused"] for c in again["classes"].values() for s in c.values())
    assert any("nothing to train" in line for line in logs)
    # a changed language setting retrains only the language stages
    other = C.update(cfg, {"joint": {"max_epochs": 7}})
    changed = run.train(other, snap, log=lambda *_: None)
    assert changed["run_id"] != manifest["run_id"]
    for stages in changed["classes"].values():
        for name, s in stages.items():
            assert s["reused"] == (not name.startswith("joint-")), name
    # view-transfer on the all-view HBEONet only: a subset of the first run, nothing trains
    paper = run.train(C.update(cfg, {"joint": {"transfer_hbeonet": ["all"]}}), snap,
                      log=lambda *_: None)
    for cls, stages in paper["classes"].items():
        assert "hbeonet-frontal" not in stages and all(s["reused"] for s in stages.values())
        assert set(stages) == set(manifest["classes"][cls]) - {
            "hbeonet-frontal", *(runs.joint_stage("transfer", v, "frontal")
                                 for v in cfg.joint.variants)}


def test_full_view_noise_variant_is_its_plain_model_trained_once(trained, tmp_path):
    """Regression: ':noise' perturbs only HBEONet's vectors, yet full-view 'X:noise' trained and
    stored a second copy of 'X' (the default and benchmark variants hold both forms of
    'minilm:cosine'). It is one stage now, scored under both names, and an older run's separate
    full-view ':noise' stage is still found under either name."""
    from evaluation.evaluate import evaluate_run
    store = Store(tmp_path / "store")
    shutil.copytree(trained[0].root, store.root)
    cfg = C.update(trained[2], {"conditions": ["full"], "joint": {
        "variants": ["wordmean:cosine", "wordmean:cosine:noise"]}}).validate()
    snap = snapshot.load("demo-v1", store)
    assert runs.joint_stage("full", "wordmean:cosine:noise") == "joint-full-wordmean-cosine"
    assert runs.joint_stage("partial", "wordmean:cosine:noise") == \
        "joint-partial-wordmean-cosine-noise"
    logs = []
    manifest = run.train(cfg, snap, log=logs.append)
    for cls, stages in manifest["classes"].items():
        assert [n for n in stages if n.startswith("joint-")] == ["joint-full-wordmean-cosine"]
        assert all(s["reused"] for s in stages.values()), cls  # the first run's model, reused
    evaluate_run(store, open_run(store, manifest["run_id"]), log=logs.append)
    top1 = run_sql(store, f"SELECT class, model, value FROM results.metrics WHERE run_id = "
                          f"'{manifest['run_id']}' AND metric = 'top1' AND model LIKE 'joint:%'")
    by = top1.pivot(index="class", columns="model", values="value")
    assert len(by) == 3 and (by["joint:wordmean:cosine"] == by["joint:wordmean:cosine:noise"]).all()

    # An older run held the same model as 'joint-full-wordmean-cosine-noise'.
    path = runs.manifest_path(store, "demo-v1", manifest["run_id"])
    old = json.loads(path.read_text())
    for stages in old["classes"].values():
        stages["joint-full-wordmean-cosine-noise"] = stages.pop("joint-full-wordmean-cosine")
    path.write_text(json.dumps(old))
    coeffs = np.zeros((2, load_beo(store, "car", manifest["run_id"])[0].components_.shape[0]))
    emb = [load_grounding(store, "car", manifest["run_id"], "full", v).embed_objects(coeffs)[0]
           for v in cfg.joint.variants]
    assert np.array_equal(emb[0], emb[1])
    with pytest.raises(KeyError, match="joint-full-minilm-cosine"):
        load_grounding(store, "car", manifest["run_id"], "full", "minilm:cosine:noise")


def test_view_transfer_models_are_found_by_the_hbeonet_they_read(trained):
    """A run from before the switch holds only the frontal-HBEONet models, under the plain
    stage name; they are scored as '+frontal-hbeonet', never as the all-view (paper's) rows."""
    from evaluation.evaluate import _sources
    _, _, cfg, manifest, _, _ = trained
    stages = manifest["classes"]["car"]
    assert _sources("transfer", stages, cfg) == [("all", ""), ("frontal", "+frontal-hbeonet")]
    old = {k: v for k, v in stages.items() if "allviews" not in k}
    assert _sources("transfer", old, cfg) == [("frontal", "+frontal-hbeonet")]
    assert _sources("partial", stages, cfg) == [("all", "")]
    assert runs.joint_stage("transfer", "minilm:cosine:noise", "all") == \
        "joint-transfer-allviews-minilm-cosine-noise"
    with pytest.raises(ValueError, match="transfer_hbeonet"):
        C.update(cfg, {"joint": {"transfer_hbeonet": ["side"]}}).validate()


def test_cli_flags_toml_and_errors(tiny_demo, tmp_path):
    src, _ = tiny_demo
    store = Store(tmp_path / "store")
    shutil.copytree(src.root, store.root)
    toml = tmp_path / "run.toml"
    toml.write_text('[hbeonet]\nmax_epochs = 1\n[joint]\nmax_epochs = 2\n'
                    'variants = ["wordmean:cosine"]\n[monolithic]\nenabled = false\n')
    proc = run_cli("training.run", "--snapshot", "demo-v1", "--class", "couch", "--config",
                   str(toml), "--conditions", "full", "--beo.n-components", "3", store=store)
    assert proc.returncode == 0, proc.stderr
    assert "Retrieval among 3" in proc.stdout and "joint:wordmean:cosine" in proc.stdout
    m = run_manifest(store)
    assert m["config"]["beo"]["n_components"] == 3 and m["config"]["hbeonet"]["max_epochs"] == 1
    assert set(m["classes"]["couch"]) == {"beo", "joint-full-wordmean-cosine"}
    bad = run_cli("training.run", "--snapshot", "v404", store=store)
    assert bad.returncode == 2 and "not found" in bad.stderr
    bad = run_cli("training.run", "--snapshot", "demo-v1", "--joint.variants", "bert:cosine",
                  store=store)
    assert bad.returncode == 2 and "joint variant 'bert:cosine'" in bad.stderr
    bad = run_cli("training.run", "--snapshot", "demo-v1", "--class", "boat", store=store)
    assert bad.returncode == 2 and "no class ['boat']" in bad.stderr


def test_snapshot_without_voxels_is_refused_clearly(tmp_path):
    from dataset.sources.amt import import_amt
    from test_snapshot import _make_amt
    store = Store(tmp_path / "store")
    import_amt(_make_amt(tmp_path / "amt"), store)
    snapshot.create(store, "v1")
    proc = run_cli("training.run", "--snapshot", "v1", store=store)
    assert proc.returncode == 1 and "no car objects with both voxels and depth views" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_report_with_figures_and_comparison(trained):
    from evaluation.report import write_report
    store, _, _, manifest, _, _ = trained
    rid = manifest["run_id"]
    path = write_report(store, rid, compare=rid[:8])
    text = path.read_text()
    assert "Retrieval among three" in text and "| joint:wordmean:cosine" in text
    assert f"Compared with run {rid}" in text and "Examples: couch" in text
    for png in ("retrieval.png", "attributes.png", "examples_couch.png"):
        assert (path.parent / png).stat().st_size > 5000, png
    proc = run_cli("evaluation", "report", "--run", "latest", "--no-examples", store=store)
    assert proc.returncode == 0, proc.stderr
    assert "paper's Table II" in proc.stdout and "paper's Table I" in proc.stdout


def test_example_voxels_are_drawn_with_the_faces_axes3d_voxels_draws():
    """The report's voxel panels are one collection of exposed faces (``Axes3D.voxels`` makes
    one collection per voxel and took seconds a panel): the same faces, wound the same way
    (so shaded the same), and the same axis limits."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d import art3d, axes3d

    from evaluation.report import _draw_voxels, _voxel_faces
    grid = np.random.default_rng(0).random((7, 6, 5)) < 0.4
    grid[1:5, 1:4, 1:4] = True
    drawn = []

    class Spy(art3d.Poly3DCollection):
        def __init__(self, verts, *args, **kwargs):
            drawn.extend(np.asarray(v, float).tolist() for v in verts)
            super().__init__(verts, *args, **kwargs)

    fig = plt.figure()
    ref = fig.add_subplot(121, projection="3d")
    with pytest.MonkeyPatch.context() as m:
        m.setattr(axes3d.art3d, "Poly3DCollection", Spy)
        ref.voxels(grid, facecolors="tab:blue", edgecolor="none")
    ours = fig.add_subplot(122, projection="3d")
    _draw_voxels(ours, grid, "tab:blue")
    faces = sorted(map(str, _voxel_faces(grid).tolist()))
    assert drawn and sorted(map(str, drawn)) == faces
    assert [ref.get_xlim3d(), ref.get_ylim3d(), ref.get_zlim3d()] == \
        [ours.get_xlim3d(), ours.get_ylim3d(), ours.get_zlim3d()]
    assert len(ours.collections) == 1
    plt.close(fig)


def test_views_per_object_cap(tiny_demo):
    store, _ = tiny_demo
    data = load_class(snapshot.load("demo-v1", store), "couch")
    rows = data.views_of("train", None, 3)
    counts = np.bincount(data.view_object[rows])
    assert set(counts[data.objects_in("train")]) == {3} and counts[data.objects_in("test")].sum() == 0
    assert (data.views_of("train", None, 3) == rows).all()
    assert (data.views_of("train", None, 3, seed=1) != rows).any()


def test_capped_views_cover_every_elevation_not_the_first_stored(tiny_demo):
    """Regression: the cap took each object's first N stored views, and the renderer stores
    them along a spiral (elevation rising with the index), so HBEONet at 10 of 20 views never
    saw a view above 19 degrees and erred twice as much on the highest test views."""
    store, _ = tiny_demo
    data = load_class(snapshot.load("demo-v1", store), "couch")
    elev = data.view_angles[:, 1]
    first = np.searchsorted(data.view_object, data.view_object, side="left")
    position = np.arange(len(elev)) - first
    per = int(np.bincount(data.view_object).min())
    assert np.corrcoef(position, elev)[0, 1] > 0.9, "the stored order is no longer a spiral"
    rows = data.views_of("train", None, per // 2)
    high = elev[rows] > np.median(elev)
    assert 0.3 < high.mean() < 0.7, f"{high.mean():.0%} of capped views are high ones"


def test_corrupt_voxel_blob_stops_training_with_its_digest_and_a_fix(tiny_demo, tmp_path):
    """A flipped byte in one grid: `error:` naming digest, object and the job that repairs it."""
    import shutil

    from conftest import run_cli
    from dataset.core.store import Store
    store = Store(tmp_path / "store")
    shutil.copytree(tiny_demo[0].root, store.root)
    snap = snapshot.load("demo-v1", store)
    voxels = snap.table("voxels")
    objects = snap.table("objects").set_index("object_id")["class"]
    oid, digest = next((o, b) for o, b in zip(voxels.object_id, voxels.blob) if objects[o] == "car")
    path = store.blob_path(digest)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    proc = run_cli("training.run", "--snapshot", "demo-v1", "--store", str(store.root),
                   "--class", "car", "--hbeonet.max-epochs", "1")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    err = proc.stderr.strip()
    assert err.startswith("error: ") and digest in err and oid in err and "corrupt" in err
    assert "python -m dataset voxelize --resolution 32" in err
    # the hint is true: the job recomputes the grid, and the snapshot verifies again
    fix = run_cli("dataset", "voxelize", "--resolution", "32", "--workers", "1", store=store,
                  check=True)
    assert "1 of 1 objects done" in fix.stdout
    again = load_class(snapshot.load("demo-v1", store), "car")
    assert oid in again.object_ids and store.get_blob(digest, verify=True)


def test_app_ground_page_ranks_with_the_trained_run(trained, monkeypatch):
    """The app's Ground page on a real run: ranked candidates with scores and attributes."""
    from streamlit.testing.v1 import AppTest

    from app import services
    from conftest import REPO
    store = trained[0]
    monkeypatch.setenv("GBEO_STORE", str(store.root))
    at = AppTest.from_file(str(REPO / "app" / "pages" / "6_Ground.py"), default_timeout=120)
    at.session_state["principal"] = services.Principal("W1", "annotator")
    at.run()
    assert not at.exception, at.exception
    at.selectbox[1].set_value("couch")
    at.run()
    at.text_input[0].input("a long couch with arms")
    at.run()
    at = [b for b in at.button if b.label == "Rank"][0].click().run()
    assert not at.exception, at.exception
    ranked = [m.value for m in at.markdown if "score" in str(m.value)]
    assert len(ranked) == 3 and sum("best match" in r for r in ranked) == 1
    assert any("arms" in str(c.value) for c in at.caption)


def test_help_shows_each_default_once(capsys):
    """Regression: argparse's defaults formatter appended '(default: None)' to every derived
    flag, next to the real default the field gives."""
    with pytest.raises(SystemExit) as exit_:
        run.main(["--help"])
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "default: None" not in text and "default: False" not in text
    assert "--joint.lr LR (default 0.0001, before the preset; > 0 and <= 1: Adam moves" in text
    assert "--store DIR" in text and "--config FILE" in text


def test_a_copied_store_loads_its_own_models(trained, tmp_path, monkeypatch):
    """Regression: manifests held the stage paths as the run saw them (relative to the folder it
    started in when the store was `./store`), so `bench_query --store other/store` or a moved
    store looked for models that were not there."""
    from evaluation.ground import Grounder
    store = trained[0]
    manifest = json.loads(next(runs.models_dir(store).glob("*/runs/*.json")).read_text())
    on_disk = [s["path"] for st in manifest["classes"].values() for s in st.values()]
    assert on_disk and all(not Path(p).is_absolute() and p.startswith("models/") for p in on_disk)
    copy = Store(tmp_path / "elsewhere" / "store")
    shutil.copytree(store.root, copy.root)
    monkeypatch.chdir(tmp_path)
    m = run_manifest(copy)
    paths = [Path(s["path"]) for st in m["classes"].values() for s in st.values()]
    assert all(p.is_dir() and copy.root.resolve() in p.parents for p in paths)
    assert load_grounding(copy, "couch") is not None
    assert Grounder.load(copy, "latest", "couch") is not None


def test_monolithic_cnn_has_its_own_views_per_object_cap(tiny_demo, tmp_path):
    """The demo gives HBEONet every view but the monolithic CNN 8: its cap is its own."""
    from training.language.minilm import SentenceVectors
    store, _ = tiny_demo
    snap = snapshot.load("demo-v1", store)
    data = load_class(snap, "couch")
    cfg = C.update(C.resolve("demo", {**FAST, "snapshot": "demo-v1"}),
                   {"hbeonet": {"max_views": 0}, "monolithic": {"max_views": 2}})
    info = fit_monolithic_stage(cfg, data, None, SentenceVectors(tmp_path / "cache"), tmp_path)
    assert info["train_images"] == 2 * len(data.objects_in("train"))
    assert runs.read_grounding(tmp_path).config.batch_size == cfg.monolithic.batch_size


def test_hbeonet_attribute_weight_trains_in_the_attribute_metric(tiny_demo, tmp_path):
    """`--hbeonet.attribute-weight`: the stage's HBEONet is trained in the metric built from
    the training objects' ratings, and still stores predictions in BEO coefficient units."""
    import torch

    from training.object.hbeonet import attribute_metric, load_model, metric_basis
    store, _ = tiny_demo
    data = load_class(snapshot.load("demo-v1", store), "couch")
    coeffs = np.random.default_rng(0).normal(size=(len(data.object_ids), 4)).astype(np.float32)
    cfg = C.resolve("demo", {**FAST, "snapshot": "demo-v1"}, {"hbeonet": {"attribute_weight": 1.5}})
    assert cfg.hbeonet.attribute_weight == 1.5
    for bad in (-1.0, float("nan")):  # refused, not silently the plain loss
        with pytest.raises(ValueError, match="attribute_weight"):
            C.resolve("demo", flags={"hbeonet": {"attribute_weight": bad}})
    fit_hbeonet_stage(cfg, data, coeffs, None, tmp_path, "test")
    net, _ = load_model(next(tmp_path.glob("*.pt")), device="cpu")
    train = data.objects_in("train")
    _, inverse = metric_basis(attribute_metric(coeffs[train], data.soft_labels()[train], 1.5), 4)
    np.testing.assert_allclose(net.output_basis.numpy(), inverse, atol=1e-5)
    assert not torch.allclose(net.output_basis, torch.eye(4), atol=1e-3)
    np.testing.assert_array_equal(runs.read_predictions(tmp_path),
                                  predict(net, data.depth).astype(np.float32))


def test_soft_variant_trains_on_rescaled_mean_ratings(tiny_demo, tmp_path, monkeypatch):
    """`:soft` is one more variant: its own stage, attribute targets (mean - 1) / 4 from the
    snapshot's object_stats, where the paper recipe gets the binarized labels."""
    from training.language.joint import GroundingModel
    from training.language.minilm import SentenceVectors
    store, _ = tiny_demo
    snap = snapshot.load("demo-v1", store)
    data = load_class(snap, "couch")
    stats = snap.table("object_stats")
    stats = stats[stats["class"] == "couch"].set_index(["object_id", "attribute"])["mean"]
    oid, attr = data.object_ids[3], data.attributes[2]
    assert data.ratings[3, 2] == pytest.approx(stats[(oid, attr)])
    soft = data.soft_labels()
    assert soft[3, 2] == pytest.approx((stats[(oid, attr)] - 1) / 4)
    decided = data.ratings != 3
    assert ((soft[decided] > 0.5) == (data.labels[decided] == 1)).all()
    assert C.parse_variant("minilm:cosine:noise:soft") == ("minilm", "cosine", True, True)
    for bad in ("wordmean:cosine:soft:soft", "wordmean:cosine:hard"):
        with pytest.raises(ValueError, match="joint variant"):
            C.parse_variant(bad)
    # Regression: modifier order once gave one model two stage names (two trainings, two rows).
    spelled = C.resolve("demo", {"joint": {"variants": ["wordmean:cosine:soft:noise"]}})
    assert spelled.joint.variants == ("wordmean:cosine:noise:soft",)
    with pytest.raises(ValueError, match="more than once"):
        C.resolve("demo", {"joint": {"variants": ["minilm:cosine:soft:noise",
                                                  "minilm:cosine:noise:soft"]}})
    seen = {}
    fit = GroundingModel.fit
    monkeypatch.setattr(GroundingModel, "fit", lambda self, train, *a, **k: (
        seen.setdefault(self.desc, train.labels), fit(self, train, *a, **k))[1])
    cfg = C.resolve("demo", {**FAST, "snapshot": "demo-v1"})
    coeffs = np.zeros((len(data.object_ids), 3), np.float32)
    for variant in ("wordmean:cosine", "wordmean:cosine:soft"):
        fit_joint_stage(cfg, data, "full", variant, coeffs, None,
                            SentenceVectors(tmp_path / "cache"), tmp_path / variant)
    assert np.array_equal(seen["[couch] joint full wordmean:cosine"], data.labels, equal_nan=True)
    assert np.array_equal(seen["[couch] joint full wordmean:cosine:soft"], soft, equal_nan=True)
    assert runs.joint_stage("full", "wordmean:cosine:soft") == "joint-full-wordmean-cosine-soft"


def test_attribute_only_baseline_reads_a_binarized_variant():
    """Regression: the baseline took the first variant's heads; with ':soft' first it scored
    near chance (car 40.5) though nothing about attribute matching had changed."""
    from evaluation.evaluate import attribute_only_variant
    assert attribute_only_variant(["wordmean:cosine", "wordmean:infonce:soft"]) == 0
    assert attribute_only_variant(["wordmean:infonce:soft", "minilm:cosine:noise"]) == 1
    assert attribute_only_variant(["wordmean:infonce:soft"]) is None


def test_dev_trials_for_choosing_hyper_parameters_never_touch_test(tiny_demo):
    """The dev-sweep study scores on the evaluation's protocol over the dev split only."""
    from evaluation.evaluate import build_condition, descriptions_of
    store, _ = tiny_demo
    data = load_class(snapshot.load("demo-v1", store), "couch")
    cfg = C.resolve("demo", {**FAST, "snapshot": "demo-v1"})
    dev = build_condition("full", data, cfg, descriptions_of(data, "dev"), split="dev")
    test = build_condition("full", data, cfg, descriptions_of(data, "test"))
    assert set(data.split[dev.object_rows.ravel()]) == {"dev"}
    assert set(data.split[test.object_rows.ravel()]) == {"test"}
    dev_ids = {data.object_ids[o] for o in data.objects_in("dev")}
    assert set(dev.trials["object_id"]) <= dev_ids and len(dev.trials) > 0


def test_rating_inputs_fill_an_unknown_rating_with_its_attribute_mean(tiny_demo):
    """The ratings oracle's object input (the dev-sweep and ceiling studies)."""
    import dataclasses
    store, _ = tiny_demo
    data = load_class(snapshot.load("demo-v1", store), "couch")
    ratings = np.tile(np.array([[1.0, 2.0, 3.0, 4.0, 5.0, 2.0]], np.float32),
                      (len(data.object_ids), 1))
    ratings[1] = [5.0, 4.0, 3.0, 2.0, 1.0, np.nan]
    ratings[2, 0] = np.nan
    got = dataclasses.replace(data, ratings=ratings).rating_inputs()
    n = len(ratings)
    assert got.dtype == np.float32 and not np.isnan(got).any()
    assert np.isclose(got[2, 0], (5.0 + (n - 2) * 1.0) / (n - 1))
    assert np.isclose(got[1, 5], 2.0) and np.array_equal(got[1, :5], ratings[1, :5])
    assert np.array_equal(got[3], ratings[3])


def test_a_full_view_only_run_loads_for_scoring_and_querying(trained, tmp_path):
    """Regression (issue 27.2): load_beo and Grounder.load raised KeyError: no stage 'hbeonet'
    for a run trained full-view only. It loads now; a query says plainly why it cannot rank
    depth images. Also `--no-eval`: the command trains and publishes nothing."""
    from evaluation import results
    from evaluation.ground import Grounder, QueryError
    store = Store(tmp_path / "store")
    shutil.copytree(trained[0].root, store.root)
    proc = run_cli("training.run", "--snapshot", "demo-v1", "--class", "couch", "--conditions",
                   "full", "--monolithic.enabled", "false", "--no-eval", "--beo.n-components", "6",
                   "--hbeonet.max-epochs", "2", "--joint.max-epochs", "6", "--joint.patience", "3",
                   "--joint.variants", "wordmean:cosine", store=store)
    assert proc.returncode == 0, proc.stderr
    manifest = run_manifest(store)
    assert set(manifest["classes"]["couch"]) == {"beo", "joint-full-wordmean-cosine"}
    assert all(s["reused"] for s in manifest["classes"]["couch"].values())
    assert manifest["run_id"] not in set(results.read(store, "runs").get("run_id", []))
    beo, net, m = load_beo(store, "couch", manifest["run_id"])
    assert net is None and m["run_id"] == manifest["run_id"] and beo.components_.shape[0] > 0
    g = Grounder.load(store, manifest["run_id"], "couch")
    assert g.hbeonet is None and g.model.encoder == "wordmean"
    with pytest.raises(QueryError, match="full-view only"):
        g.rank("a long couch", [np.ones((32, 32), np.float32)])


def test_ctrl_c_during_the_evaluation_exits_130_and_publishes_nothing(trained, tmp_path):
    """`python -m training.run` evaluates in a child process; Ctrl-C there (a terminal sends it
    to the whole group) stops both with exit 130, keeps the trained run, publishes no table."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from conftest import REPO
    from test_interrupts import _children
    store = Store(tmp_path / "store")
    shutil.copytree(trained[0].root, store.root, ignore=shutil.ignore_patterns("results"))
    toml = tmp_path / "run.toml"
    toml.write_text('[beo]\nn_components = 6\n[hbeonet]\nmax_epochs = 2\n[joint]\nmax_epochs = 6\n'
                    'patience = 3\nvariants = ["wordmean:cosine", "minilm:infonce"]\n'
                    'transfer_hbeonet = ["all", "frontal"]\n[monolithic]\nmax_epochs = 1\n')
    proc = subprocess.Popen([sys.executable, "-m", "training.run", "--store", str(store.root),
                             "--snapshot", "demo-v1", "--config", str(toml)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:   # the evaluation has started
        if _children(proc.pid):
            break
        time.sleep(0.1)
    time.sleep(3)
    os.killpg(proc.pid, signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("Ctrl-C did not stop the evaluation")
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "is kept" in err and "python -m evaluation" in err, err
    assert not (Path(store.root) / "tables" / "results").exists()
    assert run_manifest(store)["run_id"] == trained[3]["run_id"]     # the run itself is kept
