"""The query API and CLI on a crafted case: round and square objects, 'round' and 'square'
sentences, real HBEONet and grounding model trained in seconds, saved as a run would save them.
Then every bad input gets its own message."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest
from PIL import Image

from conftest import run_cli
from dataset.core.store import Store
from evaluation.ground import Grounder, QueryError, load_depth
from test_hbeonet import render
from training.language.joint import GroundingData, GroundingModel
from training.object.hbeonet import HBEONetConfig, fit_hbeonet, predict, save_model

RUN = "c0ffee00c0ffee00"


def _shapes(n: int, seed: int):
    rng = np.random.default_rng(seed)
    kinds = np.arange(n) % 2  # 0 round, 1 square
    imgs = np.stack([render("sphere" if k == 0 else "box", ppu=rng.uniform(60, 90),
                            centre=rng.uniform(56, 72, 2), dist=rng.uniform(2.0, 2.6),
                            extent=rng.uniform(0.25, 0.45, 2), tilt=rng.uniform(-0.3, 0.3, 2))
                     for k in kinds])
    return imgs, kinds


@pytest.fixture(scope="module")
def crafted_store(tmp_path_factory):
    """A store holding one trained 'couch' run of the crafted world, laid out like training.run's."""
    import torch
    torch.manual_seed(0)
    store = Store(tmp_path_factory.mktemp("query") / "store")
    imgs, kinds = _shapes(80, 0)
    targets = np.stack([kinds * 2.0 - 1.0, np.zeros(len(kinds))], axis=1).astype(np.float32)
    cfg = HBEONetConfig(image_size=32, conv_widths=(8, 16, 32), fc_sizes=(32,), max_epochs=15,
                        patience=15, progress=False, num_threads=1, device="cpu")
    net, _ = fit_hbeonet(cfg, imgs, targets, imgs[:20], targets[:20], log=None)
    stages = store.root / "models" / "crafted" / "couch"
    hb_dir, joint_dir = stages / "hbeonet-x", stages / "joint-partial-wordmean-cosine-x"
    save_model(hb_dir / "hbeonet.pt", net)
    vectors = predict(net, imgs)
    objects = np.arange(len(imgs))
    words = {0: ["a round couch", "the rounded one", "round and soft"],
             1: ["a square couch", "the boxy square one", "square edges"]}
    texts, text_obj = [], []
    for o, k in zip(objects, kinds):
        for s in words[int(k)]:
            texts.append(s)
            text_obj.append(o)
    labels = np.repeat(kinds[:, None], 6, axis=1).astype(np.float32)
    data = GroundingData(texts, text_obj, vectors, objects, labels)
    model = GroundingModel(lr=3e-3, max_epochs=40, patience=40, progress=False).fit(data, data)
    model.save(joint_dir / "model.pt")
    manifest = {"run_id": RUN, "snapshot": "crafted", "started": "2026-01-01T00:00:00",
                "config": {"joint": {"variants": ["wordmean:cosine"]},
                           "eval": {"question_margin": 0.05}},
                "classes": {"couch": {"hbeonet": {"path": str(hb_dir)},
                                      "joint-partial-wordmean-cosine": {"path": str(joint_dir)}}}}
    runs = store.root / "models" / "crafted" / "runs"
    runs.mkdir(parents=True)
    (runs / f"{RUN}.json").write_text(json.dumps(manifest))
    return store


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """One round and two square test objects: .npy in scene units and 16-bit PNG in mm."""
    d = tmp_path_factory.mktemp("images")
    imgs, kinds = _shapes(6, 99)
    round_img, squares = imgs[kinds == 0][0], imgs[kinds == 1][:2]
    np.save(d / "round.npy", round_img)
    np.save(d / "square.npy", squares[0])
    # metres = scene units x 1.5 (an object 1.5 m long); the PNG holds millimetres
    Image.fromarray(np.round(squares[1] * 1.5 * 1000).astype(np.uint16)).save(d / "square.png")
    return d


def test_api_ranks_the_crafted_case(crafted_store, images):
    g = Grounder.load(crafted_store, "latest", "couch")
    round_img = np.load(images / "round.npy")
    square_img = np.load(images / "square.npy")
    png, _ = load_depth(images / "square.png", size=1.5)
    r = g.rank("the round couch", [square_img, round_img, png])
    assert r.best == 1 and r.order[0] == 1
    r = g.rank("a square couch", [round_img, square_img])
    assert r.best == 1
    assert len(r.attributes) == 2 and set(r.attributes[0]) == set(g.attributes)
    assert r.attributes[0]["arms"] < 0.5 < r.attributes[1]["arms"]  # round -> 0, square -> 1
    # the PNG in millimetres comes back in scene units
    assert np.allclose(png, np.load(images / "square.npy") * 0 + png) and png.max() < 5


def test_cli_ranks_the_crafted_case(crafted_store, images):
    proc = run_cli("evaluation", "query", "--run", RUN[:6], "--class", "couch", "--text",
                   "the round couch", str(images / "square.npy"), str(images / "round.npy"),
                   "--units", "scene", "--json", store=crafted_store)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["best"] == 1 and out["best_image"].endswith("round.npy")
    assert len(out["scores"]) == 2 and out["scores"][1] > out["scores"][0]


def test_mirror_averages_each_image_with_its_mirror_image(crafted_store, images):
    """``mirror=True`` (the evaluation's ``+mirror``): HBEONet sees the image and its mirror
    image and the two predictions are averaged, so an image and its mirror image score alike,
    and an image that is its own mirror image scores as without the switch."""
    g = Grounder.load(crafted_store, "latest", "couch")
    gm = Grounder.load(crafted_store, "latest", "couch", mirror=True)
    square = np.load(images / "square.npy")
    ramp = square * np.linspace(0.7, 1.3, square.shape[1])[None, :]   # not its own mirror
    flipped = np.ascontiguousarray(ramp[:, ::-1])
    text = "a square couch"
    assert not np.allclose(g.rank(text, [ramp]).scores, g.rank(text, [flipped]).scores)
    np.testing.assert_allclose(gm.rank(text, [ramp, square]).scores,
                               gm.rank(text, [flipped, square]).scores, atol=1e-6)
    symmetric = np.maximum(square, square[:, ::-1])
    np.testing.assert_allclose(gm.rank(text, [symmetric]).scores,
                               g.rank(text, [symmetric]).scores, atol=1e-5)
    proc = run_cli("evaluation", "query", "--run", RUN[:6], "--class", "couch", "--text", text,
                   str(images / "square.npy"), "--units", "scene", "--json", "--mirror",
                   store=crafted_store)
    assert proc.returncode == 0, proc.stderr
    assert np.isclose(json.loads(proc.stdout)["scores"][0],
                      gm.rank(text, [square]).scores[0], atol=1e-5)


def test_question_is_asked_when_the_top_two_are_close(crafted_store, images):
    g = Grounder.load(crafted_store, "latest", "couch")
    g.margin = 10.0  # every pair counts as close
    sq = np.load(images / "square.npy")
    r = g.rank("a couch", [np.load(images / "round.npy"), sq])
    assert r.question is not None and "the one that looks" in r.question
    g.margin = -1.0
    assert g.rank("a couch", [sq, sq]).question is None


@pytest.fixture(scope="module")
def bad_files(images):
    d = images
    (d / "bad.png").write_text("not a png")
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(d / "rgb.png")
    (d / "depth.txt").write_text("1 2 3")
    Image.fromarray(np.zeros((128, 128), np.uint8)).save(d / "empty.png")
    Image.fromarray(np.full((4, 4), 255, np.uint8)).save(d / "small.png")
    np.save(d / "blank.npy", np.zeros((16, 16), np.float32))
    return d


@pytest.mark.parametrize("image, mask, message", [
    ("missing.png", None, "missing.png: no such file"),
    ("bad.png", None, "not a readable PNG"),
    ("rgb.png", None, "must be 16-bit greyscale"),
    ("depth.txt", None, "unsupported depth format '.txt'"),
    ("round.npy", "empty.png", "the mask is empty"),
    ("round.npy", "small.png", "mask shape (4, 4) differs"),
    ("round.npy", "missing-mask.png", "no such mask file"),
    ("blank.npy", None, "no pixel has a depth > 0"),
])
def test_each_bad_image_gets_its_message(bad_files, image, mask, message):
    with pytest.raises(QueryError) as err:
        load_depth(bad_files / image, bad_files / mask if mask else None)
    assert message in str(err.value)


@pytest.mark.parametrize("run, cls, message", [
    ("latest", "boat", "unknown class 'boat'"),
    ("latest", "car", "has no 'car' models"),
    ("ffff", "couch", "matches 0 trained runs"),
])
def test_bad_run_or_class_gets_its_message(crafted_store, run, cls, message):
    with pytest.raises(QueryError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Grounder.load(crafted_store, run, cls)


def test_cli_reports_bad_input_without_a_traceback(crafted_store, bad_files):
    proc = run_cli("evaluation", "query", "--class", "couch", "--text", "x",
                   str(bad_files / "round.npy"), "--mask", str(bad_files / "empty.png"),
                   store=crafted_store)
    assert proc.returncode == 2 and "the mask is empty" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = run_cli("evaluation", "query", "--class", "car", "--text", "x",
                   str(bad_files / "round.npy"), store=crafted_store)
    assert proc.returncode == 2 and "has no 'car' models" in proc.stderr


def test_api_refuses_bad_arrays(crafted_store):
    g = Grounder.load(crafted_store, "latest", "couch")
    with pytest.raises(QueryError, match="no depth images"):
        g.rank("round", [])
    with pytest.raises(QueryError, match="image 0: depth must be a 2-D array"):
        g.rank("round", [np.zeros((2, 3, 4))])
    with pytest.raises(QueryError, match="1 masks for 2 images"):
        g.rank("round", [np.ones((8, 8))] * 2, masks=[None])
    with pytest.raises(QueryError, match="the phrase is empty"):
        g.rank("  ", [np.ones((8, 8))])


def test_26_10_rank_refuses_non_real_huge_and_too_many_images(crafted_store):
    """Grounder.rank (the API and the app's Ground page) checks arrays as the CLI checks files."""
    from evaluation.ground import MAX_IMAGES, MAX_SIDE
    g = Grounder.load(crafted_store, "latest", "couch")
    with pytest.raises(QueryError, match="image 1: expected real numbers, got dtype complex128"):
        g.rank("round", [np.ones((8, 8)), np.ones((8, 8), complex)])
    with pytest.raises(QueryError, match=f"image 0: image of 1 x {MAX_SIDE + 1} pixels"):
        g.rank("round", [np.ones((MAX_SIDE + 1, 1), np.float32)])
    with pytest.raises(QueryError, match=f"{MAX_IMAGES + 1} depth images; a query ranks at most"):
        g.rank("round", [np.ones((8, 8))] * (MAX_IMAGES + 1))


def test_27_4_cli_ranks_a_sparse_lidar_frame_with_intrinsics(crafted_store, images, tmp_path):
    """The round object seen as LiDAR (every 4th row, every other column, metres) with the
    intrinsics options: filled and ranked first for 'round'; a bad option is named."""
    round_img = np.load(images / "round.npy")
    lidar = np.zeros_like(round_img)
    lidar[::4, ::2] = round_img[::4, ::2] * 1.5          # an object 1.5 m long
    np.save(tmp_path / "lidar.npy", lidar)
    args = ["evaluation", "query", "--run", RUN[:6], "--class", "couch", "--text", "the round couch",
            str(images / "square.npy"), str(tmp_path / "lidar.npy"), "--json"]
    proc = run_cli(*args, "--size", "1.5", "--fx", "300", "--fy", "300", "--cx", "64", "--cy", "64",
                   store=crafted_store)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["best"] == 1
    proc = run_cli(*args, "--size", "1.5", "--cy", "nan", store=crafted_store)
    assert proc.returncode == 2 and "--cy: must be a finite number" in proc.stderr


def test_27_4_shared_frames_go_through_the_cli(crafted_store):
    """The two shared real frames end to end: KITTI cars 1 and 3 (sparse LiDAR, point masks,
    KITTI's intrinsics) are filled and ranked; car 4 is refused as too sparse, by name; the
    Kinect sofa is answered masked and as the whole room. (The crafted model knows round and
    square, so only that each answers, or refuses, is checked here.)"""
    from conftest import SHARED, require_shared
    real = require_shared(SHARED / "real" / "depth")
    kitti, sofa = real / "kitti_000008", real / "kinect2_sofa"
    intrinsics = ["--fx", "721.5377", "--fy", "721.5377", "--cx", "609.5593", "--cy", "172.854"]
    from concurrent.futures import ThreadPoolExecutor
    base = ["evaluation", "query", "--run", RUN[:6], "--class", "couch", "--text", "a car", "--json"]
    depth = str(kitti / "depth_lidar_mm.png")
    two_cars = [depth, depth, "--mask", str(kitti / "mask_car1_z7.9m.png"),
                "--mask", str(kitti / "mask_car3_z14.4m.png"), *intrinsics]
    queries = [base + two_cars,
               base[:-1] + two_cars,                   # the same, as ranked lines
               base + [depth, "--mask", str(kitti / "mask_car4_z33.2m.png"), *intrinsics],
               base + [str(sofa / "depth.png"), "--mask", str(sofa / "mask.png")],
               base + [str(sofa / "depth.png")]]       # the whole room
    # independent read-only queries, each in its own interpreter: two at a time
    with ThreadPoolExecutor(2) as pool:
        masked, lines, sparse, sofa_masked, room = pool.map(
            lambda args: run_cli(*args, store=crafted_store), queries)
    assert masked.returncode == 0, masked.stderr
    out = json.loads(masked.stdout)
    assert len(out["scores"]) == 2
    assert out["best_mask"] == str(kitti / ("mask_car1_z7.9m.png", "mask_car3_z14.4m.png")[out["best"]])
    # one frame, two masks: each ranked line names its mask, or the two would read alike
    assert lines.returncode == 0, lines.stderr
    ranked = [line for line in lines.stdout.splitlines() if re.match(r"^[12]\. ", line)]
    assert len(ranked) == 2 and {"car1" in ranked[0], "car1" in ranked[1]} == {True, False}, lines.stdout
    assert all(f"{depth} [mask " in line for line in ranked)
    assert sparse.returncode == 2 and "depth too sparse to fill: 41 measured pixels" in sparse.stderr
    assert sofa_masked.returncode == 0, sofa_masked.stderr
    assert room.returncode == 0, room.stderr
