"""Annotate: the next object you have not rated, its 360° views, six questions, a description.

The form is kept on the server as it is filled (`annotation.save_draft`), so a reload shows the
same object with the same answers; the questions live in a fragment, so answering one does not
redraw the views. The page draws the next object from the app's kept view of store.duckdb
(`liveview`) and cached blobs, so a snapshot or an import holding that file never delays it; the
turnable 3D view is drawn only when the annotator asks for it. Keys (see `ui.hotkeys`): 1-5
answer the highlighted question, ↑/↓ or Tab move, Enter submits.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import streamlit as st  # noqa: E402

from app import ui  # noqa: E402
from app.services import annotation, completion, liveview, media  # noqa: E402
from dataset.core.credentials import SecretsError  # noqa: E402
from dataset.core.schema import get_class  # noqa: E402

p, store = ui.page("Annotate")

target = ui.session_target()
s = ui.session()
done = (annotation.session_progress(store, p.annotator_id, s.started) if s is not None
        else annotation.annotation_progress(store, p.annotator_id)["submitted"])
st.progress(min(done / target, 1.0), text=completion.progress_text(done, target))
try:
    code = completion.code_for_session(store, p.annotator_id, s.session_id if s else None, done,
                                       target)
except SecretsError as exc:  # STORE/secrets/completion.key broken: named from the store only
    ui.secrets_broken(exc)
if done >= target:  # said plainly, with what to do next; never "21 of 20" without a word
    st.success(completion.target_reached_text(done, target, code))
    if code is not None:
        st.code(code, language=None)
else:
    left = completion.session_estimate(store, p.annotator_id, s.started if s else None,
                                       target - done)
    if left is not None:
        st.caption(left.text())

flash = st.session_state.pop("annotate_flash", None)  # shown below, once a next object is known

a = st.session_state.get("assignment")
if a is None:
    got = annotation.open_draft(store, p.annotator_id)
    if got is not None:  # a reload, or a new tab: the same object, the answers given so far
        a, saved, saved_text = got
        for attr, label in saved.items():
            st.session_state.setdefault(f"{a.token}-{attr}", label)
        st.session_state.setdefault(f"{a.token}-description", saved_text)
    else:
        try:
            a = annotation.new_assignment(store, p)
        except annotation.QueueConfigError as exc:  # $GBEO_QUEUE_POLICY or $GBEO_GOLD_RATE
            st.error(f"The annotation queue cannot serve objects: {exc}. Ask the app's operator.")
            st.stop()
        except SecretsError as exc:  # STORE/secrets/gold.key broken: named from the store only
            st.error(f"The annotation queue cannot serve objects: {exc.public}")
            st.stop()
    st.session_state["assignment"] = a
if a is None:  # the end of the queue: no "here is the next object" flash above it
    st.info("Nothing left for you to rate: you have rated every object that is open for "
            "annotation. Thank you!" + ("" if done >= target else
                                        f" You have rated {done} of {target}: the queue ran "
                                        f"out before your target, so tell the task's "
                                        f"requester (no completion code is due yet)."))
    st.stop()
if flash:
    st.success(flash)

cls = get_class(a.class_name)
guide, placeholder = annotation.class_guide(a.class_name)
ui.annotate_layout()  # a scale's five answers on one line at 1280 px
views, questions = st.columns([1, 2], gap="medium")
with views:
    st.write(f"This object is a **{a.class_name}**. Look at it from all sides, then answer the "
             f"questions about it.")
    st.markdown("**360° view**")
    shown = liveview.current(store, refresh=False)  # what to draw: no wait on store.duckdb
    if a.object_id in shown.shaded:
        ui.turntable_blob(store, shown.shaded[a.object_id], width=420)
    else:  # rendered after the view was read: from store.duckdb, waiting if it must
        ui.turntable(media.turntable(store, a.object_id), width=420)
    # the turnable 3D view on request, and then for every object until turned off: drawing it
    # is most of a browser's work per object (WebGL), and the turntable already shows all sides
    if st.toggle("3D view you can turn", key="annotate_3d",
                 help="drag to turn, scroll to zoom; stays on for the next objects"):
        ui.mesh(store, a.object_id, key=f"mesh-{a.token}", height=380,
                blob=shown.mesh_blobs.get(a.object_id))
    with st.expander(f"How to answer for a {a.class_name}", expanded=done == 0):
        st.markdown(guide)
        if st.toggle("Show examples of each scale's two ends", key="annotate_examples"):
            ui.pole_examples(store, cls)


def _answers() -> dict:
    return {x.name: st.session_state.get(f"{a.token}-{x.name}") for x in cls.attributes}


def _text() -> str:
    return st.session_state.get(f"{a.token}-description") or ""


STALE = ("This form was already submitted (in another tab or window), so this answer was not "
         "kept; take the next object.")


def _save_draft() -> None:
    if not annotation.save_draft(store, p, a, _answers(), _text()):
        # a stale tab: the draft row is the other tab's next object, left as it is
        st.session_state[f"{a.token}-errors"] = {"form": STALE}
        st.session_state["assignment"] = None


def _submit() -> None:
    result = annotation.submit_annotation(store, p, a, _answers(), _text())
    st.session_state[f"{a.token}-errors"] = result.errors
    if result.stored or result.duplicate:
        st.session_state["assignment"] = None
        st.session_state["annotate_flash"] = (
            "Stored — thank you." if result.stored else "That form was already stored once.")
        st.session_state["annotate_next"] = True
    elif "form" in result.errors:  # the form itself is unusable (object withdrawn, rated, ...)
        st.session_state["assignment"] = None


def _skip(kind: str) -> None:
    note = st.session_state.get(f"{a.token}-broken-note", "")
    try:
        annotation.skip_object(store, p, a, kind, note)
    except (ValueError, KeyError, PermissionError) as exc:
        st.session_state[f"{a.token}-errors"] = {"form": str(exc)}
        return
    st.session_state["assignment"] = None
    st.session_state["annotate_flash"] = ("Reported — a curator will look at this mesh. Here is "
                                          "the next object." if kind == "broken" else
                                          "Skipped. Here is the next object.")
    st.session_state["annotate_next"] = True


def _without_guide(message: str) -> str:
    """A description error without the guide the caption under the box already shows."""
    for joint in (" — ", "; "):
        if message.endswith(joint + annotation.DESCRIPTION_GUIDE):
            return message[:-len(annotation.DESCRIPTION_GUIDE)] + "see the guide below"
    return message


@st.fragment
def _questions() -> None:
    if st.session_state.pop("annotate_next", False):
        st.rerun()  # a new object: the whole page, views included
    errors = st.session_state.get(f"{a.token}-errors", {})
    with st.container(key=f"annotate-form-{a.token}"):
        for attr in cls.attributes:
            st.radio(attr.question, attr.labels, index=None, horizontal=True,
                     key=f"{a.token}-{attr.name}", on_change=_save_draft)
            if attr.name in errors:
                st.error(errors[attr.name])
        st.text_area("Describe the object", key=f"{a.token}-description",
                     max_chars=annotation.MAX_CHARS, help=annotation.DESCRIPTION_GUIDE,
                     placeholder=placeholder, on_change=_save_draft)
        if "description" in errors:  # the guide is printed just below: not a second time
            st.error(_without_guide(errors["description"]))
        st.caption(annotation.DESCRIPTION_GUIDE)
        if "form" in errors:
            st.error(errors["form"])
        submit, skip, broken = st.columns([1, 1, 2])
        submit.button("Submit", type="primary", on_click=_submit)
        skip.button("Skip", on_click=_skip, args=("skip",), help="not sure: show me another object")
        with broken.popover("Report a broken mesh"):
            st.text_input("What is wrong? (optional)", key=f"{a.token}-broken-note",
                          placeholder="e.g. missing parts, not a " + a.class_name)
            st.button("Report and skip", on_click=_skip, args=("broken",))
        st.caption("Keys: **1–5** answer the highlighted question and move to the next, **↑/↓** "
                   "or **Tab** move between questions, **Enter** submits.")
    if "form" in errors and st.session_state.get("assignment") is None:
        if st.button("Next object"):
            st.rerun()


with questions:
    _questions()


@st.fragment
def _edit_last() -> None:
    last = annotation.last_response(store, p.annotator_id)
    if last is None:
        return
    # no object id here (nor anywhere on this page): ids let workers collect and share which
    # objects they were served, the first step to telling gold ones apart
    with st.expander(f"Change your last answer (the {last['class_name']} you rated last)"):
        lcls = get_class(last["class_name"])
        with st.form(f"edit-{last['response_id']}"):
            answers = {x.name: st.radio(x.question, x.labels, horizontal=True,
                                        index=x.labels.index(last["answers"][x.name])
                                        if x.name in last["answers"] else None,
                                        key=f"edit-{last['response_id']}-{x.name}")
                       for x in lcls.attributes}
            text = st.text_area("Description", value=last["text"], max_chars=annotation.MAX_CHARS,
                                key=f"edit-{last['response_id']}-description")
            if st.form_submit_button("Save changes"):
                result = annotation.edit_last_response(store, p, last["response_id"], answers, text)
                if result.stored:
                    st.success("Your last answer was changed.")
                for message in result.errors.values():
                    st.error(message)


with questions:
    _edit_last()

ui.hotkeys(a.token)
