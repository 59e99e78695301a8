"""Issue 38.3: Curate pluralises its counts, Results opens on top-1, and the end of the
Annotate queue says only that nothing is left (and that the target is reached)."""
from __future__ import annotations

from streamlit.testing.v1 import AppTest

from app import services
from app.services import results
from conftest import APP_CURATOR, REPO, publish_results
from dataset.core.schema import get_class

TEXT = "a wide couch with thick rolled arms and a low straight back"


def _page(name: str, principal, **params) -> AppTest:
    at = AppTest.from_file(str(REPO / "app" / "pages" / f"{name}.py"), default_timeout=60)
    at.session_state["principal"] = principal
    for k, v in params.items():
        at.query_params[k] = v
    return _ran(at.run())


def _ran(at: AppTest) -> AppTest:
    assert not at.exception, [e.value for e in at.exception]
    return at


def _click(at: AppTest, label: str) -> AppTest:
    return _ran([b for b in at.button if b.label == label][0].click().run())


def _texts(at: AppTest) -> str:
    return "\n".join(str(e.value) for kind in ("markdown", "caption", "success", "info", "error")
                     for e in getattr(at, kind))


def test_curate_says_1_object(app_store):
    one = app_store.df("SELECT object_id FROM objects ORDER BY object_id LIMIT 1")["object_id"][0]
    with app_store.write() as con:
        con.execute("UPDATE objects SET status = 'pending' WHERE object_id = ?", [one])
    at = _page("2_Curate", services.Principal(APP_CURATOR, "curator"))
    at.multiselect[1].set_value(["pending"])
    at = _ran(at.run())
    assert at.dataframe[0].value["object_id"].tolist() == [one]
    shown = _texts(at) + "\n" + "\n".join(c.label for c in at.checkbox)
    assert "1 object matches the filter" in shown
    assert "Decide the 1 object in the filter" in shown and "yes, apply to the 1 object" in shown
    assert "1 objects" not in shown
    at.radio(key="bulk_status").set_value("accepted")
    at.checkbox(key="bulk_sure").check()
    at = _click(at, "Record for all")
    assert "1 object: accepted" in [s.value for s in at.success]


def test_results_open_on_top1(app_store):
    publish_results(app_store, [("r1", "couch", "full-view", "joint", metric, 0.5, 0.4, 0.6, 30)
                                for metric in ("accuracy:depth, ci_low", "question_rate", "top1")])
    at = _page("5_Results", services.sign_in_annotator(app_store, "W1"))
    metric = [s for s in at.selectbox if s.label == "Metric"][0]
    assert metric.value == "top1"
    assert set(at.dataframe[1].value["metric"]) == {"top1"}
    assert results.default_metric(["a", "b"]) == 0


def _leave_one_open(store) -> None:
    with store.write() as con:
        con.execute("UPDATE objects SET status = 'rejected' WHERE object_id <> (SELECT "
                    "min(object_id) FROM objects WHERE class = 'couch')")


def test_skipping_the_last_object_says_only_that_nothing_is_left(app_store):
    _leave_one_open(app_store)
    at = _page("1_Annotate", services.sign_in_annotator(app_store, "W1"))
    assert at.session_state["assignment"] is not None
    at = _click(at, "Skip")
    assert at.session_state["assignment"] is None
    shown = _texts(at)
    assert "Nothing left for you to rate" in at.info[0].value
    assert "next object" not in shown and not at.success, shown


def test_the_end_of_the_queue_says_the_target_is_reached(app_store):
    _leave_one_open(app_store)
    at = _page("1_Annotate", services.sign_in_annotator(app_store, "W1"), target="1")
    a = at.session_state["assignment"]
    for r, x in zip(at.radio, get_class(a.class_name).attributes):
        r.set_value(x.labels[2])
    at.text_area[0].input(TEXT)
    at = _click(at, "Submit")
    assert at.session_state["assignment"] is None
    info = at.info[0].value
    assert "Nothing left for you to rate" in info and "queue ran out" not in info
    assert at.success[0].value.startswith("You have rated 1 of 1 — the target is reached")
    assert "next object" not in _texts(at)
