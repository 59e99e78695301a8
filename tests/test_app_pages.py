"""Every page's logic through Streamlit's AppTest (the real scripts, no browser)."""
from __future__ import annotations

from streamlit.testing.v1 import AppTest

from app import services, ui
from conftest import APP_CURATOR, APP_PASSWORD, APP_VERSION, REPO, publish_results
from dataset import snapshot
from dataset.core.accounts import SIGN_IN_REFUSED
from dataset.core.schema import get_class
from dataset.demo import PRESETS

TEXT = "a wide couch with thick rolled arms and a low straight back"

N = PRESETS["tiny"].objects_per_class["couch"]  # objects per class in the tiny demo



def page(name: str, principal=None) -> AppTest:
    path = REPO / "app" / ("Home.py" if name == "Home" else f"pages/{name}.py")
    at = AppTest.from_file(str(path), default_timeout=60)
    if principal is not None:
        at.session_state["principal"] = principal
    return _ran(at.run())


def _ran(at: AppTest) -> AppTest:
    assert not at.exception, [e.value for e in at.exception]  # no page ever shows a traceback
    return at


def click(at: AppTest, label: str) -> AppTest:
    buttons = [b for b in at.button if b.label == label]
    assert buttons, f"no button {label!r}; have {[b.label for b in at.button]}"
    return _ran(buttons[0].click().run())


def texts(at: AppTest) -> str:
    parts = []
    for kind in ("markdown", "caption", "error", "success", "info", "warning", "title", "subheader"):
        parts += [str(e.value) for e in getattr(at, kind)]
    return "\n".join(parts)


def refused(at: AppTest) -> bool:
    return any(str(e.value).startswith("Refused:") for e in at.error)


# ------------------------------------------------------------------------------- sign-in

def test_home_signs_in_annotators_and_curators(app_store):
    at = page("Home")
    at.text_input(key=None)  # the element tree is there
    worker, name, password = at.text_input
    worker.input("W-home")
    at = click(at, "Sign in")
    assert at.session_state["principal"] == services.Principal("W-home", "annotator")
    assert "Signed in as **W-home** (annotator)" in texts(at)
    assert "Curate" not in texts(at)  # annotators are not pointed at curator pages

    messages = []
    for n, pw in [(APP_CURATOR, "wrong-password"), ("nobody", APP_PASSWORD)]:
        at = page("Home")
        at.text_input[1].input(n)
        at.text_input[2].input(pw)
        at = [b for b in at.button if b.label == "Sign in"][1].click().run()
        assert "principal" not in at.session_state
        messages.append([e.value for e in at.error])
    assert messages[0] == messages[1] == [SIGN_IN_REFUSED]

    at = page("Home")
    at.text_input[1].input(APP_CURATOR)
    at.text_input[2].input(APP_PASSWORD)
    at = [b for b in at.button if b.label == "Sign in"][1].click().run()
    assert at.session_state["principal"] == services.Principal(APP_CURATOR, "curator")
    assert "Curate" in texts(at) and "Audit" in texts(at)

    at = page("Home")
    at.text_input[0].input(APP_CURATOR)  # a curator's name as a worker id
    at = click(at, "Sign in")
    assert "principal" not in at.session_state and "curator password" in at.error[0].value
    at = page("Home")
    at.text_input[0].input("bad id!")
    at = click(at, "Sign in")
    assert "not valid" in at.error[0].value


def test_pages_need_a_sign_in(app_store):
    for name in ("1_Annotate", "4_Human_baseline", "5_Results", "6_Ground"):
        at = page(name)
        assert "Sign in on the Home page first" in at.warning[0].value, name
        assert not at.radio and not at.dataframe and not at.text_area, name


def test_curator_pages_are_refused_to_annotators_on_the_server(app_store):
    w = services.sign_in_annotator(app_store, "W1")
    for who in (None, w, services.Principal("W1", "curator")):  # the last one is forged
        for name in ("2_Curate", "3_Audit"):
            at = page(name, who)
            assert refused(at), (name, who)
            assert not at.dataframe and not at.button_group and not at.text_input, (name, who)
            assert [b.label for b in at.button] in ([], ["Sign out"]), (name, who)


# ------------------------------------------------------------------------------ annotate

def test_annotate_asks_the_schemas_questions_with_nothing_preselected(app_store):
    w = services.sign_in_annotator(app_store, "W1")
    at = page("1_Annotate", w)
    a = at.session_state["assignment"]
    cls = get_class(a.class_name)
    assert [(r.label, list(r.options), r.value) for r in at.radio] == \
        [(x.question, list(x.labels), None) for x in cls.attributes]
    assert all(r.horizontal for r in at.radio)
    assert at.text_area[0].label == "Describe the object"
    assert "shape and its parts" in texts(at)
    assert len(at.image) == 1  # the turntable GIF (the 3D view, on request, is a plotly chart)
    # nobody else's work on the page: none of this object's stored sentences, no tables
    others = app_store.df("SELECT text FROM sentences WHERE object_id = ?", [a.object_id])["text"]
    page_text = texts(at)
    assert len(others) == 10 and not any(t in page_text for t in others)
    assert not at.dataframe


def test_annotate_shows_every_validation_error_and_stores_nothing(app_store):
    w = services.sign_in_annotator(app_store, "W1")
    at = page("1_Annotate", w)
    at.text_area[0].input("a couch")
    at = click(at, "Submit")
    errors = [e.value for e in at.error]
    a = at.session_state["assignment"]
    assert len(errors) == 7
    for x in get_class(a.class_name).attributes:
        assert f"{x.question}: choose one of the five answers" in errors
    assert any("too short" in e for e in errors)
    assert app_store.df("SELECT count(*) AS n FROM sentences WHERE annotator_id = 'W1'")["n"][0] == 0
    assert at.session_state["assignment"] is a  # the same form, answers kept for fixing


def test_annotate_submit_stores_one_response_and_moves_on(app_store):
    w = services.sign_in_annotator(app_store, "W1")
    at = page("1_Annotate", w)
    a = at.session_state["assignment"]
    cls = get_class(a.class_name)
    for r, x in zip(at.radio, cls.attributes):
        r.set_value(x.labels[4])
    at.text_area[0].input(TEXT)
    at = click(at, "Submit")
    assert "Stored — thank you." in [s.value for s in at.success]
    nxt = at.session_state["assignment"]
    assert nxt.object_id != a.object_id and nxt.token != a.token
    # the answer is in the live store now and moves into store.duckdb soon (at once when the
    # file is free, else from the background mover): wait for that move, then read it there
    from app.services import annotation
    annotation.flush(app_store)
    stored = app_store.df("SELECT attribute, value FROM ratings WHERE response_id = ?", [a.token])
    assert sorted(stored["attribute"]) == sorted(cls.attribute_names) and set(stored["value"]) == {5}
    assert app_store.df("SELECT text FROM sentences WHERE response_id = ?",
                        [a.token])["text"][0] == TEXT
    assert app_store.df("SELECT seconds FROM response_times WHERE response_id = ?",
                        [a.token])["seconds"][0] >= 0
    # the old form submitted again (a double click that arrives late) stores nothing new
    at.session_state["assignment"] = a
    at.run()
    for r, x in zip(at.radio, cls.attributes):
        r.set_value(x.labels[4])
    at.text_area[0].input(TEXT)
    at = click(at, "Submit")
    assert "That form was already stored once." in [s.value for s in at.success]
    annotation.flush(app_store)
    assert app_store.df("SELECT count(*) AS n FROM sentences WHERE annotator_id = 'W1'")["n"][0] == 1


def test_annotate_says_when_nothing_is_left(app_store):
    w = services.sign_in_annotator(app_store, "W1")
    with app_store.write() as con:
        con.execute("UPDATE objects SET status = 'rejected'")
    at = page("1_Annotate", w)
    assert "Nothing left for you to rate" in at.info[0].value and not at.radio


# -------------------------------------------------------------------------------- curate

def _curator():
    return services.Principal(APP_CURATOR, "curator")


def test_curate_rejects_with_a_reason_in_bulk_and_makes_a_snapshot(app_store):
    at = page("2_Curate", _curator())
    assert not refused(at) and at.dataframe[0].value.shape[0] == 3 * N
    assert at.selectbox[1].label == "Object"
    oid = at.selectbox[1].value
    at.radio(key="one_status").set_value("rejected")
    at = click(at, "Record decision")
    assert any("needs a reason" in e.value for e in at.error)
    at.radio(key="one_status").set_value("rejected")
    at.text_input(key="one_reason").input("broken mesh")
    at = click(at, "Record decision")
    assert f"{oid}: rejected" in [s.value for s in at.success]
    at.multiselect[0].set_value(["airplane"])
    at.run()
    assert set(at.dataframe[0].value["class"]) == {"airplane"}
    at.radio(key="bulk_status").set_value("rejected")
    at.text_input(key="bulk_reason").input("toy planes")
    at = click(at, "Record for all")
    assert any("tick the confirmation" in e.value for e in at.error)
    at.radio(key="bulk_status").set_value("rejected")
    at.text_input(key="bulk_reason").input("toy planes")
    at.checkbox(key="bulk_sure").check()
    at = click(at, "Record for all")
    assert f"{N} objects: rejected" in [s.value for s in at.success]
    log = services.decision_log(app_store)
    assert len(log) == N + 1 and set(log["curator"]) == {APP_CURATOR}
    assert set(log["reason"]) == {"broken mesh", "toy planes"}
    at.text_input[-2].input("curated-1")  # the snapshot form: version, note
    at = click(at, "Create snapshot")
    assert any(s.value.startswith("created curated-1") for s in at.success)
    frozen = snapshot.load("curated-1", app_store).table("objects")
    assert oid not in set(frozen["object_id"]) and "airplane" not in set(frozen["class"])
    at.text_input[-2].input("curated-1")
    at = click(at, "Create snapshot")
    assert any("already exists" in e.value for e in at.error)


# --------------------------------------------------------------------------------- audit

def test_audit_bans_an_annotator_and_the_next_snapshot_leaves_them_out(app_store):
    at = page("3_Audit", _curator())
    assert not refused(at)
    assert at.dataframe[0].value.shape[0] == 18  # agreement: 3 classes x 6 attributes
    quality = at.dataframe[1].value
    assert {"loo_r", "median_seconds", "straight_lining", "too_fast"} <= set(quality.columns)
    assert len(at.get("vega_lite_chart")) == 3  # the rating distributions, one per class
    victim = quality["annotator_id"].iloc[0]
    at = click(at, "Ban")
    assert any("choose an annotator" in e.value for e in at.error)
    at.selectbox[1].set_value(victim)
    at.text_input[0].input("too fast")
    at = click(at, "Ban")
    assert f"banned {victim}" in [s.value for s in at.success]
    assert victim not in set(at.dataframe[1].value["annotator_id"])  # banned: out of the table
    services.create_snapshot(app_store, _curator(), "after-ban")
    new = snapshot.load("after-ban", app_store)
    assert not (new.table("ratings")["annotator_id"] == victim).any()
    assert not (new.table("sentences")["annotator_id"] == victim).any()
    assert (snapshot.load(APP_VERSION, app_store).table("ratings")["annotator_id"] == victim).any()


# ------------------------------------------------------------------------ human baseline

def test_human_baseline_trial_is_stored_and_counted(app_store):
    p = services.sign_in_annotator(app_store, "P1")
    at = page("4_Human_baseline", p)
    assert at.selectbox[0].value == APP_VERSION and at.selectbox[2].value == "test"
    trial = at.session_state["trial"]
    assert f"#### “{ui.plain(trial.text)}”" in [m.value for m in at.markdown]
    assert len(at.image) == 3
    assert at.radio[0].options == ["Object 1", "Object 2", "Object 3"] and at.radio[0].value is None
    at = click(at, "Submit answer")
    assert "pick one of the 3 objects" in at.error[0].value
    at.radio[0].set_value(f"Object {trial.target_index + 1}")
    at = click(at, "Submit answer")
    assert "Answer recorded — here is the next one." in [s.value for s in at.success]
    row = app_store.df("SELECT * FROM human_trials").iloc[0]
    assert row["trial_id"] == trial.token and bool(row["correct"])
    assert not at.dataframe  # no accuracy while the participant has trials left (issue 38)
    table = services.baseline_table(app_store, APP_VERSION, "test")
    assert table[["class", "n", "accuracy"]].values.tolist() == [[trial.class_name, 1, 1.0]]
    at.selectbox[2].set_value("train")
    at.run()
    assert at.session_state["trial"].split == "train"


# ------------------------------------------------------------------------------- results

def _publish(store):
    publish_results(store, [("r1", c, cond, m, "top1", v, v - 0.1, v + 0.1, 30)
                            for c in ("car", "couch") for cond in ("full-view", "view-transfer")
                            for m, v in (("joint", 0.6), ("chance", 1 / 3))])
    report = store.root / "reports" / "runs" / "r1"
    report.mkdir(parents=True)
    from PIL import Image
    Image.new("L", (8, 8), 128).save(report / "curve.png")
    (report / "report.md").write_text("# Run r1\n\nTop-1 per condition.\n\n![curve](curve.png)\n")


def test_results_show_runs_metrics_reports_and_a_guarded_sql_box(app_store):
    _publish(app_store)
    w = services.sign_in_annotator(app_store, "W1")
    at = page("5_Results", w)
    assert at.dataframe[0].value["run_id"].tolist() == ["r1"]
    metrics = at.dataframe[1].value
    assert set(metrics["model"]) == {"joint", "chance"} and set(metrics["class"]) == {"car"}
    assert len(at.get("vega_lite_chart")) == 1
    assert "# Run r1" in [m.value.strip().splitlines()[0] for m in at.markdown if m.value.strip()]
    assert any(c == "curve.png" for im in at.image for c in im.captions)
    assert "The SQL console is for curators" in texts(at) and not at.text_area  # annotators

    at = page("5_Results", _curator())
    at.text_area[0].input("SELECT count(*) AS n FROM results.metrics")
    at = click(at, "Run")
    assert at.dataframe[-1].value["n"].tolist() == [8]
    at.text_area[0].input("DROP TABLE ratings")
    at = click(at, "Run")
    assert "refused" in at.error[0].value
    at.text_area[0].input("SELECT * FROM curator_credentials")
    at = click(at, "Run")
    assert "refused" in at.error[0].value


def test_ground_says_there_is_no_trained_run(app_store):
    at = page("6_Ground", services.sign_in_annotator(app_store, "W1"))
    assert at.info[0].value == services.NO_RUN
    assert not at.text_input and not at.button_group


def test_stored_text_is_shown_as_plain_text():
    import re
    hostile = "![t](http://evil.example/p.png) [link](javascript:x) # big :red[x] <b>b</b> a_b"
    shown = ui.plain(hostile + "\n\nnext")
    for ch in "![]()#:<>_":  # every one of them escaped
        assert not re.search(r"(?<!\\)" + re.escape(ch), shown), ch
    assert "\n" not in shown
    assert shown.replace("\\", "") == hostile + " next"  # only escapes were added
