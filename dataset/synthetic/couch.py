"""Couches: straight, curved, L- and U-shaped sofas built from seat modules.

A couch is a path of seat modules (base block, seat cushion, back segment, optional back
cushion), each in its own frame: the seat faces local +X with its front edge on x = 0 and its
back at x = -depth, local +Y is the sitter's left. Layouts place the modules: a straight run
(optionally bent along an arc), an L (main run, corner, return facing inward) or a U. Arms close
the two ends of the path. Seat cushions are separated by gaps deep enough that each one reads
as its own bump from above, which is what makes "seats" countable on a 128 px depth image.

Parameter -> score mapping (1 = first label, 5 = last):

* straight_bent: layout "straight": 1 + bend_t (bend_t scales an arc of up to 40 degrees;
  fewer than three seats are always straight, an L needs three and a U five);
  "L": 2 + 2 * bend_t (bend_t lengthens the return and its chaise end); "U": 4 + bend_t.
* seats: n_seats cushions, plus -0.45..+0.45 for narrow..wide cushions (seat_width 0.4..0.85 m
  about 0.62 m per person), capped at 5 ("5+").
* arms: 1 + 4 * arm_t; arm_t = 0 builds no arms, otherwise arm tops rise 0.02 + 0.28 * arm_t m
  above the seat (score >= 3 <=> arms at least 0.16 m above the cushions).
* plush_understuffed: 1 + 4 * stuffing (0 = thick, rounded 0.21 m cushions; 1 = thin, flat
  0.07 m ones with small radii).
* short_long: longest footprint extent over back height, 1.2 -> 1 and 4.0 -> 5, linear.
* simple_ornate: 1 + 4 * ornate; ornate switches on tapered then turned/bun legs, rolled and
  scroll arms, a skirt, camel-back hump, button tufting and a crest rail at rising thresholds.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from dataset.synthetic.shapes import (
    Manifold, box, cylinder, difference, hull, lerp, revolve_profile, rounded_box, sample_unit,
    score_to_unit, sphere, union, unit_from_target, unit_to_score,
)

GAP = 0.03            # between neighbouring seat cushions
BACK_CLEARANCE = 0.42  # back top above the seat top, so arms (<= 0.30) stay clearly below it
ARM_MIN_T = 0.08       # arm_t below this builds no arms
NOMINAL_SEAT_WIDTH = 0.62


# --------------------------------------------------------------------------------------------
# Sampling and the score mapping


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    n = int(rng.choice([1, 2, 3, 4, 5, 6], p=[0.08, 0.28, 0.34, 0.16, 0.09, 0.05]))
    layout = _sample_layout(rng, n)
    arm_kind = rng.random()
    if arm_kind < 0.15:
        arm_t = 0.0
    elif arm_kind < 0.35:
        arm_t = float(rng.uniform(ARM_MIN_T, 1.0))
    else:
        arm_t = float(rng.uniform(0.55, 1.0))
    p = _nuisance(rng)
    p.update(layout=layout, bend_t=sample_unit(rng) if n > 1 else 0.0, n_seats=n,
             seat_width=float(rng.uniform(0.42, 0.84)), arm_t=arm_t,
             stuffing=sample_unit(rng), ornate=sample_unit(rng),
             back_height=float(rng.uniform(0.72, 1.12)))
    return p


def _sample_layout(rng: np.random.Generator, n: int) -> str:
    r = rng.random()
    if n >= 5 and r < 0.3:
        return "U"
    if n >= 3 and r < 0.45:
        return "L"
    return "straight"


def params_from_scores(targets: Mapping[str, float], rng: np.random.Generator) -> dict[str, Any]:
    p = _nuisance(rng)
    if "seats" in targets:
        s = targets["seats"]
        n = int(np.clip(math.floor(s + 0.5), 1, 5))
        if s >= 5.0:  # "5+": five or six cushions, any width reads as 5+
            n = int(rng.choice([5, 6], p=[0.7, 0.3]))
            width = NOMINAL_SEAT_WIDTH + float(rng.uniform(-0.15 if n == 6 else 0.0, 0.2))
        else:
            width = NOMINAL_SEAT_WIDTH + (s - n) * 0.5
    else:
        n = int(rng.choice([1, 2, 3, 4, 5], p=[0.1, 0.3, 0.35, 0.15, 0.1]))
        width = float(rng.uniform(0.45, 0.8))
    p["n_seats"] = n
    p["seat_width"] = float(np.clip(width, 0.4, 0.85))
    if "straight_bent" in targets:
        b = targets["straight_bent"]
        layout, bend_t = ("straight", b - 1.0) if b < 2.0 else (
            ("L", (b - 2.0) / 2.0) if b < 4.0 else ("U", b - 4.0))
    else:
        layout, bend_t = _sample_layout(rng, n), sample_unit(rng)
    feasible = _feasible_layout(layout, n)
    if feasible != layout:  # too few seats for the shape: the most bent one that fits
        layout, bend_t = feasible, 1.0
    if n == 1:  # a single seat cannot bend
        bend_t = 0.0
    p.update(layout=layout, bend_t=float(np.clip(bend_t, 0.0, 1.0)))
    arm_t = unit_from_target(targets, "arms", rng)
    p["arm_t"] = 0.0 if arm_t < ARM_MIN_T else arm_t
    p["stuffing"] = unit_from_target(targets, "plush_understuffed", rng)
    p["ornate"] = unit_from_target(targets, "simple_ornate", rng)
    p["back_height"] = float(rng.uniform(0.72, 1.12))
    if "short_long" in targets:
        # Long-and-low needs a low back, which needs a low seat: drop legs and base first.
        rho = 1.2 + 2.8 * score_to_unit(targets["short_long"])
        dims = _dims(p)
        height = _extent(p, dims) / rho - dims.hump
        if height < dims.seat_top + BACK_CLEARANCE:
            p["leg_height"], p["base_thickness"] = 0.04, 0.13
            dims = _dims(p)
            height = _extent(p, dims) / rho - dims.hump
        p["back_height"] = float(np.clip(height, 0.55, 1.35))
    return p


def _feasible_layout(layout: str, n: int) -> str:
    if layout == "U" and n < 5:
        layout = "L"
    if layout == "L" and n < 3:
        layout = "straight"
    return layout


def _nuisance(rng: np.random.Generator) -> dict[str, Any]:
    return {
        "depth": float(rng.uniform(0.82, 1.0)),
        "back_thickness": float(rng.uniform(0.14, 0.24)),
        "leg_height": float(rng.uniform(0.04, 0.16)),
        "base_thickness": float(rng.uniform(0.13, 0.24)),
        "arm_width": float(rng.uniform(0.1, 0.26)),
        "arm_front": float(rng.uniform(-0.04, 0.03)),
        "back_tilt": float(rng.uniform(0.0, 7.0)),
        "return_side": str(rng.choice(["left", "right"])),
        "back_cushion_roll": float(rng.random()),
        "style_roll": float(rng.random()),
        "leg_roll": float(rng.random()),
    }


def scores(params: Mapping[str, Any]) -> dict[str, float]:
    layout, bend_t = params["layout"], float(params["bend_t"])
    bent = {"straight": 1.0 + bend_t, "L": 2.0 + 2.0 * bend_t, "U": 4.0 + bend_t}[layout]
    n, w = int(params["n_seats"]), float(params["seat_width"])
    seats = min(5.0, n + float(np.clip((w - NOMINAL_SEAT_WIDTH) / 0.5, -0.45, 0.45)))
    dims = _dims(params)
    rho = _extent(params, dims) / (dims.back_top + dims.hump)
    return {
        "straight_bent": bent,
        "seats": seats,
        "arms": unit_to_score(params["arm_t"]),
        "plush_understuffed": unit_to_score(params["stuffing"]),
        "short_long": unit_to_score((rho - 1.2) / 2.8),
        "simple_ornate": unit_to_score(params["ornate"]),
    }


# --------------------------------------------------------------------------------------------
# Derived dimensions and the module layout


@dataclass(frozen=True)
class _Dims:
    depth: float
    back_t: float
    leg_h: float
    base_top: float
    cushion_t: float
    cushion_r: float
    seat_top: float
    arm_top: float
    arm_w: float
    back_top: float
    hump: float
    back_cushion_t: float


def _dims(p: Mapping[str, Any]) -> _Dims:
    s, o = float(p["stuffing"]), float(p["ornate"])
    leg_h = float(p["leg_height"]) + (0.06 * o if o > 0.3 else 0.0)
    base_top = leg_h + float(p["base_thickness"])
    cushion_t = lerp(0.21, 0.07, s)
    seat_top = base_top + cushion_t - 0.005
    has_back_cushion = s < 0.35 or (s < 0.75 and float(p["back_cushion_roll"]) < 0.6)
    back_top = max(float(p["back_height"]), seat_top + BACK_CLEARANCE)
    hump = 0.15 * max(0.0, (o - 0.55) / 0.45) if float(p["style_roll"]) < 0.7 else 0.0
    return _Dims(
        depth=float(p["depth"]), back_t=float(p["back_thickness"]), leg_h=leg_h,
        base_top=base_top, cushion_t=cushion_t, cushion_r=lerp(0.075, 0.025, s),
        seat_top=seat_top, arm_top=seat_top + 0.02 + 0.28 * float(p["arm_t"]),
        arm_w=float(p["arm_width"]) * lerp(1.15, 0.8, s), back_top=back_top, hump=hump,
        back_cushion_t=lerp(0.2, 0.09, s) if has_back_cushion else 0.0)


@dataclass(frozen=True)
class _Module:
    origin: tuple[float, float]   # world position of the front-edge midpoint
    yaw: float                    # degrees; 0 faces +X
    width: float                  # along local Y at the front edge
    back_widen: float             # extra half-width at the back (closes arc wedges)
    backs: tuple[str, ...]        # "rear", "left", "right" sides that carry a back
    corner: bool = False
    hump_span: tuple[float, float] | None = None  # path positions (0..1) of the local y edges


@dataclass(frozen=True)
class _Arm:
    module: _Module
    side: int                     # +1: local +Y edge, -1: local -Y edge


def _layout(p: Mapping[str, Any], d: _Dims) -> tuple[list[_Module], list[_Arm]]:
    n, w, layout, t = int(p["n_seats"]), float(p["seat_width"]), p["layout"], float(p["bend_t"])
    mods: list[_Module] = []
    arms: list[_Arm] = []
    if layout == "straight":
        alpha = math.radians(40.0 * t)
        if alpha < 1e-3:
            for i in range(n):
                y = (i - (n - 1) / 2.0) * w
                span = (i / n, (i + 1) / n)
                mods.append(_Module((0.0, y), 0.0, w, 0.0, ("rear",), hump_span=span))
        else:
            dphi = alpha / n
            radius = w / (2.0 * math.tan(dphi / 2.0))
            widen = d.depth * math.tan(dphi / 2.0) + 0.002
            for i in range(n):
                phi = (i - (n - 1) / 2.0) * dphi
                origin = (radius - radius * math.cos(phi), radius * math.sin(phi))
                span = (i / n, (i + 1) / n)
                mods.append(_Module(origin, -math.degrees(phi), w, widen, ("rear",),
                                    hump_span=span))
        arms = [_Arm(mods[0], -1), _Arm(mods[-1], +1)]
        return mods, arms
    depth = d.depth
    remaining = n - (1 if layout == "L" else 2)
    if layout == "L":
        # The longer run is the main one and faces +X, so "front view" means the same
        # for every sectional.
        n_ret = int(np.clip(round(0.2 * remaining + 0.6 * remaining * t), 1, remaining // 2))
        rets = [n_ret]
    else:
        # A U keeps at least one main seat between its returns.
        per = int(np.clip(round((0.3 + 0.4 * t) * remaining / 2.0), 1, (remaining - 1) // 2))
        rets = [per, per]
    n_main = remaining - sum(rets)
    y0 = -n_main * w / 2.0
    main = []
    for i in range(n_main):
        span = (i / max(n_main, 1), (i + 1) / max(n_main, 1))
        main.append(_Module((0.0, y0 + (i + 0.5) * w), 0.0, w, 0.0, ("rear",), hump_span=span))
    chaise = 0.1 + 0.5 * t
    ym = y0 + n_main * w
    left_corner = _Module((0.0, ym + depth / 2.0), 0.0, depth, 0.0, ("rear", "left"), True)
    left_ret = [_Module((j * w + w / 2.0 + (chaise / 2.0 if j == rets[0] - 1 else 0.0), ym),
                        -90.0, w + (chaise if j == rets[0] - 1 else 0.0), 0.0, ("rear",))
                for j in range(rets[0])]
    mods = main + [left_corner] + left_ret
    arms = [_Arm(left_ret[-1], +1)]
    if layout == "U":
        right_corner = _Module((0.0, y0 - depth / 2.0), 0.0, depth, 0.0, ("rear", "right"), True)
        right_ret = [_Module((j * w + w / 2.0 + (chaise / 2.0 if j == rets[1] - 1 else 0.0), y0),
                             90.0, w + (chaise if j == rets[1] - 1 else 0.0), 0.0, ("rear",))
                     for j in range(rets[1])]
        mods += [right_corner] + right_ret
        arms.append(_Arm(right_ret[-1], -1))
    else:
        arms.append(_Arm(main[0] if main else left_corner, -1))
    if p["return_side"] == "right":
        mods = [_mirror_module(m) for m in mods]
        arms = [_Arm(_mirror_module(a.module), -a.side) for a in arms]
    return mods, arms


def _mirror_module(m: _Module) -> _Module:
    swap = {"left": "right", "right": "left", "rear": "rear"}
    span = None if m.hump_span is None else (1.0 - m.hump_span[1], 1.0 - m.hump_span[0])
    return _Module((m.origin[0], -m.origin[1]), -m.yaw, m.width, m.back_widen,
                   tuple(swap[b] for b in m.backs), m.corner, span)


def _to_world(m: _Module, pts: np.ndarray) -> np.ndarray:
    c, s = math.cos(math.radians(m.yaw)), math.sin(math.radians(m.yaw))
    x, y = pts[:, 0], pts[:, 1]
    return np.stack([x * c - y * s + m.origin[0], x * s + y * c + m.origin[1]], axis=1)


def _footprints(p: Mapping[str, Any], d: _Dims) -> np.ndarray:
    mods, arms = _layout(p, d)
    pts = []
    for m in mods:
        hw = m.width / 2.0
        local = np.array([[0, -hw], [0, hw], [-d.depth, hw + m.back_widen],
                          [-d.depth, -hw - m.back_widen]], float)
        pts.append(_to_world(m, local))
    if float(p["arm_t"]) > 0:
        for a in arms:
            e = a.side * a.module.width / 2.0
            local = np.array([[0, e], [0, e + a.side * d.arm_w], [-d.depth, e],
                              [-d.depth, e + a.side * d.arm_w]], float)
            pts.append(_to_world(a.module, local))
    return np.concatenate(pts)


def _extent(p: Mapping[str, Any], d: _Dims) -> float:
    pts = _footprints(p, d)
    return float((pts.max(axis=0) - pts.min(axis=0)).max())


# --------------------------------------------------------------------------------------------
# Building


def build(p: Mapping[str, Any]) -> Manifold:
    d = _dims(p)
    mods, arms = _layout(p, d)
    o = float(p["ornate"])
    parts: list[Manifold] = []
    dimples: list[Manifold] = []
    for m in mods:
        local, cuts = _module_parts(p, d, m)
        parts += [_place(m, part) for part in local]
        dimples += [_place(m, c) for c in cuts]
    if float(p["arm_t"]) > 0:
        for a in arms:
            parts += [_place(a.module, part) for part in _arm_parts(p, d, a)]
    parts += _legs(p, d)
    if o >= 0.55 and float(p["leg_roll"]) < 0.45:
        parts += _skirt(p, d)
    solid = union(parts)
    return difference(solid, dimples)


def _place(m: _Module, part: Manifold) -> Manifold:
    return part.rotate((0.0, 0.0, m.yaw)).translate((m.origin[0], m.origin[1], 0.0))


def _prism(xs_half: list[tuple[float, float]], z0: float, z1: float | tuple[float, float]
           ) -> Manifold:
    """Hull of a quad footprint [(x, half_width_at_x)] x [z0, z1]; z1 may be (top at -y, top
    at +y) for a sloped (camel-back) top."""
    ztop = (z1, z1) if isinstance(z1, float) else z1
    pts = []
    for x, hw in xs_half:
        pts += [(x, -hw, z0), (x, hw, z0), (x, -hw, ztop[0]), (x, hw, ztop[1])]
    return hull(pts)


def _rounded_wedge(x_rear: float, x_front: float, y_lo: float, y_hi: float, grow: float,
                   z0: float, z1: float, r: float) -> Manifold:
    """Rounded prism over a footprint that is `grow` wider on each side at the rear: the hull
    of corner spheres, so arc cushions stay rounded."""
    if grow <= 1e-4:
        return rounded_box((x_front - x_rear, y_hi - y_lo, z1 - z0), r,
                           ((x_front + x_rear) / 2.0, (y_lo + y_hi) / 2.0, (z0 + z1) / 2.0))
    ball = Manifold.sphere(r, 12)
    pts = []
    for x, g in ((x_rear + r, grow), (x_front - r, 0.0)):
        for y in (y_lo - g + r, y_hi + g - r):
            for z in (z0 + r, z1 - r):
                pts.append(ball.translate((x, y, z)))
    return Manifold.batch_hull(pts)


def _hump(d: _Dims, t: float) -> float:
    return d.back_top + d.hump * math.sin(math.pi * float(np.clip(t, 0.0, 1.0))) ** 2


def _module_parts(p: Mapping[str, Any], d: _Dims, m: _Module
                  ) -> tuple[list[Manifold], list[Manifold]]:
    hw, wid, dep = m.width / 2.0, m.back_widen, d.depth
    parts = [_prism([(0.0, hw), (-dep, hw + wid)], d.leg_h, d.base_top)]
    tops = (d.back_top, d.back_top)
    if m.hump_span is not None and d.hump > 0:
        tops = (_hump(d, m.hump_span[0]), _hump(d, m.hump_span[1]))
    bt = d.back_t
    if "rear" in m.backs:
        parts.append(_prism([(-dep + bt, hw + wid * (1 - bt / dep) + 0.001),
                             (-dep, hw + wid + 0.001)], d.leg_h, tops))
    for side in ("left", "right"):
        if side in m.backs:
            sgn = 1.0 if side == "left" else -1.0
            parts.append(box((dep, bt, d.back_top - d.leg_h),
                             (-dep / 2.0, sgn * (hw - bt / 2.0), (d.back_top + d.leg_h) / 2.0)))
    # Seat cushion: reaches back to the back frame (back cushions sit on its rear strip, so
    # no deck shows behind it), sunk 5 mm into the base.
    bc = d.back_cushion_t
    rear = -dep + bt - 0.01
    y_lo = -hw + GAP / 2.0 + (bt - 0.01 if "right" in m.backs else 0.0)
    y_hi = hw - GAP / 2.0 - (bt - 0.01 if "left" in m.backs else 0.0)
    front = -GAP / 2.0 if m.corner else 0.02  # a corner has a return seat in front of it
    cz = d.base_top - 0.005 + d.cushion_t / 2.0
    # Arc modules are wedges: the cushion follows the wedge so the gap stays even.
    parts.append(_rounded_wedge(rear, front, y_lo, y_hi, wid * (-rear / dep),
                                cz - d.cushion_t / 2.0, cz + d.cushion_t / 2.0, d.cushion_r))
    cuts: list[Manifold] = []
    rows = 2 if float(p["ornate"]) > 0.8 else 1
    if bc > 0:
        parts += _back_cushions(p, d, m, y_lo, y_hi, cuts)
    elif float(p["ornate"]) >= 0.65 and "rear" in m.backs:
        cuts += _tufts(d, -dep + bt, 0.0, (d.seat_top + d.back_top) / 2.0, y_lo, y_hi, rows)
    if float(p["ornate"]) >= 0.85 and "rear" in m.backs:
        parts.append(cylinder((-dep + bt / 2.0, -hw, tops[0]), (-dep + bt / 2.0, hw, tops[1]),
                              bt * 0.45, segments=12))
    return parts, cuts


def _back_cushions(p: Mapping[str, Any], d: _Dims, m: _Module, y_lo: float, y_hi: float,
                   cuts: list[Manifold]) -> list[Manifold]:
    bc, bt, dep = d.back_cushion_t, d.back_t, d.depth
    z0, z1 = d.seat_top - 0.03, d.back_top - 0.04
    zc = (z0 + z1) / 2.0
    r = min(d.cushion_r, bc / 2.2)
    out = []
    if "rear" in m.backs:
        x0, x1 = -dep + bt - 0.01, -dep + bt + bc
        grow = m.back_widen * (-x1 / dep)
        cush = _rounded_wedge(x0, x1, y_lo, y_hi, grow, z0, z1, r)
        tilt = float(p["back_tilt"])
        xc = (x0 + x1) / 2.0
        out.append(cush.translate((-xc, 0.0, -zc)).rotate((0.0, -tilt, 0.0)).translate(
            (xc, 0.0, zc)))
        if float(p["ornate"]) >= 0.65:
            rows = 2 if float(p["ornate"]) > 0.8 else 1
            cuts += _tufts(d, x1, tilt, zc, y_lo, y_hi, rows)
    for side in ("left", "right"):
        if side in m.backs:
            sgn = 1.0 if side == "left" else -1.0
            ys = sgn * (m.width / 2.0 - bt - bc / 2.0 + 0.01)
            x_lo, x_hi = -dep + bt + bc, 0.0
            out.append(rounded_box((x_hi - x_lo, bc, z1 - z0), r,
                                   ((x_lo + x_hi) / 2.0, ys, zc)))
    return out


def _tufts(d: _Dims, x_face: float, tilt: float, zc: float, y_lo: float, y_hi: float,
           rows: int) -> list[Manifold]:
    """Button dimples: small spheres sunk into a back face that passes through (x_face, zc)
    leaning back by `tilt` degrees."""
    cols = max(2, int((y_hi - y_lo) / 0.2))
    zs = [zc] if rows == 1 else [zc - 0.09, zc + 0.09]
    ys = np.linspace(y_lo, y_hi, cols + 2)[1:-1]
    slope = math.tan(math.radians(tilt))
    return [sphere((x_face - (z - zc) * slope + 0.012, float(y), z), 0.03, 8)
            for y in ys for z in zs]


def _arm_parts(p: Mapping[str, Any], d: _Dims, a: _Arm) -> list[Manifold]:
    o, s, roll = float(p["ornate"]), float(p["stuffing"]), float(p["style_roll"])
    m, sg = a.module, a.side
    e = sg * m.width / 2.0
    w = d.arm_w
    x0, x1 = -d.depth, float(p["arm_front"])
    e -= sg * 0.01  # overlap the base so the arm fuses to it
    yc = e + sg * w / 2.0
    z0, z1 = d.leg_h, d.arm_top
    r = min(lerp(0.07, 0.012, s), w / 2.2, (z1 - z0) / 2.2)
    parts = []
    if o >= 0.4:
        # Rolled arm: a lower panel with a roll on top that overhangs outward.
        rr = min(0.05 + 0.04 * o, (z1 - z0) / 2.0)
        panel = rounded_box((x1 - x0, w, z1 - z0 - rr), min(r, 0.03),
                            ((x0 + x1) / 2.0, yc, (z0 + z1 - rr) / 2.0))
        axis_y = yc + sg * max(0.0, rr - w / 2.0)
        parts += [panel, cylinder((x0 + 0.02, axis_y, z1 - rr), (x1, axis_y, z1 - rr), rr,
                                  segments=16)]
        if o >= 0.7:
            parts.append(cylinder((x1 - 0.01, axis_y, z1 - rr), (x1 + 0.025, axis_y, z1 - rr),
                                  rr * 1.12, segments=16))
    elif roll < 0.5:
        parts.append(rounded_box((x1 - x0, w, z1 - z0), r, ((x0 + x1) / 2.0, yc, (z0 + z1) / 2.0)))
    else:
        # Flared arm: wider at the top than at the base.
        top_w, bot_w = w, w * 0.6
        pts = []
        for x in (x0, x1):
            for yy, zz in ((e, z0), (e + sg * bot_w, z0), (e, z1), (e + sg * top_w, z1)):
                pts.append((x, yy, zz))
        parts.append(hull(pts))
    return parts


def _legs(p: Mapping[str, Any], d: _Dims) -> list[Manifold]:
    o, roll = float(p["ornate"]), float(p["leg_roll"])
    spots = _leg_spots(p, d)
    h = d.leg_h + 0.02
    legs = []
    for x, y in spots:
        if o < 0.3:
            leg = box((0.06, 0.06, h), (x, y, h / 2.0)) if roll < 0.6 else \
                cylinder((x, y, 0.0), (x, y, h), 0.035, segments=10)
        elif o < 0.6:
            leg = cylinder((x, y, 0.0), (x, y, h), 0.018, 0.035, segments=12)
        elif roll < 0.45 or roll >= 0.8:
            ball = min(0.05, h / 2.0)
            leg = sphere((x, y, ball), ball + 0.01, 12) + cylinder((x, y, ball), (x, y, h), 0.03,
                                                                    segments=10)
        else:
            prof = [(0.0, 0.0), (0.02, 0.0), (0.028, 0.2 * h), (0.02, 0.35 * h), (0.034, 0.5 * h),
                    (0.022, 0.68 * h), (0.03, 0.85 * h), (0.036, h), (0.0, h)]
            leg = revolve_profile(prof, 12).translate((x, y, 0.0))
        legs.append(leg)
    return legs


def _leg_spots(p: Mapping[str, Any], d: _Dims) -> list[tuple[float, float]]:
    """Legs under module corners (inset, so always under the base), thinned to ~0.5 m apart so
    long sofas do not stand on a forest of legs."""
    mods, _ = _layout(p, d)
    spots: list[np.ndarray] = []
    for m in mods:
        hw = m.width / 2.0 - 0.06
        local = np.array([[-0.06, -hw], [-0.06, hw], [-d.depth + 0.06, hw],
                          [-d.depth + 0.06, -hw]], float)
        for c in _to_world(m, local):
            if all(np.hypot(*(c - q)) > 0.5 for q in spots):
                spots.append(c)
    return [(float(x), float(y)) for x, y in spots]


def _skirt(p: Mapping[str, Any], d: _Dims) -> list[Manifold]:
    mods, _ = _layout(p, d)
    out = []
    for m in mods:
        hw = m.width / 2.0 + 0.005
        part = _prism([(0.012, hw), (-d.depth - 0.005, hw + m.back_widen)], 0.02, d.leg_h + 0.03)
        out.append(_place(m, part))
    return out
