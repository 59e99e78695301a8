"""Human baseline: one description, three objects of its class; pick the one it describes."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import streamlit as st  # noqa: E402

from app import ui  # noqa: E402
from app.services import baseline, curation  # noqa: E402
from dataset.core.schema import class_names  # noqa: E402

p, store = ui.page("Human baseline", "Human retrieval baseline")

versions = curation.snapshot_versions(store)
if not versions:
    st.info("no snapshot yet: a curator creates one on the Curate page")
    st.stop()
c1, c2, c3 = st.columns(3)
version = c1.selectbox("Snapshot", versions[::-1])
cls = c2.selectbox("Class", class_names())
split = c3.selectbox("Objects from split", baseline.BASELINE_SPLITS,
                     help="test is the paper's protocol (the models' trials); 'all' is for "
                          "stores with fewer than three test objects of a class")

flash = st.session_state.pop("trial_flash", None)
if flash:
    st.success(flash)

key = (version, cls, split)
trial = st.session_state.get("trial")
if trial is None or (trial.snapshot, trial.class_name, trial.split) != key:
    try:
        trial = baseline.next_trial(store, p, version, cls, split)
    except ValueError as exc:
        st.warning(str(exc))
        st.stop()
    st.session_state["trial"] = trial

if trial is None:
    st.info(f"You have answered every {cls} description of this snapshot and split. Thank you!")
else:
    st.caption(f"Trial {trial.number} of {trial.total}")
    st.progress((trial.number - 1) / max(trial.total, 1))
    st.write("Which of these three objects does this description describe?")
    st.markdown(f"#### “{ui.plain(trial.text)}”")
    cols = st.columns(3)
    for i, (col, images) in enumerate(zip(cols, baseline.candidate_turntables(store, trial))):
        with col:
            ui.turntable(images, caption=f"Object {i + 1}", width=240)
    labels = [f"Object {i + 1}" for i in range(len(trial.candidates))]
    with st.form(f"pick-{trial.token}"):
        choice = st.radio("Your answer", labels, index=None, horizontal=True,
                          key=f"{trial.token}-choice")
        submitted = st.form_submit_button("Submit answer", type="primary")
    if submitted:
        result = baseline.submit_trial(store, p, trial,
                                       None if choice is None else labels.index(choice))
        if result.stored or result.duplicate:
            st.session_state["trial"] = None
            st.session_state["trial_flash"] = "Answer recorded — here is the next one."
            st.rerun()
        st.error(result.error)

st.subheader("Accuracy per class")
if trial is not None:
    # shown only once this participant is done: a live table would tell them, answer by
    # answer, whether they were right (n goes up by one, accuracy moves or not)
    st.caption("The accuracy table is shown once you have answered every trial of this class.")
    st.stop()
table = baseline.baseline_table(store, version, split)
if table.empty:
    st.caption("no answers yet")
else:
    st.caption("human accuracy with its standard error (chance is 1/3), beside the best real "
               "model's top-1 accuracy on the same class where a run has published it "
               "(yardsticks and chance are not models and are left out)")
    st.dataframe(table, hide_index=True)
    yard = baseline.yardstick_table(store)
    yard = yard[yard["class"].isin(table["class"])]
    if not yard.empty:
        st.markdown("**Yardstick (not a model)**")
        st.caption("An oracle on the language side: it ranks the candidates by their *true* "
                   "human ratings (`:ties-win` counts ties as wins), so it is a ceiling for "
                   "reference, not a competitor people are compared with.")
        st.dataframe(yard, hide_index=True)
