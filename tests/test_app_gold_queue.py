"""Issue 29, points 2 and 4 in the app: gold items (stored by curators, mixed into the queue at
a rate, scored on Audit) and the queue's pluggable policy (``app.services.queueing``), on a copy
of the tiny demo's app store; ``active`` on a full-view run trained in seconds."""
from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys

import numpy as np
import pytest

from app import services
from app.services import annotation, auditing, curation, queueing
from app.services.queueing import QueueConfigError, QueueSettings, queue_settings
from conftest import APP_CURATOR, APP_PASSWORD, REPO
from dataset.core.accounts import Principal
from dataset.core.schema import get_class

TEXT = "a long couch with two thin square arms and three seat cushions"
LEAST = QueueSettings("least-annotated", 0.0)


def curator(store) -> Principal:
    return services.sign_in_curator(store, APP_CURATOR, APP_PASSWORD)


def answers_for(class_name: str, values: dict[str, int] | None = None, k: int = 0) -> dict:
    """Labels for every question: ``values`` (1..5) where given, else (k + i) % 5 + 1."""
    attrs = get_class(class_name).attributes
    return {a.name: a.labels[(values or {}).get(a.name, (k + i) % 5 + 1) - 1]
            for i, a in enumerate(attrs)}


def objects(store, cls: str | None = None) -> list[str]:
    where = "WHERE class = ?" if cls else ""
    return store.df(f"SELECT object_id FROM objects {where} ORDER BY 1",
                    [cls] if cls else [])["object_id"].tolist()


def first_attribute(store, oid: str) -> str:
    cls = store.df("SELECT class FROM objects WHERE object_id = ?", [oid])["class"][0]
    return get_class(cls).attribute_names[0]


def gold_rows(store):
    return store.df("SELECT * FROM gold_items ORDER BY object_id, attribute")


def serve_and_submit(store, who: Principal, settings: QueueSettings, **kw):
    a = services.next_object(store, who.annotator_id, settings=settings, **kw)
    if a is None:
        return None
    r = services.submit_annotation(store, who, a, answers_for(a.class_name), TEXT)
    assert r.stored, r.errors
    return a


# ------------------------------------------------------------------------- gold: storage

def test_mark_gold_stores_and_replaces_and_removes(app_store):
    store, cur = app_store, curator(app_store)
    oid = objects(store, "couch")[0]
    attrs = get_class("couch").attribute_names
    assert curation.mark_gold(store, cur, oid, {attrs[0]: (5, 1), attrs[1]: (2, 0)}) == 2
    g = gold_rows(store)
    assert g[["attribute", "value", "tolerance"]].values.tolist() == \
        sorted([[attrs[0], 5.0, 1.0], [attrs[1], 2.0, 0.0]])
    assert set(g["curator"]) == {APP_CURATOR} and g["created_at"].notna().all()
    # a new answer for one, the other kept; replace=True keeps only the given ones
    curation.mark_gold(store, cur, oid, {attrs[0]: (4, 0.5)})
    assert dict(zip(gold_rows(store)["attribute"], gold_rows(store)["value"])) == \
        {attrs[0]: 4.0, attrs[1]: 2.0}
    curation.mark_gold(store, cur, oid, {attrs[2]: (3, 2)}, replace=True)
    assert gold_rows(store)["attribute"].tolist() == [attrs[2]]
    listed = curation.gold_items(store, class_name="couch")
    assert listed[["object_id", "class", "attribute"]].values.tolist() == [[oid, "couch", attrs[2]]]
    assert curation.gold_items(store, class_name="car").empty
    with pytest.raises(KeyError, match="no gold item"):
        curation.remove_gold(store, cur, oid, [attrs[0]])
    assert curation.remove_gold(store, cur, oid, [attrs[2]]) == 1
    assert gold_rows(store).empty
    with pytest.raises(KeyError, match="no gold item"):
        curation.remove_gold(store, cur, oid)


@pytest.mark.parametrize("object_id, items, field, match", [
    (None, {"ATTR": (0, 1)}, "ATTR", r"^ATTR: value 0 is not within 1\.\.5$"),
    (None, {"ATTR": (6, 1)}, "ATTR", r"^ATTR: value 6 is not within 1\.\.5$"),
    (None, {"ATTR": ("high", 1)}, "ATTR", r"^ATTR: value high is not within"),
    (None, {"ATTR": (float("nan"), 1)}, "ATTR", r"^ATTR: value nan"),
    (None, {"ATTR": (3, 3)}, "ATTR", r"^ATTR: tolerance 3 is not within 0\.\.2$"),
    (None, {"ATTR": (3, -0.5)}, "ATTR", r"^ATTR: tolerance -0\.5"),
    # issue 37.13: a checkbox's True was stored as 1.0; 2.5 ± 0 can match no whole-point rating
    (None, {"ATTR": (True, 1)}, "ATTR", r"^ATTR: value True is a yes/no, not a number"),
    (None, {"ATTR": (3, False)}, "ATTR", r"^ATTR: tolerance False is a yes/no"),
    (None, {"ATTR": (2.5, 0)}, "ATTR", r"^ATTR: value 2\.5 with tolerance 0 matches no rating "
                                       r"\(ratings are whole points 1\.\.5\)"),
    (None, {"ATTR": (3,)}, "ATTR", r"^ATTR: expected \(known answer, tolerance\)"),
    (None, {"wings": (3, 1)}, "wings", r"^wings: not a question about a couch"),
    (None, {" ": (3, 1)}, "attribute", r"^attribute: attribute is empty"),
    (None, {}, "attribute", r"^attribute: mark at least one question"),
    ("no-such-object", {"ATTR": (3, 1)}, "object_id", r"^object_id: unknown object 'no-such-object'"),
    ("", {"ATTR": (3, 1)}, "object_id", r"^object_id: choose an object"),
])
def test_bad_gold_input_is_refused_naming_the_field_and_nothing_is_written(
        app_store, object_id, items, field, match):
    store, cur = app_store, curator(app_store)
    oid = objects(store, "couch")[0]
    attr = first_attribute(store, oid)
    items = {(attr if k == "ATTR" else k): v for k, v in items.items()}
    good = get_class("couch").attribute_names[1]
    items = {good: (4, 1), **items} if items and object_id is None else items  # one good beside it
    with pytest.raises(curation.GoldError, match=match.replace("ATTR", attr)) as exc:
        curation.mark_gold(store, cur, oid if object_id is None else object_id, items)
    assert exc.value.field == field.replace("ATTR", attr)
    assert gold_rows(store).empty  # all or nothing: the good item was not stored either


def test_only_curators_mark_or_remove_gold(app_store):
    store, cur = app_store, curator(app_store)
    oid = objects(store, "car")[0]
    attr = first_attribute(store, oid)
    for who in (None, Principal("W1", "annotator"), Principal(APP_CURATOR, "annotator")):
        with pytest.raises(PermissionError):
            curation.mark_gold(store, who, oid, {attr: (3, 1)})
    assert gold_rows(store).empty
    curation.mark_gold(store, cur, oid, {attr: (3, 1)})
    with pytest.raises(PermissionError):
        curation.remove_gold(store, Principal("W1", "annotator"), oid)
    assert len(gold_rows(store)) == 1


def test_gold_form_starts_from_the_mean_rating_then_the_stored_answer(app_store):
    store, cur = app_store, curator(app_store)
    oid = objects(store, "airplane")[0]
    means = store.df("SELECT attribute, avg(value) AS m FROM ratings WHERE object_id = ? "
                     "GROUP BY 1", [oid]).set_index("attribute")["m"]
    start = curation.gold_prefill(store, oid)
    assert set(start) == set(get_class("airplane").attribute_names)
    for a, v in start.items():
        assert v["mean"] == pytest.approx(means[a]) and v["value"] == round(means[a])
        assert not v["gold"] and v["tolerance"] == curation.GOLD_TOLERANCE
    attr = next(iter(start))
    curation.mark_gold(store, cur, oid, {attr: (1, 0)})
    again = curation.gold_prefill(store, oid)[attr]
    assert again["gold"] and again["value"] == 1 and again["tolerance"] == 0
    with pytest.raises(curation.GoldError, match="object_id: unknown object"):
        curation.gold_prefill(store, "nope")


# ---------------------------------------------------------------------------- gold: queue

def _mark_every(store, cur, step: int) -> set[str]:
    gold = set(objects(store)[::step])
    for oid in gold:
        curation.mark_gold(store, cur, oid, {first_attribute(store, oid): (3, 1)})
    return gold


@pytest.mark.parametrize("rate", [0.25, 0.1])
def test_gold_rate_is_honoured_and_no_object_is_served_twice(app_store, rate):
    store, cur = app_store, curator(app_store)
    gold = _mark_every(store, cur, 6)  # 12 of the 72 objects
    who = services.sign_in_annotator(store, "gold-w1")
    settings = QueueSettings("least-annotated", rate)
    seen, gold_seen = [], 0
    while (a := serve_and_submit(store, who, settings)) is not None:
        assert not hasattr(a, "gold") and set(vars(a)) == {"object_id", "class_name", "token",
                                                            "shown_at"}  # nothing tells
        seen.append(a.object_id)
        gold_seen += a.object_id in gold
        if len(seen) <= 40:  # while plain objects last: the share stays within one of the rate
            assert abs(gold_seen - rate * len(seen)) < 1.0, (len(seen), gold_seen)
    assert len(seen) == len(set(seen)) == len(objects(store))  # every object once, then None
    assert set(seen) >= gold  # gold ones too (the rest when the plain ones ran out)
    # gold ratings are stored like every other response: six ratings, a sentence, a time
    annotation.flush(store)   # the answers reach store.duckdb from the live store's mover
    g = next(iter(gold))
    rows = store.df("SELECT r.attribute, s.batch, t.seconds FROM ratings r JOIN sentences s "
                    "USING (response_id) JOIN response_times t USING (response_id) WHERE "
                    "r.annotator_id = 'gold-w1' AND r.object_id = ?", [g])
    assert len(rows) == 6 and set(rows["batch"]) == {"app"}


def test_gold_rate_zero_serves_gold_last_and_one_serves_gold_first(app_store):
    store, cur = app_store, curator(app_store)
    gold = _mark_every(store, cur, 12)  # 6 objects
    for rate, who in ((0.0, "rate0"), (1.0, "rate1")):
        w = services.sign_in_annotator(store, who)
        order = []
        while (a := services.next_object(store, who, settings=QueueSettings("random", rate))):
            order.append(a.object_id)
            annotation.skip_object(store, w, a)  # a skip is a served object too
        is_gold = [o in gold for o in order]
        assert len(order) == len(objects(store)) and sum(is_gold) == len(gold)
        expected = [False] * (len(order) - len(gold)) + [True] * len(gold)
        assert is_gold == (expected if rate == 0 else expected[::-1]), who


def test_gold_objects_already_done_are_not_served_again(app_store):
    store, cur = app_store, curator(app_store)
    oid = objects(store, "couch")[3]
    sim = store.df("SELECT DISTINCT annotator_id FROM sentences WHERE object_id = ? LIMIT 1",
                   [oid])["annotator_id"][0]  # a simulated worker who rated it in the demo
    curation.mark_gold(store, cur, oid, {first_attribute(store, oid): (3, 1)})
    a = services.next_object(store, sim, settings=QueueSettings("least-annotated", 1.0))
    assert a is not None and a.object_id != oid  # gold due, but theirs already: a plain one
    fresh = services.next_object(store, "fresh-w", settings=QueueSettings("least-annotated", 1.0))
    assert fresh.object_id == oid


# ---------------------------------------------------------------------------- gold: audit

def test_audit_shows_gold_accuracy_beside_agreement_and_flags_without_banning(app_store):
    store, cur = app_store, curator(app_store)
    couches = objects(store, "couch")[:6]
    attr = get_class("couch").attribute_names[0]
    for oid in couches:
        curation.mark_gold(store, cur, oid, {attr: (5, 1)})
    good, bad = (services.sign_in_annotator(store, w) for w in ("gold-good", "gold-bad"))
    for who, value in ((good, 4), (bad, 1)):
        for i in range(6):  # rate 1: six gold objects in a row
            a = services.next_object(store, who.annotator_id, class_name="couch",
                                     settings=QueueSettings("least-annotated", 1.0))
            assert a.object_id in couches
            vals = {attr: value if who is bad or i < 5 else 2}  # good misses the last one
            r = services.submit_annotation(store, who, a, answers_for("couch", vals, i), TEXT)
            assert r.stored
    annotation.flush(store)   # what Audit reads is store.duckdb, once the mover has moved it
    q = auditing.audit(store, cur, "couch")["annotators"].set_index("annotator_id")
    cols = list(q.columns)
    assert cols.index("gold_ratings") == cols.index("loo_mae") + 1  # beside agreement
    assert q.loc["gold-good", "gold_ratings"] == 6
    assert q.loc["gold-good", "gold_accuracy"] == pytest.approx(5 / 6)
    assert q.loc["gold-good", "gold_mae"] == pytest.approx((5 * 1 + 3) / 6)
    assert q.loc["gold-bad", "gold_accuracy"] == 0 and q.loc["gold-bad", "gold_mae"] == 4
    assert q.loc["gold-bad", "gold_flagged"] and not q.loc["gold-good", "gold_flagged"]
    assert not q.loc["gold-bad", "banned"]  # a flag, not a ban
    # the demo's simulated workers rated these couches too: those ratings are gold ratings
    sims = store.df("SELECT annotator_id, count(*) AS n FROM ratings WHERE attribute = ? AND "
                    "object_id IN (SELECT object_id FROM gold_items) AND annotator_id NOT LIKE "
                    "'gold-%' GROUP BY 1", [attr]).set_index("annotator_id")["n"]
    assert len(sims) and (q.loc[sims.index, "gold_ratings"] == sims).all()
    others = q.index.difference([*sims.index, "gold-good", "gold-bad"])
    assert (q.loc[others, "gold_ratings"] == 0).all() and q.loc[others, "gold_accuracy"].isna().all()
    assert store.df("SELECT count(*) AS n FROM bans")["n"][0] == 0
    table = auditing.gold_summary(q.reset_index(), limit=10_000)
    assert len(table) == (q["gold_ratings"] > 0).sum()
    assert table["gold_accuracy"].str.rstrip("%").astype(int).is_monotonic_increasing
    assert len(auditing.gold_summary(q.reset_index(), limit=3)) == 3
    t = table.set_index("annotator_id")
    assert t.loc["gold-bad", "gold_accuracy"] == "0%" and t.loc["gold-bad", "gold_flagged"] == "flagged"
    assert t.loc["gold-good", "gold_accuracy"] == "83%" and t.loc["gold-good", "gold_flagged"] == ""
    # no gold at all: every worker 0 gold ratings, NaN accuracy, no flag
    curation.remove_gold(store, cur, couches[0])
    for oid in couches[1:]:
        curation.remove_gold(store, cur, oid)
    q = auditing.audit(store, cur, "couch")["annotators"]
    assert (q["gold_ratings"] == 0).all() and q["gold_accuracy"].isna().all()
    assert not q["gold_flagged"].any() and auditing.gold_summary(q).empty


# ------------------------------------------------------------------------ queue settings

def test_queue_settings_defaults_and_refusals():
    assert queue_settings({}) == QueueSettings("least-annotated", 0.1)
    assert queue_settings({"GBEO_QUEUE_POLICY": " active ", "GBEO_GOLD_RATE": "0.25"}) == \
        QueueSettings("active", 0.25)
    assert queue_settings({"GBEO_QUEUE_POLICY": "", "GBEO_GOLD_RATE": " "}) == QueueSettings()
    for bad in ("Random", "least_annotated", "uncertainty", "random;drop"):
        with pytest.raises(QueueConfigError, match=r"GBEO_QUEUE_POLICY=.*must be one of random, "
                                                   r"least-annotated, active"):
            queue_settings({"GBEO_QUEUE_POLICY": bad})
    for bad in ("abc", "1.5", "-0.1", "nan", "inf", "10%",
                # issue 37.13: float() reads these as 0.1 (or 1): only ASCII decimals are taken
                "\uff10.\uff11", "\u0660.\u0661", "\u0966.\u0967", "0_1", "0.1\u3000", "1e-1"):
        with pytest.raises(QueueConfigError, match=r"GBEO_GOLD_RATE=.*within 0\.\.1 in ASCII"):
            queue_settings({"GBEO_GOLD_RATE": bad})
    for good, rate in (("0.1", 0.1), (" .5 ", 0.5), ("1", 1.0), ("0", 0.0), ("1.", 1.0)):
        assert queue_settings({"GBEO_GOLD_RATE": good}).gold_rate == rate


def test_next_object_reads_the_policy_from_the_environment(app_store, monkeypatch):
    from annotation.queue import choose
    store = app_store
    monkeypatch.setenv("GBEO_QUEUE_POLICY", "bogus")
    with pytest.raises(QueueConfigError, match="GBEO_QUEUE_POLICY='bogus'"):
        services.next_object(store, "env-w")
    monkeypatch.setenv("GBEO_QUEUE_POLICY", "random")
    monkeypatch.setenv("GBEO_GOLD_RATE", "0")
    ids = objects(store)
    firsts = {w: services.next_object(store, w).object_id for w in ("env-a", "env-b", "env-c")}
    for w, got in firsts.items():
        assert got == ids[int(choose("random", ids, 1, seed=0, worker=w)[0])]
    monkeypatch.setenv("GBEO_GOLD_RATE", "2")
    with pytest.raises(QueueConfigError, match="GBEO_GOLD_RATE='2'"):
        services.next_object(store, "env-w")


def test_least_annotated_is_todays_order_fewest_first(app_store):
    store = app_store
    ids = objects(store)
    with store.write() as con:  # one object with fewer responses than the rest
        con.execute("DELETE FROM ratings WHERE response_id IN (SELECT response_id FROM sentences "
                    "WHERE object_id = ? ORDER BY 1 LIMIT 3)", [ids[40]])
        con.execute("DELETE FROM sentences WHERE response_id IN (SELECT response_id FROM "
                    "sentences WHERE object_id = ? ORDER BY 1 LIMIT 3)", [ids[40]])
    for w in ("la-1", "la-2", "la-3"):
        assert services.next_object(store, w, settings=LEAST).object_id == ids[40]


def test_the_annotate_page_says_when_the_queue_is_misconfigured(app_store, monkeypatch):
    from test_app_pages import page
    monkeypatch.setenv("GBEO_QUEUE_POLICY", "smart")
    at = page("1_Annotate", Principal("page-w", "annotator"))
    assert any("GBEO_QUEUE_POLICY='smart'" in e.value for e in at.error)


def test_heavy_libraries_load_only_for_the_active_policy(app_store):
    code = ("import sys; from app import services; from app.services.queueing import "
            "QueueSettings as Q; s = services.open_store(sys.argv[1]); "
            "[services.next_object(s, 'light', settings=Q(p, 0.1)) for p in "
            "('least-annotated', 'random')]; "
            "print(sorted(m for m in ('torch', 'training.runs', 'training.language.joint') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code, str(app_store.root)], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


# ---------------------------------------------------------------------------- active

def test_active_without_a_run_orders_as_least_annotated_and_says_so_once(app_store, caplog):
    store = app_store
    with caplog.at_level(logging.WARNING, logger="app.queue"):
        for w in ("act-1", "act-2", "act-3"):
            got = services.next_object(store, w, settings=QueueSettings("active", 0.0))
            assert got.object_id == services.next_object(store, w, settings=LEAST).object_id
    said = [r.getMessage() for r in caplog.records if r.name == "app.queue"]
    assert len(said) == 1 and "no trained run" in said[0] and "least-annotated" in said[0]


TINY_FULL = {"snapshot": "demo-v1", "classes": ["couch"], "conditions": ["full"],
             "beo": {"n_components": 6},
             "joint": {"max_epochs": 4, "patience": 2, "variants": ["wordmean:cosine"]},
             "monolithic": {"enabled": False}}


@pytest.fixture(scope="module")
def active_store(app_template, tmp_path_factory):
    """The app store with a full-view couch run trained on it (seconds), and the run."""
    from dataset import snapshot
    from training import config as C
    from training import run
    from training.runs import open_run
    root = tmp_path_factory.mktemp("active") / "store"
    shutil.copytree(app_template, root)
    store = services.open_store(root)
    manifest = run.train(C.resolve("demo", TINY_FULL), snapshot.load("demo-v1", store),
                         log=lambda *a: None)
    return store, open_run(store, manifest["run_id"])


def _entropies(r) -> dict[str, float]:
    """The test's own reading of the run: couch objects in ClassData order, their entropy."""
    from annotation.queue import attribute_entropy
    from training.data import load_class
    data = load_class(r.snapshot(), "couch", max_views=1)
    _, probs = r.grounding("couch", condition="full").embed_objects(r.coefficients("couch"))
    return dict(zip(data.object_ids, attribute_entropy(probs)))


def test_active_serves_the_object_the_run_is_least_sure_of(active_store):
    store, r = active_store
    ent = _entropies(r)
    assert len(set(np.round(list(ent.values()), 6))) > 3  # the scores really differ
    active = QueueSettings("active", 0.0)
    # every object has its 10 demo responses: under a target of 11 all are open
    a = services.next_object(store, "act-w", class_name="couch", target=11, settings=active)
    assert a.object_id == max(ent, key=ent.get)
    # cars and airplanes have no model here: NaN, after the scored couches
    b = services.next_object(store, "act-w", target=11, settings=active)
    assert b.object_id == a.object_id
    key = (str(store.root.resolve()), r.run_id)
    assert key in queueing._SCORES  # cached under the run's id
    cached = queueing._SCORES[key]
    assert set(cached.uncertainty) == set(ent)
    for oid, h in ent.items():
        assert cached.uncertainty[oid] == pytest.approx(h, abs=1e-6)
    # every worker gets the most uncertain object; least-annotated ignores the model: the hash
    # order of (worker, object) decides among equals, so workers start on different objects
    workers = [f"act-{i}" for i in range(6)]
    assert {services.next_object(store, w, class_name="couch", target=11,
                                 settings=active).object_id for w in workers} == {a.object_id}
    assert len({services.next_object(store, w, class_name="couch", target=11,
                                     settings=LEAST).object_id for w in workers}) > 1
    # once the worker has done every couch, a car or airplane comes (NaN: least-annotated order)
    w = services.sign_in_annotator(store, "act-w")
    served = []
    while (x := services.next_object(store, "act-w", target=11, settings=active)) is not None:
        served.append((x.class_name, x.object_id))
        annotation.skip_object(store, w, x)
        if len(served) > 30:
            break
    classes = [c for c, _ in served]
    n_couch = len(ent)
    assert classes[:n_couch] == ["couch"] * n_couch and set(classes[n_couch:]) <= {"car", "airplane"}
    assert len(classes) > n_couch and served[0][1] == a.object_id
    assert json.dumps(served)  # plain ids


def test_active_spreads_the_queue_over_the_beo_space(active_store):
    """After the first pick is rated (it reaches the target), the next one is chosen with the
    diversity term: the object scoring highest on (1 - d) * entropy + d * distance-to-covered,
    which need not be the second most uncertain one."""
    from annotation.queue import DEFAULT_DIVERSITY as D
    store, r = active_store
    ent = _entropies(r)
    ids = sorted(ent)
    X = dict(zip(list(ent), r.coefficients("couch").astype(float)))  # ClassData order
    active = QueueSettings("active", 0.0)
    first = services.next_object(store, "spread-1", class_name="couch", target=11, settings=active)
    extra = services.sign_in_annotator(store, "spread-extra")
    r1 = services.submit_annotation(store, extra, first, answers_for("couch"), TEXT)
    assert r1.stored  # now `first` has 11 responses: covered
    second = services.next_object(store, "spread-2", class_name="couch", target=11,
                                  settings=active)
    rest = [o for o in ids if o != first.object_id]
    e = np.array([ent[o] for o in rest])
    e = (e - e.min()) / (e.max() - e.min())
    d = np.array([np.linalg.norm(X[o] - X[first.object_id]) for o in rest])
    score = (1 - D) * e + D * d / d.max()
    assert second.object_id == rest[int(np.argmax(score))]
    print(f"\nactive: first {first.object_id} (entropy {ent[first.object_id]:.3f}), second "
          f"{second.object_id} (entropy {ent[second.object_id]:.3f}, rank "
          f"{sorted(ent.values(), reverse=True).index(ent[second.object_id]) + 1} of {len(ent)})")


def test_a_class_the_run_cannot_score_is_left_unscored_and_said_once(active_store, caplog):
    """A run whose manifest names a class without a full-view model (here: car, no stages)
    scores the classes it can; the other's objects keep NaN, and the log says why, once."""
    from training.runs import Run
    store, r = active_store
    manifest = json.loads(json.dumps(r.manifest))
    manifest["run_id"] = r.run_id + "-edited"
    manifest["classes"]["car"] = {}
    with caplog.at_level(logging.WARNING, logger="app.queue"):
        scores = queueing._compute_scores(Run(store, manifest))
        queueing._compute_scores(Run(store, manifest))
    assert set(scores.uncertainty) == set(objects(store, "couch"))
    said = [m.getMessage() for m in caplog.records if m.name == "app.queue"]
    assert len(said) == 1 and "gives no car scores" in said[0]


# ------------------------------------------------------------------------ the pages (AppTest)

def test_curate_page_marks_gold_and_refuses_a_question_without_an_answer(app_store):
    from test_app_pages import click, page
    store, cur = app_store, curator(app_store)
    oid = objects(store, "airplane")[0]  # the page opens on the first object (airplanes first)
    with store.write() as con:  # no ratings: nothing to prefill the known answers from
        con.execute("DELETE FROM ratings WHERE object_id = ?", [oid])
    attrs = get_class("airplane").attribute_names
    at = page("2_Curate", cur)
    assert at.selectbox(key="curate_object").value == oid
    at.checkbox(key=f"gold-{oid}-{attrs[0]}-on").check()
    at = click(at, "Save gold items")
    assert any(e.value == f"{attrs[0]}: choose the known answer" for e in at.error)
    assert gold_rows(store).empty
    at.checkbox(key=f"gold-{oid}-{attrs[0]}-on").check()
    at.radio(key=f"gold-{oid}-{attrs[0]}-value").set_value(get_class("airplane").attributes[0].labels[1])
    at.number_input(key=f"gold-{oid}-{attrs[0]}-tolerance").set_value(0.5)
    at = click(at, "Save gold items")
    assert f"{oid}: 1 gold item saved" in [s.value for s in at.success]
    assert gold_rows(store)[["attribute", "value", "tolerance"]].values.tolist() == \
        [[attrs[0], 2.0, 0.5]]
    # unticking every question of a gold object removes its gold items
    at.checkbox(key=f"gold-{oid}-{attrs[0]}-on").uncheck()
    at = click(at, "Save gold items")
    assert f"{oid}: 1 gold item removed" in [s.value for s in at.success]
    assert gold_rows(store).empty


def test_audit_page_shows_the_gold_table(app_store):
    from test_app_pages import page
    store, cur = app_store, curator(app_store)
    at = page("3_Audit", cur)
    assert any("no gold ratings yet" in c.value for c in at.caption)
    oid = objects(store, "couch")[0]
    curation.mark_gold(store, cur, oid, {first_attribute(store, oid): (3, 1)})
    at = page("3_Audit", cur)
    shown = at.table[0].value
    assert len(shown) == store.df("SELECT count(DISTINCT annotator_id) AS n FROM ratings WHERE "
                                  "object_id = ?", [oid])["n"][0]
    assert {"gold_ratings", "gold_accuracy", "loo_r"} <= set(shown.columns)


# ------------------------------------------------------------- adaptive redundancy in the queue

def test_redundancy_setting_is_validated():
    assert not queue_settings({}).redundancy
    assert queue_settings({"GBEO_QUEUE_REDUNDANCY": "on"}).redundancy
    assert not queue_settings({"GBEO_QUEUE_REDUNDANCY": "OFF"}).redundancy
    with pytest.raises(QueueConfigError, match="GBEO_QUEUE_REDUNDANCY='maybe'"):
        queue_settings({"GBEO_QUEUE_REDUNDANCY": "maybe"})


def test_settled_objects_follow_the_stopping_rule(app_store):
    """Known answer: a fresh object with three identical extreme responses is settled (mean 5 or
    1, sd floored at 0.5: 4.6 standard errors from 3); with a split first attribute it is not."""
    from dataset.core.store import Store  # noqa: F401  (the fixture's store type)
    store = app_store
    ids = objects(store, "couch")[:2]
    attrs = get_class("couch").attribute_names
    with store.write() as con:
        con.execute("DELETE FROM ratings WHERE object_id IN (SELECT unnest($i))", {"i": ids})
        for k in range(3):
            for j, a in enumerate(attrs):
                first = 5 if j % 2 == 0 else 1
                split = (5 if k % 2 == 0 else 1) if j == 0 else first
                for oid, v in ((ids[0], first), (ids[1], split)):
                    con.execute("INSERT INTO ratings (response_id, object_id, annotator_id, attribute,"
                                " value, submitted_at, batch) VALUES (?, ?, ?, ?, ?, now(), 'test')",
                                [f"{oid}-r{k}", oid, f"w{k}", a, v])
    with store.read() as con:
        assert queueing.settled_objects(con, ids) == {ids[0]}
        assert queueing.settled_objects(con, []) == set()


def test_redundancy_on_asks_about_unsettled_objects_first(app_store):
    store = app_store
    couch = objects(store, "couch")
    with store.read() as con:
        settled = queueing.settled_objects(con, couch)
    assert 0 < len(settled) < len(couch), "the tiny crowd should leave some objects unsettled"
    on = QueueSettings("least-annotated", 0.0, redundancy=True)
    served = [annotation.next_object(store, f"fresh-{i}", "couch", target=20, settings=on).object_id
              for i in range(8)]
    assert not set(served) & settled, (served, settled)
