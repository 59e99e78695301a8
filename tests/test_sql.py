"""Read-only SQL over the store and snapshots."""
from __future__ import annotations

import pytest

from conftest import run_cli
from dataset import snapshot
from dataset.amt_import import import_amt
from dataset.sql import WriteRefused, check_read_only, run_sql
from dataset.store import Store
from test_snapshot import _make_amt


@pytest.fixture
def filled(tmp_path):
    store = Store(tmp_path / "store")
    import_amt(_make_amt(tmp_path / "amt"), store)
    snapshot.create(store, "v1")
    snapshot.create(store, "demo-v1")
    return store


def test_cli_group_by_counts(filled):
    out = run_cli("dataset", "sql", "SELECT class, count(*) AS n FROM objects GROUP BY class "
                  "ORDER BY class", store=filled, check=True).stdout
    lines = [ln.split() for ln in out.strip().splitlines()]
    assert lines == [["class", "n"], ["car", "12"], ["couch", "6"]]


def test_snapshot_tables_by_version_name(filled):
    df = run_sql(filled, 'SELECT count(*) AS n FROM v1.ratings')
    assert df["n"][0] == 360
    df = run_sql(filled, 'SELECT count(DISTINCT object_id) AS n FROM "demo-v1".labels')
    assert df["n"][0] == 18


def test_csv_and_json_output(filled):
    csv_out = run_cli("dataset", "sql", "SELECT class, count(*) AS n FROM objects GROUP BY 1 "
                      "ORDER BY 1", "--csv", store=filled, check=True).stdout
    assert csv_out.splitlines() == ["class,n", "car,12", "couch,6"]
    js = run_cli("dataset", "sql", "SELECT 1 AS x", "--json", store=filled, check=True).stdout
    assert '"x":1' in js.replace(" ", "")


@pytest.mark.parametrize("stmt", [
    "DROP TABLE ratings", "DELETE FROM ratings", "UPDATE objects SET status='rejected'",
    "INSERT INTO annotators VALUES ('x','annotator',now(),'')", "CREATE TABLE t AS SELECT 1",
    "ATTACH 'other.duckdb' AS o", "COPY ratings TO 'out.csv'", "SELECT 1; DROP TABLE ratings",
    "ALTER TABLE ratings RENAME TO r2", "PRAGMA enable_profiling",
])
def test_writes_are_refused(filled, stmt):
    with pytest.raises(WriteRefused, match="refused"):
        check_read_only(stmt)


def test_drop_refused_and_table_still_there(filled):
    before = run_sql(filled, "SELECT count(*) AS n FROM ratings")["n"][0]
    proc = run_cli("dataset", "sql", "DROP TABLE ratings", store=filled)
    assert proc.returncode == 2 and "refused" in proc.stderr and "DROP" in proc.stderr
    assert run_sql(filled, "SELECT count(*) AS n FROM ratings")["n"][0] == before == 360


def test_bad_query_is_a_clear_error(filled):
    proc = run_cli("dataset", "sql", "SELECT * FROM nope", store=filled)
    assert proc.returncode == 1 and "nope does not exist" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = run_cli("dataset", "sql", "SELEC 1", store=filled)
    assert proc.returncode == 1 and "does not parse" in proc.stderr
