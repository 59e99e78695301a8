"""The Ground page in a real browser on a trained run (issue 29.1): a 16-bit PNG upload in
millimetres, the query command's documented format, is accepted and ranked beside .npy
uploads; a rejected upload gets a message that names the file.

The run is test_query.py's crafted one (real HBEONet and grounding model, trained in seconds),
published as `results.runs` so the page lists it.
"""
from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from app.services import grounding
from test_app_browser import CHROMIUM, _page, _sign_in_worker, serve
from test_app_browser import browser  # noqa: F401  (fixture)
from test_query import RUN, crafted_store, images  # noqa: F401  (fixtures)

needs_chromium = pytest.mark.skipif(not CHROMIUM.exists(),
                                    reason="Debian chromium is not installed at /usr/bin/chromium")


@pytest.fixture(scope="module")
def ground_server(crafted_store, tmp_path_factory):  # noqa: F811
    from app.services.common import open_store
    open_store(crafted_store.root)  # the app's tables (annotators, sessions)
    folder = crafted_store.root / "tables" / "results" / "runs"
    folder.mkdir(parents=True, exist_ok=True)
    pd.DataFrame({"run_id": [RUN], "snapshot": ["crafted"], "started": ["2026-01-01T00:00:00"]}
                 ).to_parquet(folder / "runs.parquet")
    with serve(crafted_store.root, tmp_path_factory.mktemp("ground")) as url:
        yield {"url": url, "store": crafted_store}


def upload_on_ground(browser, server, worker: str, phrase: str, files: list):  # noqa: F811
    """A signed-in worker's Ground page with ``phrase`` typed and ``files`` uploaded; the page."""
    page = _page(browser, server)
    _sign_in_worker(page, worker)
    page.get_by_role("link", name="Ground", exact=True).click()
    page.get_by_text("Ground a phrase").first.wait_for()
    # the first visit loads the run's models (torch, HBEONet): over 30 s on a loaded machine
    page.get_by_role("textbox", name="Phrase").wait_for(timeout=120_000)
    page.get_by_role("textbox", name="Phrase").fill(phrase)
    page.get_by_role("textbox", name="Phrase").press("Enter")
    page.get_by_text("uploaded depth images", exact=True).click()
    page.locator("input[type=file]").first.set_input_files([str(f) for f in files])  # depth
    return page


@needs_chromium
def test_a_16_bit_png_upload_on_ground_ranks(browser, ground_server, images, tmp_path):  # noqa: F811
    rgb = tmp_path / "photo.png"
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(rgb)  # a photo, not depth
    notes = tmp_path / "notes.txt"
    notes.write_text("not an image")
    with Image.open(images / "square.png") as im:
        assert im.mode.startswith("I;16") or im.mode == "I"  # the file really is 16-bit
    page = upload_on_ground(browser, ground_server, "ground-w1", "the round couch",
                            [images / "square.png", images / "round.npy", images / "square.npy",
                             rgb, notes])
    page.get_by_text("photo.png: a depth PNG must be 16-bit greyscale").wait_for()
    page.get_by_text("notes.txt: not a depth image").wait_for()
    page.get_by_role("button", name="Rank").click()
    page.get_by_text("best match").wait_for()
    # the ranks are drawn one element at a time: on a loaded machine the body was read while
    # only the first was there (CI: ['1. round.npy score 1.000 — best match']); wait for the
    # last rank a correct page shows, then read (a page with fewer still fails, by timeout)
    page.get_by_text(re.compile(r"^3\. .* score ")).wait_for()
    body = page.inner_text("body")
    ranked = [line for line in body.splitlines() if " score " in line]
    assert len(ranked) == 3, ranked
    assert {r.split(". ", 1)[1].split(" score")[0] for r in ranked} == \
        {"square.png", "round.npy", "square.npy"}
    assert sum("best match" in r for r in ranked) == 1
    page.context.close()


def test_query_messages_name_the_file_not_a_position():
    names = ["kitchen.png", "hall.npy"]
    assert grounding.name_images("image 1: no pixel has a depth > 0", names) == \
        "hall.npy: no pixel has a depth > 0"
    assert grounding.name_images("image 7: mask", names) == "image 7: mask"  # unknown: kept


def test_png_upload_messages_name_the_upload(images):  # noqa: F811
    depth = grounding.read_depth_upload("square.png", (images / "square.png").read_bytes())
    assert depth.ndim == 2 and 0 < depth.max() < 5  # millimetres became scene units
    for name, data, expected in [("empty.png", b"", "empty.png: not a readable PNG"),
                                 ("x.jpg", b"\xff\xd8", "x.jpg: not a depth image")]:
        with pytest.raises(ValueError) as exc:
            grounding.read_depth_upload(name, data)
        assert str(exc.value).startswith(expected) and "gbeo-upload" not in str(exc.value)


@needs_chromium
def test_more_uploads_than_a_query_ranks_are_refused_unread(browser, ground_server, images,  # noqa: F811
                                                             tmp_path):
    """Regression: the page read and converted every upload before the query's cap of 16
    applied, so memory grew with the number of files. Now 17 are refused before any is read
    (a bad one among them gets no message of its own: it was not read)."""
    from evaluation.ground import MAX_IMAGES
    files = []
    for i in range(MAX_IMAGES + 1):
        f = tmp_path / f"copy{i:02d}.npy"
        f.write_bytes((images / "round.npy").read_bytes())
        files.append(f)
    notes = tmp_path / "notes.txt"
    notes.write_text("not an image")
    page = upload_on_ground(browser, ground_server, "ground-w2", "the round couch",
                            files[:-1] + [notes, files[-1]])
    page.get_by_text(f"{MAX_IMAGES + 2} files uploaded; a query ranks at most {MAX_IMAGES}: "
                     f"remove 2 and rank again (none was read)").wait_for()
    assert page.get_by_text("notes.txt: not a depth image").count() == 0
    assert page.get_by_role("button", name="Rank").is_disabled()
    page.context.close()


def test_candidate_cap_message():
    from evaluation.ground import MAX_IMAGES
    from evaluation.ground import too_many_images
    assert grounding.too_many_uploads(MAX_IMAGES) is None and too_many_images(MAX_IMAGES) is None
    assert grounding.too_many_uploads(MAX_IMAGES + 3) == (
        f"{MAX_IMAGES + 3} files uploaded; a query ranks at most {MAX_IMAGES}: remove 3 and "
        f"rank again (none was read)")
    assert too_many_images(MAX_IMAGES + 1) == (
        f"{MAX_IMAGES + 1} depth images; a query ranks at most {MAX_IMAGES}: remove 1")
