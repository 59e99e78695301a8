"""Curate (curators): filter objects by flag, score and class; accept or reject; snapshots."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import streamlit as st  # noqa: E402

from app import ui  # noqa: E402
from app.services import completion, curation, media  # noqa: E402
from dataset.core.completion import CodeRefused  # noqa: E402
from dataset.core.credentials import SecretsError  # noqa: E402
from dataset.core.schema import class_names, get_class  # noqa: E402

p, store = ui.page("Curate", curator=True)


def _gold_form(oid: str) -> None:
    """Mark some of this object's questions as gold: a known answer (prefilled from the stored
    gold answer, else the object's mean rating) and a tolerance in points."""
    cls = get_class(queue.loc[queue["object_id"] == oid, "class"].iloc[0])
    start = curation.gold_prefill(store, oid)
    with st.expander(f"Gold items of `{oid}`", expanded=any(v["gold"] for v in start.values())):
        st.caption("A gold question has a known answer: a rating within the tolerance counts as "
                   "correct, and Audit shows each annotator's share of correct gold ratings. "
                   "Gold objects are mixed into annotators' queues without telling them.")
        with st.form(f"gold-{oid}"):
            marked, answers, tolerances = {}, {}, {}
            for attr in cls.attributes:
                v = start[attr.name]
                c1, c2, c3 = st.columns([3, 6, 2])
                mean = "" if v["mean"] is None else f" (mean rating {v['mean']:.1f})"
                marked[attr.name] = c1.checkbox(f"gold: {attr.name}", value=v["gold"],
                                                key=f"gold-{oid}-{attr.name}-on")
                answers[attr.name] = c2.radio(
                    f"{attr.question}{mean}", attr.labels, horizontal=True,
                    index=None if v["value"] is None else int(round(v["value"])) - 1,
                    key=f"gold-{oid}-{attr.name}-value")
                tolerances[attr.name] = c3.number_input(
                    f"tolerance ({attr.name})", min_value=0.0, max_value=2.0, step=0.5,
                    value=float(v["tolerance"]), key=f"gold-{oid}-{attr.name}-tolerance")
            save = st.form_submit_button("Save gold items")
        if save:
            try:
                items = {}
                for attr in cls.attributes:
                    if not marked[attr.name]:
                        continue
                    if answers[attr.name] is None:
                        raise curation.GoldError(attr.name, f"{attr.name}: choose the known answer")
                    items[attr.name] = (attr.labels.index(answers[attr.name]) + 1,
                                        tolerances[attr.name])
                if items:
                    n = curation.mark_gold(store, p, oid, items, replace=True)
                    done = f"{n} gold item{'s' * (n != 1)} saved"
                elif any(v["gold"] for v in start.values()):
                    n = curation.remove_gold(store, p, oid)
                    done = f"{n} gold item{'s' * (n != 1)} removed"
                else:
                    raise curation.GoldError("attribute", "tick a question to mark it as gold")
                st.session_state["curate_flash"] = f"{oid}: {done}"
                st.rerun()
            except (ValueError, KeyError, PermissionError) as exc:
                st.error(str(exc))


def _gold_list() -> None:
    st.subheader("Gold items")
    gold = curation.gold_items(store)
    if gold.empty:
        st.info("no gold items yet: open an object above and mark some of its questions as gold")
        return
    st.dataframe(gold, hide_index=True, height=200)
    with st.form("gold_remove"):
        gone = st.multiselect("Remove gold items", list(zip(gold["object_id"], gold["attribute"])),
                              format_func=lambda pair: f"{pair[0]} · {pair[1]}",
                              key="gold_remove_pairs")
        if st.form_submit_button("Remove"):
            try:
                if not gone:
                    raise ValueError("choose the gold items to remove")
                n = sum(curation.remove_gold(store, p, o, [a for o2, a in gone if o2 == o])
                        for o in sorted({o for o, _ in gone}))
                st.session_state["curate_flash"] = f"{n} gold item{'s' * (n != 1)} removed"
                st.rerun()
            except (ValueError, KeyError, PermissionError) as exc:
                st.error(str(exc))


def _objects(n: int) -> str:
    """"1 object", "3 objects": the counts this page prints."""
    return f"{n} object{'s' * (n != 1)}"


flash = st.session_state.pop("curate_flash", None)
if flash:
    st.success(flash)

c1, c2, c3, c4 = st.columns(4)
classes = c1.multiselect("Class", class_names())
statuses = c2.multiselect("Status", curation.STATUSES)
check = c3.selectbox("Check", ["(any check)", *curation.check_names(store)])
check = None if check == "(any check)" else check
flag = c4.radio("Flag", curation.FLAG_FILTERS, horizontal=True)
min_score = max_score = None
if check:
    s1, s2 = st.columns(2)
    if s1.checkbox("minimum score"):
        min_score = s1.number_input("score ≥", value=0.0, format="%.4f")
    if s2.checkbox("maximum score"):
        max_score = s2.number_input("score ≤", value=1.0, format="%.4f")

queue = curation.curation_queue(store, classes, statuses, check, flag, min_score, max_score)
st.caption(f"{_objects(len(queue))} match{'es' * (len(queue) == 1)} the filter")
st.dataframe(queue, hide_index=True, height=240)

ids = queue["object_id"].tolist()
advance = st.session_state.pop("curate_advance", None)
if advance is not None:  # after a decision: the next object, an empty decision form
    for k in ("one_status", "one_reason"):
        st.session_state.pop(k, None)
    if advance in ids:
        st.session_state["curate_object"] = advance
if not queue.empty:
    oid = st.selectbox("Object", ids, key="curate_object")
    left, right = st.columns(2)
    with left:
        st.markdown("**Renders**")
        ui.turntable(media.turntable(store, oid))
    with right:
        st.markdown("**Mesh**")
        ui.mesh(store, oid, key=f"mesh-{oid}")
    st.markdown("**Checks**")
    st.dataframe(curation.object_checks(store, oid), hide_index=True)
    _gold_form(oid)

    one, bulk = st.columns(2)
    with one, st.form("decide_one"):
        st.markdown(f"**Decide `{oid}`**")
        status = st.radio("Decision", ["accepted", "rejected", "pending"], horizontal=True,
                          index=None, key="one_status")
        reason = st.text_input("Reason (required to reject)", key="one_reason")
        go_one = st.form_submit_button("Record decision")
    with bulk, st.form("decide_bulk"):
        st.markdown(f"**Decide {'the' if len(queue) == 1 else 'all'} {_objects(len(queue))} in the filter**")
        b_status = st.radio("Decision", ["accepted", "rejected", "pending"], horizontal=True,
                            index=None, key="bulk_status")
        b_reason = st.text_input("Reason (required to reject)", key="bulk_reason")
        sure = st.checkbox(f"yes, apply to {'the' if len(queue) == 1 else 'all'} "
                           f"{_objects(len(queue))}", key="bulk_sure")
        go_bulk = st.form_submit_button("Record for all")
    try:
        if go_one:
            if status is None:
                raise ValueError("choose a decision: accepted, rejected or pending")
            n = curation.decide(store, p, [oid], status, reason)
            st.session_state["curate_flash"] = f"{oid}: {status}"
            rest = ids[ids.index(oid) + 1:] + ids[:ids.index(oid)]
            st.session_state["curate_advance"] = rest[0] if rest else ""
            st.rerun()
        if go_bulk:
            if b_status is None:
                raise ValueError("choose a decision: accepted, rejected or pending")
            if not sure:
                st.error("tick the confirmation to apply the decision to every object in the filter")
            else:
                n = curation.decide(store, p, queue["object_id"].tolist(), b_status, b_reason)
                st.session_state["curate_flash"] = f"{_objects(n)}: {b_status}"
                st.rerun()
    except (ValueError, KeyError, PermissionError) as exc:
        st.error(str(exc))

_gold_list()

st.subheader("Verify a completion code")
with st.form("verify_code"):
    st.caption("The code a crowd worker pasted into MTurk or Prolific: it verifies only if this "
               "app issued it when that worker reached that session's target "
               "(`python -m dataset curator verify-code CODE` does the same).")
    pasted = st.text_input("Completion code", placeholder="WORKER:SESSION:TARGET:MAC")
    if st.form_submit_button("Verify"):
        try:
            got = completion.verify_for_curator(store, p, pasted)
        except CodeRefused as exc:
            st.error(f"Not verified: {ui.plain(str(exc))}")  # the pasted text, escaped
        except SecretsError as exc:
            st.error(f"Refused: {exc.public}")
        else:
            st.success(f"Verified: worker {got.worker} reached the target of {got.target} "
                       f"responses in session {got.session_id}.")

st.subheader("Decision log")
st.dataframe(curation.decision_log(store), hide_index=True, height=200)

st.subheader("Create a snapshot")
with st.form("snapshot"):
    versions = curation.snapshot_versions(store)
    st.caption(f"existing: {', '.join(versions) or 'none'}. Accepted objects only; banned "
               f"annotators' work left out.")
    version = st.text_input("Version", placeholder="v2")
    note = st.text_input("Note", placeholder="after curation round 2")
    tie = st.radio("Ties (mean rating exactly 3)", ["random", "drop"], horizontal=True)
    if st.form_submit_button("Create snapshot"):
        try:
            with st.spinner("freezing the store…"):
                m = curation.create_snapshot(store, p, version, note, tie)
            st.success(f"created {m['version']}: {m['counts']['objects_by_class']}, "
                       f"{m['counts']['responses']} responses")
        except Exception as exc:  # SnapshotError, ChecksumError, lock timeouts: all shown
            st.error(f"{type(exc).__name__}: {exc}")
