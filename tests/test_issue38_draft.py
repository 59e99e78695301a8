"""Issue 38.3: a stale second tab must not wipe the draft another tab moved on to."""
from __future__ import annotations

from app import services
from app.services import annotation, sessions
from dataset.core.schema import get_class
from dataset.core.live import live_store

TEXT = "a wide couch with thick rolled arms and a low straight back"


def test_a_stale_tab_cannot_replace_the_draft_of_the_object_the_other_tab_moved_to(app_store):
    w = services.sign_in_annotator(app_store, "W1")
    tab_a = sessions.resume_session(app_store, sessions.start_session(app_store, w).token)
    tab_b = sessions.resume_session(app_store, sessions.start_session(app_store, w).token)
    assert tab_a.session_id != tab_b.session_id and tab_a.principal == tab_b.principal == w

    first = annotation.new_assignment(app_store, tab_a.principal)  # tab A shows it
    a_form, _, _ = annotation.open_draft(app_store, "W1")           # tab B opens the same form
    assert a_form.token == first.token
    cls = get_class(first.class_name)
    answers = {x.name: x.labels[2] for x in cls.attributes}
    assert annotation.submit_annotation(app_store, tab_b.principal, a_form, answers, TEXT).stored
    nxt = annotation.new_assignment(app_store, tab_b.principal)     # B moves on to X
    assert nxt is not None and nxt.object_id != first.object_id
    b_answers = {get_class(nxt.class_name).attributes[0].name:
                 get_class(nxt.class_name).attributes[0].labels[4]}
    annotation.save_draft(app_store, tab_b.principal, nxt, b_answers, "half written")

    # a click in tab A, still on the submitted object: refused, nothing replaced
    late = annotation.save_draft(app_store, tab_a.principal, first, answers, "late click")
    got = annotation.open_draft(app_store, "W1")                     # B reloads
    assert got is not None, "tab B's draft of X was wiped"
    form, saved, text = got
    assert (form.token, form.object_id) == (nxt.token, nxt.object_id)
    assert saved == b_answers and text == "half written"
    rows = live_store(app_store.root).df("SELECT token FROM drafts WHERE annotator_id = 'W1'")
    assert rows["token"].tolist() == [nxt.token]
    assert late is False  # the caller is told the click was dropped
