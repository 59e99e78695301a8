"""Cars: a convex lower body and a convex greenhouse (cabin), wheels in cut arches, details.

Both body and cabin are hulls of superellipse cross-sections, so one exponent moves the car from
round (curvy) to slab-sided (boxy) while staying a clean solid. Length runs along X with the
nose at +X. Emergency vehicles get a light bar (or a single beacon) on the highest roof and,
for ambulances, a tall box module behind the cab; the light is the one roof protrusion, so it
stays detectable at depth-image resolution.

Parameter -> score mapping (1 = first label, 5 = last):

* long_short: length 5.9 m -> 1 (Long) ... 2.7 m -> 5 (Short), linear; the length is raised
  where the cabin would not fit, and the score follows the length actually built.
* curvy_boxy: 1 + 4 * boxy (section exponent 2.6 -> 10, plan taper, straight vs. arched
  profile, upright glass).
* fast_slow: 1 + 4 * slow (roof 1.08 -> 1.95 m, ground clearance 0.10 -> 0.24 m, glass rake;
  fast cars may carry a rear wing).
* emergency: with a light, 3.4 - 1.2 * light_size - 1.2 * ambulance (>= 1); without one,
  5 - 1.4 * ambulance. So score < 3.5 <=> a light is on the roof.
* luxury_economy: 1 + 4 * economy (luxury: long hood, bigger wheels, wider, tall grille).
* seats: category 1..5 for seat counts 1, 2, 4, 5, 6+ (1 narrow row, 1 row, 2 short rows,
  2 rows, 3 rows), plus -0.45..+0.45 for a shorter..longer cabin within the category.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from dataset.synthetic import proportions
from dataset.synthetic.shapes import (
    Manifold, box, cylinder, difference, ellipsoid, hull, lerp, rounded_box, sample_unit,
    score_to_unit, section_ring, union, unit_from_target, unit_to_score,
)

SEATS_BY_CATEGORY = {1: (1,), 2: (2,), 3: (4,), 4: (5,), 5: (6, 7, 8)}
ROWS_BY_CATEGORY = {1: 1, 2: 1, 3: 2, 4: 2, 5: 3}
CABIN_BY_CATEGORY = {1: 1.45, 2: 1.6, 3: 2.2, 4: 2.5, 5: 3.3}   # greenhouse base length, m
LENGTH_LONG, LENGTH_SHORT = 5.9, 2.7
#: Realistic proxies (``realism`` = a proportions table): a real car's metric length range. Only
#: the detail sizes (wheels, bumpers, mirrors) see metres; proportions come from the table.
REAL_LENGTH_LONG, REAL_LENGTH_SHORT = 5.0, 3.8


# --------------------------------------------------------------------------------------------
# Sampling and the score mapping


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    p = _nuisance(rng)
    k = int(rng.choice([1, 2, 3, 4, 5], p=[0.06, 0.26, 0.3, 0.26, 0.12]))
    roll = rng.random()
    emergency = (lerp(1.0, 3.4, sample_unit(rng)) if roll < 0.16 else
                 (float(rng.uniform(3.6, 4.9)) if roll < 0.26 else 5.0))
    p.update(_emergency_params(emergency, rng))
    amb = p["ambulance"]
    slow = sample_unit(rng)
    if amb > 0.3:
        slow = max(slow, float(rng.uniform(0.5, 1.0)))
    p.update(seat_category=k, n_seats=int(rng.choice(SEATS_BY_CATEGORY[k])),
             cabin_offset=float(rng.uniform(-0.45, 0.45)),
             length=lerp(LENGTH_SHORT, LENGTH_LONG, sample_unit(rng)),
             boxy=sample_unit(rng), slow=slow, economy=sample_unit(rng))
    return p


def _emergency_params(e: float, rng: np.random.Generator) -> dict[str, Any]:
    """Invert the emergency mapping; the seed splits a light's share between its size and
    the ambulance body."""
    if e < 3.5:
        deficit = float(np.clip(3.4 - e, 0.0, 2.4)) / 1.2
        amb = float(np.clip(deficit * rng.uniform(0.2, 0.6), max(0.0, deficit - 1.0), 1.0))
        return {"light": True, "light_size": min(1.0, deficit - amb), "ambulance": amb}
    return {"light": False, "light_size": 0.0,
            "ambulance": float(np.clip((5.0 - e) / 1.4, 0.0, 1.0))}


def _emergency_params_real(e: float, p: Mapping[str, Any]) -> dict[str, Any]:
    """Realistic proxies keep ordinary cars ordinary: a mean rating of 4 ("non-emergency" with
    two raters unsure) made a box ambulance (5 - 1.4 * ambulance), which is how a rally hatchback
    got a van as its proxy. Without a light, only 3.5..3.75 grows the ambulance body
    (3.75 - 0.25 * ambulance); 3.75..5 is the unseen ``calm`` (3.75 + 1.25 * calm). Lit cars
    are unchanged."""
    if p["light"]:
        return {}
    return {"ambulance": float(np.clip((3.75 - e) / 0.25, 0.0, 1.0)),
            "calm": float(np.clip((e - 3.75) / 1.25, 0.0, 1.0))}


def params_from_scores(targets: Mapping[str, float], rng: np.random.Generator,
                       realism: str | None = None) -> dict[str, Any]:
    """Params that follow ``targets``. ``realism`` names a ``proportions`` table: the car is
    then built around real cars' measured proportions (see ``_dims_real``) instead of the
    procedural ranges; the draws from ``rng`` are the same either way."""
    if realism is not None:
        proportions.table(realism)  # fail early on an unknown name
    p = _nuisance(rng)
    if "seats" in targets:
        k = int(np.clip(math.floor(targets["seats"] + 0.5), 1, 5))
        offset = float(np.clip(targets["seats"] - k, -0.45, 0.45))
    else:
        k, offset = int(rng.choice([2, 3, 4])), float(rng.uniform(-0.45, 0.45))
    p.update(seat_category=k, n_seats=int(rng.choice(SEATS_BY_CATEGORY[k])), cabin_offset=offset)
    ls = targets.get("long_short")
    p["length"] = (lerp(LENGTH_LONG, LENGTH_SHORT, score_to_unit(ls)) if ls is not None
                   else lerp(LENGTH_SHORT, LENGTH_LONG, sample_unit(rng)))
    p["boxy"] = unit_from_target(targets, "curvy_boxy", rng)
    p["slow"] = unit_from_target(targets, "fast_slow", rng)
    p["economy"] = unit_from_target(targets, "luxury_economy", rng)
    e = targets.get("emergency", 5.0 if rng.random() < 0.8 else float(rng.uniform(1, 5)))
    p.update(_emergency_params(e, rng))
    if realism is not None:
        p.update(_emergency_params_real(e, p))
        short = (LENGTH_LONG - p["length"]) / (LENGTH_LONG - LENGTH_SHORT)
        p["length"] = lerp(REAL_LENGTH_LONG, REAL_LENGTH_SHORT, short)
        p["realism"] = realism
    return p


def _nuisance(rng: np.random.Generator) -> dict[str, Any]:
    return {
        "width_jitter": float(rng.uniform(-0.06, 0.06)),
        "hood_jitter": float(rng.uniform(-0.06, 0.06)),
        "rear_style": float(rng.random()),
        "tumblehome": float(rng.uniform(0.6, 1.2)),
        "wheel_width": float(rng.uniform(0.19, 0.27)),
        "rim_depth": float(rng.uniform(0.0, 0.04)),
        "spoiler_roll": float(rng.random()),
        "mirror_roll": float(rng.random()),
        "bumper_depth": float(rng.uniform(0.02, 0.07)),
        "beacons": int(rng.integers(2, 5)),
        "nose_drop": float(rng.uniform(0.0, 1.0)),
    }


def scores(params: Mapping[str, Any]) -> dict[str, float]:
    d = _dims(params)
    amb, size = float(params["ambulance"]), float(params["light_size"])
    if params["light"]:
        emergency = max(1.0, 3.4 - 1.2 * size - 1.2 * amb)
    elif "realism" in params:
        emergency = 3.75 - 0.25 * amb + 1.25 * float(params["calm"])
    else:
        emergency = 5.0 - 1.4 * amb
    long, short = ((REAL_LENGTH_LONG, REAL_LENGTH_SHORT) if "realism" in params
                   else (LENGTH_LONG, LENGTH_SHORT))
    return {
        "long_short": unit_to_score((long - d["L"]) / (long - short)),
        "curvy_boxy": unit_to_score(params["boxy"]),
        "fast_slow": unit_to_score(params["slow"]),
        "emergency": emergency,
        "luxury_economy": unit_to_score(params["economy"]),
        "seats": int(params["seat_category"]) + float(np.clip(params["cabin_offset"], -0.45, 0.45)),
    }


# --------------------------------------------------------------------------------------------
# Dimensions


def _dims(p: Mapping[str, Any]) -> dict[str, float]:
    """Every derived length of the car, shared by scores() and build()."""
    if "realism" in p:
        return _dims_real(p)
    c, f, u = float(p["boxy"]), float(p["slow"]), float(p["economy"])
    k = int(p["seat_category"])
    rows = ROWS_BY_CATEGORY[k]
    cabin = CABIN_BY_CATEGORY[k] + 0.3 * float(p["cabin_offset"]) + 0.25 * f
    H = lerp(1.08, 1.95, f)
    g = lerp(0.1, 0.24, f)
    R = lerp(0.36, 0.29, u) * lerp(0.92, 1.1, f)
    W = lerp(1.95, 1.62, u) + float(p["width_jitter"]) - (0.3 if k == 1 else 0.0)
    belt = g + lerp(0.55, 0.78, f) * (H - g) * lerp(0.75, 0.62, f)
    belt = max(belt, 2.0 * R + 0.08)  # wheel arches stay below the shoulder
    van = rows == 3 or float(p["ambulance"]) > 0.1 or float(p["rear_style"]) < 0.25 * c
    hood = lerp(1.45, 0.7, u) * lerp(1.0, 0.55, f if rows == 3 else 0.0) + float(p["hood_jitter"])
    hood = max(hood, 0.45)
    tail_min = 0.15 if van else 0.45
    L = max(float(p["length"]), hood + cabin + tail_min)
    ws_run = lerp(1.05, 0.35, max(f, 0.6 * c)) * min(1.0, (H - belt) / 0.45)
    rear_run = (0.08 if van else lerp(1.0, 0.3, c) * lerp(1.0, 0.6, f))
    roof = cabin - ws_run - rear_run
    if roof < 0.45:
        scale = (cabin - 0.45) / (ws_run + rear_run)
        ws_run, rear_run, roof = ws_run * scale, rear_run * scale, 0.45
    x_cowl = L / 2.0 - hood
    x_rear_base = x_cowl - cabin
    if van:  # roof runs to the tail
        extra = x_rear_base - (-L / 2.0 + 0.1)
        roof += max(0.0, extra)
        x_rear_base = -L / 2.0 + 0.1 if extra > 0 else x_rear_base
    gh_half = W / 2.0 - (0.05 if k != 1 else 0.2)
    return {
        "L": L, "W": W, "H": H, "g": g, "R": R, "belt": belt, "hood": hood, "cabin": cabin,
        "ws_run": ws_run, "rear_run": rear_run, "roof": roof, "x_cowl": x_cowl,
        "x_rear_base": x_rear_base, "van": float(van), "gh_half": gh_half,
        "gh_top_half": gh_half - lerp(0.22, 0.05, c) * float(p["tumblehome"]),
        "x_front_axle": L / 2.0 - lerp(0.8, 0.95, u) * min(1.0, hood / 0.9) * 0.95,
        "x_rear_axle": -L / 2.0 + lerp(0.95, 0.7, c) * (0.8 if L < 3.6 else 1.0),
    }


def _real_features(p: Mapping[str, Any]) -> dict[str, float]:
    """The ``proportions`` features this car is built to (fractions of its length), from its
    table and its rating leans (the z-scores of ``proportions.lean_inputs``, here from the
    params, which carry the same scores)."""
    zs = 2.0 * (REAL_LENGTH_LONG - float(p["length"])) / (REAL_LENGTH_LONG - REAL_LENGTH_SHORT) - 1
    zf, zu, zc = (2.0 * float(p[k]) - 1.0 for k in ("slow", "economy", "boxy"))
    zk = float(np.clip((int(p["seat_category"]) + float(p["cabin_offset"]) - 3.0) / 2.0, -1, 1))
    return proportions.features(str(p["realism"]), (zs, zc, zf, zu, zk))


#: What this builder adds to a requested feature, as ``proportions.car_profile`` measures the
#: voxelized result (mean over mid-range proxies, generated shapes only; no real data): the
#: arched glass reaches the roof line early, so roofs measured long. Subtracted before building;
#: tests/test_proxy_realism.py checks the remaining bias.
_BUILD_BIAS = {"h": 0.006, "belt": -0.008, "deck": -0.032, "roof_f": -0.05, "roof_r": 0.053, "tumble": 0.044}


def _dims_real(p: Mapping[str, Any]) -> dict[str, float]:
    """``_dims`` for a realistic proxy: the same keys, placed from ``_real_features``.

    Heights are above the ground (the wheels' contact), as ``car_profile`` measures them; the
    glass runs are set by the rise and the boxiness, the hood by where the roof starts, the
    greenhouse's top by the measured tumblehome, and a high tail deck makes a hatchback (the
    glass runs to the tail). Vans (three rows, ambulances) keep their roof to the tail.
    """
    fe = {k: v - _BUILD_BIAS.get(k, 0.0) for k, v in _real_features(p).items()}
    c, f, u = float(p["boxy"]), float(p["slow"]), float(p["economy"])
    k = int(p["seat_category"])
    L = float(p["length"])
    W = fe["w"] * L + 0.5 * float(p["width_jitter"]) - (0.3 if k == 1 else 0.0)
    g = max(fe["g"] * L, 0.06)
    R = lerp(0.36, 0.29, u) * lerp(0.95, 1.05, f)
    belt = max(fe["belt"] * L, 2.0 * R + 0.08)
    H = max(fe["h"] * L, belt + 0.3)
    van = ROWS_BY_CATEGORY[k] == 3 or float(p["ambulance"]) > 0.1
    ws_run = (H - belt) * lerp(1.6, 0.9, c)
    hood = max(fe["roof_f"] * L - ws_run + float(p["hood_jitter"]), 0.45)
    x_cowl = L / 2.0 - hood
    x_roof_end = min(L / 2.0 - fe["roof_r"] * L, x_cowl - ws_run - 0.45)
    deck = fe["deck"] * L
    hatch = van or deck - belt > 0.4 * (H - belt)
    if hatch:
        x_rear_base = -L / 2.0 + 0.1
        rear_run = 0.08 if van else max(x_roof_end - x_rear_base, 0.08)
    else:
        x_rear_base = max(x_roof_end - (H - belt) * lerp(1.4, 0.8, c), -L / 2.0 + 0.1)
        rear_run = max(x_roof_end - x_rear_base, 0.08)
    roof = (x_cowl - ws_run) - (x_rear_base + rear_run)
    gh_half = W / 2.0 - (0.05 if k != 1 else 0.2)
    return {
        "L": L, "W": W, "H": H, "g": g, "R": R, "belt": belt, "hood": hood,
        "cabin": x_cowl - x_rear_base, "ws_run": ws_run, "rear_run": rear_run, "roof": roof,
        "x_cowl": x_cowl, "x_rear_base": x_rear_base, "van": float(van), "gh_half": gh_half,
        "gh_top_half": min(gh_half, fe["tumble"] * W / 2.0),
        "tail_top": min(deck, belt - 0.02) if not hatch else belt - lerp(0.12, 0.02, c),
        "x_front_axle": L / 2.0 - 0.19 * L, "x_rear_axle": -L / 2.0 + 0.22 * L,
    }


# --------------------------------------------------------------------------------------------
# Building


def build(p: Mapping[str, Any]) -> Manifold:
    d = _dims(p)
    c, f, u = float(p["boxy"]), float(p["slow"]), float(p["economy"])
    expo = lerp(2.6, 10.0, c)
    body = _lower_body(p, d, expo)
    cabin = _greenhouse(p, d, expo)
    parts = [body, cabin]
    wheels, arches, axles = _wheels(p, d)
    parts = [difference(union(parts), arches)] + axles + wheels
    parts += _bumpers(p, d)
    if u < 0.4:
        parts.append(_grille(p, d))
    if p["mirror_roll"] < 0.8:
        parts += _mirrors(d)
    if f < 0.3 and p["spoiler_roll"] < 0.6 and not d["van"]:
        parts += _spoiler(d)
    top = d["H"]
    amb = float(p["ambulance"])
    module_rise = 0.45 * amb - 0.05
    if module_rise > 0.0:
        parts.append(_ambulance_box(d, module_rise, c))
        top = d["H"] + module_rise
    if p["light"]:  # on the highest roof, clear of its edges
        x_bar = (_module_front(d) - 0.3 if module_rise > 0
                 else d["x_cowl"] - d["ws_run"] - min(0.35, d["roof"] / 2.0))
        parts += _light(p, x_bar, top)
    return union(parts)


def _lower_body(p: Mapping[str, Any], d: Mapping[str, float], expo: float) -> Manifold:
    """Hull of sections from bumper to tail. Top: nose -> cowl (hood), flat belt, deck -> tail."""
    c = float(p["boxy"])
    L, W, g, belt = d["L"], d["W"], d["g"], d["belt"]
    nose_top = belt - lerp(0.22, 0.06, c) - 0.1 * float(p["nose_drop"]) * (1 - c)
    tail_top = d.get("tail_top", belt - lerp(0.12, 0.02, c))
    n = 14
    xs = np.linspace(-L / 2.0, L / 2.0, n)
    rings = []
    for x in xs:
        t = x / (L / 2.0)  # -1 tail .. +1 nose
        if x > d["x_cowl"]:
            s = (x - d["x_cowl"]) / (L / 2.0 - d["x_cowl"])
            top = belt + (nose_top - belt) * s ** lerp(1.8, 1.0, c)
        elif x < d["x_rear_base"] - 0.05:
            s = (d["x_rear_base"] - 0.05 - x) / max(d["x_rear_base"] - 0.05 + L / 2.0, 1e-3)
            top = belt + (tail_top - belt) * s ** lerp(2.0, 1.0, c)
        else:
            top = belt
        # Ends curve up underneath (approach angle) and narrow in plan, more so when curvy.
        end = abs(t) ** lerp(3.0, 8.0, c)
        bottom = g + lerp(0.12, 0.05, c) * end
        half = W / 2.0 * (1.0 - lerp(0.16, 0.03, c) * end)
        rings.append(section_ring(float(x), half, half * lerp(0.93, 0.99, c), bottom, top,
                                  expo, n=20))
    return hull(np.concatenate(rings))


def _roof_top(d: Mapping[str, float], x: float, c: float) -> float:
    """Greenhouse top profile: rises over the windshield, flat roof, falls over the rear glass.
    Curvy cars get arched glass that blends into the roof (1 - (1 - s)^q), boxy ones straight
    glass (q = 1); either way the profile is concave-down, as the convex hull needs."""
    belt, H = d["belt"], d["H"]
    x_ws_top = d["x_cowl"] - d["ws_run"]
    x_roof_end = x_ws_top - d["roof"]
    q = lerp(2.2, 1.0, c)
    if x >= x_ws_top:
        s = (d["x_cowl"] - x) / max(d["ws_run"], 1e-3)
    elif x >= x_roof_end:
        s = 1.0
    else:
        s = (x - d["x_rear_base"]) / max(d["rear_run"], 1e-3)
    s = float(np.clip(s, 0.0, 1.0))
    return belt + (H - belt) * (1.0 - (1.0 - s) ** q)


def _greenhouse(p: Mapping[str, Any], d: Mapping[str, float], expo: float) -> Manifold:
    c = float(p["boxy"])
    x_front, x_back = d["x_cowl"], d["x_rear_base"]
    xs = np.linspace(x_back, x_front, 16)
    rings = []
    for x in xs:
        top = max(_roof_top(d, float(x), c), d["belt"] + 0.02)
        rings.append(section_ring(float(x), d["gh_half"], d["gh_top_half"], d["belt"] - 0.06,
                                  top, expo, n=20))
    return hull(np.concatenate(rings))


def _wheels(p: Mapping[str, Any], d: Mapping[str, float]
            ) -> tuple[list[Manifold], list[Manifold], list[Manifold]]:
    R, W, tw = d["R"], d["W"], float(p["wheel_width"])
    wheels, arches, axles = [], [], []
    for x in (d["x_front_axle"], d["x_rear_axle"]):
        for s in (-1.0, 1.0):
            y_out = s * (W / 2.0 - 0.015)
            y_in = s * (W / 2.0 - 0.015 - tw)
            tire = cylinder((x, y_in, R), (x, y_out, R), R, segments=20)
            rim = float(p["rim_depth"])
            if rim > 0.01:
                tire = difference(tire, [cylinder((x, y_out - s * rim, R),
                                                  (x, y_out + s * 0.01, R), R * 0.68,
                                                  segments=16)])
            wheels.append(tire)
            arches.append(cylinder((x, y_in - s * 0.04, R), (x, s * (W / 2.0 + 0.2), R),
                                   R + 0.045, segments=20))
            axles.append(cylinder((x, y_in + s * 0.02, R), (x, y_in - s * 0.25, R), R * 0.35,
                                  segments=10))
    return wheels, arches, axles


def _bumpers(p: Mapping[str, Any], d: Mapping[str, float]) -> list[Manifold]:
    L, W, g = d["L"], d["W"], d["g"]
    t = float(p["bumper_depth"])
    z0, z1 = g + 0.06, g + 0.24
    r = lerp(0.05, 0.015, float(p["boxy"]))
    out = []
    for sx in (1.0, -1.0):
        out.append(rounded_box((0.16 + t, W * 0.88, z1 - z0), r,
                               (sx * (L / 2.0 - 0.08 + t / 2.0), 0.0, (z0 + z1) / 2.0), 8))
    return out


def _grille(p: Mapping[str, Any], d: Mapping[str, float]) -> Manifold:
    """Upright grille on the nose: a luxury cue, taller for more luxurious cars."""
    u = float(p["economy"])
    L, g, belt = d["L"], d["g"], d["belt"]
    h = lerp(0.38, 0.2, u / 0.4)
    z0 = g + 0.2
    return rounded_box((0.2, lerp(0.7, 0.45, u / 0.4), h), 0.02,
                       (L / 2.0 - 0.06, 0.0, min(z0 + h / 2.0, belt - h / 2.0 - 0.02)), 8)


def _mirrors(d: Mapping[str, float]) -> list[Manifold]:
    """Door mirrors on stalks that start inside the greenhouse, so they are always attached."""
    x = d["x_cowl"] - 0.35 * d["ws_run"]
    z = d["belt"] + 0.06
    out = []
    for s in (-1.0, 1.0):
        stalk = box((0.05, 0.05, 0.04), (x, s * d["gh_half"] * 0.55, z))
        head = rounded_box((0.1, 0.18, 0.12), 0.03, (x, s * (d["W"] / 2.0 + 0.06), z + 0.02), 8)
        out.append(Manifold.batch_hull([stalk, head.scale((1.0, 0.15, 1.0)).translate(
            (0.0, s * (d["W"] / 2.0 + 0.06) * 0.85, 0.0))]) + head)
    return out


def _spoiler(d: Mapping[str, float]) -> list[Manifold]:
    L, W, belt, H = d["L"], d["W"], d["belt"], d["H"]
    z = min(belt + 0.16, H - 0.15)
    x = -L / 2.0 + 0.22
    wing = rounded_box((0.28, W * 0.9, 0.04), 0.015, (x, 0.0, z), 8)
    struts = [box((0.12, 0.04, z - belt + 0.2), (x, s * W * 0.3, (z + belt - 0.2) / 2.0))
              for s in (-1.0, 1.0)]
    return [wing, *struts]


def _module_front(d: Mapping[str, float]) -> float:
    """Front face of the ambulance box: just behind the first seat row."""
    return d["x_cowl"] - d["ws_run"] - 0.25


def _ambulance_box(d: Mapping[str, float], rise: float, c: float) -> Manifold:
    x0, x1 = -d["L"] / 2.0 + 0.04, _module_front(d)
    z0, z1 = d["belt"] - 0.1, d["H"] + rise
    return rounded_box((x1 - x0, d["W"] - 0.04, z1 - z0), lerp(0.12, 0.03, c),
                       ((x0 + x1) / 2.0, 0.0, (z0 + z1) / 2.0), 12)


def _light(p: Mapping[str, Any], x: float, roof_z: float) -> list[Manifold]:
    """A light bar (wide, several beacons) or, for small light_size, a single beacon."""
    size = float(p["light_size"])
    base_h = 0.07
    z0 = roof_z - 0.04
    if size < 0.25:
        r = 0.11
        return [cylinder((x, 0.0, z0), (x, 0.0, roof_z + base_h), r, segments=14),
                ellipsoid((x, 0.0, roof_z + base_h), (r, r, 0.07), 12)]
    width = lerp(0.6, 1.35, (size - 0.25) / 0.75)
    bar = rounded_box((0.26, width, base_h + 0.04), 0.03, (x, 0.0, z0 + (base_h + 0.04) / 2.0),
                      8)
    n = int(p["beacons"])
    domes = [ellipsoid((x, float(y), roof_z + base_h - 0.005), (0.09, 0.09, 0.06), 10)
             for y in np.linspace(-width / 2.0 + 0.12, width / 2.0 - 0.12, n)]
    return [bar, *domes]
