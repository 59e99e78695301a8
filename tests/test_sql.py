"""Read-only SQL over the store and snapshots."""
from __future__ import annotations

import re

import pytest

from conftest import run_cli
from dataset import snapshot
from dataset.sources.amt import import_amt
from dataset.snapshot.sql import WriteRefused, check_read_only, query, run_sql
from dataset.core.store import Store
from test_snapshot import _make_amt


def _filled(root):
    store = Store(root / "store")
    import_amt(_make_amt(root / "amt"), store)
    snapshot.create(store, "v1")
    snapshot.create(store, "demo-v1")
    return store


@pytest.fixture
def filled(tmp_path):
    return _filled(tmp_path)


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    """One store for the attacks that must leave it unchanged (each test checks it did)."""
    return _filled(tmp_path_factory.mktemp("attacked"))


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
def test_writes_are_refused(attacked, stmt):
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


# -- the console as a hostile user sees it ---------------------------------------------------

def _labels_file(store):
    return store.snapshots_dir / "demo-v1" / "labels.parquet"


@pytest.mark.parametrize("stmt", [
    "EXPLAIN ANALYZE COPY (SELECT 1 AS x) TO '{labels}' (FORMAT parquet)",
    "EXPLAIN ANALYZE COPY (SELECT 1 AS x) TO '{labels}' (FORMAT parquet, USE_TMP_FILE false)",
    "EXPLAIN ANALYZE COPY (SELECT * FROM ratings) TO '{tmp}/x.parquet'",
    "explain   analyze\tDELETE FROM ratings",
    "EXPLAIN (ANALYZE, FORMAT json) COPY (SELECT 1) TO '{tmp}/y.csv'",
    "EXPLAIN COPY (SELECT 1) TO '{tmp}/z.csv'",
    "EXPLAIN /* a comment */ ANALYZE COPY (SELECT 1) TO '{tmp}/x.csv'",
    "EXPLAIN ANALYZE WITH x AS (DELETE FROM ratings RETURNING *) SELECT * FROM x",
])
def test_explain_of_a_write_is_refused_and_writes_nothing(attacked, tmp_path, stmt):
    labels = _labels_file(attacked)
    before = labels.read_bytes()
    with pytest.raises(WriteRefused, match="refused"):
        query(attacked, stmt.format(labels=labels, tmp=tmp_path))
    assert labels.read_bytes() == before
    assert not list(tmp_path.glob("[xyz].*"))
    assert snapshot.load("demo-v1", attacked).version == "demo-v1"  # still verifies


def test_cli_explain_analyze_copy_over_a_snapshot_is_refused(filled):
    labels = _labels_file(filled)
    before = labels.read_bytes()
    proc = run_cli("dataset", "sql", f"EXPLAIN ANALYZE COPY (SELECT 1 AS x) TO '{labels}' "
                   "(FORMAT parquet)", store=filled)
    assert proc.returncode == 2 and "refused" in proc.stderr and "COPY" in proc.stderr
    assert labels.read_bytes() == before


def test_explain_of_a_read_still_works(filled):
    plan = run_sql(filled, "EXPLAIN SELECT * FROM ratings")["explain_value"][0]
    assert "Seq Scan" in plan and "ratings" in plan
    plan = run_sql(filled, "EXPLAIN ANALYZE SELECT count(*) FROM v1.ratings")["explain_value"][0]
    assert "Total Time" in plan


@pytest.mark.parametrize("stmt", [
    "WITH x AS (DELETE FROM ratings RETURNING *) SELECT count(*) FROM x",
    "WITH a AS (SELECT 1), b AS (UPDATE objects SET status = 'rejected' RETURNING *) SELECT * FROM b",
    "SELECT * FROM (WITH z AS (INSERT INTO annotators VALUES ('x','annotator',now(),'') "
    "RETURNING *) SELECT * FROM z)",
    "WITH x AS MATERIALIZED (DELETE FROM sentences RETURNING *) SELECT 1",
])
def test_writes_hidden_in_a_cte_are_refused_by_the_check(attacked, stmt):
    with pytest.raises(WriteRefused, match="refused"):
        check_read_only(stmt)
    with pytest.raises(WriteRefused, match="DELETE|UPDATE|INSERT"):
        query(attacked, stmt)
    assert run_sql(attacked, "SELECT count(*) AS n FROM ratings")["n"][0] == 360


@pytest.mark.parametrize("stmt", [
    "SELECT content FROM read_text('/etc/shadow')",
    "SELECT content FROM read_text('/etc/passwd')",
    "SELECT * FROM read_csv('/etc/passwd')",
    "SELECT * FROM read_csv_auto('/etc/hostname')",
    "SELECT * FROM glob('/root/*')",
    "SELECT * FROM glob('{store}/**')",
    "SELECT * FROM read_blob('/etc/hostname')",
    "SELECT * FROM '{outside}'",
    "SELECT * FROM read_parquet('{outside_parquet}')",
    "SELECT * FROM read_json('{store}/snapshots/v1/manifest.json')",
    "SELECT content FROM read_text('{store}/snapshots/v1/manifest.json')",
    "SELECT * FROM read_blob('{blob}')",
    "SELECT * FROM read_text('{repo}/README.md')",
    "ATTACH '{tmp}/other.duckdb' AS o",
    "SELECT * FROM read_parquet('https://example.com/x.parquet')",
    "SET enable_external_access = true",
    "RESET lock_configuration",
    "INSTALL httpfs",
    "LOAD httpfs",
])
def test_console_reads_nothing_outside_the_stores_tables(attacked, tmp_path, stmt):
    import duckdb
    from conftest import REPO
    outside = tmp_path / "secret.csv"
    outside.write_text("secret\nhunter2\n")
    outside_parquet = tmp_path / "secret.parquet"
    duckdb.sql(f"COPY (SELECT 'hunter2' AS secret) TO '{outside_parquet}' (FORMAT parquet)")
    blob = attacked.blobs_dir / "ab" / ("ab" + "0" * 62)
    blob.parent.mkdir(parents=True, exist_ok=True)
    blob.write_bytes(b"hunter2")
    stmt = stmt.format(store=attacked.root, outside=outside, outside_parquet=outside_parquet,
                       tmp=tmp_path, blob=blob, repo=REPO)
    with pytest.raises((WriteRefused, duckdb.Error)) as err:
        query(attacked, stmt)
    assert re.search("refused|disabled by configuration|configuration has been locked",
                     str(err.value)), err.value
    assert "hunter2" not in str(err.value)
    # and the store's own tables and snapshots still answer
    assert query(attacked, "SELECT count(*) FROM ratings")[1] == [(360,)]
    assert query(attacked, "SELECT count(*) FROM v1.ratings")[1] == [(360,)]


def test_cli_read_of_a_system_file_is_refused(filled):
    # read_text is refused by name before anything runs (issue 26.1: no file readers at all) ...
    proc = run_cli("dataset", "sql", "SELECT content FROM read_text('/etc/passwd')", store=filled)
    assert proc.returncode == 2 and "read_text is not available" in proc.stderr
    assert "root:" not in proc.stdout and "Traceback" not in proc.stderr
    # ... and DuckDB's own file fence still holds for the functions that may run
    proc = run_cli("dataset", "sql", "SELECT * FROM read_parquet('/etc/passwd')", store=filled)
    assert proc.returncode == 1 and "disabled by configuration" in proc.stderr
    assert "root:" not in proc.stdout and "Traceback" not in proc.stderr


def test_result_tables_answer_and_symlinks_out_are_not_followed(filled, tmp_path):
    import duckdb
    table = filled.root / "tables" / "results" / "beo_metrics"
    table.mkdir(parents=True)
    for run, value in (("r1", 0.5), ("r2", 0.75)):
        duckdb.sql(f"COPY (SELECT '{run}' AS run_id, 'view-transfer' AS condition, "
                   f"{value} AS value) TO '{table / (run + '.parquet')}' (FORMAT parquet)")
    secret = tmp_path / "secret.parquet"
    duckdb.sql(f"COPY (SELECT 'hunter2' AS run_id, 'view-transfer' AS condition, 9.0 AS value) "
               f"TO '{secret}' (FORMAT parquet)")
    (table / "r3.parquet").symlink_to(secret)
    df = run_sql(filled, "SELECT run_id, value FROM results.beo_metrics "
                         "WHERE condition = 'view-transfer' ORDER BY run_id")
    assert list(df.run_id) == ["r1", "r2"] and list(df.value) == [0.5, 0.75]
    with pytest.raises(Exception, match="disabled by configuration"):
        run_sql(filled, f"SELECT * FROM read_parquet('{table / 'r3.parquet'}')")


README_QUERIES = [
    "SELECT class, count(*) FROM objects GROUP BY class",
    "SELECT attribute, avg(label) FROM v3.labels GROUP BY 1",
    "SELECT * FROM results.beo_metrics WHERE condition = 'view-transfer'",
    'SELECT count(*) FROM "demo-v1".ratings',
    "SELECT * FROM v3.labels",
    "SHOW TABLES", "DESCRIBE ratings", "SUMMARIZE v3.ratings", "PRAGMA show_tables",
    "PRAGMA table_info('objects')", "SELECT * FROM snapshots",
    "WITH m AS (SELECT object_id, avg(value) AS v FROM ratings GROUP BY 1) SELECT count(*) FROM m",
    "SELECT version FROM snapshots UNION ALL SELECT 'x'",
]


def test_documented_queries_still_answer(filled):
    import duckdb
    snapshot.create(filled, "v3")
    table = filled.root / "tables" / "results" / "beo_metrics"
    table.mkdir(parents=True)
    duckdb.sql(f"COPY (SELECT 'r1' AS run_id, 'view-transfer' AS condition, 0.5 AS value) "
               f"TO '{table / 'r1.parquet'}' (FORMAT parquet)")
    for q in README_QUERIES:
        proc = run_cli("dataset", "sql", q, "--csv", store=filled)
        assert proc.returncode == 0, (q, proc.stderr)
        assert len(proc.stdout.splitlines()) >= 2, q


def test_broken_and_colliding_snapshots_do_not_break_the_console(filled):
    """Names that collide with a catalog (or differ only in case) and a corrupt manifest."""
    import json
    import shutil
    src = filled.snapshots_dir / "v1"
    for name in ("V1", "store", "results", "memory", "main", "system", "temp"):
        shutil.copytree(src, filled.snapshots_dir / name)  # as an older version allowed
        path = filled.snapshots_dir / name / "manifest.json"
        m = json.loads(path.read_text())
        m["version"], m["created_at"] = name, "2999-01-01T00:00:00+00:00"  # made after v1
        path.write_text(json.dumps(m))
    (filled.snapshots_dir / "demo-v1" / "manifest.json").write_text("")  # corrupt
    notes: list[str] = []
    cols, rows = query(filled, "SELECT count(*) FROM v1.ratings", notes)
    assert rows == [(360,)]
    assert query(filled, "SELECT count(*) FROM objects")[1] == [(18,)]
    text = "\n".join(notes)
    assert "'demo-v1' is broken" in text and "manifest.json" in text
    for name in ("V1", "store", "results", "memory", "main", "system", "temp"):
        assert f"snapshot {name!r} is not reachable in SQL" in text
    proc = run_cli("dataset", "sql", "SELECT count(*) AS n FROM v1.labels", store=filled)
    assert proc.returncode == 0 and "demo-v1" in proc.stderr, proc.stderr


def test_26_7_sql_csv_neutralizes_formula_leading_cells(filled):
    sql = ("SELECT '=HYPERLINK(\"http://evil.example\",\"x\")' AS \"=head\", '+cmd|'' /C calc''!A0' "
           "AS b, '=1+1' AS id, '@SUM(A1)' AS c, '-2+3' AS d, -3 AS n, 'plain' AS e")
    out = run_cli("dataset", "sql", sql, "--csv", store=filled, check=True).stdout
    import csv
    import io
    header, row = list(csv.reader(io.StringIO(out)))
    assert header == ["'=head", "b", "id", "c", "d", "n", "e"]
    assert row == ["'=HYPERLINK(\"http://evil.example\",\"x\")", "'+cmd|' /C calc'!A0", "'=1+1",
                   "'@SUM(A1)", "'-2+3", "-3", "plain"]  # a number stays a number


def test_26_7_sql_output_never_prints_raw_ansi_escapes(filled):
    sql = "SELECT 'a' || chr(27) || ']0;owned' || chr(7) || chr(27) || '[31mred' AS \"t\x1b[2J\", 1 AS n"
    for flags in ([], ["--csv"], ["--json"]):
        proc = run_cli("dataset", "sql", sql, *flags, store=filled, check=True)
        assert "\x1b" not in proc.stdout and "\x07" not in proc.stdout, flags
        assert "red" in proc.stdout
    table = run_cli("dataset", "sql", sql, store=filled, check=True).stdout
    assert "a\\x1b]0;owned\\x07\\x1b[31mred" in table  # shown, visibly, as escapes
