"""Real-shape proportion statistics, measured on voxel grids, that proxy generators follow.

The procedural generators' hand-set ranges make cars that are too wide, too tall and too van-like
once normalized (voxel IoU of a real ShapeNet car with its own AMT proxy was 0.70, no better than
with another real car). Proportions of a normalized shape are what its voxels and depth views
show, so they are measured straight from real voxel grids (canonical frame, +X front, +Z up,
longest side 1) by ``car_profile``, summarised per feature (mean, standard deviation) by ``fit``,
and frozen in a named table. A generator asked for ``realism=<table name>`` builds around the
table's means and lets the ratings move each feature by about one real standard deviation per
half scale. A table is never edited after it is used: stored params name their table, so a
proxy rebuilt from its JSON params is the same shape; a refit gets a new name.

Each feature is ``mean + sd * clip(leans . slopes, -2, 2)``: ``leans`` are five rating
z-scores in [-1, 1] (``lean_inputs``: shorter, boxier, slower, more economy, more seats), and the
slopes start from a prior, the generator's own score mapping (slow cars stand taller on higher
sills, short cars are relatively wide and tall, luxury cars have long hoods, boxy cars upright
sides and longer roofs, more seats a longer cabin, at one sd per half scale). ``fit`` with the
cars' ratings moves the slopes toward the data by ridge regression shrunk to that prior (six
cars cannot pin five slopes per feature alone); without ratings the slopes stay the prior.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

#: Features of ``car_profile``, as fractions of the car's length (tumble: of its width).
CAR_FEATURES = ("w", "h", "belt", "deck", "g", "roof_f", "roof_r", "tumble")

#: The rating z-scores a car's features lean on (see ``lean_inputs``).
LEAN_INPUTS = ("short", "boxy", "slow", "economy", "seats")

#: Prior slopes (per feature, over LEAN_INPUTS), in sds per unit lean.
PRIOR_SLOPES = {
    "w": (0.8, 0.0, 0.0, -0.4, 0.0), "h": (0.5, 0.0, 1.0, 0.0, 0.0),
    "belt": (0.3, 0.0, 0.8, 0.0, 0.0), "deck": (0.0, 0.8, 0.0, 0.0, 0.4),
    "g": (0.0, 0.0, 1.0, 0.0, 0.0), "roof_f": (0.0, 0.0, -0.4, -0.8, -0.3),
    "roof_r": (0.0, 0.5, 0.3, 0.0, 0.6), "tumble": (0.0, 1.0, 0.0, 0.0, 0.0),
}

#: Ridge strength pulling fitted slopes to the prior (in units of the sum of squared leans).
RIDGE = 2.0

#: Floors on the fitted spreads: a feature that happens to agree on a few cars still varies.
_MIN_SD = {"w": 0.015, "h": 0.02, "belt": 0.015, "deck": 0.03, "g": 0.008, "roof_f": 0.03,
           "roof_r": 0.04, "tumble": 0.04}

#: Frozen tables: per feature ``stats`` (mean, sd) and ``slopes`` (over LEAN_INPUTS).
#: ``real-cars-v1``: ``fit`` over ``car_profile`` of the six real cars in ../shared/real (four
#: ShapeNet v2 cars, two via their solid binvox, two remeshed cars), all in the AMT train split,
#: at 64^3, prior slopes: IN-SAMPLE for those six cars (the proxy-realism study reports a
#: leave-one-out figure next to it). Recomputed by ``python -m evaluation.studies.proxy_realism``.
TABLES: dict[str, dict[str, dict[str, tuple[float, ...]]]] = {
    "real-cars-v1": {
        "stats": {
            "w": (0.4323, 0.0235), "h": (0.3385, 0.0491), "belt": (0.2135, 0.0352),
            "deck": (0.3021, 0.071), "g": (0.0286, 0.0183), "roof_f": (0.4167, 0.0554),
            "roof_r": (0.8333, 0.0781), "tumble": (0.6982, 0.0549),
        },
        "slopes": PRIOR_SLOPES,
    },
    # The same cars and stats, slopes fitted to their mean AMT ratings (ridge to the prior):
    # IN-SAMPLE in both; the study's leave-one-out row says what the slopes are worth.
    "real-cars-v2": {
        "stats": {
            "w": (0.4323, 0.0235), "h": (0.3385, 0.0491), "belt": (0.2135, 0.0352),
            "deck": (0.3021, 0.071), "g": (0.0286, 0.0183), "roof_f": (0.4167, 0.0554),
            "roof_r": (0.8333, 0.0781), "tumble": (0.6982, 0.0549),
        },
        "slopes": {
            "w": (0.9907, 0.3428, 0.0535, -0.5206, -0.2255),
            "h": (0.7868, 0.5697, 0.9001, 0.1534, -0.1258),
            "belt": (0.6062, 0.5842, 0.7449, 0.1694, -0.1279),
            "deck": (0.1161, 1.0682, -0.0123, 0.1061, 0.3823),
            "g": (0.5303, 0.3222, 0.7252, 0.1321, -0.4149),
            "roof_f": (-0.0528, -0.4071, -0.1211, -0.7143, -0.2832),
            "roof_r": (-0.1011, 0.7677, 0.2619, 0.2024, 0.6172),
            "tumble": (-0.154, 1.2048, 0.1976, 0.0267, 0.2205),
        },
    },
}

# The same recipes refitted on the six cars' grids as the store makes them since issue 39.1
# (a binvox-only car placed on its own box and sampled on the voxelizer's lattice, not
# max-pooled: its shell made it wider). Only w and tumble move (w 0.4323 -> 0.4271,
# tumble 0.6982 -> 0.7046; the fitted w and tumble slopes by up to 0.144).
_STATS_V3 = {
    "w": (0.4271, 0.0274), "h": (0.3385, 0.0491), "belt": (0.2135, 0.0352),
    "deck": (0.3021, 0.071), "g": (0.0286, 0.0183), "roof_f": (0.4167, 0.0554),
    "roof_r": (0.8333, 0.0781), "tumble": (0.7046, 0.0587),
}
TABLES["real-cars-v3"] = {"stats": _STATS_V3, "slopes": PRIOR_SLOPES}
TABLES["real-cars-v4"] = {
    "stats": _STATS_V3,
    # the refit moves only the w and tumble slopes; the others are real-cars-v2's
    "slopes": {**TABLES["real-cars-v2"]["slopes"],
               "w": (0.9433, 0.1984, -0.0047, -0.5348, -0.2668),
               "tumble": (-0.1553, 1.1763, 0.2404, 0.0711, 0.2643)},
}

#: How each frozen table was fitted: ``fit(profiles)`` ("prior slopes") or
#: ``fit(profiles, leans)`` ("fitted slopes"); the study refits both ways, leaving one out.
RECIPES = {"real-cars-v1": "prior slopes", "real-cars-v2": "fitted slopes",
           "real-cars-v3": "prior slopes", "real-cars-v4": "fitted slopes"}

#: Tables fitted on grids the store no longer makes (the binvox path before issue 39.1), and
#: the refit that replaces each: kept, never edited, because proxies built with them name them
#: (every ``amt-proxy-v1`` built so far used real-cars-v2); a refit of them cannot match.
SUPERSEDED = {"real-cars-v1": "real-cars-v3", "real-cars-v2": "real-cars-v4"}

#: The table ``realism="real"`` means, per class (``build-amt-proxy`` asks for it): for cars
#: the fitted slopes, which did better than the prior ones left out one car at a time (own IoU
#: 0.738 vs 0.732, median own rank 28 vs 42 of 101, 5 vs 4 of 6 above real-real). Classes
#: without one (no real couch is at hand; one real airplane gives no spread and no holdout)
#: keep their procedural proportions. Still real-cars-v2, though SUPERSEDED by real-cars-v4:
#: switching changes every proxy car ``build-amt-proxy`` makes (a store resumed across the
#: switch would mix both), so it waits for a new AMT-proxy snapshot version (issue 39).
DEFAULT_TABLES = {"car": "real-cars-v2"}


def table(name: str) -> dict[str, dict[str, tuple[float, ...]]]:
    """A registered table, by name; a clear error for an unknown one."""
    if name not in TABLES:
        raise KeyError(f"unknown proportion table {name!r}; known: {sorted(TABLES)}")
    return TABLES[name]


def register(name: str, fitted: Mapping[str, Mapping[str, Sequence[float]]]) -> None:
    """Add a table (e.g. a leave-one-out fit) under a new name; existing names are immutable."""
    if name in TABLES:
        raise ValueError(f"proportion table {name!r} exists and is never redefined")
    stats, slopes = fitted.get("stats", {}), fitted.get("slopes", PRIOR_SLOPES)
    missing = (set(CAR_FEATURES) - set(stats)) | (set(CAR_FEATURES) - set(slopes))
    if missing:
        raise ValueError(f"table {name!r} lacks features {sorted(missing)}")
    clean_stats, clean_slopes = {}, {}
    for k in CAR_FEATURES:
        mean, sd = (float(x) for x in stats[k])
        slope = tuple(float(x) for x in slopes[k])
        if not (np.isfinite(mean) and np.isfinite(sd) and sd >= 0):
            raise ValueError(f"table {name!r}: feature {k!r} needs a finite mean and sd >= 0")
        if len(slope) != len(LEAN_INPUTS) or not np.isfinite(slope).all():
            raise ValueError(f"table {name!r}: feature {k!r} needs {len(LEAN_INPUTS)} finite "
                             f"slopes over {LEAN_INPUTS}")
        clean_stats[k], clean_slopes[k] = (mean, sd), slope
    TABLES[name] = {"stats": clean_stats, "slopes": clean_slopes}


def lean_inputs(scores: Mapping[str, float]) -> np.ndarray:
    """The car's rating z-scores in [-1, 1], over LEAN_INPUTS, from its 1..5 attribute scores
    (``seats`` 1..5 is centred on 3, two rows of seats)."""
    def unit(name: str) -> float:
        return float(np.clip((float(scores[name]) - 1.0) / 4.0, 0.0, 1.0))
    return np.array([2 * unit("long_short") - 1, 2 * unit("curvy_boxy") - 1,
                     2 * unit("fast_slow") - 1, 2 * unit("luxury_economy") - 1,
                     float(np.clip((float(scores["seats"]) - 3.0) / 2.0, -1.0, 1.0))])


def features(name: str, leans: Sequence[float]) -> dict[str, float]:
    """The features a car with these leans is built to: mean + sd * clip(leans . slopes, +-2)."""
    t = table(name)
    x = np.asarray(leans, dtype=float)
    return {k: t["stats"][k][0] + t["stats"][k][1]
            * float(np.clip(x @ np.asarray(t["slopes"][k]), -2.0, 2.0)) for k in CAR_FEATURES}


def car_profile(grid: np.ndarray) -> dict[str, float]:
    """Proportions of a car from its solid occupancy grid [x, y, z] (front +X, up +Z).

    All lengths are fractions of the car's length along x, heights from its lowest voxel (the
    wheels' contact): ``w`` body width (median over the middle 80 % of the length, so mirrors do
    not count), ``h`` roof height (95th percentile of the top line there), ``belt`` hood height
    (top line at 80-92 % toward the nose), ``deck`` tail height (3-12 % from the tail), ``g``
    sill height (lowest voxel of the centre strip mid-way), ``roof_f``/``roof_r`` where the
    roof (top within 15 % of the way from belt to roof) starts and ends, measured from the
    nose, and ``tumble`` the greenhouse's width two voxels below the roof over the body width.
    """
    g = np.asarray(grid, dtype=bool)
    if g.ndim != 3 or not g.any():
        raise ValueError(f"expected a non-empty 3-D occupancy grid, got shape {g.shape}")
    nx = g.shape[0]
    xs = np.flatnonzero(g.any(axis=(1, 2)))
    length = float(xs[-1] - xs[0] + 1)
    if length < 8:
        raise ValueError(f"car is only {length:.0f} voxels long: too coarse to measure")
    z0 = int(np.flatnonzero(g.any(axis=(0, 1)))[0])
    has = g.any(axis=(1, 2))
    top = np.array([np.flatnonzero(g[i].any(axis=0))[-1] + 1 - z0 if has[i] else 0
                    for i in range(nx)], dtype=float)
    width = g.any(axis=2).sum(axis=1).astype(float)
    x = (np.arange(nx) - xs[0] + 0.5) / length       # 0 at the tail, 1 at the nose
    mid = (x > 0.1) & (x < 0.9)
    w = float(np.median(width[mid]))
    h = float(np.percentile(top[mid], 95))
    belt = float(np.median(top[(x > 0.8) & (x < 0.92)]))
    deck = float(np.median(top[(x > 0.03) & (x < 0.12)]))
    roof = mid & (top >= belt + 0.85 * (h - belt))
    rx = x[roof]
    c = g.shape[1] // 2
    strip = g[:, max(c - 2, 0):c + 2]
    sill = [np.flatnonzero(strip[i].any(axis=0))[0] - z0 for i in range(nx)
            if 0.4 < x[i] < 0.6 and strip[i].any()]
    z_gh = min(z0 + int(h) - 2, g.shape[2] - 1)
    gh = [g[i, :, z_gh].sum() for i in np.flatnonzero(roof)]
    return {"w": w / length, "h": h / length, "belt": belt / length, "deck": deck / length,
            "g": float(np.median(sill)) / length if sill else 0.0,
            "roof_f": float(1.0 - rx.max()), "roof_r": float(1.0 - rx.min()),
            "tumble": float(np.median(gh)) / w if gh and w else 1.0}


def fit(profiles: Sequence[Mapping[str, float]],
        leans: Sequence[Sequence[float]] | None = None) -> dict[str, dict[str, tuple[float, ...]]]:
    """A table from measured profiles: per feature (mean, sample sd floored by ``_MIN_SD``)
    and, when the cars' ``leans`` are given, slopes fitted by ridge regression of the
    standardized feature on the leans, shrunk toward ``PRIOR_SLOPES`` with strength ``RIDGE``;
    otherwise the prior slopes. Rounded to 4 decimals, as tables are frozen."""
    if len(profiles) < 2:
        raise ValueError(f"need at least 2 profiles to fit a spread, got {len(profiles)}")
    if leans is not None and len(leans) != len(profiles):
        raise ValueError(f"{len(leans)} lean vectors for {len(profiles)} profiles")
    stats, slopes = {}, {}
    for k in CAR_FEATURES:
        v = np.array([float(p[k]) for p in profiles])
        mean, sd = float(v.mean()), max(float(v.std(ddof=1)), _MIN_SD[k])
        stats[k] = (round(mean, 4), round(sd, 4))
        prior = np.asarray(PRIOR_SLOPES[k], dtype=float)
        if leans is None:
            slopes[k] = tuple(prior)
            continue
        X = np.asarray(leans, dtype=float)
        y = (v - mean) / sd
        beta = np.linalg.solve(X.T @ X + RIDGE * np.eye(X.shape[1]), X.T @ y + RIDGE * prior)
        slopes[k] = tuple(round(float(b), 4) for b in beta)
    return {"stats": stats, "slopes": slopes}
