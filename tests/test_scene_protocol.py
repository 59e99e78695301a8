"""Issue 36.3, the scene protocol: each partial-view trial's three candidates rendered in one
depth frame on a floor (``dataset.geometry.scene``), segmented and ranked
(``evaluation.scenes.protocol``), scored on the same trials as the per-image protocol.

Geometry is checked on boxes whose answer is known (heights above the floor, pixels hidden by a
nearer box); the end-to-end case trains a tiny couch run on the app's snapshot (three test
couches, so a trial exists) and scores three scene trials through ``evaluate_run``."""
from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest
import trimesh

from dataset.geometry.scene import Scene, SceneConfig, occlusion_shares, render_scene
from evaluation.protocol import sample_trials
from evaluation.scenes.protocol import (MATCH_IOU, SCENE, ScenePlan, match_clusters,
                                        nominal_size_m, scene_trials)


TINY = {"snapshot": "app-v1", "classes": ["couch"], "conditions": ["partial"],
        "beo": {"n_components": 2}, "hbeonet": {"max_epochs": 2},
        "joint": {"max_epochs": 2, "patience": 1, "variants": ["wordmean:cosine"]},
        "monolithic": {"enabled": False}}


def _box(extents=(0.6, 1.0, 0.4)):
    """A unit-cube-normalized box (longest side 1), canonical frame."""
    b = trimesh.creation.box(extents=extents)
    return np.asarray(b.vertices), np.asarray(b.faces)


def _points(scene: Scene, mask: np.ndarray) -> np.ndarray:
    """Camera-frame points (metres) of ``mask``'s pixels, back-projected with the scene's
    OpenCV-convention intrinsics (pixel centres at integers)."""
    fx, fy, cx, cy = scene.intrinsics
    v, u = np.nonzero(mask)
    z = scene.depth[v, u].astype(np.float64)
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)


def test_scene_objects_stand_on_the_floor_at_their_size():
    """Every pixel is an object, the floor or nothing; the floor's pixels lie on one plane, and
    each box's pixels rise from it to the box's height in metres (0.4 of a 2 m longest side)."""
    cfg = SceneConfig(size_jitter=0.0, max_occlusion=0.0)
    scene = render_scene([_box(), _box()], 2.0, np.random.default_rng(3), cfg)
    assert scene.depth.shape == (480, 640) and scene.depth.dtype == np.float32
    assert scene.intrinsics == (525.0, 525.0, 319.5, 239.5)
    assert set(np.unique(scene.labels)) == {Scene.BACKGROUND, Scene.FLOOR, 0, 1}
    assert (scene.depth[scene.labels == Scene.BACKGROUND] == 0).all()
    assert (scene.depth[scene.labels != Scene.BACKGROUND] > 0).all()
    floor = _points(scene, scene.floor)
    centre = floor.mean(axis=0)
    normal = np.linalg.svd(floor - centre, full_matrices=False)[2][-1]
    normal *= -np.sign(normal[1])                 # up: toward the camera's -y (image up)
    assert np.abs((floor - centre) @ normal).max() < 1e-3 * np.abs(floor[:, 2]).max()
    # The camera's elevation is the angle between its optical axis and the floor.
    elevation = np.degrees(np.arcsin(abs(normal[2])))
    assert cfg.elevation_deg[0] - 0.1 <= elevation <= cfg.elevation_deg[1] + 0.1
    for i in range(2):
        height = (_points(scene, scene.masks[i]) - centre) @ normal
        assert height.max() == pytest.approx(0.4 * 2.0, abs=0.01)
        assert height.min() > -0.01
    # nothing hides anything: each visible mask is its whole silhouette
    assert (scene.masks == scene.alone).all() and (scene.occlusion == 0).all()


def test_occlusion_is_the_share_of_the_silhouette_the_others_hide():
    cfg = SceneConfig(spacing=(0.3, 0.6), depth_jitter=1.0, min_occlusion=0.1,
                      max_occlusion=0.6, max_attempts=400)
    scene = render_scene([_box(), _box(), _box()], 1.5, np.random.default_rng(0), cfg)
    visible, alone = scene.masks, scene.alone
    assert (visible <= alone).all()               # a visible pixel is one of its own
    by_hand = 1 - visible.reshape(3, -1).sum(1) / alone.reshape(3, -1).sum(1)
    np.testing.assert_allclose(scene.occlusion, by_hand)
    assert 0.1 <= scene.occlusion.max() <= 0.6
    hidden = int(np.argmax(scene.occlusion))
    lost = alone[hidden] & ~visible[hidden]
    # each hidden pixel shows another box, nearer than the hidden box would be there
    assert np.isin(scene.labels[lost], [i for i in range(3) if i != hidden]).all()
    assert occlusion_shares(np.zeros((1, 4, 4), bool), np.zeros((1, 4, 4), bool))[0] == 1.0


def test_impossible_layouts_are_refused_in_bounded_attempts():
    cfg = SceneConfig(min_occlusion=0.9, max_occlusion=0.95, max_attempts=5)
    with pytest.raises(ValueError, match=r"no scene layout of 3 objects .* in 5 attempts"):
        render_scene([_box()] * 3, 2.0, np.random.default_rng(0), cfg)
    with pytest.raises(ValueError, match="SceneConfig.max_occlusion"):
        SceneConfig(max_occlusion=2.0)
    with pytest.raises(ValueError, match="normalized"):
        render_scene([(np.asarray(_box()[0]) * 100, _box()[1])], 2.0, np.random.default_rng(0))


def test_same_description_same_scene():
    plan = ScenePlan()
    from evaluation.scenes.protocol import render_trial
    meshes = {"a": _box(), "b": _box((1.0, 0.5, 0.5)), "c": _box((0.8, 1.0, 0.3))}
    one = render_trial("r1", ["a", "b", "c"], meshes, 2.0, plan)
    two = render_trial("r1", ["a", "b", "c"], meshes, 2.0, plan)
    other = render_trial("r2", ["a", "b", "c"], meshes, 2.0, plan)
    assert np.array_equal(one.depth, two.depth)
    assert not np.array_equal(one.depth, other.depth)


def test_scene_trials_are_the_per_image_trials():
    """Same response ids, descriptions, candidate triples and target indices, in the same
    order; a capped subset keeps that order and does not depend on the layout seed."""
    pool = pd.DataFrame({"object_id": [f"o{i}" for i in range(6)], "class": "couch"})
    desc = pd.DataFrame({"response_id": [f"r{i}" for i in range(20)],
                         "object_id": [f"o{i % 6}" for i in range(20)], "class": "couch",
                         "text": [f"sentence {i}" for i in range(20)]})
    per_image = sample_trials(desc, pool, seed=4)
    scenes = scene_trials(per_image)
    cols = ["response_id", "text", "candidates", "target_index"]
    pd.testing.assert_frame_equal(scenes[cols], per_image[cols])
    sub = scene_trials(per_image, max_trials=7, seed=4)
    assert len(sub) == 7
    pos = [list(per_image["response_id"]).index(r) for r in sub["response_id"]]
    assert pos == sorted(pos)
    merged = sub.merge(per_image, on="response_id", suffixes=("", "_img"))
    assert (merged["candidates"] == merged["candidates_img"]).all()
    assert (merged["target_index"] == merged["target_index_img"]).all()
    with pytest.raises(ValueError, match="lack columns"):
        scene_trials(per_image.drop(columns=["candidates"]))


def test_a_cluster_finds_an_object_at_half_iou():
    objects = np.zeros((2, 4, 4), bool)
    objects[0, :2] = True                        # 8 pixels
    objects[1, 2:] = True
    half = np.zeros((4, 4), bool)
    half[0] = True                               # IoU 4/8 with object 0
    less = np.zeros((4, 4), bool)
    less[2, :3] = True                           # IoU 3/8 with object 1
    match, iou = match_clusters([less, half], objects)
    assert MATCH_IOU == 0.5
    assert list(match) == [1, -1] and iou == pytest.approx([0.5, 0.375])
    assert list(match_clusters([], objects)[0]) == [-1, -1]
    assert nominal_size_m("couch") == pytest.approx(np.sqrt(0.6 * 4.5))


@pytest.fixture(scope="module")
def tiny_scene_run(app_template, tmp_path_factory):
    """(store, run): a partial-view couch run trained in seconds on a copy of the app's
    snapshot (three test couches, so each test description makes one trial)."""
    from dataset import snapshot
    from dataset.core.store import Store
    from training import config as C
    from training import run
    from training.runs import open_run
    store = Store(tmp_path_factory.mktemp("scenes") / "store")
    shutil.copytree(app_template, store.root)
    manifest = run.train(C.resolve("demo", TINY),
                         snapshot.load("app-v1", store), log=lambda *a: None)
    return store, open_run(store, manifest["run_id"])


def test_scene_condition_is_scored_beside_the_per_image_one(tiny_scene_run):
    """``evaluate_run(scenes=...)`` publishes 'scene' rows with the run's other conditions:
    top-1 of each partial-view model and its per-image top-1 on the same trials, segmentation
    recall and the share lost to it; its trial rows are the partial-view ones, row for row."""
    from evaluation import results
    from evaluation.evaluate import evaluate_run
    store, r = tiny_scene_run
    evaluate_run(store, r, log=lambda *a: None, scenes=ScenePlan(max_trials=2))
    m = results.read(store, "metrics", r.run_id)
    assert {"partial-view", SCENE} <= set(m["condition"])
    s = m[m["condition"] == SCENE].set_index(["model", "metric"])
    for model in ("joint:wordmean:cosine", "joint:wordmean:cosine+mirror"):
        assert s.loc[(model, "top1"), "n"] == s.loc[(model, "top1_per_image"), "n"] == 2
        assert 0.0 <= s.loc[(model, "top1"), "value"] <= 1.0
    seg = s.loc["segmentation"]
    assert seg.loc["recall", "n"] == 6 and seg.loc["target_recall", "n"] == 2
    assert seg.loc["lost_to_segmentation", "value"] == pytest.approx(
        1 - seg.loc["target_recall", "value"])
    assert seg.loc["occlusion_max", "value"] <= ScenePlan().config.max_occlusion
    t = results.read(store, "trials", r.run_id)
    scene = t[(t["condition"] == SCENE) & (t["model"] == "joint:wordmean:cosine")]
    image = t[(t["condition"] == "partial-view") & (t["model"] == "joint:wordmean:cosine")]
    paired = scene.merge(image, on="response_id", suffixes=("", "_img"))
    assert len(paired) == len(scene) == 2
    assert (paired["text"] == paired["text_img"]).all()
    assert all(list(a) == list(b) for a, b in zip(paired["candidates"], paired["candidates_img"]))
    assert (paired["target_index"] == paired["target_index_img"]).all()
    per_image = image.set_index("response_id").loc[scene["response_id"], "correct"].mean()
    assert s.loc[("joint:wordmean:cosine", "top1_per_image"), "value"] == pytest.approx(per_image)
    assert (scene["correct"] == (scene["chosen"] == scene["target_index"])).all()
    from evaluation import report          # the printed report and the study pages show it
    table = report.scene_table(m)
    assert set(table["model"]) == {"joint:wordmean:cosine", "joint:wordmean:cosine+mirror"}
    assert (table["n (trials)"] == 2).all() and table["scene - image"].str.match(r"[+-]").all()


def test_each_layout_keeps_its_own_rows_and_no_evaluation_drops_them(tiny_scene_run):
    """A run's tables are replaced whole by each evaluation: a second layout
    (``--scene-occlusion``) replaced the first one's scene rows, and an evaluation without
    ``--scenes`` dropped them all. Now each layout is its own condition, and the rows of every
    scene condition an evaluation does not score are kept; the one it scores is replaced."""
    from dataclasses import replace

    from dataset.geometry.scene import SceneConfig
    from evaluation import report, results
    from evaluation.evaluate import evaluate_run
    from evaluation.scenes.protocol import is_scene, layout_label
    store, r = tiny_scene_run
    quiet = lambda *a: None  # noqa: E731
    plain = ScenePlan(max_trials=2)
    other = ScenePlan(max_trials=2, config=replace(SceneConfig(), spacing=(1.0, 1.4)))
    assert plain.condition == SCENE and other.condition == "scene:spacing=1-1.4"
    assert ScenePlan(config=SceneConfig.occluding(0.1, 0.2), noise="kinect_v1", seed=3).condition \
        == "scene:min_occlusion=0.1,noise=kinect_v1,seed=3,spacing=0.4-0.9,stagger"
    assert is_scene(other.condition) and not is_scene("partial-view")
    assert layout_label(SCENE) == "default" and layout_label(other.condition) == "spacing=1-1.4"

    def rows(table):
        t = results.read(store, table, r.run_id)
        return t[t["condition"].map(is_scene)]

    evaluate_run(store, r, log=quiet, scenes=plain)
    first = rows("metrics")
    evaluate_run(store, r, log=quiet, scenes=other)
    m, t = rows("metrics"), rows("trials")
    assert set(m["condition"]) == {SCENE, other.condition}
    pd.testing.assert_frame_equal(m[m["condition"] == SCENE].reset_index(drop=True),
                                  first.reset_index(drop=True))      # the first layout kept
    assert set(t["condition"]) == {SCENE, other.condition}
    assert (t.groupby(["condition", "model"]).size() == 2).all()     # two trials each, once
    evaluate_run(store, r, log=quiet)                                # no --scenes
    pd.testing.assert_frame_equal(rows("metrics").sort_values(list(m.columns)).reset_index(drop=True),
                                  m.sort_values(list(m.columns)).reset_index(drop=True))
    assert len(rows("trials")) == len(t)
    evaluate_run(store, r, log=quiet, scenes=plain)                  # the same layout again
    again = rows("metrics")
    assert len(again) == len(m) and not again.duplicated(["condition", "model", "metric"]).any()
    table = report.scene_table(again)
    assert list(dict.fromkeys(table["layout"])) == ["default", "spacing=1-1.4"]


def test_sensor_noise_keeps_the_ground_truth_and_its_seed():
    """``ScenePlan(noise=...)``: the frame is a sensor's (noisy, holes), the masks are the
    rendered ones, the same description gets the same noise; the CLI offers the same presets."""
    from evaluation.__main__ import build_parser
    from evaluation.scenes.protocol import NOISE, render_trial
    meshes = {"a": _box(), "b": _box((1.0, 0.5, 0.5)), "c": _box((0.8, 1.0, 0.3))}
    clean = render_trial("r1", ["a", "b", "c"], meshes, 1.5, ScenePlan())
    noisy = render_trial("r1", ["a", "b", "c"], meshes, 1.5, ScenePlan(noise="kinect_v2"))
    again = render_trial("r1", ["a", "b", "c"], meshes, 1.5, ScenePlan(noise="kinect_v2"))
    assert np.array_equal(noisy.labels, clean.labels) and np.array_equal(noisy.depth, again.depth)
    on = clean.labels >= 0
    err = np.abs(noisy.depth - clean.depth)[on & (noisy.depth > 0)]
    assert 0 < np.median(err) < 0.02                    # millimetres to centimetres at ~5 m
    assert ((noisy.depth == 0) & on).any()               # holes inside the objects
    with pytest.raises(ValueError, match="scene noise"):
        ScenePlan(noise="lidar")
    run = next(a for a in build_parser()._subparsers._group_actions[0].choices["run"]._actions
               if a.dest == "scene_noise")
    assert tuple(run.choices) == NOISE


def test_a_scene_trial_is_answered_as_the_scene_query_answers(tiny_scene_run):
    """The protocol's shortcut (one segmentation per frame, clusters cropped before ranking)
    gives the scores and the answer ``Grounder.rank_scene`` gives on the same frame."""
    from evaluation.scenes.protocol import (answer, grounders, load_meshes, render_trial,
                                            segment_trial)
    from evaluation.scenes.segment import Intrinsics
    store, r = tiny_scene_run
    snap = r.snapshot()
    objs = snap.table("objects")
    split = snap.table("splits").merge(objs, on="object_id")
    ids = sorted(split[(split["class"] == "couch") & (split["split"] == "test")]["object_id"])[:3]
    meshes = load_meshes(snap, ids)
    plan = ScenePlan()
    frame = segment_trial("t1", ids, "couch", meshes, nominal_size_m("couch"), plan)
    scene = render_trial("t1", ids, meshes, nominal_size_m("couch"), plan)
    text = "a couch with arms"
    for name, g in grounders(r, "couch", r.sentence_vectors(progress=False), True).items():
        best, order, scores, unfamiliar = answer(g, text, frame.images)
        q = g.rank_scene(text, scene.depth, Intrinsics(*scene.intrinsics))
        assert q.ranked == list(range(len(frame.images))), name
        np.testing.assert_allclose([q.scores[i] for i in q.ranked], scores, atol=1e-5)
        assert q.best == best and q.order == order
        assert [q.unfamiliar[i] for i in q.ranked] == list(unfamiliar)


def test_scene_options_of_the_run_command():
    """``run --scenes`` builds the plan from its options; without ``--scenes`` there is none,
    and an occlusion range out of order is a usage error before any work."""
    from evaluation.__main__ import _scene_plan, build_parser
    p = build_parser()
    assert _scene_plan(p.parse_args(["run", "--run", "r"])) is None
    plan = _scene_plan(p.parse_args(["run", "--run", "r", "--scenes", "--scene-trials", "0",
                                     "--scene-seed", "2", "--scene-occlusion", "0.1,0.2",
                                     "--scene-noise", "kinect_v1", "--scene-spacing", "0.4,1"]))
    assert (plan.max_trials, plan.seed, plan.noise) == (0, 2, "kinect_v1")
    assert (plan.config.min_occlusion, plan.config.max_occlusion) == (0.1, 0.2)
    assert plan.config.spacing == (0.4, 1.0) and plan.config.stagger
    from dataset.geometry.scene import SceneConfig
    assert _scene_plan(p.parse_args(["run", "--run", "r", "--scenes"])).config == SceneConfig()
    band = _scene_plan(p.parse_args(["run", "--run", "r", "--scenes", "--scene-occlusion",
                                     "0.1,0.2"])).config
    assert band == SceneConfig.occluding(0.1, 0.2) and band.stagger and band.spacing == (0.4, 0.9)
    for flag, bad in [("--scene-occlusion", b) for b in ("0.3,0.2", "0.2", "a,b", "0,1.5")] + \
            [("--scene-spacing", b) for b in ("1,0.5", "-1,1", "0.4", "0,11")]:
        with pytest.raises(SystemExit) as exit_:
            p.parse_args(["run", "--run", "r", "--scenes", flag, bad])
        assert exit_.value.code == 2


def test_an_occlusion_band_is_drawn_in_a_staggered_row():
    """Three couch-sized boxes asked to hide 10-20 % of one another: SceneConfig.occluding's
    staggered row reaches it for every seed tried, and every object's share is within the
    band's top; the default row asked the same runs out of draws (the benchmark's first
    trial: closest 4 % in 200)."""
    from dataset.geometry.scene import SceneConfig, render_scene
    couch = _box((0.45, 1.0, 0.4))
    for seed in range(4):
        sc = render_scene([couch] * 3, 1.64, np.random.default_rng(seed),
                          SceneConfig.occluding(0.1, 0.2))
        assert 0.1 <= sc.occlusion.max() <= 0.2 and (sc.occlusion <= 0.2).all(), sc.occlusion
        xs = sorted(p.x for p in sc.placements)
        assert xs[-1] - xs[0] >= 0.7 * 1.64 * 0.9   # before and behind the row's line


def test_an_occlusion_no_layout_reaches_says_how_to_reach_it():
    """Asking for 60-95 % occlusion of boxes 5-6 sizes apart: the refusal names the closest
    layout and says to stand the objects closer."""
    from dataset.geometry.scene import SceneConfig, render_scene
    box = _box()
    cfg = SceneConfig(min_occlusion=0.6, max_occlusion=0.95, spacing=(5.0, 6.0), max_attempts=3)
    with pytest.raises(ValueError, match="stand them closer .*--scene-spacing"):
        render_scene([box, box], 1.0, np.random.default_rng(0), cfg)
