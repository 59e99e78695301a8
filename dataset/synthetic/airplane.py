"""Airplanes: lofted fuselage, hulled wing and tail panels, podded engines and propellers.

Geometry is laid out in units of the wing span S (nose at +X, left wing toward +Y) and scaled
to metres at the end. Every engine is a distinct pod: a jet nacelle under the wing, on the rear
fuselage, above the tail or (military singles) under the belly, each on a thin pylon; or a
propeller nacelle through the wing; or, for a nose engine, a spinner and propeller on the
fuselage nose. Wings, fins, pylons, struts and wheels are kept thinner than 0.03 S while pods
are at least 0.052 S across, so engines stay separate blobs at voxel resolution, and every
propeller is a thin disc (or blades) in front of its hub, which is what the probes rely on.

Parameter -> score mapping (1 = first label, 5 = last):

* rounded_angular: 1 + 4 * angular (round 24-gon fuselage, blunt nose, NACA-like airfoils,
  elliptical tips -> 6-gon faceted fuselage, sharp cone nose, diamond airfoils, raked tips).
* commercial_military: 1 + 4 * military (low wing, single fin -> swept/delta wing, mid or high
  wing, twin fins, slimmer longer fuselage).
* propeller_jet: propeller: 1 + 1.4 * kind_t (piston -> turboprop); no engine (glider): 3;
  jet: 3.6 + 1.4 * kind_t (stubby turbofan -> long turbojet pod).
* historical_modern: 1 + 4 * modern (biplane, struts, fixed tail-dragger gear, straight
  wings -> swept wings, T-tails, winglets, no gear shown).
* engines: 1 + min(n_engines, 4) + engine_offset (|offset| < 0.5; it scales nacelle size,
  larger reading as more); n_engines = 6 is a "4+" six-pod airplane.
* seats: 1 + min(seat_count, 4) + seat_offset (canopy / cabin length); 0 = drone (no
  canopy), 1-3 = bubble canopy of growing length, 4+ = wide cabin fuselage.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from dataset.synthetic.shapes import (
    Manifold, box, cylinder, difference, ellipsoid, hull, lerp, loft, sample_unit, union,
    unit_from_target, unit_to_score,
)

ENGINE_COUNTS = (0, 1, 2, 3, 4, 6)
MIN_POD_DIAMETER = 0.052   # of span
MAX_THIN = 0.026           # wing / fin / pylon / wheel thickness cap, of span


# --------------------------------------------------------------------------------------------
# Sampling and the score mapping


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    p = _nuisance(rng)
    r = rng.random()
    kind = "none" if r < 0.07 else ("prop" if r < 0.37 else "jet")
    if kind == "none":
        n = 0
    elif kind == "prop":
        n = int(rng.choice([1, 2, 3, 4, 6], p=[0.45, 0.3, 0.08, 0.14, 0.03]))
    else:
        n = int(rng.choice([1, 2, 3, 4, 6], p=[0.14, 0.55, 0.1, 0.18, 0.03]))
    military = sample_unit(rng)
    modern = sample_unit(rng)
    if kind == "jet":
        modern = max(modern, float(rng.uniform(0.35, 1.0)))
    if kind == "none":
        seats = int(rng.choice([0, 1, 2], p=[0.2, 0.5, 0.3]))
    elif military > 0.6 and n <= 2:
        seats = int(rng.choice([0, 1, 2, 4], p=[0.1, 0.5, 0.25, 0.15]))
    else:
        seats = int(rng.choice([1, 2, 3, 4], p=[0.1, 0.15, 0.1, 0.65]))
    p.update(angular=sample_unit(rng), military=military, modern=modern,
             engine_kind=kind, kind_t=float(rng.random()), n_engines=n,
             engine_offset=_offset(rng, min(n, 4)), seat_count=seats,
             seat_offset=_offset(rng, seats))
    return p


def _offset(rng: np.random.Generator, count: int) -> float:
    lo = 0.0 if count == 0 else -0.45
    hi = 0.0 if count >= 4 else 0.45
    return float(rng.uniform(lo, hi)) if rng.random() < 0.6 else 0.0


def params_from_scores(targets: Mapping[str, float], rng: np.random.Generator) -> dict[str, Any]:
    p = _nuisance(rng)
    pj = targets.get("propeller_jet")
    if "engines" in targets:
        e = targets["engines"]
        count = int(np.clip(math.floor(e + 0.5), 1, 5)) - 1
        n = 6 if count == 4 and rng.random() < 0.15 else count
        off = float(np.clip(e - (count + 1), -0.45 if count else 0.0, 0.45 if count < 4 else 0.0))
    else:
        n = int(rng.choice([0, 1, 2, 4], p=[0.05, 0.3, 0.45, 0.2])) if pj is None or \
            abs(pj - 3.0) > 0.4 else 0
        off = 0.0
    if n == 0:
        kind, kind_t = "none", 0.5
    else:
        if pj is None:
            pj = float(rng.choice([1.0, 5.0]))
        if pj < 3.0:
            kind, kind_t = "prop", float(np.clip((pj - 1.0) / 1.4, 0.0, 1.0))
        else:
            kind, kind_t = "jet", float(np.clip((pj - 3.6) / 1.4, 0.0, 1.0))
    if "seats" in targets:
        s = targets["seats"]
        seats = int(np.clip(math.floor(s + 0.5), 1, 5)) - 1
        s_off = float(np.clip(s - (seats + 1), -0.45 if seats else 0.0,
                              0.45 if seats < 4 else 0.0))
    else:
        seats, s_off = int(rng.choice([1, 2, 4], p=[0.3, 0.2, 0.5])), 0.0
    p.update(angular=unit_from_target(targets, "rounded_angular", rng),
             military=unit_from_target(targets, "commercial_military", rng),
             modern=unit_from_target(targets, "historical_modern", rng),
             engine_kind=kind, kind_t=kind_t, n_engines=n, engine_offset=off,
             seat_count=seats, seat_offset=s_off)
    return p


def _nuisance(rng: np.random.Generator) -> dict[str, Any]:
    return {
        "span_m": float(rng.uniform(0.8, 1.25)),
        "length_jitter": float(rng.uniform(-0.06, 0.06)),
        "radius_jitter": float(rng.uniform(-0.08, 0.08)),
        "wing_pos_roll": float(rng.random()),
        "taper_jitter": float(rng.uniform(-0.1, 0.1)),
        "dihedral_deg": float(rng.uniform(0.0, 6.0)),
        "tail_roll": float(rng.random()),
        "delta_roll": float(rng.random()),
        "pod_roll": float(rng.random()),
        "gear_roll": float(rng.random()),
        "biplane_roll": float(rng.random()),
        "prop_disc": bool(rng.random() < 0.4),
        "blades": int(rng.integers(2, 5)),
        "wing_x": float(rng.uniform(-0.04, 0.04)),
    }


def scores(params: Mapping[str, Any]) -> dict[str, float]:
    kind, t = params["engine_kind"], float(params["kind_t"])
    pj = {"prop": 1.0 + 1.4 * t, "none": 3.0, "jet": 3.6 + 1.4 * t}[kind]
    n, seats = int(params["n_engines"]), int(params["seat_count"])
    return {
        "rounded_angular": unit_to_score(params["angular"]),
        "commercial_military": unit_to_score(params["military"]),
        "propeller_jet": pj,
        "historical_modern": unit_to_score(params["modern"]),
        "engines": 1.0 + min(n, 4) + float(params["engine_offset"]),
        "seats": 1.0 + min(seats, 4) + float(params["seat_offset"]),
    }


# --------------------------------------------------------------------------------------------
# Layout (all lengths in units of span)


def _layout(p: Mapping[str, Any]) -> dict[str, Any]:
    a, m, h = float(p["angular"]), float(p["military"]), float(p["modern"])
    kind, n, seats = p["engine_kind"], int(p["n_engines"]), int(p["seat_count"])
    jet = kind == "jet"
    fast = h if jet else 0.0
    big = seats >= 4
    glider = kind == "none"
    biplane = (h < 0.25 and kind == "prop" and n <= 1 and not big
               and float(p["biplane_roll"]) < 0.75)
    L = (0.45 if glider else lerp(0.72, 0.98, float(big)) + 0.45 * m * fast)
    L += float(p["length_jitter"])
    r = 0.022 if glider else (0.055 if big else 0.042) + 0.01 * m * fast
    r *= 1.0 + float(p["radius_jitter"])
    if not glider:
        r = max(r, 0.036)
    delta = m > 0.6 and fast > 0.5 and float(p["delta_roll"]) < 0.5
    sweep = 0.0 if biplane else lerp(0.0, 30.0, fast) + 22.0 * m * fast + (8.0 if delta else 0.0)
    root_c = 0.055 if glider else (lerp(0.13, 0.17, float(big)) if not delta else 0.5)
    root_c = min(root_c, 0.62 * L)
    taper = float(np.clip((0.45 if glider else lerp(0.75, 0.3, fast)) + float(p["taper_jitter"]),
                          0.12, 1.0))
    if delta:
        taper = 0.12
    tc = lerp(0.13, 0.05, max(fast, 0.5 * m))
    if delta:
        tc = 0.035
    wp = float(p["wing_pos_roll"])
    if biplane:
        wing_z = -0.8
    elif m > 0.55 and big:
        wing_z = 0.75 if wp < 0.7 else -0.55
    elif m > 0.6 and fast > 0.4:
        wing_z = 0.0
    else:
        wing_z = -0.55 if (wp < 0.6 or big) else 0.75
    nose_len = lerp(0.12, 0.26, a) * L if not big else lerp(0.09, 0.16, a) * L
    return {
        "a": a, "m": m, "h": h, "kind": kind, "n": n, "seats": seats, "jet": jet,
        "fast": fast, "big": big, "glider": glider, "biplane": biplane, "delta": delta,
        "L": L, "r": r, "sweep": sweep, "root_c": root_c, "taper": taper, "tc": tc,
        "wing_z": wing_z * r, "x_root_mid": lerp(0.12, 0.05, fast) * L + float(p["wing_x"]) * L
        - (0.12 * L if delta else 0.0), "nose_len": nose_len,
        "dihedral": 0.0 if (delta or biplane) else float(p["dihedral_deg"]) * (1.0 - 0.6 * m),
        "twin_fin": m > 0.62 and fast > 0.4 and float(p["tail_roll"]) < 0.7,
        "t_tail": (not (m > 0.62 and fast > 0.4)) and h > 0.45 and float(p["tail_roll"]) < 0.3,
        "gear": h < 0.45 or (float(p["gear_roll"]) < 0.2 and not jet),
        "sides": 24 if a < 0.3 else (14 if a < 0.55 else (8 if a < 0.8 else 6)),
        "pod_d": max(MIN_POD_DIAMETER, lerp(0.058, 0.072, float(big)) *
                     (1.0 + 0.3 * float(p["engine_offset"]))),
    }


def _fuselage_radius(lay: Mapping[str, Any], x: float) -> float:
    """Radius at station x (nose at +L/2): nose cap, straight barrel, tapering tail cone."""
    L, r = lay["L"], lay["r"]
    s_nose = (L / 2.0 - x) / lay["nose_len"]
    tail_len = 0.38 * L
    s_tail = (x + L / 2.0) / tail_len
    if s_nose < 1.0:
        s = max(s_nose, 0.0)
        return r * (s if lay["a"] >= 0.55 else math.sqrt(1.0 - (1.0 - s) ** 2))
    if s_tail < 1.0:
        end = 0.18 if not lay["glider"] else 0.3
        return r * (end + (1.0 - end) * (1.0 - (1.0 - s_tail) ** 1.6))
    return r


def _fuselage_center_z(lay: Mapping[str, Any], x: float) -> float:
    """Tail upsweep: the lower rear fuselage rises so the tail cone ends high."""
    s_tail = (x + lay["L"] / 2.0) / (0.38 * lay["L"])
    return lay["r"] * 0.6 * (1.0 - s_tail) ** 1.5 if s_tail < 1.0 else 0.0


# --------------------------------------------------------------------------------------------
# Building


def build(p: Mapping[str, Any]) -> Manifold:
    lay = _layout(p)
    parts = [_fuselage(lay)]
    parts += _wings(lay)
    parts += _tail(lay)
    if lay["seats"] > 0 and not lay["big"]:
        parts.append(_canopy(p, lay))
    parts += _engines(p, lay)
    if lay["gear"]:
        parts += _gear(lay)
    solid = union(parts)
    zmin = solid.bounding_box()[2]
    scale = _span_metres(p, lay)
    return solid.translate((0.0, 0.0, -zmin)).scale((scale, scale, scale))


def _span_metres(p: Mapping[str, Any], lay: Mapping[str, Any]) -> float:
    """Realistic absolute size (the pipeline normalizes it away): airliners ~36 m, military
    transports ~30 m, gliders ~16 m, everything else ~11 m, times a nuisance factor."""
    if lay["big"]:
        base = 30.0 if lay["m"] > 0.6 else 36.0
    else:
        base = 16.0 if lay["glider"] else 11.0
    return base * float(p["span_m"])


def _fuselage(lay: Mapping[str, Any]) -> Manifold:
    L, sides = lay["L"], lay["sides"]
    ang = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False) + np.pi / sides
    unit = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    squash = 1.0 if not lay["big"] else 1.05  # airliners are a touch taller than wide
    xs = np.concatenate([
        L / 2.0 - lay["nose_len"] * np.linspace(0.0, 1.0, 8) ** (1.0 if lay["a"] >= 0.55 else 2.0),
        np.linspace(L / 2.0 - lay["nose_len"] - 0.02, -L / 2.0, 10)])
    rings = [np.array([[L / 2.0, 0.0, 0.0]])]
    for x in xs[1:]:
        rad = _fuselage_radius(lay, float(x))
        zc = _fuselage_center_z(lay, float(x))
        rings.append(np.stack([np.full(sides, x), unit[:, 0] * rad,
                               zc + unit[:, 1] * rad * squash], axis=1))
    return loft(rings)


def _airfoil(lay: Mapping[str, Any], x_le: float, chord: float, thick: float) -> np.ndarray:
    """(k, 2) points of a symmetric section in (chordwise x, thickness), LE at x_le."""
    if lay["a"] >= 0.55:  # angular: diamond / hexagonal section
        us = np.array([0.0, 0.35, 0.65, 1.0]) if lay["a"] < 0.8 else np.array([0.0, 0.5, 1.0])
        half = np.where((us == 0.0) | (us == 1.0), 0.0, thick / 2.0)
    else:
        us = (1.0 - np.cos(np.linspace(0.0, np.pi, 9))) / 2.0
        half = 5.0 * thick * (0.2969 * np.sqrt(us) - 0.126 * us - 0.3516 * us ** 2
                              + 0.2843 * us ** 3 - 0.1036 * us ** 4)
    half = np.maximum(half, 0.0008)
    x = x_le - chord * us
    return np.concatenate([np.stack([x, half], 1), np.stack([x[::-1], -half[::-1]], 1)])


def _panel_h(lay: Mapping[str, Any], stations: list[tuple[float, float, float, float]]
             ) -> list[Manifold]:
    """Horizontal surface through (y, x_le, chord, z) stations: hulls of consecutive
    sections, mirrored to the other side."""
    secs = []
    for y, x_le, c, z in stations:
        th = min(lay["tc"] * c, MAX_THIN * 0.9)
        af = _airfoil(lay, x_le, c, th)
        secs.append(np.stack([af[:, 0], np.full(len(af), y), z + af[:, 1]], axis=1))
    out = []
    for s0, s1 in zip(secs[:-1], secs[1:]):
        panel = hull(np.concatenate([s0, s1]))
        out += [panel, panel.mirror((0.0, 1.0, 0.0))]
    return out


def _wing_stations(lay: Mapping[str, Any], semi: float, root_c: float, taper: float,
                   sweep: float, z0: float, dihedral: float, y0: float = 0.0
                   ) -> list[tuple[float, float, float, float]]:
    """Stations from the root to the tip; rounded wings get an elliptical tip, historical
    rounded wings an elliptical planform."""
    tan_s, tan_d = math.tan(math.radians(sweep)), math.tan(math.radians(dihedral))
    x0 = lay["x_root_mid"] + root_c / 2.0
    elliptic = lay["a"] < 0.35 and lay["h"] < 0.45 and not lay["glider"]
    ys = list(np.linspace(y0, semi, 6 if elliptic else 2))
    out = []
    for y in ys:
        f = (y - y0) / (semi - y0)
        if elliptic:
            c = root_c * max(math.sqrt(max(1.0 - f * f, 0.0)), 0.3)
            x_le = x0 - (root_c - c) * 0.25 - (y - y0) * tan_s
        else:
            c = root_c * (1.0 + (taper - 1.0) * f)
            x_le = x0 - (y - y0) * tan_s
        out.append((float(y), float(x_le), float(c), z0 + (y - y0) * tan_d))
    if lay["a"] < 0.35 and not elliptic:  # rounded tip cap
        y, x_le, c, z = out[-1]
        cap = max(0.4 * c, 0.02)  # wide enough never to pass for a propeller blade
        out.append((y + 0.25 * c, x_le - (c - cap) * 0.5, cap, z))
    return out


def _wings(lay: Mapping[str, Any]) -> list[Manifold]:
    semi = 0.5
    parts = []
    if lay["biplane"]:
        r = lay["r"]
        z_lo, z_hi = -0.8 * r, r + 0.09
        c = lay["root_c"]
        lo = _wing_stations(lay, semi * 0.92, c, 1.0, 0.0, z_lo, 2.0)
        hi = _wing_stations(lay, semi, c, 1.0, 0.0, z_hi, 0.0)
        parts += _panel_h(lay, lo) + _panel_h(lay, hi)
        x_mid = lay["x_root_mid"]  # root mid-chord
        for s in (-1.0, 1.0):
            for dx in (-0.3 * c, 0.3 * c):  # interplane and cabane struts, streamlined along X
                parts.append(box((0.025, 0.008, z_hi - z_lo),
                                 (x_mid + dx, s * 0.33, (z_lo + z_hi) / 2.0)))
                parts.append(box((0.02, 0.008, z_hi - 0.5 * r), (x_mid + dx, s * 0.6 * r,
                                                                (z_hi + 0.5 * r) / 2.0)))
        return parts
    st = _wing_stations(lay, semi, lay["root_c"], lay["taper"], lay["sweep"], lay["wing_z"],
                        lay["dihedral"])
    parts += _panel_h(lay, st)
    if lay["h"] > 0.75 and not lay["m"] > 0.6 and not lay["glider"]:  # winglets
        y, x_le, c, z = st[-1]
        parts += _winglet(lay, y, x_le, c, z)
    return parts


def _winglet(lay: Mapping[str, Any], y: float, x_le: float, c: float, z: float
             ) -> list[Manifold]:
    th = min(lay["tc"] * c, 0.012)
    h = 0.05
    root = _airfoil(lay, x_le, c * 0.9, th)
    tip = _airfoil(lay, x_le - c * 0.5, c * 0.4, th * 0.7)
    pts = np.concatenate([
        np.stack([root[:, 0], y - 0.004 + root[:, 1] * 0.5, np.full(len(root), z)], 1),
        np.stack([tip[:, 0], y + 0.01 + tip[:, 1] * 0.5, np.full(len(tip), z + h)], 1)])
    w = hull(pts)
    return [w, w.mirror((0.0, 1.0, 0.0))]


def _fin(lay: Mapping[str, Any], x_le: float, y: float, z0: float, height: float,
         root_c: float, tip_c: float, sweep: float, cant: float = 0.0) -> Manifold:
    th = min(0.09 * root_c, 0.012)
    tan_s = math.tan(math.radians(sweep))
    secs = []
    for z, c, xl in ((z0 - 0.01, root_c, x_le), (z0 + height, tip_c, x_le - height * tan_s)):
        af = _airfoil(lay, xl, c, th)
        secs.append(np.stack([af[:, 0], y + af[:, 1] + (z - z0) * cant, np.full(len(af), z)], 1))
    if lay["a"] < 0.35:
        cap = max(0.45 * tip_c, 0.02)
        af = _airfoil(lay, x_le - height * tan_s - (tip_c - cap) * 0.5, cap, th)
        secs.append(np.stack([af[:, 0], y + af[:, 1] + height * cant,
                              np.full(len(af), z0 + height + 0.15 * tip_c)], 1))
        return union([hull(np.concatenate(secs[:2])), hull(np.concatenate(secs[1:]))])
    return hull(np.concatenate(secs))


def _tail(lay: Mapping[str, Any]) -> list[Manifold]:
    L, r = lay["L"], lay["r"]
    x_end = -L / 2.0
    zc = _fuselage_center_z(lay, x_end + 0.05)
    top = zc + _fuselage_radius(lay, x_end + 0.05)
    fin_h = (0.13 if not lay["big"] else 0.16) + (0.04 if lay["glider"] else 0.0)
    fin_c = 0.12 if not lay["glider"] else 0.08
    fin_sweep = lerp(15.0, 45.0, lay["fast"])
    parts = []
    x_fin = x_end + fin_c + 0.01
    if lay["twin_fin"]:
        for s in (-1.0, 1.0):
            parts.append(_fin(lay, x_fin, s * r * 0.7, zc + 0.3 * r, fin_h * 0.75, fin_c,
                              fin_c * 0.45, fin_sweep, cant=s * 0.25))
    else:
        parts.append(_fin(lay, x_fin, 0.0, top - 0.2 * r, fin_h, fin_c, fin_c * 0.5, fin_sweep))
    semi = 0.17 if not lay["big"] else 0.2
    c = 0.07 if not lay["glider"] else 0.05
    if lay["t_tail"] and not lay["twin_fin"]:
        z = top - 0.2 * r + fin_h - 0.01
        x_le = x_fin - fin_h * math.tan(math.radians(fin_sweep)) + 0.01
    else:
        z = zc + 0.15 * r
        x_le = x_end + c + 0.005
    st = _wing_stations({**lay, "x_root_mid": x_le - c / 2.0, "h": 1.0}, semi, c, 0.55,
                        lerp(5.0, 35.0, lay["fast"]), z, 0.0)
    parts += _panel_h(lay, st)
    return parts


def _canopy(p: Mapping[str, Any], lay: Mapping[str, Any]) -> Manifold:
    L, r = lay["L"], lay["r"]
    seats = lay["seats"]
    length = ({1: 0.1, 2: 0.16, 3: 0.22}[seats] + 0.05 * float(p["seat_offset"])) * L
    length = max(length, 0.05)
    x = L / 2.0 - lay["nose_len"] - length / 2.0 + (0.02 if lay["glider"] else 0.0)
    zc = _fuselage_center_z(lay, x) + _fuselage_radius(lay, x) * 0.8
    width = r * (0.75 if seats < 3 else 0.95)
    height = max(r * 0.75, 0.018)
    if lay["a"] >= 0.55:
        pts = [(x + length / 2.0, 0.0, zc - 0.3 * height), (x - length / 2.0, 0.0, zc),
               (x + length / 4.0, width, zc), (x + length / 4.0, -width, zc),
               (x - length / 4.0, width * 0.8, zc), (x - length / 4.0, -width * 0.8, zc),
               (x, width * 0.5, zc + height), (x, -width * 0.5, zc + height),
               (x - length / 3.0, 0.0, zc + height * 0.8), (x + length / 2.0, 0.0, zc - height)]
        return hull(pts)
    return ellipsoid((x, 0.0, zc), (length / 2.0, width, height), 16)


# --------------------------------------------------------------------------------------------
# Engines


def _engines(p: Mapping[str, Any], lay: Mapping[str, Any]) -> list[Manifold]:
    n, kind = lay["n"], lay["kind"]
    if n == 0:
        return []
    parts: list[Manifold] = []
    wing_ys: list[float] = []
    roll = float(p["pod_roll"])
    if kind == "prop":
        nose = n in (1, 3)
        if nose:
            parts += _nose_prop(p, lay)
        n_wing = n - (1 if nose else 0)
        wing_ys = {0: [], 2: [0.3], 4: [0.27, 0.55], 6: [0.24, 0.5, 0.74]}[n_wing]
        spacing = min(np.diff([0.0, *wing_ys]) * 0.5) if wing_ys else 1.0
        for y in wing_ys:
            parts += _wing_prop(p, lay, y * 0.5, max_radius=0.42 * spacing)
        return parts
    rear = (n in (2, 3) and roll < (0.35 if lay["m"] < 0.6 else 0.5)) or \
        (n == 2 and lay["fast"] > 0.4 and lay["m"] > 0.6 and lay["delta"])
    if n == 1:
        parts += _belly_pod(p, lay) if lay["m"] >= 0.5 else _dorsal_pod(p, lay)
        return parts
    if n == 3:
        parts += _dorsal_pod(p, lay)
    if n in (2, 3) and rear:
        parts += _rear_pods(p, lay)
        return parts
    wing_ys = {2: [0.34], 3: [0.34], 4: [0.33, 0.64], 6: [0.3, 0.52, 0.74]}[n]
    for y in wing_ys:
        parts += _wing_jet(p, lay, y * 0.5)
    return parts


def _wing_geom(lay: Mapping[str, Any], y: float) -> tuple[float, float, float, float]:
    """(x_le, chord, z_mid, thickness) of the main wing at span position y."""
    st = _wing_stations(lay, 0.5, lay["root_c"], lay["taper"], lay["sweep"], lay["wing_z"],
                        lay["dihedral"])
    ys = np.array([s[0] for s in st])
    i = int(np.clip(np.searchsorted(ys, y) - 1, 0, len(st) - 2))
    f = (y - st[i][0]) / max(st[i + 1][0] - st[i][0], 1e-9)
    x_le, c, z = (st[i][k] + f * (st[i + 1][k] - st[i][k]) for k in (1, 2, 3))
    return x_le, c, z, min(lay["tc"] * c, MAX_THIN * 0.9)


def _nacelle(lay: Mapping[str, Any], x_front: float, y: float, z: float, d: float,
             length: float, jet: bool) -> Manifold:
    """Pod along -X from x_front: lip, barrel, tapering exhaust; jets get a recessed intake."""
    r = d / 2.0
    sides = 16 if lay["a"] < 0.55 else 8
    ang = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], 1)
    prof = [(0.0, 0.88), (0.12, 1.0), (0.65, 1.0), (1.0, 0.62 if jet else 0.45)]
    rings = [np.stack([np.full(sides, x_front - length * s), y + ring[:, 0] * r * k,
                       z + ring[:, 1] * r * k], 1) for s, k in prof]
    if jet:
        rings.append(np.array([[x_front - length - 0.25 * d, y, z]]))
    pod = loft(rings)
    if jet:
        pod = difference(pod, [cylinder((x_front - 0.15 * d, y, z), (x_front + 0.01, y, z),
                                        r * 0.66, segments=sides)])
        pod = union([pod, cylinder((x_front - 0.2 * d, y, z), (x_front - 0.1 * d, y, z),
                                   r * 0.3, 0.05 * r, segments=sides)])
    return pod


def _pod_dims(p: Mapping[str, Any], lay: Mapping[str, Any]) -> tuple[float, float]:
    d = lay["pod_d"]
    t = float(p["kind_t"])
    return d, d * (lerp(2.0, 3.4, t) if lay["kind"] == "jet" else lerp(2.6, 3.2, t))


def _wing_jet(p: Mapping[str, Any], lay: Mapping[str, Any], y: float) -> list[Manifold]:
    d, length = _pod_dims(p, lay)
    y = max(y, lay["r"] + d / 2.0 + 0.04)
    x_le, c, z, th = _wing_geom(lay, y)
    gap = 0.3 * d
    zc = z - th / 2.0 - gap - d / 2.0
    x_front = x_le + 0.45 * length
    pod = _nacelle(lay, x_front, y, zc, d, length, True)
    pylon = box((min(0.7 * length, c * 0.8 + 0.3 * length), 0.007, gap + d / 2.0 + th / 2.0),
                (x_front - 0.55 * length, y, zc + (gap + d / 2.0 + th / 2.0) / 2.0))
    return [pod, pylon, pod.mirror((0.0, 1.0, 0.0)), pylon.mirror((0.0, 1.0, 0.0))]


def _rear_pods(p: Mapping[str, Any], lay: Mapping[str, Any]) -> list[Manifold]:
    """Pods on short stub pylons either side of the rear fuselage (business-jet / A-10 style)."""
    d, length = _pod_dims(p, lay)
    L = lay["L"]
    x_c = -L / 2.0 + 0.3 * L
    x_front = x_c + length / 2.0
    rf = max(_fuselage_radius(lay, x_front), _fuselage_radius(lay, x_front - length))
    zc = _fuselage_center_z(lay, x_c) + 0.35 * lay["r"]
    y = rf + 0.035 + d / 2.0
    pod = _nacelle(lay, x_front, y, zc, d, length, True)
    pylon = box((0.6 * length, y, 0.007), (x_c, y / 2.0, zc))
    return [pod, pylon, pod.mirror((0.0, 1.0, 0.0)), pylon.mirror((0.0, 1.0, 0.0))]


def _dorsal_pod(p: Mapping[str, Any], lay: Mapping[str, Any]) -> list[Manifold]:
    d, length = _pod_dims(p, lay)
    L = lay["L"]
    x_c = -L / 2.0 + 0.27 * L
    x_front = x_c + length / 2.0
    top = max(_fuselage_center_z(lay, x) + _fuselage_radius(lay, x)
              for x in np.linspace(x_front - length, x_front, 5))
    gap = 0.03
    zc = top + gap + d / 2.0
    pod = _nacelle(lay, x_front, 0.0, zc, d, length, True)
    pylon = box((0.6 * length, 0.007, gap + d / 2.0 + 0.3 * lay["r"]),
                (x_c, 0.0, zc - (gap + d / 2.0 + 0.3 * lay["r"]) / 2.0))
    return [pod, pylon]


def _belly_pod(p: Mapping[str, Any], lay: Mapping[str, Any]) -> list[Manifold]:
    d, length = _pod_dims(p, lay)
    x_le, c, _, _ = _wing_geom(lay, lay["r"])
    x_front = x_le + 0.35 * length
    bottom = min(_fuselage_center_z(lay, x) - _fuselage_radius(lay, x)
                 for x in np.linspace(x_front - length, x_front, 5))
    gap = 0.03
    zc = bottom - gap - d / 2.0
    pod = _nacelle(lay, x_front, 0.0, zc, d, length, True)
    keel = box((0.6 * length, 0.007, gap + d / 2.0 + 0.3 * lay["r"]),
               (x_front - length / 2.0, 0.0, zc + (gap + d / 2.0 + 0.3 * lay["r"]) / 2.0))
    return [pod, keel]


def _propeller(p: Mapping[str, Any], lay: Mapping[str, Any], x: float, y: float, z: float,
               radius: float, hub: float) -> list[Manifold]:
    """A thin disc or 2-4 thin blades in the plane x, with a spinner cone in front."""
    thick = 0.006
    parts = [cylinder((x - 0.02, y, z), (x + hub * 1.6, y, z), hub, 0.15 * hub, segments=14)]
    if p["prop_disc"]:
        parts.append(cylinder((x - thick / 2.0, y, z), (x + thick / 2.0, y, z), radius,
                              segments=24))
        return parts
    n = int(p["blades"])
    chord = radius * lerp(0.24, 0.17, (n - 2) / 2.0)
    for k in range(n):
        ang = 2.0 * math.pi * k / n + math.pi / 2.0
        dy, dz = math.cos(ang), math.sin(ang)
        pts = []
        for rr, cw in ((hub * 0.5, chord * 0.7), (radius * 0.7, chord), (radius, chord * 0.6)):
            cy, cz = y + dy * rr, z + dz * rr
            for sgn in (-1.0, 1.0):
                for sx in (-1.0, 1.0):
                    pts.append((x + sx * thick / 2.0, cy - dz * sgn * cw / 2.0,
                                cz + dy * sgn * cw / 2.0))
        parts.append(hull(pts))
    return parts


def _nose_prop(p: Mapping[str, Any], lay: Mapping[str, Any]) -> list[Manifold]:
    L, r = lay["L"], lay["r"]
    radius = max(lerp(0.085, 0.07, float(p["kind_t"])), 1.5 * r)
    x_nose = L / 2.0 - 0.35 * lay["nose_len"]  # props sit on a blunted nose
    hub = max(_fuselage_radius(lay, x_nose) * 0.6, 0.012)
    cowl = cylinder((x_nose - 0.02, 0.0, 0.0), (x_nose + 0.03, 0.0, 0.0),
                    max(_fuselage_radius(lay, x_nose), hub * 1.2), segments=lay["sides"])
    return [cowl, *_propeller(p, lay, x_nose + 0.04, 0.0, 0.0, radius, hub)]


def _wing_prop(p: Mapping[str, Any], lay: Mapping[str, Any], y: float, max_radius: float
               ) -> list[Manifold]:
    d, length = _pod_dims(p, lay)
    radius = min(lerp(0.075, 0.06, float(p["kind_t"])), y - lay["r"] - 0.02, max_radius)
    radius = max(radius, 0.04)
    x_le, c, z, th = _wing_geom(lay, y)
    zc = z - 0.15 * d
    x_front = x_le + 0.35 * length
    pod = _nacelle(lay, x_front, y, zc, d, length, False)
    prop = _propeller(p, lay, x_front + 0.01, y, zc, radius, d * 0.32)
    out = [pod, *prop]
    return out + [q.mirror((0.0, 1.0, 0.0)) for q in out]


# --------------------------------------------------------------------------------------------
# Landing gear


def _gear(lay: Mapping[str, Any]) -> list[Manifold]:
    """Fixed gear: two thin main wheels on struts, plus a tail wheel (historical) or a nose
    wheel. Wheels are thin discs so they never read as engine pods."""
    L, r = lay["L"], lay["r"]
    x_le, c, z_w, _ = _wing_geom(lay, r)
    wheel_r = 0.028
    x_main = x_le - 0.15 * c if lay["h"] < 0.45 else x_le - 0.45 * c
    bottom = -r - 0.08
    parts = []
    for s in (-1.0, 1.0):
        y = s * (r + 0.05)
        parts.append(cylinder((x_main, y - 0.006, bottom + wheel_r),
                              (x_main, y + 0.006, bottom + wheel_r), wheel_r, segments=16))
        parts.append(hull([(x_main - 0.008, y, bottom + wheel_r), (x_main + 0.008, y,
                           bottom + wheel_r), (x_main - 0.012, s * r * 0.4, -0.3 * r),
                           (x_main + 0.012, s * r * 0.4, -0.3 * r),
                           (x_main, y + 0.003, bottom + wheel_r),
                           (x_main, s * r * 0.4, -0.3 * r + 0.005)]))
    if lay["h"] < 0.45:
        xt = -L / 2.0 + 0.06
        zb = _fuselage_center_z(lay, xt) - _fuselage_radius(lay, xt)
        wr = 0.012
        parts.append(cylinder((xt, -0.004, zb - 0.03), (xt, 0.004, zb - 0.03), wr, segments=12))
        parts.append(box((0.01, 0.006, 0.04), (xt, 0.0, zb - 0.012)))
    else:
        xn = L / 2.0 - lay["nose_len"] - 0.02
        parts.append(cylinder((xn, -0.006, bottom + wheel_r * 0.8), (xn, 0.006,
                              bottom + wheel_r * 0.8), wheel_r * 0.8, segments=14))
        parts.append(box((0.012, 0.006, -bottom - wheel_r), (xn, 0.0,
                         (bottom + wheel_r * 0.8 - 0.2 * r) / 2.0)))
    return parts
