"""Issue 38.3: Ground ranks each uploaded image once; a file uploaded twice is left out, with a
note, instead of becoming a second, identical candidate the model asks a question about."""
from __future__ import annotations

import re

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
