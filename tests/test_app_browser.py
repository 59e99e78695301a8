"""End to end in a real browser: the Streamlit server on localhost, headless Chromium driven by
Playwright; an annotation and a human-baseline trial go through the forms into the store.

Screenshots of the Annotate, Curate and Human baseline pages are written to the test's
temporary folder (printed with `pytest -s`); with GBEO_UPDATE_SCREENSHOTS=1 they also replace
docs/screenshots/*.png, the README's pictures.
"""
from __future__ import annotations

import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from conftest import APP_CURATOR, APP_PASSWORD, REPO
from dataset.core.schema import class_names, get_class
from dataset.core.store import Store

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TIMEOUT_MS = 30_000
DESCRIPTION = "this {} has a long narrow body, wide flat parts on both sides and a rounded front"

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(),
                                reason="Debian chromium is not installed at /usr/bin/chromium "
                                       "(`apt-get install -y chromium`; .ci/run installs it)")


@contextmanager
def serve(root: Path, work: Path):
    """`streamlit run app/Home.py` on the store at `root` until the block ends (``app.launch``,
    which the browser benchmark uses too), its log in `work`; then its process group is stopped
    and nothing is left behind. Yields the base URL."""
    from app.launch import serve as serve_app
    with serve_app(root, work / "streamlit.log", start_timeout=60) as url:
        yield url


@pytest.fixture(scope="module")
def server(app_template, tmp_path_factory):
    """The app on a copy of the app store (one object flagged), for the module."""
    work = tmp_path_factory.mktemp("browser")
    root = work / "store"
    shutil.copytree(app_template, root)
    _flag_one_object(Store(root))
    with serve(root, work) as url:
        yield {"url": url, "store": Store(root), "shots": work / "screenshots", "log": work}


def _flag_one_object(store) -> None:
    """The tiny demo's meshes pass every check; give the Curate page one flagged object."""
    with store.write() as con:
        con.execute("UPDATE curation_checks SET flagged = true, score = 0.62, threshold = 0.5, "
                    "reason = '412 connected components; 62% of the surface area lies outside "
                    "the largest 10 (threshold 50%)' WHERE check_name = 'fragmented' AND "
                    "object_id = (SELECT min(object_id) FROM objects WHERE class = 'couch')")
        con.execute("UPDATE objects SET status = 'pending', status_reason = 'fragmented' "
                    "WHERE object_id = (SELECT min(object_id) FROM objects WHERE class = 'couch')")


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def _page(browser, server):
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    page.goto(server["url"])
    return page


def _sign_in_worker(page, worker: str) -> None:
    page.get_by_role("textbox", name="Worker id").fill(worker)
    page.get_by_role("button", name="Sign in").first.click()
    page.get_by_text(f"Signed in as {worker} (annotator).").wait_for()
    _wait_for_session_cookie(page)


def _wait_for_session_cookie(page) -> None:
    """Wait until the page has set the session cookie to the token in its URL. The server cannot
    set a cookie; an iframe in the signed-in page's sidebar does, a moment after the sign-in
    shows. An address typed before then opens signed out (the page is refused and shows only
    Home), which is what a test that types an address right after signing in ran into."""
    from urllib.parse import parse_qs, urlparse

    from app.services.sessions import COOKIE, QUERY_PARAM
    deadline = time.monotonic() + TIMEOUT_MS / 1000
    while True:
        token = parse_qs(urlparse(page.url).query).get(QUERY_PARAM, [None])[0]
        cookie = {c["name"]: c["value"] for c in page.context.cookies()}.get(COOKIE)
        if token and cookie == token:
            return
        assert time.monotonic() < deadline, \
            f"the session cookie was not set to the URL's token: cookie {cookie!r}, URL {page.url}"
        time.sleep(0.1)


def _sign_in_curator(page) -> None:
    """The curator tab of Home with the right password (the tab may already be open)."""
    page.get_by_role("tab", name="Curator").click()
    page.get_by_role("textbox", name="Curator name").fill(APP_CURATOR)
    page.get_by_role("textbox", name="Password").fill(APP_PASSWORD)
    page.locator("button:visible", has_text="Sign in").click()
    page.get_by_text(f"Signed in as {APP_CURATOR} (curator).").wait_for()
    _wait_for_session_cookie(page)


def _go(page, link: str, wait_text: str) -> None:
    page.get_by_role("link", name=link, exact=True).click()
    page.get_by_text(wait_text).first.wait_for()


def _shot(page, server, name: str) -> Path:
    """A small PNG of the visible page (960 px wide), kept in the test's folder."""
    from PIL import Image
    server["shots"].mkdir(exist_ok=True)
    time.sleep(0.5)  # let images and charts finish drawing
    path = server["shots"] / f"{name}.png"
    page.screenshot(path=str(path))
    with Image.open(path) as im:
        small = im.convert("RGB").resize((960, round(im.height * 960 / im.width)), Image.LANCZOS)
        small.quantize(colors=128).save(path, optimize=True)  # a few dozen KB for the README
    if os.environ.get("GBEO_UPDATE_SCREENSHOTS") == "1":
        docs = REPO / "docs" / "screenshots"
        docs.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, docs / path.name)
    print(f"\nscreenshot: {path}")
    return path


def _store_df(server, sql: str, params=()):
    return server["store"].df(sql, list(params))


def test_browser_sign_in_and_submit_one_annotation(browser, server):
    page = _page(browser, server)
    _sign_in_worker(page, "browser-w1")
    _go(page, "Annotate", "Describe the object")
    body = page.inner_text("body")
    cls = next(c for c in class_names() if f"This object is a {c}." in body)
    chosen = {}
    for i, attr in enumerate(get_class(cls).attributes):
        group = page.get_by_role("radiogroup", name=attr.question)
        assert group.get_by_role("radio", checked=True).count() == 0  # nothing preselected
        label = attr.labels[(i + 1) % 5]
        group.get_by_text(label, exact=True).click()
        chosen[attr.name] = attr.labels.index(label) + 1
    page.get_by_role("textbox", name="Describe the object").fill(DESCRIPTION.format(cls))
    _shot(page, server, "annotate")
    page.get_by_role("button", name="Submit", exact=True).click()
    page.get_by_text("Stored — thank you.").wait_for()
    sent = _store_df(server, "SELECT response_id, object_id, text FROM sentences "
                             "WHERE annotator_id = 'browser-w1'")
    assert sent["text"].tolist() == [DESCRIPTION.format(cls)]
    rid = sent["response_id"][0]
    rat = _store_df(server, "SELECT attribute, value FROM ratings WHERE response_id = ?", [rid])
    assert dict(zip(rat["attribute"], rat["value"])) == chosen
    secs = _store_df(server, "SELECT seconds FROM response_times WHERE response_id = ?", [rid])
    assert len(secs) == 1 and secs["seconds"][0] > 0
    page.context.close()


def test_browser_curator_sees_the_curate_page(browser, server):
    page = _page(browser, server)
    page.get_by_role("tab", name="Curator").click()
    page.get_by_role("textbox", name="Curator name").fill(APP_CURATOR)
    page.get_by_role("textbox", name="Password").fill(APP_PASSWORD + "-wrong")
    page.locator("button:visible", has_text="Sign in").click()
    page.get_by_text("unknown curator name or wrong password").wait_for()
    _sign_in_curator(page)
    _go(page, "Curate", "objects match the filter")
    page.get_by_role("radiogroup", name="Flag").get_by_text("flagged", exact=True).click()
    page.get_by_text("1 object matches the filter").wait_for()  # not "1 objects" (issue 38)
    page.get_by_text("Decide the 1 object in the filter").wait_for()
    page.set_viewport_size({"width": 1280, "height": 1250})
    page.locator("img").first.wait_for()
    _shot(page, server, "curate")
    page.context.close()


def test_browser_one_human_baseline_trial(browser, server):
    page = _page(browser, server)
    _sign_in_worker(page, "browser-p1")
    assert page.get_by_role("link", name="Curate", exact=True).count() == 0  # no curator links
    page.goto(f"{server['url']}/Curate")  # typed, a curator page refuses an annotator
    page.get_by_text("Refused:").first.wait_for()
    body = page.inner_text("body")
    assert "objects match the filter" not in body
    assert "Signed in as browser-p1 (annotator)" in body  # refused as the annotator, still signed in
    _go(page, "Human baseline", "Which of these three objects")
    page.get_by_role("radiogroup", name="Your answer").get_by_text("Object 2", exact=True).click()
    _shot(page, server, "human_baseline")
    page.get_by_role("button", name="Submit answer").click()
    page.get_by_text("Answer recorded").wait_for()
    rows = _store_df(server, "SELECT * FROM human_trials WHERE participant_id = 'browser-p1'")
    assert len(rows) == 1
    row = rows.iloc[0]
    assert row["chosen_index"] == 1 and row["chosen_object"] == list(row["candidates"])[1]
    assert bool(row["correct"]) == (row["target_index"] == 1) and row["split"] == "test"
    page.context.close()
