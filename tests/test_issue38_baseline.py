"""Issue 38.3: the human-baseline page compares people with real models only, counts trials,
and shows no accuracy to a participant before they have finished their trials."""
from __future__ import annotations

from streamlit.testing.v1 import AppTest

from app import services
from app.services import baseline
from conftest import APP_VERSION, REPO, publish_results

YARD = "yardstick:tfidf-lr+true-labels:ties-win"


def _page(principal) -> AppTest:
    at = AppTest.from_file(str(REPO / "app" / "pages" / "4_Human_baseline.py"), default_timeout=60)
    at.session_state["principal"] = principal
    at.run()
    assert not at.exception, [e.value for e in at.exception]
    return at


def _publish(store, classes) -> None:
    """A run whose best row is a yardstick (0.575) above the best real model (0.4375)."""
    publish_results(store, [("r1", c, cond, m, "top1", v, v - 0.1, v + 0.1, 30)
                            for c in classes for cond in ("full-view", "view-transfer")
                            for m, v in (("joint", 0.4375), (YARD, 0.575), ("chance", 1 / 3))])


def _texts(at: AppTest) -> str:
    return "\n".join(str(e.value) for kind in ("markdown", "caption", "success", "info")
                     for e in getattr(at, kind))


def test_trial_counter_and_no_accuracy_until_the_participant_is_done(app_store):
    p = services.sign_in_annotator(app_store, "P1")
    at = _page(p)
    trial = at.session_state["trial"]
    assert trial.total > 1, "the tiny demo should give a participant several trials"
    assert f"Trial 1 of {trial.total}" in _texts(at)
    at.radio[0].set_value(f"Object {trial.target_index + 1}")
    at = [b for b in at.button if b.label == "Submit answer"][0].click().run()
    assert not at.exception
    assert f"Trial 2 of {trial.total}" in _texts(at)
    # one right answer stored: a live table would now read n=1, accuracy 1.0
    assert not at.dataframe, "per-class accuracy shown while trials remain"
    assert "shown once you have answered every trial" in _texts(at)


def test_baseline_compares_with_real_models_and_shows_the_yardstick_apart(app_store):
    p = services.sign_in_annotator(app_store, "P1")
    cls = _page(p).selectbox[1].value
    _publish(app_store, [cls])
    while (t := baseline.next_trial(app_store, p, APP_VERSION, cls, "test")) is not None:
        assert baseline.submit_trial(app_store, p, t, t.target_index).stored
    table = baseline.baseline_table(app_store, APP_VERSION, "test")
    assert set(table["full-view model"]) == {"joint"} and set(table["full-view"]) == {0.4375}
    at = _page(p)
    assert at.session_state["trial"] is None
    models = at.dataframe[0].value
    assert models["class"].tolist() == [cls]
    shown = models.astype(str).to_string()
    assert "yardstick" not in shown and "chance" not in shown and "0.575" not in shown
    assert models["full-view model"].tolist() == ["joint"]
    yard = at.dataframe[1].value
    assert set(yard["yardstick"]) == {YARD} and set(yard["value"]) == {0.575}
    assert "Yardstick (not a model)" in _texts(at)
