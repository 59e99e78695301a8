"""Home: sign in (annotators with a worker id, curators with a password) and what each page does.

Start the app with `streamlit run app/Home.py` (store: $GBEO_STORE, or `-- --store PATH`).
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout before any installed copy

import streamlit as st  # noqa: E402

from app import ui  # noqa: E402
from app.services import signin  # noqa: E402

st.set_page_config(page_title="Grounding BEO", page_icon="🛋️", layout="wide")
ui.sidebar()
st.title("Grounding language to 3D objects")
store = ui.store()
p = ui.principal()

if p is None:
    st.write("Sign in to annotate objects, take the human retrieval baseline, or curate.")
    worker_tab, curator_tab = st.tabs(["Annotator", "Curator"])
    with worker_tab, st.form("sign_in_annotator"):
        worker = st.text_input("Worker id", help="the id your crowd platform gave you")
        if st.form_submit_button("Sign in", type="primary"):
            try:
                ui.sign_in(signin.sign_in_annotator(store, worker))
                st.rerun()
            except (ValueError, PermissionError) as exc:
                st.error(str(exc))
    with curator_tab, st.form("sign_in_curator"):
        name = st.text_input("Curator name")
        password = st.text_input("Password", type="password")
        if st.form_submit_button("Sign in", type="primary"):
            try:
                ui.sign_in(signin.sign_in_curator(store, name, password, client=ui.client_id()))
                st.rerun()
            except signin.SignInError as exc:
                st.error(str(exc))
        st.caption("Curators are created on the command line: `python -m dataset curator add NAME`.")
else:
    st.success(f"Signed in as **{p.annotator_id}** ({p.role}).")
    pages = [("Annotate", "rate and describe objects you have not rated yet"),
             ("Human baseline", "pick which of three objects a description was written for"),
             ("Results", "runs and metrics; reports")]
    if p.is_curator:
        pages[2:2] = [("Curate", "accept or reject objects the checks flagged; create snapshots"),
                      ("Audit", "agreement, rating distributions, annotator quality; bans")]
    pages.append(("Ground", "ask a trained run which object a phrase means"))
    st.markdown("\n".join(f"- **{n}**: {d}" for n, d in pages))

