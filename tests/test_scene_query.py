"""The scene query (issue 36.2): a frame's candidates ranked through the masked single-image
path (the same scores), several phrases from one segmentation, and the CLI's --scene/--out."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest
from PIL import Image

from conftest import run_cli
from evaluation.ground import Grounder, QueryError, load_depth
from evaluation.scenes import synthetic
from test_query import RUN, crafted_store  # noqa: F401  (the trained crafted run)

CAM = synthetic.camera((240, 320))
BOXES = [synthetic.Box(-0.7, 3.0, (1.9, 0.85, 0.9), 0.3),
         synthetic.Box(0.9, 3.6, (0.9, 0.8, 0.85), -0.5),
         synthetic.Box(0.5, 2.2, (0.09, 0.1, 0.09))]


@pytest.fixture(scope="module")
def frame():
    return synthetic.frame(BOXES, (240, 320), CAM)


def test_scene_scores_are_the_masked_single_image_queries(crafted_store, frame, tmp_path):  # noqa: F811
    depth, _ = frame
    g = Grounder.load(crafted_store, "latest", "couch")
    r = g.rank_scene("the round couch", depth, CAM)
    assert len(r.ranked) == 2 and r.best in r.ranked
    assert r.scores[r.best] == max(r.scores[i] for i in r.ranked)
    np.save(tmp_path / "frame.npy", depth)
    for i in r.ranked:   # each as `query FRAME --mask MASK --size S --fx ...` would read it
        Image.fromarray(r.candidates[i].mask.astype(np.uint8) * 255).save(tmp_path / f"m{i}.png")
        img, mask = load_depth(tmp_path / "frame.npy", tmp_path / f"m{i}.png", fx=CAM.fx,
                               size=r.candidates[i].scale_m, fy=CAM.fy, cx=CAM.cx, cy=CAM.cy)
        single = g.rank("the round couch", [img], [mask])
        assert single.scores[0] == pytest.approx(r.scores[i], abs=1e-5)
        assert single.attributes[0] == pytest.approx(r.attributes[i], abs=1e-5)
    aside = [i for i in range(len(r.candidates)) if i not in r.ranked]
    assert aside and all(r.scores[i] is None and r.candidates[i].reason for i in aside)


def test_several_phrases_share_one_segmentation(crafted_store, frame, monkeypatch):  # noqa: F811
    from evaluation.scenes import query
    depth, _ = frame
    g = Grounder.load(crafted_store, "latest", "couch")
    calls = []
    real = query.find_candidates
    monkeypatch.setattr(query, "find_candidates", lambda *a, **k: calls.append(1) or real(*a, **k))
    both = g.rank_scene(["the round couch", "a square couch"], depth, CAM)
    assert len(calls) == 1 and [r.text for r in both] == ["the round couch", "a square couch"]
    for r in both:
        alone = g.rank_scene(r.text, depth, CAM)
        assert all(alone.scores[i] == pytest.approx(r.scores[i]) for i in r.ranked)
        assert alone.best == r.best


def test_a_frame_with_no_object_of_the_class_size_is_refused(crafted_store):  # noqa: F811
    depth, _ = synthetic.frame([BOXES[2]], (240, 320), CAM)
    g = Grounder.load(crafted_store, "latest", "couch")
    with pytest.raises(QueryError, match="no candidate of a couch's size"):
        g.rank_scene("the round couch", depth, CAM)


def test_cli_scene_prints_the_candidates_and_out_draws_the_frame(crafted_store, frame, tmp_path):  # noqa: F811
    depth, _ = frame
    png = tmp_path / "frame.png"
    Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(png)
    out = tmp_path / "picture.png"
    # no intrinsics: a Kinect's field of view, stated (the synthetic camera's, 62.7 degrees)
    proc = run_cli("evaluation", "query", "--run", RUN[:6], "--class", "couch", "--text",
                   "the round couch", "--scene", str(png), "--out", str(out), store=crafted_store)
    assert proc.returncode == 0, proc.stderr
    assert "assuming a Kinect's field of view" in proc.stderr
    assert "2 candidates of a couch's size, 1 set aside" in proc.stdout
    assert "best: candidate" in proc.stdout and "outside a couch's" in proc.stdout
    # the size in metres, the longest side the image is divided by, the score, per candidate
    assert re.search(r" m \(longest side \d+\.\d\d m\)  score ", proc.stdout), proc.stdout
    with Image.open(out) as im:
        assert im.size == (320, 240) and im.format == "PNG"
    intr = ["--fx", str(CAM.fx), "--fy", str(CAM.fy), "--cx", str(CAM.cx), "--cy", str(CAM.cy)]
    proc = run_cli("evaluation", "query", "--run", RUN[:6], "--class", "couch", "--text",
                   "the round couch", "--scene", str(png), *intr, "--json", store=crafted_store)
    got = json.loads(proc.stdout)
    assert got["best"] is not None and len(got["candidates"]) == 3
    assert sum(c["set_aside"] is not None for c in got["candidates"]) == 1
    assert all(c["longest_side_m"] >= c["size_m"][0] * 0.5 > 0 for c in got["candidates"])


@pytest.mark.parametrize("extra, message", [
    (["a.png"], "--scene takes one frame"),
    (["--size", "2"], "each candidate's size is estimated"),
    (["--out", "/no/such/folder/p.png"], "no such folder"),
])
def test_cli_scene_refusals(crafted_store, frame, tmp_path, extra, message):  # noqa: F811
    depth, _ = frame
    png = tmp_path / "frame.png"
    Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(png)
    proc = run_cli("evaluation", "query", "--run", RUN[:6], "--class", "couch", "--text", "x",
                   "--scene", str(png), *extra, store=crafted_store)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr
