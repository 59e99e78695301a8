"""Issue 38.3 in a real browser (test_app_browser.py's server and headless Chromium): a stale
second tab leaves the other tab's draft alone, a scale's five answers fit one line at 1280 px,
and the description error does not repeat the guide printed under the box."""
from __future__ import annotations

import json

import pytest

from app.services.annotation import DESCRIPTION_GUIDE
from dataset.core.schema import get_class
from test_app_browser import CHROMIUM, DESCRIPTION, _go, _page, _sign_in_worker
from test_app_browser import browser, server  # noqa: F401  (fixtures)
from test_app_browser_annotate import _draft, _shown_class, _wait_for

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(),
                                reason="Debian chromium is not installed at /usr/bin/chromium")


def _answer(page, attr, label: str) -> None:
    page.get_by_role("radiogroup", name=attr.question).get_by_text(label, exact=True).click()


def test_a_click_in_a_stale_tab_keeps_the_other_tabs_draft(browser, server):  # noqa: F811
    tab_a = _page(browser, server)
    _sign_in_worker(tab_a, "tabs-w1")
    _go(tab_a, "Annotate", "Describe the object")
    cls = get_class(_shown_class(tab_a))
    first = _draft(server, "tabs-w1")
    tab_b = tab_a.context.new_page()                # the same browser: the cookie resumes
    tab_b.bring_to_front()                          # a hidden tab's page is not drawn
    tab_b.goto(tab_a.url)                           # the same address: a duplicated tab
    assert get_class(_shown_class(tab_b)) == cls
    assert _draft(server, "tabs-w1")["token"] == first["token"]   # B opened A's form
    for attr in cls.attributes:
        _answer(tab_b, attr, attr.labels[1])
    tab_b.get_by_role("textbox", name="Describe the object").fill(DESCRIPTION.format(cls.name))
    tab_b.get_by_role("button", name="Submit").click()
    tab_b.get_by_text("Stored — thank you.").wait_for()
    nxt = get_class(_shown_class(tab_b))            # B moved on to X and answers its first question
    x = _wait_for(lambda: (d := _draft(server, "tabs-w1")) and d["token"] != first["token"] and d,
                  "X's draft")
    _answer(tab_b, nxt.attributes[0], nxt.attributes[0].labels[4])
    _wait_for(lambda: json.loads(_draft(server, "tabs-w1")["answers"]) ==
              {nxt.attributes[0].name: nxt.attributes[0].labels[4]}, "B's answer on the server")

    tab_a.bring_to_front()
    _answer(tab_a, cls.attributes[0], cls.attributes[0].labels[3])   # A: still the old form
    tab_a.get_by_text("This form was already submitted (in another tab or window)").wait_for()
    after = _draft(server, "tabs-w1")
    assert (after["token"], after["object_id"]) == (x["token"], x["object_id"])
    assert json.loads(after["answers"]) == {nxt.attributes[0].name: nxt.attributes[0].labels[4]}

    tab_b.bring_to_front()
    tab_b.reload()                                  # B reloads X with its answer
    assert get_class(_shown_class(tab_b)) == nxt
    group = tab_b.get_by_role("radiogroup", name=nxt.attributes[0].question)
    _wait_for(lambda: group.get_by_role("radio", name=nxt.attributes[0].labels[4],
                                        exact=True).is_checked(), "X's answer after the reload")
    tab_a.bring_to_front()
    tab_a.get_by_role("button", name="Next object").click()   # A catches up: X, as B left it
    tab_a.get_by_text(f"This object is a {nxt.name}.").wait_for()
    tab_a.context.close()


def test_five_answers_on_one_line_at_1280_and_the_guide_said_once(browser, server):  # noqa: F811
    with server["store"].write() as con:            # a car: the widest scale ("Maybe Non-emergency")
        con.execute("UPDATE objects SET status = 'pending' WHERE class <> 'car'")
    page = _page(browser, server)                   # 1280 px wide, the sidebar open
    _sign_in_worker(page, "layout-w1")
    _go(page, "Annotate", "Describe the object")
    cls = get_class(_shown_class(page))
    assert cls.name == "car"
    for attr in cls.attributes:
        labels = page.get_by_role("radiogroup", name=attr.question).locator("label")
        ys = [round(labels.nth(i).bounding_box()["y"]) for i in range(labels.count())]
        assert len(ys) == 5 and max(ys) - min(ys) <= 2, (attr.question, ys)
    box = page.get_by_role("textbox", name="Describe the object")
    box.fill("a couch")
    box.blur()
    page.get_by_role("button", name="Submit").click()
    page.get_by_text("description: too short").wait_for()
    body = page.inner_text("body")
    assert body.count(DESCRIPTION_GUIDE) == 1, body   # the caption under the box, once
    page.context.close()
