"""Agreement statistics against an independent computation straight from the CSV files."""
from __future__ import annotations

import csv

import krippendorff
import numpy as np
import pandas as pd
import pytest

from dataset.snapshot.agreement import compute_and_store
from annotation.binarize import binarize
from conftest import AMT_DIR, require_shared, run_cli
from dataset.sources.amt import import_amt
from dataset.core.schema import load_schema
from dataset.core.store import Store


@pytest.fixture(scope="module")
def agreement(tmp_path_factory):
    require_shared(AMT_DIR)
    store = Store(tmp_path_factory.mktemp("agr") / "store")
    import_amt(AMT_DIR, store)
    return store, compute_and_store(store)


def _csv_ratings(prefix: str) -> dict[str, list[list[int]]]:
    by_object: dict[str, list[list[int]]] = {}
    for split in ("train", "dev", "test"):
        with open(AMT_DIR / f"{prefix}_{split}.csv", newline="") as f:
            for row in csv.reader(f):
                by_object.setdefault(row[0], []).append([int(x) for x in row[1:7]])
    return by_object


@pytest.mark.parametrize("cls", ["couch", "car", "airplane"])
def test_alpha_matches_direct_krippendorff(agreement, cls):
    _, table = agreement
    oc = load_schema()[cls]
    by_object = _csv_ratings(oc.amt_file_prefix)
    width = max(len(v) for v in by_object.values())
    for j, attr in enumerate(oc.attributes):
        # units as columns, coders as rows, padded with NaN (independent of the store's code)
        data = np.full((width, len(by_object)), np.nan)
        for u, rows in enumerate(by_object.values()):
            for c, r in enumerate(rows):
                data[c, u] = r[j]
        row = table[(table["class"] == cls) & (table["attribute"] == attr.name)].iloc[0]
        for level in ("ordinal", "interval"):
            expected = krippendorff.alpha(reliability_data=data, level_of_measurement=level)
            assert abs(row[f"alpha_{level}"] - expected) < 1e-9, (cls, attr.name, level)
        values = np.array([r[j] for rows in by_object.values() for r in rows], dtype=float)
        assert abs(row["mean"] - values.mean()) < 1e-9
        assert abs(row["std"] - values.std(ddof=1)) < 1e-9
        means = np.array([np.mean([r[j] for r in rows]) for rows in by_object.values()])
        assert abs(row["share_mean_3"] - np.mean(means == 3)) < 1e-9
        assert abs(row["share_label_1"] - np.mean(means[means != 3] > 3)) < 1e-9


def test_agreement_is_a_store_table(agreement):
    store, table = agreement
    stored = store.df("SELECT * FROM agreement ORDER BY class, attribute")
    assert len(stored) == 18
    stats = store.df("SELECT count(*) AS n FROM object_stats").iloc[0, 0]
    assert stats == 8699 * 6


def test_cli_prints_table_for_one_class(agreement):
    store, _ = agreement
    proc = run_cli("annotation", "agreement", "--class", "couch", store=store, check=True)
    assert "straight_bent" in proc.stdout and "alpha_ordinal" in proc.stdout
    assert "airplane" not in proc.stdout
    bad = run_cli("annotation", "agreement", "--class", "boat", store=store)
    assert bad.returncode == 2 and "unknown class 'boat'" in bad.stderr


def test_binarize_rules():
    stats = pd.DataFrame({"object_id": ["a", "b", "c", "d"], "attribute": ["x"] * 4,
                          "mean": [3.4, 2.6, 3.0, 3.0]})
    drop = binarize(stats, "drop")
    assert drop[["object_id", "label"]].values.tolist() == [["a", 1], ["b", 0]]
    r1 = binarize(stats, "random", seed=1)
    assert r1["label"].tolist()[:2] == [1, 0] and r1["tie"].tolist() == [False, False, True, True]
    assert r1.equals(binarize(stats.iloc[::-1].reset_index(drop=True), "random", seed=1)
                     .sort_values("object_id").reset_index(drop=True))
    seeds = {tuple(binarize(stats, "random", seed=s)["label"]) for s in range(20)}
    assert len(seeds) > 1  # ties really depend on the seed
    with pytest.raises(ValueError, match="tie rule"):
        binarize(stats, "coin")


def test_agreement_of_no_ratings_is_an_empty_table_with_its_columns(tmp_path):
    """Regression: a snapshot without ratings wrote a Parquet file with no columns, and the SQL
    console then failed for the whole store ("Need at least one non-root column")."""
    import duckdb
    import pandas as pd

    from annotation.agreement import AGREEMENT_COLUMNS, agreement_table
    empty = pd.DataFrame({"object_id": [], "class": [], "attribute": [], "value": []})
    table = agreement_table(empty)
    assert table.empty and tuple(table.columns) == AGREEMENT_COLUMNS
    path = tmp_path / "agreement.parquet"
    table.to_parquet(path)
    assert duckdb.sql(f"SELECT count(*) FROM '{path}'").fetchall() == [(0,)]
