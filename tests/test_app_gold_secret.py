"""Issue 37.2 in the app: the gold schedule is drawn from the store's secret
(STORE/secrets/gold.key), and nothing the Annotate page shows tells a gold object apart.

The code before this issue drew each worker's phase from sha256 of the public seed "gold" and
the worker id: from the code alone a new worker's gold positions were predicted 40 of 40 times,
and the "change your last answer" expander showed the object id, so workers could collect and
share the gold set.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil

import numpy as np
import pytest

from app import services
from app.services import annotation, curation, queueing
from app.services.queueing import QueueSettings
from conftest import APP_CURATOR, APP_PASSWORD, run_cli
from dataset.core.accounts import Principal
from test_app_gold_queue import answers_for, first_attribute, objects
from test_app_pages import page
from app.services import liveview
from dataset.core.live import live_store

TEXT = "a long couch with two thin square arms and three seat cushions"


def _copy(template, where):
    root = where / "store"
    shutil.copytree(template, root)
    return services.open_store(root)


def _mark(store, step: int) -> set[str]:
    cur = services.sign_in_curator(store, APP_CURATOR, APP_PASSWORD)
    gold = set(objects(store)[::step])
    for oid in gold:
        curation.mark_gold(store, cur, oid, {first_attribute(store, oid): (3, 1)})
    return gold


def _gold_positions(store, who: str, gold: set[str], rate: float, n: int) -> list[int]:
    w = services.sign_in_annotator(store, who)
    out = []
    for i in range(n):
        a = services.next_object(store, who, settings=QueueSettings("least-annotated", rate))
        if a.object_id in gold:
            out.append(i)
        annotation.skip_object(store, w, a)  # a skip is a served object too
    return out


def _old_formula(who: str, rate: float, n: int) -> list[int]:
    """The positions the old code served, computable by anyone with the code."""
    u = int.from_bytes(hashlib.sha256(f"gold\x1f{who}".encode()).digest()[:8], "big") / 2.0**64
    out, g = [], 0
    for i in range(n):
        if int(np.floor(rate * (i + 1) + u)) > g:
            out.append(i)
            g += 1
    return out


def test_two_stores_with_different_secrets_serve_different_gold_schedules(app_template, tmp_path):
    """The same gold set, the same worker ids, the same rate: each store's gold.key (made on
    first use, 32 bytes, 0600) gives its own schedule, and none is the public formula's."""
    a, b = _copy(app_template, tmp_path / "a"), _copy(app_template, tmp_path / "b")
    gold = _mark(a, 6)
    assert _mark(b, 6) == gold  # 12 of the 72 objects in both
    rate, n = 0.25, 40
    differ = same_as_old = 0
    for who in ("new-w1", "new-w2"):
        pa, pb = _gold_positions(a, who, gold, rate, n), _gold_positions(b, who, gold, rate, n)
        assert len(pa) == len(pb) == rate * n  # the rate still holds
        differ += pa != pb
        same_as_old += pa == _old_formula(who, rate, n) or pb == _old_formula(who, rate, n)
    assert differ == 2 and same_as_old == 0
    for store in (a, b):
        key = store.root / "secrets" / queueing.GOLD_KEY_FILE
        assert key.stat().st_size == 32 and key.stat().st_mode & 0o777 == 0o600
    assert (a.root / "secrets/gold.key").read_bytes() != (b.root / "secrets/gold.key").read_bytes()


def test_the_gold_key_is_out_of_the_sql_consoles_reach(app_store):
    _mark(app_store, 12)
    services.next_object(app_store, "w-key", settings=QueueSettings("least-annotated", 0.5))
    path = app_store.root / "secrets" / queueing.GOLD_KEY_FILE
    secret = path.read_bytes().hex()
    for sql in (f"SELECT hex(content) FROM read_blob('{path}')",
                f"SELECT content FROM read_text('{path}')",
                "SELECT hex(content) FROM read_blob('secrets/gold.key')"):
        proc = run_cli("dataset", "sql", sql, store=app_store)
        assert proc.returncode != 0, (sql, proc.stdout)
        assert secret.lower() not in (proc.stdout + proc.stderr).lower()


def test_the_secrets_are_out_of_reach_of_the_allowed_file_functions(app_store):
    """read_blob and read_text are refused by name, so probing with them alone would pass even
    if STORE/secrets/ were in DuckDB's allowed paths: read_parquet and parquet_metadata are on
    the allow-list, and the secrets' paths must still be refused (DuckDB's file sandbox)."""
    from dataset.core import accounts
    _mark(app_store, 12)
    services.next_object(app_store, "w-key", settings=QueueSettings("least-annotated", 0.5))
    accounts.session_key(app_store)
    for name in (queueing.GOLD_KEY_FILE, "session.key"):
        path = app_store.root / "secrets" / name
        secret = path.read_bytes()
        assert len(secret) == 32, name
        for sql in (f"SELECT * FROM read_parquet('{path}')",
                    f"SELECT * FROM parquet_metadata('{path}')",
                    f"SELECT * FROM read_parquet('secrets/{name}')",
                    f"SELECT * FROM parquet_metadata('secrets/{name}')"):
            proc = run_cli("dataset", "sql", sql, store=app_store)
            said = proc.stdout + proc.stderr
            assert proc.returncode != 0, (sql, proc.stdout)
            assert "Permission Error" in said or "refused" in said, (sql, said)
            assert "magic bytes" not in said, (sql, said)  # what a file it could open gives
            assert secret.hex() not in said.lower() and "Traceback" not in said, (sql, said)


def test_a_broken_gold_key_is_one_message_on_the_page(app_store, monkeypatch):
    """A gold.key that is a link is refused by name from the store (no server path, no
    traceback), and nothing is served until an administrator fixes it."""
    _mark(app_store, 12)
    secrets = app_store.root / "secrets"
    secrets.mkdir(mode=0o700, exist_ok=True)
    (app_store.root / "elsewhere.key").write_bytes(os.urandom(32))
    os.symlink(app_store.root / "elsewhere.key", secrets / queueing.GOLD_KEY_FILE)
    monkeypatch.setenv("GBEO_GOLD_RATE", "0.5")
    at = page("1_Annotate", Principal("broken-key-w", "annotator"))
    shown = " ".join(e.value for e in at.error)
    assert "STORE/secrets/gold.key" in shown and str(app_store.root) not in shown
    assert live_store(app_store.root).df("SELECT count(*) AS n FROM drafts WHERE annotator_id "
                                         "= 'broken-key-w'")["n"][0] == 0


# ------------------------------------------------------------------ what the page shows

def _everything(at) -> str:
    """Every element's content on the page (labels, options, text, captions, expander titles),
    as Streamlit would send it to the browser, less images and charts (the object's own look)."""
    parts = []

    def walk(node):
        proto = getattr(node, "proto", None)
        kind = getattr(node, "type", "")
        if proto is not None and kind not in ("imgs", "plotly_chart", "image"):
            parts.append(str(proto))
        for child in getattr(node, "children", {}).values():
            walk(child)
    walk(at._tree)
    return "\n".join(parts)


def _shown(store, who: str, rate: float, monkeypatch) -> tuple[str, str]:
    """(the page's content, the object served) for a worker who has skipped every object but
    the couches and rated one couch, so the page serves a couch and offers to change that last
    answer: two such workers see pages of the same shape, whatever is gold."""
    monkeypatch.setenv("GBEO_GOLD_RATE", str(rate))
    monkeypatch.setenv("GBEO_QUEUE_POLICY", "least-annotated")
    w = services.sign_in_annotator(store, who)
    with store.write() as con:
        con.execute("INSERT INTO annotation_skips SELECT ?, object_id, 'skip', '', now() FROM "
                    "objects WHERE class <> 'couch'", [who])
    # Written straight into store.duckdb, past the app: the queue reads a kept view of it that
    # is re-read only when that needs no wait (app.services.liveview), and the previous
    # worker's submission had the background mover holding the file now and then, so the
    # skips were sometimes not seen yet (a car served; flaky under load). Forgotten, the view
    # is read again, waiting if it must.
    liveview.forget(store)
    first = services.next_object(store, who, settings=QueueSettings("least-annotated", rate))
    assert first.class_name == "couch"
    r = services.submit_annotation(store, w, first, answers_for(first.class_name), TEXT)
    assert r.stored, r.errors
    at = page("1_Annotate", w)
    served = live_store(store.root).df("SELECT object_id, class FROM drafts WHERE annotator_id "
                                       "= ?", [who]).iloc[0]
    assert served["class"] == "couch"
    labels = [e.label for e in at.expander]
    assert any(x.startswith("Change your last answer") for x in labels), labels
    return _everything(at), str(served["object_id"])


def test_the_annotate_page_shows_no_object_id_and_gold_looks_like_any_other(app_store,
                                                                            monkeypatch):
    """Regression: the expander read "Change your last answer (object couch-...)". Now no object
    id is anywhere on the page, and a page serving a gold couch (after a gold one) is the same
    as one serving a plain couch (after a plain one) but for the form's token and the mesh's
    triangle count."""
    store = app_store
    gold = set(objects(store, "couch")[::4])
    cur = services.sign_in_curator(store, APP_CURATOR, APP_PASSWORD)
    for oid in gold:
        curation.mark_gold(store, cur, oid, {first_attribute(store, oid): (3, 1)})
    ids = objects(store)
    norm = {}
    for who, rate in (("page-w1", 1.0), ("page-w2", 0.0)):
        content, served = _shown(store, who, rate, monkeypatch)
        assert (served in gold) == (rate == 1.0), (who, served)
        leaked = [o for o in ids if o in content]
        assert not leaked, (who, leaked[:3])
        assert "gold" not in content.lower()
        content = re.sub(r"app-[0-9a-f]{24}", "<token>", content.replace(who, "<worker>"))
        content = re.sub(r"\$\$ID-[0-9a-f]{32}", "<element>", content)  # Streamlit's, by token
        content = re.sub(r"\(\d+ triangles shown\)", "(N triangles shown)", content)  # its mesh
        norm[who] = content
    import difflib
    diff = list(difflib.unified_diff(norm["page-w1"].splitlines(), norm["page-w2"].splitlines(),
                                     lineterm="", n=2))
    assert not diff, "\n".join(diff[:80])


@pytest.mark.parametrize("message_of", ["rejected", "rated"])
def test_form_errors_name_no_object(app_store, message_of):
    store = app_store
    w = services.sign_in_annotator(store, f"err-{message_of}")
    a = services.next_object(store, w.annotator_id, settings=QueueSettings("least-annotated", 0))
    if message_of == "rejected":
        with store.write() as con:
            con.execute("UPDATE objects SET status = 'rejected' WHERE object_id = ?", [a.object_id])
    else:
        assert services.submit_annotation(store, w, a, answers_for(a.class_name), TEXT).stored
        a = annotation.Assignment(a.object_id, a.class_name, "app-" + "0" * 24, a.shown_at)
    r = services.submit_annotation(store, w, a, answers_for(a.class_name), TEXT)
    assert not r.stored and "form" in r.errors and a.object_id not in r.errors["form"]


def test_no_gold_object_is_shown_as_an_example_of_a_scales_end(app_store):
    """The examples show the crowd's answer: a gold object there would give its answer away."""
    store = app_store
    before = annotation.pole_examples(store, "couch")
    shown = {o for pair in before.values() for o in pair if o is not None}
    assert shown
    cur = services.sign_in_curator(store, APP_CURATOR, APP_PASSWORD)
    for oid in shown:
        curation.mark_gold(store, cur, oid, {first_attribute(store, oid): (3, 1)})
    after = annotation.pole_examples(store, "couch")
    again = {o for pair in after.values() for o in pair if o is not None}
    assert again and not again & shown
