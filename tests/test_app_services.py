"""The app's rules, checked without a browser: next object, validation, atomic and idempotent
submits, roles, curation log, bans and snapshots, the human baseline, the SQL box."""
from __future__ import annotations

import io
import threading

import numpy as np
import pandas as pd
import pytest

from app import services
from app.services import Principal, annotation
from conftest import APP_CURATOR, APP_PASSWORD, APP_VERSION, run_cli
from dataset import snapshot
from dataset.core.schema import get_class
from dataset.demo import PRESETS

TEXT = "a long couch with two thin square arms and three seat cushions"

N = PRESETS["tiny"].objects_per_class["couch"]  # objects per class in the tiny demo



def answers_for(class_name: str, k: int = 0) -> dict[str, str]:
    """Label (k + i) % 5 for the i-th question: a valid, not straight-lined response."""
    return {a.name: a.labels[(k + i) % 5] for i, a in enumerate(get_class(class_name).attributes)}


def curator(store) -> Principal:
    return services.sign_in_curator(store, APP_CURATOR, APP_PASSWORD)


def submit(store, who: Principal, k: int = 0, **kw):
    a = services.next_object(store, who.annotator_id, **kw)
    return a, services.submit_annotation(store, who, a, answers_for(a.class_name, k), TEXT)


# ----------------------------------------------------------------------------- next object

def _extra_responses(store, annotator: str, object_ids) -> None:
    """One more stored response per object (test set-up straight into the tables)."""
    with store.write() as con:
        con.execute("INSERT OR IGNORE INTO annotators (annotator_id, role) VALUES (?, 'annotator')",
                    [annotator])
        for oid in object_ids:
            rid = f"x-{annotator}-{oid}"
            con.execute("INSERT INTO sentences VALUES (?, ?, ?, 'filler text', now(), 'test')",
                        [rid, oid, annotator])
            con.execute("INSERT INTO ratings VALUES (?, ?, ?, 'seats', 3, now(), 'test')",
                        [rid, oid, annotator])


def test_next_object_fewer_than_k_first_never_rated_twice(app_store):
    store = app_store
    counts = store.df("SELECT object_id, count(*) AS n FROM sentences GROUP BY 1")
    assert set(counts["n"]) == {10}  # the tiny demo: ten simulated workers per object
    objects = sorted(counts["object_id"])
    _extra_responses(store, "filler", objects[1:])  # all but the first get an eleventh
    first = services.next_object(store, "ZZ", target=11)
    assert first.object_id == objects[0]  # the only one below K = 11
    z = services.sign_in_annotator(store, "ZZ")
    seen = []
    while (a := services.next_object(store, "ZZ", class_name="airplane", target=11)) is not None:
        assert a.class_name == "airplane"
        assert services.submit_annotation(store, z, a, answers_for(a.class_name), TEXT).stored
        seen.append(a.object_id)
    planes = [o for o in objects if "airplane" in o]
    assert seen[0] == objects[0] == planes[0]
    assert sorted(seen) == planes and len(set(seen)) == len(seen)  # each once, then None
    assert services.next_object(store, "filler").object_id == objects[0]  # filler's only unrated


def test_next_object_skips_rejected_unrendered_and_own_objects(app_store):
    store = app_store
    cur = curator(store)
    sim = store.df("SELECT annotator_id, list(object_id) AS objs FROM sentences "
                   "GROUP BY 1 ORDER BY 1 LIMIT 1").iloc[0]
    worker, rated = sim["annotator_id"], set(sim["objs"])
    couches = store.df("SELECT object_id FROM objects WHERE class = 'couch' ORDER BY 1")["object_id"]
    services.decide(store, cur, [couches[0]], "rejected", "broken mesh")
    with store.write() as con:
        con.execute("DELETE FROM renders WHERE object_id = ? AND kind = 'shaded'", [couches[1]])
    offered = set()
    for k in range(40):
        a = services.next_object(store, worker, class_name="couch")
        if a is None:
            break
        offered.add(a.object_id)
        services.submit_annotation(store, Principal(worker, "annotator"), a,
                                   answers_for("couch", k), TEXT)
    assert offered and not offered & rated
    assert couches[0] not in offered and couches[1] not in offered
    assert offered == set(couches[2:]) - rated


def test_banned_workers_responses_do_not_count_toward_k(app_store):
    store = app_store
    cur = curator(store)
    objs = store.df("SELECT object_id FROM objects ORDER BY 1")["object_id"].tolist()
    for who in ("extra0", "extra1"):  # every object but the last gets responses 11 and 12
        _extra_responses(store, who, objs[:-1])
    assert services.next_object(store, "fresh", target=11).object_id == objs[-1]
    for who in ("extra0", "extra1"):
        services.ban(store, cur, who, "testing")
    # with their responses discounted every object is back at ten: the hash order decides
    firsts = {services.next_object(store, f"fresh{i}", target=11).object_id for i in range(8)}
    assert len(firsts) > 1


# ------------------------------------------------------------------------------ validation

def test_validation_reports_every_bad_field_and_stores_nothing(app_store):
    store = app_store
    w = services.sign_in_annotator(store, "W1")
    a = services.next_object(store, "W1")
    attrs = get_class(a.class_name).attributes
    answers = answers_for(a.class_name)
    answers[attrs[0].name] = None
    answers[attrs[1].name] = "Very " + attrs[1].labels[0]
    answers["colour"] = "red"
    r = services.submit_annotation(store, w, a, answers, "a " + a.class_name)
    assert not r.stored
    assert r.errors[attrs[0].name] == f"{attrs[0].question}: choose one of the five answers"
    assert "is not one of" in r.errors[attrs[1].name]
    assert "unknown questions ['colour']" in r.errors["form"]
    assert "too short" in r.errors["description"] and "shape and its parts" in r.errors["description"]
    assert set(r.errors) == {attrs[0].name, attrs[1].name, "form", "description"}
    for text, fragment in [("", "required"), ("   \n\t ", "required"),
                           ("1234 5678 9012 3456 7890", "too short"),
                           ("word " * 300, "at most 1000")]:
        r = services.submit_annotation(store, w, a, answers_for(a.class_name), text)
        assert fragment in r.errors["description"], text
    r = services.submit_annotation(store, None, a, answers_for(a.class_name), TEXT)
    assert "sign in" in r.errors["form"]
    forged = services.Assignment(a.object_id, a.class_name, "app-'; DROP TABLE x", a.shown_at)
    assert "no longer valid" in services.submit_annotation(store, w, forged, answers_for(
        a.class_name), TEXT).errors["form"]
    assert store.df("SELECT count(*) AS n FROM sentences WHERE annotator_id = 'W1'")["n"][0] == 0


def test_description_is_cleaned_before_it_is_stored(app_store):
    store = app_store
    w = services.sign_in_annotator(store, "W1")
    a = services.next_object(store, "W1")
    r = services.submit_annotation(store, w, a, answers_for(a.class_name),
                                   "  a low\tboxy shape\n\nwith four\x00 small wheels  ")
    assert r.stored
    text = store.df("SELECT text FROM sentences WHERE response_id = ?", [a.token])["text"][0]
    assert text == "a low boxy shape with four small wheels"


# -------------------------------------------------------------------------- atomic submits

def test_submit_stores_ratings_sentence_and_time_in_one_transaction(app_store):
    store = app_store
    w = services.sign_in_annotator(store, "W1")
    a = services.next_object(store, "W1")
    cls = get_class(a.class_name)
    answers = {x.name: x.labels[i % 5] for i, x in enumerate(cls.attributes)}
    r = services.submit_annotation(store, w, a, answers, TEXT, now=a.shown_at + 42.5)
    assert r.stored and r.response_id == a.token and r.seconds == pytest.approx(42.5)
    rat = store.df("SELECT attribute, value, object_id, annotator_id, batch FROM ratings "
                   "WHERE response_id = ?", [a.token])
    assert dict(zip(rat["attribute"], rat["value"])) == {x.name: i % 5 + 1
                                                         for i, x in enumerate(cls.attributes)}
    assert set(rat["object_id"]) == {a.object_id} and set(rat["annotator_id"]) == {"W1"}
    assert set(rat["batch"]) == {"app"}
    t = store.df("SELECT * FROM response_times WHERE response_id = ?", [a.token]).iloc[0]
    assert t["seconds"] == pytest.approx(42.5) and t["object_id"] == a.object_id
    # the submission is one live-store transaction, moved into store.duckdb by one batch
    # transaction of the mover; a mover killed inside it leaves nothing (tests/test_live_store.py)
    from dataset.core.live import live_store
    with live_store(store.root).read() as con:
        assert con.execute("SELECT count(*) FROM responses WHERE response_id = ? AND moved_rev "
                           "= rev", [a.token]).fetchone()[0] == 1


def test_double_submit_stores_one_response(app_store):
    store = app_store
    w = services.sign_in_annotator(store, "W1")
    a = services.next_object(store, "W1")
    first = services.submit_annotation(store, w, a, answers_for(a.class_name), TEXT)
    again = services.submit_annotation(store, w, a, answers_for(a.class_name), TEXT)
    assert first.stored and not again.stored and again.duplicate
    other = services.sign_in_annotator(store, "W2")
    assert "someone else" in services.submit_annotation(store, other, a, answers_for(
        a.class_name), TEXT).errors["form"]
    # the same form twice at the same moment (a double click served by two threads)
    b = services.next_object(store, "W1")
    results, barrier = [], threading.Barrier(2)

    def go():
        barrier.wait()
        results.append(services.submit_annotation(store, w, b, answers_for(b.class_name), TEXT))

    threads = [threading.Thread(target=go) for _ in range(2)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert sorted((r.stored, r.duplicate) for r in results) == [(False, True), (True, False)]
    annotation.flush(store)   # a busy moment's answers reach store.duckdb from the mover
    n = store.df("SELECT count(*) AS s, count(DISTINCT object_id) AS o FROM sentences "
                 "WHERE annotator_id = 'W1'").iloc[0]
    assert (n["s"], n["o"]) == (2, 2)
    assert store.df("SELECT count(*) AS n FROM ratings WHERE annotator_id = 'W1'")["n"][0] == 12


def test_a_person_rates_an_object_once_even_from_two_tabs(app_store):
    store = app_store
    w = services.sign_in_annotator(store, "W1")
    tab1 = services.next_object(store, "W1")
    tab2 = services.next_object(store, "W1")
    assert tab1.object_id == tab2.object_id and tab1.token != tab2.token
    assert services.submit_annotation(store, w, tab1, answers_for(tab1.class_name), TEXT).stored
    r = services.submit_annotation(store, w, tab2, answers_for(tab2.class_name), TEXT)
    assert not r.stored and "already rated" in r.errors["form"]


def test_object_rejected_while_shown_is_not_taken(app_store):
    store = app_store
    w = services.sign_in_annotator(store, "W1")
    a = services.next_object(store, "W1")
    services.decide(store, curator(store), [a.object_id], "rejected", "broken mesh")
    r = services.submit_annotation(store, w, a, answers_for(a.class_name), TEXT)
    assert not r.stored and "no longer being annotated" in r.errors["form"]


# ------------------------------------------------------------------------------ roles

def test_curator_actions_are_refused_to_everyone_else(app_store):
    store = app_store
    w = services.sign_in_annotator(store, "W1")
    oid = store.df("SELECT object_id FROM objects LIMIT 1")["object_id"][0]
    for who in (w, None, Principal("W1", "curator"), Principal("ghost", "curator")):
        with pytest.raises(PermissionError):
            services.decide(store, who, [oid], "rejected", "x")
        with pytest.raises(PermissionError):
            services.create_snapshot(store, who, "v-nope")
        with pytest.raises(PermissionError):
            services.audit(store, who)
        with pytest.raises(PermissionError):
            services.ban(store, who, "W1", "x")
        with pytest.raises(PermissionError):
            services.check_curator(store, who)
    assert store.df("SELECT status FROM objects WHERE object_id = ?", [oid])["status"][0] == "accepted"
    assert "v-nope" not in services.snapshot_versions(store)
    assert store.df("SELECT count(*) AS n FROM bans")["n"][0] == 0


# --------------------------------------------------------------------------- curation

def _flag(store, rows):
    with store.write() as con:
        con.executemany("INSERT OR REPLACE INTO curation_checks (object_id, mesh_checksum, "
                        "check_name, score, threshold, flagged, reason) SELECT object_id, "
                        "mesh_checksum, ?, ?, 0.1, ?, ? FROM objects WHERE object_id = ?",
                        [[c, s, s > 0.1, f"{c} {s}", o] for o, c, s in rows])


def test_curation_filter_by_flag_score_class_and_status(app_store):
    store = app_store
    ids = store.df("SELECT object_id, class FROM objects ORDER BY 1")
    car = ids[ids["class"] == "car"]["object_id"].tolist()
    couch = ids[ids["class"] == "couch"]["object_id"].tolist()
    _flag(store, [(car[0], "fragmented", 0.5), (car[1], "fragmented", 0.05),
                  (couch[0], "fragmented", 0.9), (couch[1], "duplicate_faces", 0.3)])
    q = services.curation_queue
    assert set(q(store, flag="flagged")["object_id"]) == {car[0], couch[0], couch[1]}
    assert set(q(store, ["car"], flag="flagged")["object_id"]) == {car[0]}
    # every object has a real `fragmented` check from the demo pipeline, clean unless planted
    assert set(q(store, check="fragmented", flag="not flagged")["object_id"]) == \
        set(ids["object_id"]) - {car[0], couch[0]}
    got = q(store, check="fragmented", min_score=0.4, max_score=0.8)
    assert got["object_id"].tolist() == [car[0]] and got["score"].tolist() == [0.5]
    assert len(q(store)) == len(ids)
    assert q(store, flag="not flagged")["object_id"].isin([car[0], couch[0], couch[1]]).sum() == 0
    row = q(store, ["couch"], flag="flagged").set_index("object_id")
    assert row.loc[couch[1], "flagged_checks"] == "duplicate_faces"
    services.decide(store, curator(store), [couch[1]], "rejected", "duplicated part")
    assert q(store, statuses=["rejected"])["object_id"].tolist() == [couch[1]]
    with pytest.raises(ValueError, match="score range needs a check"):
        q(store, min_score=0.1)
    with pytest.raises(ValueError, match="flag filter"):
        q(store, flag="maybe")
    with pytest.raises(ValueError, match="unknown statuses"):
        q(store, statuses=["gone"])


def test_decisions_are_logged_with_who_and_when_and_rejects_leave_the_next_snapshot(app_store):
    store = app_store
    cur = curator(store)
    objs = store.df("SELECT object_id FROM objects WHERE class = 'airplane' ORDER BY 1")["object_id"]
    with pytest.raises(ValueError, match="needs a reason"):
        services.decide(store, cur, [objs[0]], "rejected", " ")
    with pytest.raises(KeyError, match="unknown object"):
        services.decide(store, cur, ["nope"], "accepted")
    services.decide(store, cur, [objs[0]], "rejected", "wings missing")
    services.decide(store, cur, [objs[0]], "accepted", "")
    services.decide(store, cur, [objs[0]], "rejected", "wings missing after all")
    assert services.decide(store, cur, list(objs[1:3]), "rejected", "bulk: toy planes") == 2
    log = services.decision_log(store).sort_values("decided_at", kind="stable")
    mine = log[log["object_id"] == objs[0]]
    assert mine[["previous_status", "status"]].values.tolist() == [
        ["accepted", "rejected"], ["rejected", "accepted"], ["accepted", "rejected"]]
    assert set(log["curator"]) == {APP_CURATOR} and log["decided_at"].notna().all()
    assert len(log) == 5
    proc = run_cli("dataset", "curate", "--reject", objs[3], "--reason", "cli says no",
                   "--curator", "bob", store=store, check=True)
    assert "rejected 1 objects as bob" in proc.stdout
    cli = services.decision_log(store, objs[3])
    assert cli[["curator", "status", "reason"]].values.tolist() == [["bob", "rejected", "cli says no"]]
    m = services.create_snapshot(store, cur, "after-curation")
    frozen = set(snapshot.load("after-curation", store).table("objects")["object_id"])
    assert not frozen & set(objs[:4]) and m["counts"]["objects_by_class"]["airplane"] == N - 4
    assert "by alice" in m["note"]


# --------------------------------------------------------------------------------- bans

def test_ban_excludes_work_from_later_snapshots_and_keeps_it_in_the_store(app_store):
    store = app_store
    cur = curator(store)
    victim = store.df("SELECT annotator_id FROM sentences GROUP BY 1 ORDER BY count(*) DESC, 1 "
                      "LIMIT 1")["annotator_id"][0]
    before = store.df("SELECT count(*) AS n FROM ratings WHERE annotator_id = ?", [victim])["n"][0]
    assert before > 0
    services.ban(store, cur, victim, "straight-lining")
    services.create_snapshot(store, cur, "after-ban")
    old, new = snapshot.load(APP_VERSION, store), snapshot.load("after-ban", store)
    for table in ("ratings", "sentences"):
        assert (old.table(table)["annotator_id"] == victim).any()
        assert not (new.table(table)["annotator_id"] == victim).any()
    assert len(new.table("ratings")) == len(old.table("ratings")) - before
    assert new.table("object_stats")["n"].min() < old.table("object_stats")["n"].min()
    assert store.df("SELECT count(*) AS n FROM ratings WHERE annotator_id = ?",
                    [victim])["n"][0] == before  # kept in the store
    a = services.next_object(store, victim)
    r = services.submit_annotation(store, Principal(victim, "annotator"), a,
                                   answers_for(a.class_name), TEXT)
    assert not r.stored and "can no longer submit" in r.errors["form"]


def test_audit_tables(app_store):
    store = app_store
    cur = curator(store)
    t = services.audit(store, cur, "couch")
    assert set(t["agreement"]["attribute"]) == set(get_class("couch").attribute_names)
    assert set(t["distributions"]["value"]) <= {1, 2, 3, 4, 5}
    assert t["distributions"]["count"].sum() == N * 10 * 6
    q = t["annotators"]
    assert {"loo_r", "straight_lining", "too_fast", "median_seconds", "banned"} <= set(q.columns)
    services.ban(store, cur, q["annotator_id"][0], "test")
    t2 = services.audit(store, cur, "couch")
    assert q["annotator_id"][0] not in set(t2["annotators"]["annotator_id"])
    t3 = services.audit(store, cur, "couch", include_banned=True)
    assert t3["annotators"].set_index("annotator_id").loc[q["annotator_id"][0], "banned"]


# ---------------------------------------------------------------------- human baseline

def test_baseline_trials_are_the_protocols_trials(app_store):
    from evaluation.protocol import sample_trials
    store = app_store
    snap = snapshot.load(APP_VERSION, store)
    test = snap.table("splits").query("split == 'test'")["object_id"]
    objs = snap.table("objects").query("`class` == 'car'")[["object_id", "class"]]
    objs = objs[objs["object_id"].isin(test)]
    desc = snap.table("sentences").merge(objs, on="object_id")
    expected = sample_trials(desc, objs, seed=0).set_index("response_id")
    got = services.baseline_trials(store, APP_VERSION, "car").set_index("response_id")
    assert len(got) == len(expected) == 10 * len(objs) and len(objs) >= 3
    for rid in expected.index:
        assert list(got.loc[rid, "candidates"]) == list(expected.loc[rid, "candidates"])
        assert got.loc[rid, "target_index"] == expected.loc[rid, "target_index"]
    # a snapshot with only two test cars left cannot make a trial
    from dataset.curation.decisions import decide
    test_cars = sorted(objs["object_id"])
    decide(store, test_cars[2:], "rejected", APP_CURATOR, "too few on purpose")
    snapshot.create(store, "two-test-cars")
    with pytest.raises(ValueError, match="a trial needs 3"):
        services.baseline_trials(store, "two-test-cars", "car")
    decide(store, test_cars[2:], "accepted", APP_CURATOR, "restored")


def test_trials_are_stored_once_and_never_repeat_for_a_participant(app_store):
    store = app_store
    p = services.sign_in_annotator(store, "P1")
    t = services.next_trial(store, p, APP_VERSION, "car")
    assert len(t.candidates) == 3 and len(set(t.candidates)) == 3
    assert t.candidates[t.target_index] in set(services.split_objects(store, APP_VERSION, "car"))
    imgs = services.candidate_turntables(store, t)
    assert all(im is not None and im.ndim == 3 for im in imgs)
    for bad in (None, -1, 3, "1"):
        assert "pick one" in services.submit_trial(store, p, t, bad).error
    wrong = (t.target_index + 1) % 3
    r = services.submit_trial(store, p, t, wrong, now=t.shown_at + 5)
    assert r.stored and r.correct is False
    assert services.submit_trial(store, p, t, t.target_index).duplicate
    twin = services.Trial(**{**t.__dict__, "token": services.new_token("trial")})
    assert "already answered" in services.submit_trial(store, p, twin, 0).error
    row = store.df("SELECT * FROM human_trials").iloc[0]
    assert row["participant_id"] == "P1" and row["response_id"] == t.response_id
    assert list(row["candidates"]) == t.candidates and row["chosen_index"] == wrong
    assert row["chosen_object"] == t.candidates[wrong] and not row["correct"]
    assert row["target_object"] == t.candidates[t.target_index] and row["split"] == "test"
    answered = {t.response_id}
    for _ in range(4):
        n = services.next_trial(store, p, APP_VERSION, "car")
        assert n.response_id not in answered
        answered.add(n.response_id)
        assert services.submit_trial(store, p, n, n.target_index).stored
    table = services.baseline_table(store, APP_VERSION, "test").set_index("class")
    assert table.loc["car", "n"] == 5 and table.loc["car", "accuracy"] == pytest.approx(4 / 5)
    _answer_all(store, "P1", services.baseline_trials(store, APP_VERSION, "car"))
    assert services.next_trial(store, p, APP_VERSION, "car") is None  # done: nothing repeats


def _answer_all(store, who, trials):
    """Mark every trial answered by `who` (set-up straight into the table)."""
    with store.write() as con:
        for t in trials.itertuples():
            con.execute("INSERT INTO human_trials SELECT ?, ?, ?, 'test', 0, 'car', ?, ?, 0, ?, 0, "
                        "?, true, now(), now() WHERE NOT EXISTS (SELECT 1 FROM human_trials "
                        "WHERE participant_id = ? AND response_id = ?)",
                        [services.new_token("trial"), who, APP_VERSION, t.response_id,
                         list(t.candidates), t.candidates[0], t.candidates[0], who, t.response_id])


def test_participants_are_not_tested_on_their_own_descriptions(app_store):
    store = app_store
    trials = services.baseline_trials(store, APP_VERSION, "car")
    author = trials["annotator_id"].iloc[0]
    own = trials[trials["annotator_id"] == author]
    p = Principal(author, "annotator")
    assert services.next_trial(store, p, APP_VERSION, "car").response_id not in set(own["response_id"])
    _answer_all(store, author, trials[trials["annotator_id"] != author])
    assert services.next_trial(store, p, APP_VERSION, "car") is None  # only their own are left


# ------------------------------------------------------------------------- results, SQL

def test_sql_box_reads_and_refuses_writes_and_credentials(app_store):
    store = app_store
    df, total = services.run_query(store, "SELECT class, count(*) AS n FROM objects GROUP BY 1 "
                                          "ORDER BY 1")
    assert df.values.tolist() == [["airplane", N], ["car", N], ["couch", N]] and total == 3
    df, total = services.run_query(store, "SELECT * FROM ratings", max_rows=10)
    assert len(df) == 10 and total == 3 * N * 10 * 6
    from dataset.snapshot.sql import WriteRefused
    for sql in ["DROP TABLE ratings", "DELETE FROM bans", "COPY ratings TO '/tmp/x.csv'",
                "SELECT * FROM curator_credentials", "SELECT * FROM store.main.Curator_Credentials",
                "SELECT * FROM query_table('curator_credentials')"]:
        with pytest.raises(WriteRefused, match="refused"):
            services.run_query(store, sql)
    assert store.df("SELECT count(*) AS n FROM ratings")["n"][0] == 3 * N * 10 * 6


def test_sql_box_refuses_reading_files_outside_the_store(app_store):
    # `dataset.snapshot.sql.run_sql` runs in DuckDB's sandbox (issue 12); the box reports it as a refusal.
    with pytest.raises(ValueError, match="refused"):
        services.run_query(app_store, "SELECT * FROM read_csv('/etc/passwd')")


def test_results_tables_and_reports(app_store, tmp_path):
    store = app_store
    assert services.results_table(store, "metrics") is None
    folder = store.root / "tables" / "results" / "metrics"
    folder.mkdir(parents=True)
    pd.DataFrame({"run_id": ["r1"], "class": ["car"], "condition": ["full-view"],
                  "model": ["joint"], "metric": ["top1"], "value": [0.5], "ci_low": [0.4],
                  "ci_high": [0.6], "n": [30]}).to_parquet(folder / "a.parquet")
    assert services.results_table(store, "metrics")["value"].tolist() == [0.5]
    with pytest.raises(ValueError, match="invalid result table"):
        services.results_table(store, "metrics; DROP TABLE x")
    run = store.root / "reports" / "runs" / "r1"
    run.mkdir(parents=True)
    from PIL import Image
    Image.new("L", (4, 4)).save(run / "iou.png")
    (tmp_path / "secret.png").write_bytes(b"x")
    (run / "report.md").write_text("# Run r1\n\nIoU:\n\n![iou](iou.png)\n\nmore text\n"
                                   "![leak](../../../../secret.png) end")
    assert list(services.run_reports(store)) == ["r1"]
    parts = services.report_parts(run / "report.md")
    kinds = [k for k, _ in parts]
    assert kinds == ["markdown", "image", "markdown", "markdown", "markdown"]
    assert parts[1][1] == (run / "iou.png").resolve()
    assert "not available" in parts[3][1]


def test_ground_without_a_run_or_without_the_query_api_says_so(app_store, monkeypatch):
    import sys
    assert services.grounding_runs(app_store) is None
    monkeypatch.setitem(sys.modules, "evaluation.ground", None)  # the query API not installed
    with pytest.raises(LookupError, match="no trained run yet"):
        services.load_grounder(app_store, "r1", "car")


def test_depth_uploads_are_checked(app_store):
    buf = io.BytesIO()
    np.save(buf, np.ones((8, 8), np.float16))
    assert services.read_depth_upload("d.npy", buf.getvalue()).dtype == np.float32
    for name, data, fragment in [("d.png", b"x", "d.png: not a readable PNG"),
                                 ("d.txt", b"x", "d.txt: not a depth image; upload a 16-bit PNG"),
                                 ("d.npy", b"junk", "not a .npy"),
                                 ("d.npy", _npy(np.ones((2, 2, 2))), "(H, W)"),
                                 ("d.npy", _npy(np.array([[np.nan]])), "finite")]:
        with pytest.raises(ValueError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
            services.read_depth_upload(name, data)
    assert services.depth_preview(np.array([[0.0, 2.0], [2.5, 3.0]])).tolist() == \
        [[0, 255], [155, 55]]


def _npy(a):
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def test_turntable_gif_and_decimated_mesh(app_store):
    store = app_store
    oid = store.df("SELECT object_id FROM objects ORDER BY 1 LIMIT 1")["object_id"][0]
    images = services.turntable(store, oid)
    assert images.dtype == np.uint8 and images.ndim == 3
    from PIL import Image
    gif = Image.open(io.BytesIO(services.gif_bytes(images, width=100)))
    assert gif.format == "GIF" and gif.n_frames == len(images) and gif.size[0] == 100
    v, f = services.view_mesh(store, oid, max_faces=300)
    assert 0 < len(f) <= 300 and f.max() < len(v)
    full_v, full_f = services.view_mesh(store, oid, max_faces=10**6)
    assert len(full_f) > 300
    assert np.allclose(v.min(0), full_v.min(0), atol=0.1)  # same object, fewer triangles
