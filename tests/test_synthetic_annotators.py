"""Simulated crowd: reproducible, on the scale, and about as (dis)agreeing as the real one."""
from __future__ import annotations

import re
from pathlib import Path

import krippendorff
import numpy as np
import pytest

from dataset.core.schema import class_names, get_class
from dataset.synthetic import descriptions as D
from dataset.synthetic.annotators import (
    Worker, WorkerPool, object_rng, sample_true_scores, simulate_annotations,
    simulated_agreement,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
CLASSES = class_names()


@pytest.fixture(scope="module")
def pool() -> WorkerPool:
    return WorkerPool(n_workers=300, seed=0)


@pytest.fixture(scope="module")
def crowd(pool):
    """400 simulated objects per class with their true scores and annotations."""
    out = {}
    for c in CLASSES:
        truth = sample_true_scores(c, 400, np.random.default_rng(11))
        out[c] = [(t, simulate_annotations(c, t, pool, 10, object_rng(5, i)))
                  for i, t in enumerate(truth)]
    return out


def _perfect(n: int = 10, **kw) -> WorkerPool:
    base = dict(noise=0.0, typo_rate=0.0)
    return WorkerPool.from_workers([Worker(f"sim-w{i:04d}", **{**base, **kw}) for i in range(n)])


def test_pool_is_reproducible_and_varied():
    a, b, c = WorkerPool(60, seed=3), WorkerPool(60, seed=3), WorkerPool(60, seed=4)
    assert a.workers == b.workers
    assert a.workers != c.workers
    assert all(re.fullmatch(r"sim-w\d{4}", w.worker_id) for w in a.workers)
    assert len({w.worker_id for w in a.workers}) == 60
    big = WorkerPool(1000, seed=1).workers
    assert 0.01 < np.mean([w.careless_rate > 0 for w in big]) < 0.12
    assert 0.05 < np.mean([w.midpoint_rate > 0 for w in big]) < 0.3
    assert np.std([w.bias for w in big]) > 0.05


def test_annotations_deterministic_and_independent_per_object(pool):
    truth = sample_true_scores("car", 3, np.random.default_rng(0))
    first = simulate_annotations("car", truth[1], pool, 10, object_rng(9, 1))
    # simulating other objects in between (or in parallel) changes nothing
    simulate_annotations("car", truth[0], pool, 10, object_rng(9, 0))
    again = simulate_annotations("car", truth[1], pool, 10, object_rng(9, 1))
    assert first == again
    assert first != simulate_annotations("car", truth[1], pool, 10, object_rng(9, 2))
    by_id = simulate_annotations("car", truth[1], pool, 10, object_rng(9, "1a2b3c"))
    assert by_id == simulate_annotations("car", truth[1], pool, 10, object_rng(9, "1a2b3c"))
    assert len({a.worker_id for a in first}) == 10


@pytest.mark.parametrize("class_name", CLASSES)
def test_ratings_are_ints_on_the_scale(class_name, pool):
    names = get_class(class_name).attribute_names
    rng = np.random.default_rng(1)
    for i in range(60):
        truth = {a: float(rng.uniform(-1, 7)) for a in names}  # beyond the scale on purpose
        for ann in simulate_annotations(class_name, truth, pool, 10, object_rng(2, i)):
            assert set(ann.ratings) == set(names)
            assert all(type(r) is int and 1 <= r <= 5 for r in ann.ratings.values())
            assert ann.description.strip()


@pytest.mark.parametrize("class_name", CLASSES)
def test_unbiased_noiseless_workers_reproduce_rounded_truth(class_name):
    names = get_class(class_name).attribute_names
    rng = np.random.default_rng(2)
    for i in range(50):
        truth = {a: float(rng.uniform(1, 5)) for a in names}
        expected = {a: int(np.floor(t + 0.5)) for a, t in truth.items()}
        for ann in simulate_annotations(class_name, truth, _perfect(), 10, object_rng(0, i)):
            assert ann.ratings == expected


def test_bias_shifts_ratings_and_clips():
    names = get_class("couch").attribute_names
    truth = dict(zip(names, [1.2, 2.0, 3.1, 4.0, 4.8, 2.6]))
    [ann] = simulate_annotations("couch", truth, _perfect(1, bias=1.0), 1, object_rng(0, 0))
    assert ann.ratings == dict(zip(names, [2, 3, 4, 5, 5, 4]))


def test_simulate_rejects_bad_input(pool):
    truth = sample_true_scores("couch", 1, np.random.default_rng(0))[0]
    with pytest.raises(ValueError, match="rng"):
        simulate_annotations("couch", truth, pool)
    with pytest.raises(KeyError, match="arms"):
        simulate_annotations("couch", {k: v for k, v in truth.items() if k != "arms"}, pool,
                             rng=object_rng(0, 0))
    with pytest.raises(ValueError, match="pool of 5"):
        simulate_annotations("couch", truth, _perfect(5), 10, object_rng(0, 0))


@pytest.mark.parametrize("class_name", CLASSES)
def test_agreement_in_real_range(class_name, pool):
    truth = sample_true_scores(class_name, 200, np.random.default_rng(21))
    alpha = simulated_agreement(class_name, truth, pool, seed=22)
    assert set(alpha) == set(get_class(class_name).attribute_names)
    for attr, a in alpha.items():
        assert 0.3 <= a <= 0.8, f"{class_name}.{attr}: alpha {a:.3f}"
    # the measure is live: a pool of perfect workers agrees completely
    perfect = simulated_agreement(class_name, truth[:60], _perfect(), seed=22)
    assert min(perfect.values()) > 0.99


def _real_alpha(class_name: str) -> dict[str, float]:
    pd = pytest.importorskip("pandas")
    cls = get_class(class_name)
    files = sorted((SHARED / "amt").glob(f"{cls.amt_file_prefix}_*.csv"))
    df = pd.concat([pd.read_csv(f, header=None, usecols=range(7)) for f in files])
    df.columns = ["object_id"] + [a.column for a in cls.attributes]
    df["coder"] = df.groupby("object_id").cumcount()
    out = {}
    for a in cls.attributes:
        data = df.pivot(index="coder", columns="object_id", values=a.column).to_numpy(float)
        out[a.name] = float(krippendorff.alpha(reliability_data=data,
                                               level_of_measurement="ordinal"))
    return out


def test_agreement_tracks_the_real_data(pool):
    if not (SHARED / "amt").is_dir():
        pytest.skip(f"real AMT data not found at {SHARED / 'amt'} (../shared is absent)")
    sim, real = [], []
    for c in CLASSES:
        r = _real_alpha(c)
        s = simulated_agreement(c, sample_true_scores(c, 200, np.random.default_rng(31)),
                                pool, seed=32)
        for attr in r:
            sim.append(s[attr])
            real.append(r[attr])
            if 0.35 <= r[attr] <= 0.75:  # outside that the calibration clamps on purpose
                assert abs(s[attr] - r[attr]) < 0.12, f"{c}.{attr}: {s[attr]:.3f} vs {r[attr]:.3f}"
    assert np.corrcoef(sim, real)[0, 1] > 0.7


def test_descriptions_uninformative_share(crowd):
    for c, objects in crowd.items():
        anns = [a for _, anns in objects for a in anns]
        assert all(a.description.strip() for a in anns)
        share = np.mean([not a.mentions for a in anns])
        # real AMT: about 8% (couch, airplane) and 13% (car) mention none of the six attributes
        assert 0.04 <= share <= 0.20, f"{c}: {share:.3f}"
    rng = np.random.default_rng(3)
    names = get_class("couch").attribute_names
    n = 3000
    empty = sum(not D.describe_with_mentions("couch", {a: 1.0 for a in names}, rng)[1]
                for _ in range(n))
    assert abs(empty / n - D.UNINFORMATIVE_RATE["couch"]) < 0.02


def test_mentions_agree_in_direction_with_truth(crowd):
    for c, objects in crowd.items():
        agree = [(m.level > 3) == (t[m.attribute] > 3)
                 for t, anns in objects for a in anns for m in a.mentions
                 if m.level != 3 and abs(t[m.attribute] - 3) > 0.5]
        assert len(agree) > 1000
        assert np.mean(agree) > 0.85, c


def _truth_when(crowd, class_name: str, attr: str, pattern: str) -> np.ndarray:
    rx = re.compile(pattern, re.I)
    return np.array([t[attr] for t, anns in crowd[class_name] for a in anns
                     if rx.search(a.description)])


def test_attribute_words_follow_the_truth(crowd):
    no_arms = _truth_when(crowd, "couch", "arms", r"\bno arm|\barmless")
    police = _truth_when(crowd, "car", "emergency", r"police|ambulance|fire truck|siren|cop car")
    four_engines = _truth_when(crowd, "airplane", "engines",
                               r"four[- ]engine|four (or more )?engines")
    for name, t, low in [("no arms", no_arms, True), ("police", police, True),
                         ("four engines", four_engines, False)]:
        assert len(t) >= 20, name
        assert np.mean(t < 3 if low else t > 3) > 0.8, name


def test_extremes_are_mentioned_more_than_neutral(crowd):
    for c, objects in crowd.items():
        said = {a: ([], []) for a in get_class(c).attribute_names}  # (extreme, neutral)
        for t, anns in objects:
            for ann in anns:
                mentioned = {m.attribute for m in ann.mentions}
                for attr, v in t.items():
                    if abs(v - 3) > 1.5 or abs(v - 3) < 0.5:
                        said[attr][abs(v - 3) < 0.5].append(attr in mentioned)
        enough = {a: (np.mean(e), np.mean(n)) for a, (e, n) in said.items()
                  if len(e) >= 50 and len(n) >= 50}
        assert len(enough) >= 4, c
        more = [a for a, (e, n) in enough.items() if e > 1.5 * n]
        # one attribute may go the other way: its common extreme is the unremarkable norm
        # (a non-emergency car), which nobody bothers to say
        assert len(more) >= len(enough) - 1, (c, enough)


def test_count_attributes_say_numbers(crowd):
    numeral = re.compile(r"\b(no|one|two|three|four|five|six|seven|single|twin|tri|hundred|"
                         r"dozens|\d)\b|(one|two|three|four|single|twin|tri|hundred)-", re.I)
    for c in CLASSES:
        counts = [a.name for a in get_class(c).attributes if a.kind == "count"]
        phrases = [m.phrase for _, anns in crowd[c] for a in anns for m in a.mentions
                   if m.attribute in counts]
        assert len(phrases) > 200
        assert np.mean([bool(numeral.search(p)) for p in phrases]) > 0.6, c
    twin = [m.phrase for _, anns in crowd["airplane"] for a in anns for m in a.mentions
            if m.attribute == "engines" and m.level == 3]
    assert twin and all(re.search(r"two|twin", p) for p in twin)


def test_synonyms_hedges_and_distractors(crowd):
    texts = {c: " ".join(a.description.lower() for _, anns in crowd[c] for a in anns)
             for c in CLASSES}
    for c, words in [("couch", ("couch", "sofa", "loveseat", "sectional")),
                     ("car", ("car", "vehicle", "sedan", "sports car")),
                     ("airplane", ("plane", "aircraft", "jet", "airliner"))]:
        assert all(w in texts[c] for w in words), c
    all_text = [a.description.lower() for c in CLASSES for _, anns in crowd[c] for a in anns]
    hedged = np.mean([bool(re.search(r"kind of|sort of|looks like|maybe|probably|i think", t))
                      for t in all_text])
    assert 0.05 < hedged < 0.5
    coloured = np.mean([bool(re.search(r"\b(red|black|white|blue|silver|beige)\b", t))
                        for t in all_text])
    assert 0.03 < coloured < 0.25
    assert "toyota" in texts["car"]


def _edit_distance(a: str, b: str) -> int:
    prev = list(range(len(b) + 1))
    for i, ca in enumerate(a, 1):
        cur = [i]
        for j, cb in enumerate(b, 1):
            cur.append(min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (ca != cb)))
        prev = cur
    return prev[-1]


def test_typos_are_rare_single_slips():
    names = get_class("car").attribute_names
    rng = np.random.default_rng(4)
    n, typos = 2000, 0
    for i in range(n):
        scores = {a: float(rng.uniform(1, 5)) for a in names}
        clean = D.describe("car", scores, np.random.default_rng(i), typo_rate=0.0)
        text = D.describe("car", scores, np.random.default_rng(i))
        if text != clean:
            typos += 1
            diff = [(x, y) for x, y in zip(clean.split(" "), text.split(" ")) if x != y]
            assert len(diff) == 1 and 1 <= _edit_distance(*diff[0]) <= 2, (clean, text)
    assert 0.01 < typos / n < 0.08


def test_lexicon_covers_the_schema():
    for c in CLASSES:
        assert set(D._LEXICON[c]) == set(get_class(c).attribute_names)
        for attr, levels in D._LEXICON[c].items():
            assert set(levels) == {1, 2, 3, 4, 5}, (c, attr)
            assert all(any(slot != "noun" for slot, _ in levels[k]) for k in levels), (c, attr)


@pytest.mark.parametrize("cls", ["couch", "car", "airplane"])
def test_agreement_on_the_generators_own_scores(cls):
    """The demo's annotators rate generated shapes, whose score spread differs from the prior."""
    from dataset.synthetic.shapes import _clean_params, class_rng, family, scores_for
    fam = family(cls)
    scores = [scores_for(cls, _clean_params(fam.sample_params(class_rng(cls, i))))
              for i in range(120)]
    alphas = simulated_agreement(cls, scores, WorkerPool(seed=0), seed=0)
    assert all(0.25 <= a <= 0.85 for a in alphas.values()), alphas
