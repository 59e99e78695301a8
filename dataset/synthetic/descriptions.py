"""Crowd-style object descriptions from a small hand-written grammar.

The grounding model learns from what people write, so the demo text has to carry the same mix of
signal and junk as real crowd text: a few attributes per description, mostly the clear-cut ones;
nouns that double as attribute words ("loveseat", "police car", "glider"); hedges; colour and
brand words that say nothing about shape; a share of descriptions that say nothing at all; and
the odd typo. All wording here is original; rates are rough estimates from the real AMT set
(see UNINFORMATIVE_RATE, TYPO_RATE).

Each attribute phrase is keyed by the perceived level 1..5 it expresses, in the schema's
direction (1 = first label), so a Mention can be checked against the rating scale.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from dataset.core.schema import get_class

# Share of descriptions that mention none of the six attributes, per class, for attentive
# workers. The real AMT text has roughly 8% (couch), 13% (car) and 8% (airplane) such
# descriptions by keyword count; careless workers (annotators.py) add about 2-3 points, so the
# attentive rate sits a little below the measured one.
UNINFORMATIVE_RATE: dict[str, float] = {"couch": 0.06, "car": 0.10, "airplane": 0.05}

# Probability that one description carries a typo. The real text has at least ~2% with an
# obvious one-edit misspelling of a common word (a lower bound: that count misses most).
TYPO_RATE = 0.04

# How many attributes an informative description mentions (1, 2, 3). The real text mentions
# one to three in most descriptions, two being the most common.
_N_MENTIONS_P = (0.35, 0.40, 0.25)

# Slots: "adj" goes before the head noun, "with" after it ("with no arms"), "that" is a verb
# phrase ("seats three"), "noun" replaces the head noun ("loveseat").
_Phrase = tuple[str, str]

_LEXICON: dict[str, dict[str, dict[int, tuple[_Phrase, ...]]]] = {
    "couch": {
        "straight_bent": {
            1: (("adj", "straight"), ("adj", "flat-fronted"),
                ("that", "runs in one straight line")),
            2: (("adj", "mostly straight"), ("adj", "fairly straight")),
            3: (("that", "is only a little angled"),),
            4: (("adj", "slightly curved"), ("adj", "somewhat angled"), ("with", "a gentle bend")),
            5: (("noun", "sectional"), ("noun", "corner sofa"), ("adj", "L-shaped"),
                ("adj", "curved"), ("adj", "wraparound"), ("that", "bends around a corner")),
        },
        "seats": {
            1: (("adj", "single-seat"), ("that", "seats one"), ("that", "fits one person")),
            2: (("noun", "loveseat"), ("noun", "two-seater"), ("that", "seats two"),
                ("adj", "two-seat")),
            3: (("that", "seats three"), ("adj", "three-seat"), ("with", "three cushions"),
                ("that", "fits three people")),
            4: (("that", "seats four"), ("adj", "four-seat"), ("with", "four seat cushions")),
            5: (("that", "seats five or more"), ("that", "could fit a whole family"),
                ("with", "room for six people")),
        },
        "arms": {
            1: (("adj", "armless"), ("with", "no arms"), ("with", "no armrests")),
            2: (("with", "barely any arms"), ("adj", "nearly armless")),
            3: (("with", "hard-to-see armrests"),),
            4: (("with", "small arms"), ("with", "low armrests")),
            5: (("with", "arms"), ("with", "armrests on both sides"), ("with", "thick rolled arms"),
                ("with", "big arms")),
        },
        "plush_understuffed": {
            1: (("adj", "plush"), ("adj", "overstuffed"), ("adj", "puffy"), ("adj", "cushy"),
                ("with", "thick cushions")),
            2: (("adj", "fairly comfy"), ("adj", "somewhat soft"), ("with", "decent padding")),
            3: (("with", "ordinary cushions"),),
            4: (("adj", "firm-looking"), ("with", "thin cushions")),
            5: (("adj", "hard"), ("adj", "bench-like"), ("adj", "thinly padded"),
                ("with", "hardly any padding")),
        },
        "short_long": {
            1: (("adj", "short"), ("adj", "small"), ("adj", "compact"), ("adj", "tiny")),
            2: (("adj", "smallish"), ("adj", "fairly short")),
            3: (("adj", "medium-sized"), ("adj", "average-length")),
            4: (("adj", "fairly long"), ("adj", "wide")),
            5: (("adj", "long"), ("adj", "very long"), ("adj", "extra-long")),
        },
        "simple_ornate": {
            1: (("adj", "simple"), ("adj", "plain"), ("adj", "basic"), ("adj", "minimalist"),
                ("adj", "no-frills")),
            2: (("adj", "fairly simple"), ("adj", "pretty plain")),
            3: (("adj", "standard-looking"),),
            4: (("adj", "somewhat fancy"), ("with", "some decorative trim")),
            5: (("adj", "ornate"), ("adj", "fancy"), ("adj", "elaborate"),
                ("adj", "Victorian-style"), ("with", "carved legs"), ("with", "tufted buttons")),
        },
    },
    "car": {
        "long_short": {
            1: (("adj", "long"), ("adj", "stretched"), ("with", "a long wheelbase")),
            2: (("adj", "fairly long"), ("adj", "longish")),
            3: (("adj", "mid-size"), ("adj", "medium-length")),
            4: (("adj", "fairly compact"), ("adj", "smallish")),
            5: (("adj", "short"), ("adj", "tiny"), ("adj", "compact"), ("adj", "stubby"),
                ("noun", "hatchback"), ("noun", "city car")),
        },
        "curvy_boxy": {
            1: (("adj", "curvy"), ("adj", "rounded"), ("adj", "sleek"), ("adj", "bubble-shaped")),
            2: (("adj", "somewhat rounded"), ("adj", "smooth")),
            3: (("that", "is neither boxy nor curvy"),),
            4: (("adj", "slightly boxy"), ("adj", "squarish")),
            5: (("adj", "boxy"), ("adj", "square"), ("adj", "blocky"), ("with", "flat sides")),
        },
        "fast_slow": {
            1: (("noun", "sports car"), ("noun", "race car"), ("adj", "fast"), ("adj", "sporty"),
                ("that", "looks really fast")),
            2: (("adj", "fairly sporty"), ("adj", "quick-looking")),
            3: (("that", "looks average on speed"),),
            4: (("adj", "not very fast"), ("that", "probably isn't very quick")),
            5: (("adj", "slow"), ("adj", "sluggish"), ("that", "wouldn't win any races")),
        },
        "emergency": {
            1: (("noun", "police car"), ("noun", "cop car"), ("noun", "ambulance"),
                ("noun", "fire truck"), ("with", "a siren on top"), ("with", "a light bar")),
            2: (("adj", "police-style"), ("that", "could be an emergency vehicle")),
            3: (("that", "might be some kind of work vehicle"),),
            4: (("adj", "ordinary"), ("adj", "regular")),
            5: (("adj", "everyday"), ("adj", "civilian"), ("adj", "personal")),
        },
        "luxury_economy": {
            1: (("adj", "luxury"), ("adj", "luxurious"), ("adj", "high-end"),
                ("adj", "expensive-looking"), ("adj", "classy")),
            2: (("adj", "fairly upscale"), ("adj", "somewhat fancy")),
            3: (("adj", "mid-range"),),
            4: (("adj", "affordable"), ("adj", "fairly cheap")),
            5: (("adj", "economy"), ("adj", "cheap"), ("adj", "budget"), ("adj", "economical")),
        },
        "seats": {
            1: (("adj", "single-seat"), ("that", "seats one"), ("that", "only fits the driver")),
            2: (("noun", "two-seater"), ("that", "seats two"), ("adj", "two-seat")),
            3: (("that", "seats four"), ("adj", "four-seat"), ("that", "fits four people")),
            4: (("that", "seats five"), ("adj", "five-seat"), ("noun", "sedan"),
                ("that", "fits a family of five")),
            5: (("noun", "minivan"), ("noun", "van"), ("that", "seats six or more"),
                ("adj", "seven-seat"), ("with", "three rows of seats")),
        },
    },
    "airplane": {
        "rounded_angular": {
            1: (("adj", "rounded"), ("adj", "smooth"), ("adj", "round-bodied"),
                ("with", "a round nose")),
            2: (("adj", "fairly rounded"), ("adj", "mostly smooth")),
            3: (("that", "is partly round and partly angular"),),
            4: (("adj", "slightly angular"), ("adj", "somewhat pointy")),
            5: (("adj", "angular"), ("adj", "pointy"), ("adj", "sharp-edged"),
                ("with", "sharp edges"), ("with", "angular wings")),
        },
        "commercial_military": {
            1: (("noun", "airliner"), ("noun", "passenger plane"), ("adj", "commercial"),
                ("that", "carries passengers")),
            2: (("adj", "civilian"), ("that", "might be for passengers")),
            3: (("that", "could be civilian or military"),),
            4: (("adj", "military-looking"), ("that", "might be military")),
            5: (("noun", "fighter"), ("noun", "bomber"), ("noun", "warplane"),
                ("adj", "military"), ("with", "missiles under the wings")),
        },
        "propeller_jet": {
            1: (("noun", "propeller plane"), ("noun", "prop plane"), ("with", "propellers"),
                ("with", "a propeller on the nose"), ("adj", "propeller-driven")),
            2: (("adj", "turboprop"), ("that", "probably has propellers")),
            3: (("that", "has some kind of engine"),),
            4: (("adj", "jet-like"), ("that", "probably has jet engines")),
            5: (("noun", "jet"), ("adj", "jet-powered"), ("with", "jet engines")),
        },
        "historical_modern": {
            1: (("adj", "old"), ("adj", "vintage"), ("adj", "old-fashioned"),
                ("adj", "WWII-era"), ("adj", "antique")),
            2: (("adj", "older-looking"), ("adj", "oldish")),
            3: (("that", "could be from any decade"),),
            4: (("adj", "fairly modern"), ("adj", "recent-looking")),
            5: (("adj", "modern"), ("adj", "futuristic"), ("adj", "state-of-the-art"),
                ("adj", "new-looking")),
        },
        "engines": {
            1: (("noun", "glider"), ("adj", "engineless"), ("with", "no engines"),
                ("with", "no visible engines")),
            2: (("adj", "single-engine"), ("adj", "one-engine"), ("with", "one engine")),
            3: (("adj", "twin-engine"), ("adj", "two-engine"), ("with", "two engines")),
            4: (("adj", "three-engine"), ("adj", "tri-engine"), ("with", "three engines")),
            5: (("adj", "four-engine"), ("with", "four engines"), ("with", "four or more engines")),
        },
        "seats": {
            1: (("noun", "drone"), ("adj", "unmanned"), ("adj", "pilotless"),
                ("that", "has no seats")),
            2: (("adj", "single-seat"), ("adj", "one-person"), ("that", "seats just the pilot")),
            3: (("adj", "two-seat"), ("that", "seats two")),
            4: (("adj", "three-seat"), ("that", "seats three")),
            5: (("that", "carries lots of passengers"), ("that", "seats four or more"),
                ("that", "could seat a hundred people"), ("with", "dozens of seats"),
                ("adj", "hundred-seat")),
        },
    },
}

# How readily people mention each pole (low = first label, high = last label). Defaults set
# the norm ("has arms", "non-emergency", "modern" jets) are rarely said; departures from it
# ("no arms", "police car", "WWII-era") nearly always are.
_SALIENCE: dict[str, dict[str, tuple[float, float]]] = {
    "couch": {"straight_bent": (0.5, 1.2), "seats": (1.3, 1.3), "arms": (1.6, 0.7),
              "plush_understuffed": (1.0, 0.8), "short_long": (0.8, 0.9),
              "simple_ornate": (0.6, 0.9)},
    "car": {"long_short": (0.9, 0.9), "curvy_boxy": (0.7, 0.7), "fast_slow": (1.3, 0.6),
            "emergency": (3.0, 0.08), "luxury_economy": (0.6, 0.5), "seats": (1.2, 1.4)},
    "airplane": {"rounded_angular": (0.4, 0.5), "commercial_military": (1.5, 1.6),
                 "propeller_jet": (1.6, 1.0), "historical_modern": (0.9, 0.3),
                 "engines": (1.4, 1.3), "seats": (0.8, 0.8)},
}

# Head nouns that carry no attribute, with their relative frequency.
_NOUNS: dict[str, tuple[tuple[str, float], ...]] = {
    "couch": (("couch", 5.0), ("sofa", 3.5), ("settee", 0.3)),
    "car": (("car", 6.0), ("vehicle", 2.0), ("automobile", 0.5), ("auto", 0.2)),
    "airplane": (("plane", 5.0), ("airplane", 3.0), ("aircraft", 2.0), ("aeroplane", 0.2)),
}

_COLOURS = ("red", "grey", "black", "white", "blue", "dark green", "silver", "beige", "brown")
_MATERIALS = {"couch": ("leather", "fabric", "velvet", "suede"),
              "car": ("shiny", "metallic", "two-tone"),
              "airplane": ("metal", "shiny", "white-painted")}
_ASIDES = {
    "couch": ("looks like something from a furniture catalog", "kind of like an IKEA one",
              "would go in a living room", "reminds me of my friend's place"),
    "car": ("looks like a Toyota", "kind of like a Honda", "reminds me of a Ford",
            "looks like a Chevy", "maybe a Nissan"),
    "airplane": ("looks like a toy", "like something from a video game",
                 "looks like a model kit", "reminds me of a movie prop"),
}
_OPINIONS = ("nice", "I like it", "pretty cool", "cool design", "not bad")
_ADJ_HEDGES = ("kind of", "sort of", "slightly", "somewhat")
_CARELESS = ("good", "nice", "ok", "great design", "looks good", "very nice", "fine")


@dataclass(frozen=True)
class Mention:
    """One attribute a description talks about, and the scale level its phrase expresses."""

    attribute: str
    level: int
    phrase: str


def describe(class_name: str, perceived: Mapping[str, float], rng: np.random.Generator, *,
             typo_rate: float = TYPO_RATE, uninformative_rate: float | None = None) -> str:
    """A description of an object as one worker perceived it (scores on the 1..5 scale)."""
    return describe_with_mentions(class_name, perceived, rng, typo_rate=typo_rate,
                                  uninformative_rate=uninformative_rate)[0]


def describe_with_mentions(
    class_name: str, perceived: Mapping[str, float], rng: np.random.Generator, *,
    typo_rate: float = TYPO_RATE, uninformative_rate: float | None = None,
) -> tuple[str, tuple[Mention, ...]]:
    """The description plus what it mentions: ground truth for grounding the text.

    The typo stream is split off first, so the same rng state with typo_rate=0 yields the same
    text minus its typos.
    """
    cls = get_class(class_name)
    typo_rng = np.random.default_rng(rng.integers(2**63))
    u_rate = UNINFORMATIVE_RATE[class_name] if uninformative_rate is None else uninformative_rate
    scores = {a: float(np.clip(perceived[a], 1.0, 5.0)) for a in cls.attribute_names}
    if rng.random() < u_rate:
        text, mentions = _uninformative(class_name, rng), ()
    else:
        mentions = _choose_mentions(class_name, scores, rng)
        text = _realize(class_name, mentions, rng)
    if typo_rng.random() < typo_rate:
        text = add_typo(text, typo_rng)
    return text, mentions


def careless_description(class_name: str, rng: np.random.Generator) -> str:
    """What a spammer types to get past the form: short, generic, sometimes just the noun."""
    r = rng.random()
    if r < 0.45:
        return str(rng.choice(_CARELESS))
    if r < 0.75:
        return _noun(class_name, rng)
    return f"{rng.choice(_CARELESS)} {_noun(class_name, rng)}"


def add_typo(text: str, rng: np.random.Generator) -> str:
    """One keyboard slip inside a random word of four or more letters: swap, drop or double.

    The first letter is left alone, as people rarely get it wrong.
    """
    words = text.split(" ")
    idx = [i for i, w in enumerate(words) if len(w) >= 4 and w.isalpha()]
    if not idx:
        return text
    i = int(rng.choice(idx))
    w = words[i]
    k = int(rng.integers(1, len(w) - 1))
    kind = int(rng.integers(3))
    if kind == 0 and w[k] != w[k + 1]:
        w = w[:k] + w[k + 1] + w[k] + w[k + 2:]
    elif kind == 2:
        w = w[:k] + w[k] + w[k:]
    else:
        w = w[:k] + w[k + 1:]
    words[i] = w
    return " ".join(words)


def _choose_mentions(class_name: str, scores: Mapping[str, float],
                     rng: np.random.Generator) -> tuple[Mention, ...]:
    names = list(scores)
    kinds = {a.name: a.kind for a in get_class(class_name).attributes}
    sal = _SALIENCE[class_name]
    weights = np.array([
        (sal[a][0] if scores[a] < 3 else sal[a][1]) * (0.03 + (abs(scores[a] - 3) / 2) ** 3)
        for a in names
    ])
    # people with little to say say less, rather than list the neutral attributes
    clear = sum(abs(scores[a] - 3) >= 1 for a in names)
    k = min(int(rng.choice(3, p=_N_MENTIONS_P)) + 1, max(clear, 1))
    picked = rng.choice(len(names), size=k, replace=False, p=weights / weights.sum())
    mentions, noun_taken = [], False
    for j in picked:
        a = names[int(j)]
        level = int(np.clip(np.floor(scores[a] + 0.5), 1, 5))
        lexicon = _LEXICON[class_name][a]
        options = lexicon[level]
        if level in (2, 4) and kinds[a] == "bipolar" and rng.random() < 0.3:
            # hedge a pole word instead: "kind of boxy" for a level-4 curvy/boxy
            pole = [t for s, t in lexicon[1 if level == 2 else 5] if s == "adj" and t.isalpha()]
            options = tuple(("adj", f"{rng.choice(_ADJ_HEDGES)} {t}") for t in pole) or options
        if noun_taken:
            options = tuple(o for o in options if o[0] != "noun")
        slot, text = options[int(rng.integers(len(options)))]
        noun_taken |= slot == "noun"
        mentions.append(Mention(a, level, f"{slot}:{text}"))
    return tuple(mentions)


def _realize(class_name: str, mentions: tuple[Mention, ...], rng: np.random.Generator) -> str:
    parts: dict[str, list[str]] = {"adj": [], "with": [], "that": [], "noun": []}
    for m in mentions:
        slot, text = m.phrase.split(":", 1)
        parts[slot].append(text)
    hedge_level = any(m.level in (2, 3, 4) for m in mentions)
    adjs = list(parts["adj"])
    if rng.random() < 0.12:
        adjs.insert(0, str(rng.choice(_COLOURS)))
    elif rng.random() < 0.06:
        adjs.append(str(rng.choice(_MATERIALS[class_name])))
    noun = parts["noun"][0] if parts["noun"] else _noun(class_name, rng)

    style = rng.random()
    if style < 0.25 and not parts["noun"] and (adjs or parts["with"] or parts["that"]):
        text = _predicate(noun, adjs, parts["with"], parts["that"], rng)
    elif style < 0.45:
        withs = [w if w.startswith("no ") else f"with {w}" for w in parts["with"]]
        text = ", ".join([_adj_noun(adjs, noun, rng)] + withs + parts["that"])
    else:
        np_ = _adj_noun(adjs, noun, rng)
        if parts["with"]:
            np_ += " with " + _join_and(parts["with"])
        if parts["that"]:
            np_ += " that " + _join_and(parts["that"])
        opener = _choice(rng, ("", "", "This is ", "It's ", "It is ", "Looks like ",
                               "This looks like "), (3, 3, 3, 2, 1, 1, 1))
        if hedge_level and rng.random() < 0.35:
            opener = str(rng.choice(("Looks like ", "Kind of like ", "Maybe ", "Probably ",
                                     "I think it's ", "Seems like ")))
        text = opener + _article(np_) + " " + np_
    if hedge_level and rng.random() < 0.1:
        text += ", " + str(rng.choice(("I think", "maybe", "I guess")))
    text = _finish(text, rng)
    r = rng.random()
    if r < 0.07:
        text = _join_sentences(text, str(rng.choice(_ASIDES[class_name])), rng)
    elif r < 0.11:
        text = _join_sentences(text, str(rng.choice(_OPINIONS)), rng)
    return text


def _predicate(noun: str, adjs: list[str], withs: list[str], thats: list[str],
               rng: np.random.Generator) -> str:
    subject = _choice(rng, (f"This {noun}", f"The {noun}", "It"), (4, 3, 2))
    clauses = [f"is {_join_and(adjs)}"] if adjs else []
    clauses += [f"has {w}" for w in withs] + list(thats)
    return f"{subject} {_join_and(clauses)}"


def _uninformative(class_name: str, rng: np.random.Generator) -> str:
    noun = _noun(class_name, rng)
    colour = str(rng.choice(_COLOURS))
    forms = (f"a {noun}", f"it's a {noun}", noun, f"This is a {noun}.", _a(colour, noun),
             f"just a {noun}", f"nice {noun}", f"I like this {noun}",
             _join_sentences(_a(colour, noun), str(rng.choice(_ASIDES[class_name])), rng),
             f"a {noun}, {rng.choice(_ASIDES[class_name])}")
    return _finish(str(rng.choice(forms)), rng)


def _noun(class_name: str, rng: np.random.Generator) -> str:
    words, weights = zip(*_NOUNS[class_name])
    return _choice(rng, words, weights)


def _choice(rng: np.random.Generator, options, weights) -> str:
    w = np.asarray(weights, dtype=float)
    return str(options[int(rng.choice(len(options), p=w / w.sum()))])


def _adj_noun(adjs: list[str], noun: str, rng: np.random.Generator) -> str:
    sep = ", " if len(adjs) > 1 and rng.random() < 0.5 else " "
    return sep.join(adjs) + " " + noun if adjs else noun


def _join_and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _article(phrase: str) -> str:
    w = phrase.lower()
    vowel = w[:1] in "aeiou" and not w.startswith(("one", "uni", "u-", "use", "eu"))
    return "an" if vowel else "a"


def _a(adj: str, noun: str) -> str:
    return f"{_article(adj)} {adj} {noun}"


def _finish(text: str, rng: np.random.Generator) -> str:
    """Capitalize and punctuate as unevenly as crowd workers (~25% lower-case, ~45% no period)."""
    text = text.strip()
    if rng.random() < 0.75:
        text = text[0].upper() + text[1:]
    elif not text[1:2].isupper():  # keep "WWII"
        text = text[0].lower() + text[1:]
    if text.endswith("."):
        text = text[:-1]
    return text + "." if rng.random() < 0.55 else text


def _join_sentences(first: str, second: str, rng: np.random.Generator) -> str:
    """Tack an aside on as its own sentence or after a comma."""
    if rng.random() < 0.5:
        return _finish(f"{first.rstrip('.')}. {second[0].upper()}{second[1:]}", rng)
    return f"{first.rstrip('.')}, {second}" + ("." if first.endswith(".") else "")
