"""Gold items end to end in a real browser (issue 29.4): a curator marks two of an object's
questions as gold on Curate, an annotator is served that object (nothing on the page says it
is gold) and rates it, one answer right and one wrong, and Audit shows that worker's gold
accuracy, 50 %.

Same setup as test_app_browser.py (the Streamlit server on a copy of the app store, headless
Debian Chromium), with ``GBEO_GOLD_RATE=1`` so the gold object is the worker's first.
"""
from __future__ import annotations

import re
import shutil

import pytest

from dataset.core.schema import get_class
from dataset.core.store import Store
from test_app_browser import (CHROMIUM, DESCRIPTION, _go, _page, _sign_in_curator, _sign_in_worker,
                              _store_df, serve)
from test_app_browser import browser  # noqa: F401  (fixture)
from test_app_browser_annotate import _shown_class, _wait_for
from dataset.core.live import live_store

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(),
                                reason="Debian chromium is not installed at /usr/bin/chromium")


@pytest.fixture(scope="module")
def gold_server(app_template, tmp_path_factory):
    work = tmp_path_factory.mktemp("browser-gold")
    root = work / "store"
    shutil.copytree(app_template, root)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GBEO_GOLD_RATE", "1")
        mp.setenv("GBEO_QUEUE_POLICY", "least-annotated")
        with serve(root, work) as url:
            yield {"url": url, "store": Store(root), "log": work}


def test_gold_marked_on_curate_rated_on_annotate_scored_on_audit(browser, gold_server):  # noqa: F811
    srv = gold_server
    cur = _page(browser, srv)
    _sign_in_curator(cur)
    _go(cur, "Curate", "objects match the filter")
    first = _store_df(srv, "SELECT object_id, class FROM objects ORDER BY class, object_id "
                           "LIMIT 1").iloc[0]  # the Curate page opens on the first object
    oid, cls = first["object_id"], get_class(first["class"])
    cur.get_by_text(f"Gold items of {oid}").click()
    two = cls.attributes[:2]
    for attr in two:
        cur.get_by_text(f"gold: {attr.name}", exact=True).click()
    # the known answers start from the object's mean rating; the first is set by hand to 5
    cur.get_by_role("radiogroup", name=re.compile(re.escape(two[0].question))) \
        .get_by_text(two[0].labels[4], exact=True).click()
    cur.get_by_role("button", name="Save gold items").click()
    cur.get_by_text(f"{oid}: 2 gold items saved").wait_for()
    gold = _store_df(srv, "SELECT attribute, value, tolerance, curator FROM gold_items "
                          "WHERE object_id = ?", [oid]).set_index("attribute")
    assert sorted(gold.index) == sorted(a.name for a in two)
    assert gold.loc[two[0].name, "value"] == 5 and set(gold["tolerance"]) == {1.0}
    known = int(gold.loc[two[1].name, "value"])

    ann = _page(browser, srv)
    _sign_in_worker(ann, "crowd-w1")
    _go(ann, "Annotate", "Describe the object")
    assert _shown_class(ann) == cls.name
    drafts = lambda: live_store(srv["store"].root).df(  # noqa: E731
        "SELECT object_id FROM drafts WHERE annotator_id = 'crowd-w1'")["object_id"].tolist()
    assert _wait_for(drafts, "the worker's open form") == [oid]  # the gold object first (rate 1)
    assert "gold" not in ann.inner_text("body").lower()  # nothing tells the worker
    wrong = known + 2 if known <= 3 else known - 2  # two points off: outside a tolerance of 1
    for i, attr in enumerate(cls.attributes):
        value = 5 if attr is two[0] else wrong if attr is two[1] else (i % 5) + 1
        ann.get_by_role("radiogroup", name=attr.question) \
            .get_by_text(attr.labels[value - 1], exact=True).click()
    ann.get_by_role("textbox", name="Describe the object").fill(DESCRIPTION.format(cls.name))
    ann.get_by_role("button", name="Submit", exact=True).click()
    ann.get_by_text("Stored — thank you.").wait_for()
    # issue 37.2: the "change your last answer" expander named the object; no id is shown now
    ann.get_by_text("Change your last answer").wait_for()
    body = ann.inner_text("body")
    assert oid not in body and "gold" not in body.lower()
    stored = _store_df(srv, "SELECT attribute, value FROM ratings WHERE annotator_id = 'crowd-w1' "
                            "AND object_id = ?", [oid]).set_index("attribute")["value"]
    assert len(stored) == 6 and stored[two[0].name] == 5 and stored[two[1].name] == wrong
    ann.context.close()

    _go(cur, "Audit", "Gold accuracy")
    row = cur.locator('[data-testid="stTable"] tr', has_text="crowd-w1")
    row.first.wait_for()
    cells = [c.strip() for c in row.first.locator("td, th").all_inner_texts()]
    assert "crowd-w1" in cells and "50%" in cells and "2" in cells, cells
    assert "flagged" not in cells  # two gold ratings are too few to flag anyone
    cur.context.close()
