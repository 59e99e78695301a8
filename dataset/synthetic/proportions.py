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

Only the means and spreads are fitted; which rating moves which feature, and in which direction,
comes from the generator's own score mapping (six real cars cannot support fitted slopes).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

#: Features of ``car_profile``, as fractions of the car's length (tumble: of its width).
CAR_FEATURES = ("w", "h", "belt", "deck", "g", "roof_f", "roof_r", "tumble")

#: Floors on the fitted spreads: a feature that happens to agree on a few cars still varies.
_MIN_SD = {"w": 0.015, "h": 0.02, "belt": 0.015, "deck": 0.03, "g": 0.008, "roof_f": 0.03,
           "roof_r": 0.04, "tumble": 0.04}

#: Frozen tables. ``real-cars-v1``: ``fit`` over ``car_profile`` of the six real cars in
#: ../shared/real (four ShapeNet v2 cars, two via their solid binvox, two remeshed cars), all in
#: the AMT train split, at 64^3: IN-SAMPLE for those six cars (the proxy-realism study reports a
#: leave-one-out figure next to it). Recomputed by ``python -m evaluation.studies.proxy_realism``.
TABLES: dict[str, dict[str, tuple[float, float]]] = {
    "real-cars-v1": {
        "w": (0.4323, 0.0235), "h": (0.3385, 0.0491), "belt": (0.2135, 0.0352),
        "deck": (0.3021, 0.071), "g": (0.0286, 0.0183), "roof_f": (0.4167, 0.0554),
        "roof_r": (0.8333, 0.0781), "tumble": (0.6982, 0.0549),
    },
}

#: The table ``realism="real"`` means, per class (``build-amt-proxy`` asks for it). Classes
#: without one (no real couch is at hand; one real airplane gives no spread and no holdout)
#: keep their procedural proportions.
DEFAULT_TABLES = {"car": "real-cars-v1"}


def table(name: str) -> dict[str, tuple[float, float]]:
    """A registered table, by name; a clear error for an unknown one."""
    if name not in TABLES:
        raise KeyError(f"unknown proportion table {name!r}; known: {sorted(TABLES)}")
    return TABLES[name]


def register(name: str, stats: Mapping[str, Sequence[float]]) -> None:
    """Add a table (e.g. a leave-one-out fit) under a new name; existing names are immutable."""
    if name in TABLES:
        raise ValueError(f"proportion table {name!r} exists and is never redefined")
    missing = set(CAR_FEATURES) - set(stats)
    if missing:
        raise ValueError(f"table {name!r} lacks features {sorted(missing)}")
    clean = {}
    for k in CAR_FEATURES:
        mean, sd = (float(x) for x in stats[k])
        if not (np.isfinite(mean) and np.isfinite(sd) and sd >= 0):
            raise ValueError(f"table {name!r}: feature {k!r} needs a finite mean and sd >= 0")
        clean[k] = (mean, sd)
    TABLES[name] = clean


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


def fit(profiles: Sequence[Mapping[str, float]]) -> dict[str, tuple[float, float]]:
    """Per-feature (mean, sample sd floored by ``_MIN_SD``) over measured profiles, rounded."""
    if len(profiles) < 2:
        raise ValueError(f"need at least 2 profiles to fit a spread, got {len(profiles)}")
    out = {}
    for k in CAR_FEATURES:
        v = np.array([float(p[k]) for p in profiles])
        out[k] = (round(float(v.mean()), 4), round(max(float(v.std(ddof=1)), _MIN_SD[k]), 4))
    return out
