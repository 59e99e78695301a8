"""Annotate: the next object you have not rated, its 360° views, six questions, a description."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import streamlit as st  # noqa: E402

from app import ui  # noqa: E402
from app.services import annotation, media  # noqa: E402
from dataset.core.schema import get_class  # noqa: E402

st.set_page_config(page_title="Annotate", layout="wide")
ui.sidebar()
p = ui.require_signed_in()
store = ui.store()
st.title("Annotate")

flash = st.session_state.pop("annotate_flash", None)
if flash:
    st.success(flash)

a = st.session_state.get("assignment")
if a is None:
    a = annotation.next_object(store, p.annotator_id)
    st.session_state["assignment"] = a
if a is None:
    st.info("Nothing left for you to rate: you have rated every object that is open for "
            "annotation. Thank you!")
    st.stop()

cls = get_class(a.class_name)
views, questions = st.columns([1, 2], gap="large")
with views:
    st.write(f"This object is a **{a.class_name}**. Look at it from all sides, then answer the "
             f"questions about it.")
    st.markdown("**360° view**")
    ui.turntable(media.turntable(store, a.object_id), width=300)
    st.markdown("**3D view**")
    ui.mesh(store, a.object_id, key=f"mesh-{a.token}", height=300)

with questions, st.form(f"rate-{a.token}"):
    answers = {attr.name: st.radio(attr.question, attr.labels, index=None, horizontal=True,
                                   key=f"{a.token}-{attr.name}")
               for attr in cls.attributes}
    text = st.text_area("Describe the object", key=f"{a.token}-description",
                        max_chars=annotation.MAX_CHARS, help=annotation.DESCRIPTION_GUIDE,
                        placeholder="e.g. a long, low couch with thin square arms and three "
                                    "seat cushions on short legs")
    st.caption(annotation.DESCRIPTION_GUIDE)
    submitted = st.form_submit_button("Submit", type="primary")

if submitted:
    result = annotation.submit_annotation(store, p, a, answers, text)
    if result.stored or result.duplicate:
        st.session_state["assignment"] = None
        st.session_state["annotate_flash"] = (
            "Stored — thank you." if result.stored else "That form was already stored once.")
        st.rerun()
    for name, message in result.errors.items():
        st.error(message)
    if "form" in result.errors:  # the form itself is unusable (object withdrawn, rated, ...)
        st.session_state["assignment"] = None
        st.button("Next object")

st.caption(f"You have submitted {annotation.annotation_progress(store, p.annotator_id)['submitted']} "
           f"responses.")
