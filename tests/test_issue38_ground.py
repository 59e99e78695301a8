"""Issue 38.3: Ground ranks each uploaded image once; a file uploaded twice is left out, with a
note, instead of becoming a second, identical candidate the model asks a question about."""
from __future__ import annotations

import re

import pytest

from app.services import grounding
from test_app_browser import browser  # noqa: F401  (fixture)
from test_app_browser_ground import ground_server, needs_chromium, upload_on_ground  # noqa: F401
from test_query import crafted_store, images  # noqa: F401  (fixtures)


def test_duplicate_uploads_are_found_by_content_not_name():
    got = grounding.duplicate_uploads([("a.npy", b"one"), ("b.npy", b"two"), ("a.npy", b"one"),
                                       ("copy.npy", b"one"), ("c.npy", b"three")])
    assert sorted(got) == [2, 3]
    assert got[2].startswith("a.npy: uploaded twice")
    assert got[3].startswith("copy.npy: the same file as a.npy")
    assert grounding.duplicate_uploads([("a.npy", b"x"), ("a.npy", b"y")]) == {}


@needs_chromium
def test_the_same_file_uploaded_twice_is_ranked_once(browser, ground_server, images,  # noqa: F811
                                                     tmp_path):
    again = tmp_path / "round-again.npy"
    again.write_bytes((images / "round.npy").read_bytes())
    page = upload_on_ground(browser, ground_server, "ground-dup", "the round couch",
                            [images / "round.npy", images / "square.npy", again])
    page.get_by_text("round-again.npy: the same file as round.npy; left out").wait_for()
    page.get_by_role("button", name="Rank").click()
    page.get_by_text("best match").wait_for()
    page.get_by_text(re.compile(r"^2\. .* score ")).wait_for()
    body = page.inner_text("body")
    ranked = [line for line in body.splitlines() if " score " in line]
    assert {r.split(". ", 1)[1].split(" score")[0] for r in ranked} == {"round.npy", "square.npy"}
    assert len(ranked) == 2, ranked  # before: 3, two of them the same image
    page.context.close()


KINECT = "real/depth/kinect2_sofa"
PHRASE = "a long couch with thick arms"


def _png(path, mode: str, array) -> bytes:
    from PIL import Image
    Image.fromarray(array).convert(mode).save(path)
    return path.read_bytes()


def test_a_mask_png_is_told_from_a_depth_png(images, tmp_path):  # noqa: F811
    import numpy as np
    m = np.zeros((8, 8), np.uint8)
    m[2:6, 2:6] = 255
    assert grounding.is_mask_png(_png(tmp_path / "m8.png", "L", m))
    assert grounding.is_mask_png(_png(tmp_path / "m1.png", "1", m))
    assert not grounding.is_mask_png((images / "square.png").read_bytes())   # 16-bit depth
    assert not grounding.is_mask_png(_png(tmp_path / "rgb.png", "RGB", m))   # a photo
    assert not grounding.is_mask_png(b"\x89PNG")


def test_masks_pair_with_their_depth_images():
    assert grounding.pair_masks(["depth.png"], ["mask.png", "car2.png"]) == ([(0, 0), (0, 1)], [])
    assert grounding.pair_masks(["depth.png"], []) == ([(0, None)], [])
    pairs, notes = grounding.pair_masks(["sofa.png", "hall.npy"],
                                        ["hall_mask.png", "SOFA-mask.png", "other.png"])
    assert pairs == [(0, 1), (1, 0)]
    assert notes == ["other.png: no depth image of that name (for sofa.png, name its mask "
                     "sofa_mask.png); left out"]
    assert grounding.pair_masks(["a.png", "b.png"], ["a.png"])[0] == [(0, 0), (1, None)]


def test_the_kinect_frame_with_its_mask_scores_as_the_cli_does(crafted_store):  # noqa: F811
    import json

    import numpy as np

    from conftest import SHARED, require_shared, run_cli
    from evaluation.ground import Grounder
    from test_query import RUN
    folder = require_shared(SHARED / KINECT)
    depth, mask = (folder / "depth.png").read_bytes(), (folder / "mask.png").read_bytes()
    assert grounding.is_mask_png(mask) and not grounding.is_mask_png(depth)
    g = Grounder.load(crafted_store, RUN, "couch")
    d, m = grounding.read_upload("depth.png", depth, ("mask.png", mask))
    page = g.rank(PHRASE, [d], [m])
    room = g.rank(PHRASE, [grounding.read_upload("depth.png", depth)[0]], [None])
    cli = run_cli("evaluation", "query", "--run", RUN, "--class", "couch", "--text", PHRASE,
                  "--json", str(folder / "depth.png"), "--mask", str(folder / "mask.png"),
                  store=crafted_store, check=True)
    got = json.loads(cli.stdout)
    np.testing.assert_allclose(page.scores, got["scores"], atol=1e-5)
    for a, v in page.attributes[0].items():
        assert abs(v - got["attributes"][0][a]) < 1e-5, a
    assert page.attributes[0] != room.attributes[0]   # the mask matters: the room alone differs
    with pytest.raises(ValueError, match=r"^mask.png: .*mask shape"):  # named as uploaded
        grounding.read_upload("depth.png", depth, ("mask.png", _png_small(mask)))


def _png_small(mask: bytes) -> bytes:
    import io

    from PIL import Image
    out = io.BytesIO()
    Image.open(io.BytesIO(mask)).resize((64, 48)).save(out, format="PNG")
    return out.getvalue()


@needs_chromium
def test_ground_ranks_a_kinect_frame_with_its_mask_upload(browser, ground_server,  # noqa: F811
                                                          crafted_store):  # noqa: F811
    from conftest import SHARED, require_shared
    from evaluation.ground import Grounder
    from test_query import RUN
    folder = require_shared(SHARED / KINECT)
    d, m = grounding.read_upload("depth.png", (folder / "depth.png").read_bytes(),
                                 ("mask.png", (folder / "mask.png").read_bytes()))
    expected = float(Grounder.load(crafted_store, RUN, "couch").rank(PHRASE, [d], [m]).scores[0])
    page = upload_on_ground(browser, ground_server, "ground-mask", PHRASE, [folder / "depth.png"])
    page.locator("input[type=file]").nth(1).set_input_files([str(folder / "mask.png")])  # Masks
    page.get_by_role("button", name="Rank").click()
    page.get_by_text("best match").wait_for()
    body = page.inner_text("body")
    ranked = [line for line in body.splitlines() if " score " in line]
    assert ranked == [f"1. depth.png [mask mask.png] score {expected:.3f} — best match"], ranked
    assert "not 16-bit" not in body and "must be 16-bit" not in body
    page.context.close()


def test_a_scene_upload_is_ranked_as_rank_scene_ranks_it(crafted_store):  # noqa: F811
    import io

    import numpy as np
    from PIL import Image

    from conftest import SHARED, require_shared
    from evaluation.ground import Grounder
    from evaluation.scenes.segment import default_intrinsics
    from test_query import RUN
    folder = require_shared(SHARED / KINECT)
    depth = grounding.read_scene_upload("depth.png", (folder / "depth.png").read_bytes())
    assert depth.shape == (1080, 1440) and 1 < float(np.median(depth[depth > 0])) < 10  # metres
    g = Grounder.load(crafted_store, RUN, "couch")
    got, picture, note = grounding.rank_scene_upload(g, PHRASE, depth)
    same = g.rank_scene(PHRASE, depth, default_intrinsics(depth.shape))   # the query's answer
    assert (got.best, got.order, got.scores) == (same.best, same.order, same.scores)
    assert got.intrinsics == default_intrinsics(depth.shape) and "Kinect's field of view" in note
    assert len(got.ranked) >= 1 and sorted(got.order) == sorted(got.ranked)
    assert got.best is None or (got.best in got.ranked and not got.unfamiliar[got.best])
    assert all(got.scores[i] is not None for i in got.ranked)
    assert Image.open(io.BytesIO(picture)).size == (1440, 1080)    # the frame, outlined
    with pytest.raises(ValueError, match=r"^notes.txt: not a scene frame"):
        grounding.read_scene_upload("notes.txt", b"hello")


@needs_chromium
def test_ground_ranks_the_objects_of_one_scene_frame(browser, ground_server):  # noqa: F811
    from conftest import SHARED, require_shared
    from test_app_browser import _page, _sign_in_worker
    folder = require_shared(SHARED / KINECT)
    page = _page(browser, ground_server)
    _sign_in_worker(page, "ground-scene")
    page.get_by_role("link", name="Ground", exact=True).click()
    page.get_by_role("textbox", name="Phrase").wait_for(timeout=120_000)
    page.get_by_role("textbox", name="Phrase").fill(PHRASE)
    page.get_by_role("textbox", name="Phrase").press("Enter")
    page.get_by_text("one scene frame", exact=True).click()
    page.locator("input[type=file]").first.set_input_files([str(folder / "depth.png")])
    page.get_by_role("button", name="Rank").click()
    page.get_by_text(re.compile(r"^1\. candidate \d+")).wait_for(timeout=120_000)
    page.get_by_text("green: the best match").wait_for()
    body = page.inner_text("body")
    ranked = [line for line in body.splitlines() if re.match(r"^\d+\. candidate \d+", line)]
    assert ranked and sum("best match" in r for r in ranked) <= 1, ranked
    assert all(re.search(r"\(longest side \d+\.\d\d m\)", r) for r in ranked), ranked
    assert page.locator('[data-testid="stImage"] img').count() >= 1   # the outlined frame
    page.context.close()
