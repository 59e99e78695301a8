"""Split assignment: deterministic, stratified by class, stable as objects arrive."""
from __future__ import annotations

import pandas as pd

from dataset.curation.splits import assign


def _objs(cls, n, start=0):
    return pd.DataFrame({"object_id": [f"{cls}{i}" for i in range(start, start + n)],
                         "class": cls})


EMPTY = pd.DataFrame(columns=["object_id", "class", "split"])


def test_stratified_70_15_15():
    new = pd.concat([_objs("car", 100), _objs("couch", 40)])
    out = assign(new, EMPTY).merge(new, on="object_id")
    counts = out.groupby(["class", "split"]).size().to_dict()
    assert counts[("car", "train")] == 70 and counts[("car", "dev")] == 15
    assert counts[("couch", "train")] == 28 and counts[("couch", "dev")] == 6
    assert counts[("couch", "test")] == 6


def test_deterministic_and_seeded():
    new = _objs("car", 60)
    a, b = assign(new, EMPTY, seed=3), assign(new.iloc[::-1], EMPTY, seed=3)
    assert a.sort_values("object_id").equals(b.sort_values("object_id"))
    c = assign(new, EMPTY, seed=4)
    assert not a.sort_values("object_id").reset_index(drop=True).equals(
        c.sort_values("object_id").reset_index(drop=True))


def test_new_objects_fill_targets_without_moving_old_ones():
    first = assign(_objs("car", 50), EMPTY)
    existing = first.assign(**{"class": "car"})
    second = assign(_objs("car", 50, start=50), existing)
    assert set(second["object_id"]).isdisjoint(first["object_id"])
    total = pd.concat([first, second])["split"].value_counts().to_dict()
    assert total == {"train": 70, "dev": 15, "test": 15}
