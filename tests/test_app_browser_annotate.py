"""The annotator's and curator's page in a real browser (issue 29.1): sessions that survive a
reload, hotkeys, skip and report-broken, a banned worker refused at sign-in.

Same setup as test_app_browser.py (its fixtures: the Streamlit server on a copy of the app
store, headless Debian Chromium); skipped the same way without Chromium.
"""
from __future__ import annotations

import json
import statistics
import time

import pytest

from conftest import APP_CURATOR
from dataset.core import accounts
from dataset.core.accounts import Principal
from dataset.core.schema import class_names, get_class
from test_app_browser import (CHROMIUM, DESCRIPTION, _go, _page, _sign_in_curator, _sign_in_worker,
                              _store_df)
from test_app_browser import browser, server  # noqa: F401  (fixtures)
from dataset.core.live import live_store

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(),
                                reason="Debian chromium is not installed at /usr/bin/chromium")


def _wait_for(check, what: str, timeout: float = 20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = check()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _open_popover(page, button: str, field: str, tries: int = 3) -> None:
    """Open a popover and wait for its field. A click that lands while Streamlit is still
    redrawing the page (a loaded machine, after the previous answer) can be lost with the old
    page, so the click is repeated, a few times at most, until the field is there."""
    box = page.get_by_role("textbox", name=field)
    for _ in range(tries):
        page.get_by_role("button", name=button).click()
        try:
            box.wait_for(timeout=10_000)
            return
        except Exception:  # playwright's TimeoutError: the popover did not open
            continue
    raise AssertionError(f"the {button!r} popover did not open after {tries} clicks")


def _shown_class(page) -> str:
    page.get_by_text("Describe the object").first.wait_for()
    body = page.inner_text("body")
    return next(c for c in class_names() if f"This object is a {c}." in body)


def _draft(srv, worker: str) -> dict | None:
    rows = live_store(srv["store"].root).df("SELECT object_id, token, answers, text FROM "
                                            "drafts WHERE annotator_id = ?", [worker])
    return rows.iloc[0].to_dict() if len(rows) else None


def test_reload_keeps_the_session_and_the_form(browser, server):  # noqa: F811
    page = _page(browser, server)
    _sign_in_worker(page, "reload-w1")
    assert "session=" in page.url  # the signed token rides in the address
    _go(page, "Annotate", "Describe the object")
    cls = get_class(_shown_class(page))
    chosen = {}
    for attr in cls.attributes[:3]:
        label = attr.labels[3]
        page.get_by_role("radiogroup", name=attr.question).get_by_text(label, exact=True).click()
        chosen[attr.name] = label
    box = page.get_by_role("textbox", name="Describe the object")
    box.fill(DESCRIPTION.format(cls.name))
    box.blur()
    draft = _wait_for(lambda: (d := _draft(server, "reload-w1")) is not None
                      and d["text"] == DESCRIPTION.format(cls.name) and len(json.loads(d["answers"])) == 3
                      and d, "the draft on the server")
    before = page.inner_text("body")

    page.reload()  # F5
    page.get_by_text("Signed in as reload-w1 (annotator)").wait_for()
    assert _shown_class(page) == cls.name
    assert _draft(server, "reload-w1")["object_id"] == draft["object_id"]
    for attr in cls.attributes:
        group = page.get_by_role("radiogroup", name=attr.question)
        if attr.name in chosen:
            assert group.get_by_role("radio", name=chosen[attr.name], exact=True).is_checked()
        else:
            assert group.get_by_role("radio", checked=True).count() == 0
    assert page.get_by_role("textbox", name="Describe the object").input_value() == \
        DESCRIPTION.format(cls.name)
    assert before.count("This object is a") == 1

    # F5 in mid-sentence (the text area never lost focus, so the server never had the words)
    longer = DESCRIPTION.format(cls.name) + " and short legs"
    box = page.get_by_role("textbox", name="Describe the object")
    box.click()
    page.keyboard.press("End")
    page.keyboard.type(" and short legs")
    page.reload()
    page.get_by_text("Signed in as reload-w1 (annotator)").wait_for()
    _wait_for(lambda: page.get_by_role("textbox", name="Describe the object").input_value() == longer,
              "the typed words back in the box")
    _wait_for(lambda: _draft(server, "reload-w1")["text"] == longer, "the words in the draft")

    # the page opened by its bare address in a new tab of the same browser: the cookie resumes
    other = page.context.new_page()
    other.goto(server["url"] + "/Annotate")
    other.get_by_text("Signed in as reload-w1 (annotator)").wait_for()
    other.get_by_role("textbox", name="Describe the object").wait_for()

    # a forged token (one signature digit changed) in a fresh browser signs nobody in
    token = page.url.split("session=")[1].split("&")[0]
    forged = token[:-1] + ("0" if token[-1] != "0" else "1")
    stranger = browser.new_context().new_page()
    stranger.goto(server["url"] + f"/Annotate?session={forged}")
    stranger.get_by_text("Sign in on the Home page first").wait_for()
    assert "reload-w1" not in stranger.inner_text("body")
    stranger.context.close()

    # signing out ends the session: the same token no longer works anywhere
    page.get_by_role("button", name="Sign out").click()
    page.get_by_text("Not signed in").wait_for()
    page.reload()
    page.get_by_text("Not signed in").wait_for()  # the cookie no longer signs in either
    again = browser.new_context().new_page()
    again.goto(server["url"] + f"/Annotate?session={token}")
    again.get_by_text("Sign in on the Home page first").wait_for()
    again.context.close()
    page.context.close()


# how far the page is scrolled down: the largest offset of the elements that may scroll it
SCROLLED = """() => Math.max(...[document.scrollingElement,
    ...document.querySelectorAll('[data-testid="stMain"], [data-testid="stAppViewContainer"]')]
    .filter(Boolean).map((e) => e.scrollTop))"""


def _rate_by_keys(page, cls, keys: str, text: str, scroll_down: bool = False) -> None:
    """Answer every question and submit with the keyboard only (the page focuses question 1)."""
    page.wait_for_function("() => document.activeElement && document.activeElement.type === 'radio'")
    for k in keys:
        page.keyboard.press(k)
    page.wait_for_function("() => document.activeElement && document.activeElement.tagName === 'TEXTAREA'")
    page.keyboard.type(text)
    if scroll_down:  # as after a long form: the next object must not start down there
        page.evaluate("""() => [document.scrollingElement, ...document.querySelectorAll(
            '[data-testid="stMain"], [data-testid="stAppViewContainer"]')].filter(Boolean)
            .forEach((e) => { e.scrollTop = 100000; })""")
        assert page.evaluate(SCROLLED) > 0
    page.keyboard.press("Enter")


def test_hotkeys_rate_and_submit_an_object_without_the_mouse(browser, server):  # noqa: F811
    page = _page(browser, server)
    _sign_in_worker(page, "keys-w1")
    _go(page, "Annotate", "Describe the object")
    cls = get_class(_shown_class(page))
    token = _draft(server, "keys-w1")["token"]
    page.set_viewport_size({"width": 1280, "height": 500})  # short enough to scroll
    _rate_by_keys(page, cls, "152341", DESCRIPTION.format(cls.name), scroll_down=True)
    page.get_by_text("Stored — thank you.").wait_for()
    rat = _store_df(server, "SELECT attribute, value FROM ratings WHERE response_id = ?", [token])
    assert dict(zip(rat["attribute"], rat["value"])) == dict(zip(cls.attribute_names,
                                                                 [1, 5, 2, 3, 4, 1]))
    assert _store_df(server, "SELECT text FROM sentences WHERE response_id = ?",
                     [token])["text"].tolist() == [DESCRIPTION.format(cls.name)]
    page.get_by_text("1 of 20 this session").wait_for()
    # the next object: scrolled to the top, nothing answered, question 1 focused again
    page.wait_for_function("() => document.activeElement && document.activeElement.type === 'radio'")
    assert page.evaluate(SCROLLED) == 0
    nxt = get_class(_shown_class(page))
    for attr in nxt.attributes:
        assert page.get_by_role("radiogroup", name=attr.question).get_by_role(
            "radio", checked=True).count() == 0
    # arrows move between questions: ↓ ↓ ↑ ↓ then 4 answers the third question only
    for key in ("ArrowDown", "ArrowDown", "ArrowUp", "ArrowDown", "4"):
        page.keyboard.press(key)
    third = nxt.attributes[2]
    page.get_by_role("radiogroup", name=third.question).get_by_role(
        "radio", name=third.labels[3], exact=True).wait_for(state="attached")
    _wait_for(lambda: page.get_by_role("radiogroup", name=third.question).get_by_role(
        "radio", name=third.labels[3], exact=True).is_checked(), "the third question answered")
    assert sum(page.get_by_role("radiogroup", name=x.question).get_by_role("radio", checked=True)
               .count() for x in nxt.attributes) == 1
    # Enter with questions unanswered: the errors appear at the fields, nothing is stored
    page.keyboard.press("Enter")
    page.get_by_text(f"{nxt.attributes[0].question}: choose one of the five answers").wait_for()
    first_error = page.get_by_text(f"{nxt.attributes[0].question}: choose one of the five answers")
    second_q = page.get_by_role("radiogroup", name=nxt.attributes[1].question)
    assert first_error.bounding_box()["y"] < second_q.bounding_box()["y"]  # under its question
    assert _store_df(server, "SELECT count(*) AS n FROM sentences WHERE annotator_id = 'keys-w1'")[
        "n"][0] == 1
    page.context.close()


def test_median_time_per_submission_with_hotkeys(browser, server):  # noqa: F811
    """Ten objects rated and described by keyboard: the median seconds from one object shown to
    the next one shown (printed; the README quotes it)."""
    page = _page(browser, server)
    _sign_in_worker(page, "keys-w2")
    _go(page, "Annotate", "Describe the object")
    times, stored_after = [], []
    for n in range(10):
        cls = get_class(_shown_class(page))
        start = time.perf_counter()
        keys = "".join(str((n + i) % 5 + 1) for i in range(len(cls.attributes)))
        _rate_by_keys(page, cls, keys, DESCRIPTION.format(cls.name))
        page.get_by_text(f"{n + 1} of 20 this session").wait_for()
        stored_after.append(time.perf_counter() - start)
        page.wait_for_function("() => document.activeElement && document.activeElement.type === 'radio'")
        times.append(time.perf_counter() - start)
    stored = _store_df(server, "SELECT count(*) AS n FROM sentences WHERE annotator_id = 'keys-w2'")
    assert stored["n"][0] == 10
    print(f"\nseconds per submission with hotkeys (form shown to next form ready, typing at "
          f"playwright speed): median {statistics.median(times):.2f}, all "
          f"{[round(t, 2) for t in times]}; stored after (median) {statistics.median(stored_after):.2f}")
    page.context.close()


def test_skip_and_report_broken_flag_the_mesh_for_curators(browser, server):  # noqa: F811
    page = _page(browser, server)
    _sign_in_worker(page, "skip-w1")
    _go(page, "Annotate", "Describe the object")
    _shown_class(page)
    first = _draft(server, "skip-w1")["object_id"]
    page.get_by_role("button", name="Skip", exact=True).click()
    page.get_by_text("Skipped. Here is the next object.").wait_for()
    second = _wait_for(lambda: (d := _draft(server, "skip-w1")) is not None
                       and d["object_id"] != first and d["object_id"], "the next object")
    _open_popover(page, "Report a broken mesh", "What is wrong? (optional)")
    page.get_by_role("textbox", name="What is wrong? (optional)").fill("the seat is missing")
    page.get_by_role("button", name="Report and skip").click()
    page.get_by_text("Reported — a curator will look at this mesh.").wait_for()
    skips = _store_df(server, "SELECT object_id, kind FROM annotation_skips WHERE annotator_id = "
                              "'skip-w1' ORDER BY skipped_at")
    assert skips.values.tolist() == [[first, "skip"], [second, "broken"]]
    flag = _store_df(server, "SELECT flagged, reason FROM curation_checks WHERE object_id = ? "
                             "AND check_name = 'reported_broken'", [second])
    assert flag["flagged"].tolist() == [True] and "the seat is missing" in flag["reason"][0]
    assert _draft(server, "skip-w1")["object_id"] not in (first, second)  # neither comes back
    page.context.close()

    cur = _page(browser, server)
    _sign_in_curator(cur)
    _go(cur, "Curate", "objects match the filter")
    cur.get_by_role("radiogroup", name="Flag").get_by_text("flagged", exact=True).click()
    # the fixture's fragmented couch and the reported object; the grid draws on a canvas, its
    # cells are in the page for screen readers
    cur.get_by_text("2 objects match the filter").wait_for()
    cur.locator("[role=gridcell]", has_text=second).first.wait_for(state="attached")
    cur.locator("[role=gridcell]", has_text="reported_broken").first.wait_for(state="attached")
    cur.context.close()


def test_a_banned_worker_is_refused_at_sign_in(browser, server):  # noqa: F811
    store = server["store"]
    accounts.sign_in_annotator(store, "banned-w1")
    accounts.ban(store, Principal(APP_CURATOR, "curator"), "banned-w1", "copied descriptions")
    page = _page(browser, server)
    page.get_by_role("textbox", name="Worker id").fill("banned-w1")
    page.get_by_role("button", name="Sign in").first.click()
    page.get_by_text("worker 'banned-w1' has been banned from this project").wait_for()
    assert "Signed in as" not in page.inner_text("body")
    assert page.get_by_role("link", name="Annotate", exact=True).count() == 0
    page.goto(server["url"] + "/Annotate")
    page.get_by_text("Sign in on the Home page first").wait_for()
    page.context.close()
