"""Issue 26, points 1, 2 and 9 (the console's half): no secret is reachable from any SQL console,
every console query is bounded in time and memory, and PRAGMA/PIVOT get the right answer.

Every attack runs against both entries: the command line (`python -m dataset sql`, in process
and, for a few, as a real subprocess) and the app's service layer (`app.services.run_query`).
"""
from __future__ import annotations

import time

import duckdb
import pytest

from conftest import run_cli
from dataset.core import accounts, credentials
from dataset.core.store import Store
from dataset.snapshot import sql as console
from dataset.snapshot.sql import WriteRefused
from test_sql import _filled

PASSWORD = "correct-horse-battery"

# (SQL with {db} = store.duckdb, {secrets} = the credentials file, {root} = the store; the
# answer the console must give: "refused" before anything runs, or "error" from DuckDB itself)
SECRET_BYPASSES = [
    ("SELECT * FROM curator_credentials", "refused"),
    ('SELECT * FROM store.main."Curator_Credentials"', "refused"),
    ("SELECT * FROM query_table('curator_' || 'credentials')", "refused"),
    ("SELECT * FROM query('SELECT * FROM curator_' || 'credentials')", "refused"),
    ("SELECT * FROM query_table(chr(99) || 'urator_credentials')", "refused"),
    ('SELECT * FROM "query_table"(\'annotators\')', "refused"),
    ("SELECT * FROM system.main.QUERY_TABLE('annotators')", "refused"),
    ("EXPLAIN ANALYZE SELECT * FROM query_table('curator_credentials')", "refused"),
    ("WITH x AS (SELECT * FROM query('SELECT 1')) SELECT * FROM x", "refused"),
    ("SELECT (SELECT count(*) FROM query_table('annotators'))", "refused"),
    ("SELECT list_transform([1], x -> (SELECT count(*) FROM query_table('annotators')))",
     "refused"),
    ("SELECT * FROM (FROM query_table('annotators'))", "refused"),
    ("SELECT 1; SELECT * FROM query_table('annotators')", "refused"),
    ("DESCRIBE SELECT * FROM query_table('annotators')", "refused"),
    ("PIVOT annotators ON role USING first((SELECT count(*) FROM query_table('annotators')))",
     "refused"),
    ("UNPIVOT (SELECT * FROM read_blob('{db}')) ON COLUMNS(*) INTO NAME k VALUE v", "refused"),
    ("SELECT * FROM range(3) t, LATERAL (SELECT * FROM read_blob('{db}'))", "refused"),
    ('SELECT * FROM "store.duckdb"', "refused"),
    ("SELECT * FROM read_blob('{db}')", "refused"),
    ("SELECT * FROM read_blob('{db}.wal')", "refused"),
    ("SELECT * FROM read_text('{db}')", "refused"),
    ("SELECT * FROM read_csv('{db}', columns = {{'a': 'VARCHAR'}}, sep = chr(1))", "refused"),
    ("SELECT * FROM sniff_csv('{db}')", "refused"),
    ("SELECT * FROM read_duckdb('{db}', table_name = 'annotators')", "refused"),
    ("SELECT * FROM '{db}'", "refused"),
    ("SELECT * FROM 'store.duckdb'", "refused"),
    ("SUMMARIZE SELECT * FROM read_blob('{db}')", "refused"),
    ("SELECT * FROM read_blob('{secrets}')", "refused"),
    ("SELECT * FROM read_text('{secrets}')", "refused"),
    ("SELECT * FROM glob('{root}/secrets/*')", "refused"),
    ("SELECT * FROM sqlite_scan('{secrets}', 'credentials')", "refused"),
    ("SELECT * FROM '{secrets}'", "refused"),
    ("SELECT * FROM 'secrets/credentials.sqlite'", "refused"),
    ("SELECT * FROM json_execute_serialized_sql(json_serialize_sql("
     "'SELECT * FROM annotators'))", "refused"),
    ("SELECT * FROM histogram(annotators, role)", "refused"),
    ("ATTACH '{secrets}' AS s (TYPE sqlite)", "refused"),
    ("SELECT * FROM read_parquet('{secrets}')", "error"),    # not an allowed path
    ("SELECT * FROM parquet_scan('{db}')", "error"),         # allowed path, not Parquet
    ("SELECT * FROM pragma_table_info('curator_credentials')", "error"),  # no such table
    ("PRAGMA table_info('curator_credentials')", "error"),
    ("SELECT * FROM curator_credentiaｌs", "error"),         # a full-width letter: no such table
]
# Listings that answer, but must not show a credentials table or a hash.
SECRET_LISTINGS = [
    "SELECT * FROM duckdb_tables()",
    "SELECT * FROM duckdb_columns()",
    "SELECT * FROM information_schema.tables",
    "SELECT * FROM information_schema.columns",
    "PRAGMA show_tables",
    "SHOW ALL TABLES",
]


@pytest.fixture(scope="module")
def secret_store(tmp_path_factory):
    """A store with snapshots and a curator: (store, salt, hash)."""
    store = _filled(tmp_path_factory.mktemp("secrets"))
    accounts.add_curator(store, "alice", PASSWORD)
    salt, digest = credentials.get(store.root, "alice")[:2]
    return store, salt, digest


def _sql(template: str, store: Store) -> str:
    return template.format(db=store.db_path, secrets=credentials.credentials_path(store.root),
                           root=store.root)


def _cli(store: Store, sql: str, capsys, *flags: str) -> tuple[int, str]:
    """`python -m dataset sql` in this process: (exit code, stdout + stderr)."""
    from dataset.__main__ import main
    code = main(["--store", str(store.root), "sql", sql, *flags])
    out = capsys.readouterr()
    return code, out.out + out.err


def _app(store: Store, sql: str):
    from app import services
    return services.run_query(services.open_store(store.root), sql)


@pytest.mark.parametrize("template,answer", SECRET_BYPASSES)
def test_26_1_no_console_bypass_reaches_the_credentials(secret_store, template, answer, capsys):
    store, salt, digest = secret_store
    sql = _sql(template, store)
    with pytest.raises(WriteRefused if answer == "refused" else duckdb.Error) as err:
        console.query(store, sql)
    assert salt not in str(err.value) and digest not in str(err.value)
    code, out = _cli(store, sql, capsys)
    assert code == (2 if answer == "refused" else 1), out
    assert salt not in out and digest not in out
    with pytest.raises(ValueError if answer == "refused" else (ValueError, duckdb.Error)) as err:
        _app(store, sql)  # the app calls DuckDB's own file refusal a refusal too
    assert salt not in str(err.value) and digest not in str(err.value)
    if answer == "refused":
        assert "refused" in str(err.value)


@pytest.mark.parametrize("sql", SECRET_LISTINGS)
def test_26_1_catalog_listings_show_no_credentials(secret_store, sql, capsys):
    store, salt, digest = secret_store
    columns, rows = console.query(store, sql)
    text = repr(rows).lower()
    assert rows and "credential" not in text and salt not in text and digest not in text
    code, out = _cli(store, sql, capsys, "--csv")
    assert code == 0 and "credential" not in out.lower()
    df, _ = _app(store, sql)
    assert "credential" not in df.to_csv().lower()


def test_26_1_the_cli_console_shows_no_credentials_table(secret_store):
    store, salt, digest = secret_store
    for sql in ["SELECT * FROM curator_credentials",
                f"SELECT * FROM read_blob('{store.db_path}')"]:
        proc = run_cli("dataset", "sql", sql, store=store)
        assert proc.returncode == 2 and "refused" in proc.stderr
        assert salt not in proc.stdout + proc.stderr and digest not in proc.stdout + proc.stderr
    assert digest.encode() not in store.db_path.read_bytes()
    assert accounts.sign_in_curator(store, "alice", PASSWORD).is_curator  # sign-in still works


def _legacy(root):
    """An old store whose store.duckdb still holds a curator_credentials table with a hash."""
    store = Store(root)
    accounts.add_curator(store, "alice", PASSWORD)
    salt, digest = credentials.get(root, "alice")[:2]
    credentials.credentials_path(root).unlink()
    con = duckdb.connect(str(store.db_path))
    con.execute("CREATE TABLE curator_credentials (annotator_id VARCHAR, algorithm VARCHAR, salt "
                "VARCHAR, password_hash VARCHAR, n INTEGER, r INTEGER, p INTEGER, dklen INTEGER, "
                "created_at TIMESTAMP, updated_at TIMESTAMP)")
    con.execute("INSERT INTO curator_credentials VALUES ('alice', 'scrypt', ?, ?, 16384, 8, 1, 32, "
                "now(), now())", [salt, digest])
    con.close()
    return Store(root), salt, digest


def test_26_1_an_old_store_opened_by_the_console_first_loses_its_credentials_table(tmp_path):
    store, salt, digest = _legacy(tmp_path / "old")
    columns, rows = console.query(store, "SELECT table_name FROM duckdb_tables()")
    assert "curator_credentials" not in {r[0] for r in rows}
    assert digest.encode() not in store.db_path.read_bytes()
    assert accounts.sign_in_curator(store, "alice", PASSWORD).is_curator


def test_26_1_the_console_refuses_a_store_whose_credentials_cannot_be_moved(tmp_path, monkeypatch):
    store, salt, digest = _legacy(tmp_path / "old")

    def cannot(*args, **kwargs):
        raise OSError("read-only file system")
    monkeypatch.setattr(credentials, "migrate", cannot)
    with pytest.raises(WriteRefused, match="still holds curator credentials"):
        # forked, so that the query's process has this process's patched `migrate`
        console.query(store, "SELECT * FROM annotators", start="fork")


# --------------------------------------------------------------------------- point 2: limits

def test_26_2_the_memory_limit_stops_a_huge_string_agg(secret_store, capsys):
    store, _, _ = secret_store
    sql = "SELECT length(string_agg(repeat('x', 1000000), '')) FROM range(3000)"  # ~3 GB
    start = time.monotonic()
    with pytest.raises(console.QueryLimitError, match=r"more than 1GB of memory \(limit \$GBEO_APP_SQL_MEMORY"):
        _app(store, sql)
    code, out = _cli(store, sql, capsys, "--memory-limit", "300MB")
    assert code == 1 and "query stopped: it needs more than 300MB of memory (limit --memory-limit" \
        in out
    assert time.monotonic() - start < 30


@pytest.mark.parametrize("sql", [
    "WITH RECURSIVE r(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM r) SELECT count(*) FROM r",
    "SELECT count(*) FROM ratings a, ratings b, ratings c, ratings d",
])
def test_26_2_the_timer_stops_endless_and_huge_queries(secret_store, sql, capsys, monkeypatch):
    store, _, _ = secret_store
    start = time.monotonic()
    code, out = _cli(store, sql, capsys, "--timeout", "1.5")
    assert code == 1 and "query stopped after 1.5 s (limit --timeout" in out
    assert time.monotonic() - start < 10
    monkeypatch.setenv("GBEO_APP_SQL_TIMEOUT", "1")
    start = time.monotonic()
    with pytest.raises(console.QueryLimitError, match=r"query stopped after 1 s \(limit \$GBEO_APP_SQL_TIMEOUT"):
        _app(store, sql)
    assert time.monotonic() - start < 10


def test_26_2_limit_defaults_the_app_tighter_and_bad_values_named(monkeypatch, capsys, secret_store):
    for var in ("GBEO_SQL_TIMEOUT", "GBEO_SQL_MEMORY", "GBEO_APP_SQL_TIMEOUT", "GBEO_APP_SQL_MEMORY"):
        monkeypatch.delenv(var, raising=False)
    cli, app = console.limits("cli"), console.limits("app")
    assert (cli.seconds, cli.memory, app.seconds, app.memory) == (300.0, "4GB", 10.0, "1GB")
    monkeypatch.setenv("GBEO_SQL_TIMEOUT", "42")
    assert console.limits("cli").seconds == 42 and console.limits("cli", 7).seconds == 7
    for bad in [0, -1, float("nan"), float("inf")]:
        with pytest.raises(ValueError, match="--timeout"):
            console.Limits(bad, "1GB")
    with pytest.raises(ValueError, match="--memory-limit"):
        console.Limits(5, "1GB; SET lock_configuration = false")
    store, _, _ = secret_store
    code, out = _cli(store, "SELECT 1", capsys, "--memory-limit", "lots")
    assert code == 2 and "must be a size" in out  # refused before anything runs (exit 2)
    monkeypatch.setenv("GBEO_APP_SQL_TIMEOUT", "soon")
    with pytest.raises(ValueError, match="GBEO_APP_SQL_TIMEOUT"):
        _app(store, "SELECT 1")


def test_26_2_settings_do_not_show_the_servers_folders(secret_store, capsys):
    store, _, _ = secret_store
    for sql in ["SELECT * FROM duckdb_settings()", "SELECT current_setting('home_directory')",
                "SELECT * FROM duckdb_extensions()", "SELECT * FROM pg_catalog.pg_settings",
                "FROM duckdb_logs"]:
        with pytest.raises(WriteRefused, match="not available"):
            console.query(store, sql)
        code, out = _cli(store, sql, capsys)
        assert code == 2, out
    # and the session's own values are neutral even where a setting can be reached
    with console._session(store, "SELECT 1", None) as con:
        values = dict(con.execute("SELECT name, value FROM duckdb_settings()").fetchall())
    import os
    home = os.path.expanduser("~")
    for name in ("home_directory", "secret_directory", "temp_directory", "extension_directory"):
        assert home not in str(values.get(name, "")), (name, values.get(name))


def test_26_2_a_huge_result_is_stopped_by_the_memory_limit_not_the_machine(secret_store, capsys):
    import resource
    store, _, _ = secret_store
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    code, out = _cli(store, "SELECT * FROM range(50000000)", capsys, "--memory-limit", "200MB")
    assert code == 1 and "its result needs more than 200MB of memory" in out
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 1000  # the whole result as Python tuples would be about 4.6 GB


def test_26_2_the_app_keeps_only_the_rows_it_shows(secret_store):
    store, _, _ = secret_store
    df, total = _app(store, "SELECT * FROM range(3000000)")
    assert len(df) == 1000 and total == 3_000_000


# ------------------------------------------------------------------ point 9: PRAGMA and PIVOT

@pytest.mark.parametrize("sql", ["PRAGMA /*x*/ show_tables", "/* why */ PRAGMA show_tables",
                                 "PRAGMA -- the tables\n show_tables", "PRAGMA show_tables /* c */;"])
def test_26_9_pragma_with_comments_is_read_as_the_pragma_it_is(secret_store, sql, capsys):
    store, _, _ = secret_store
    columns, rows = console.query(store, sql)
    assert ("ratings",) in rows
    code, out = _cli(store, sql, capsys)
    assert code == 0 and "ratings" in out
    with pytest.raises(WriteRefused, match="only the read-only PRAGMAs"):
        console.query(store, "PRAGMA /* x */ enable_profiling")


def test_26_9_pivot_without_values_runs_as_the_read_it_is(secret_store, capsys):
    store, _, _ = secret_store
    sql = "PIVOT (SELECT object_id, attribute, value FROM ratings) ON attribute USING avg(value)"
    columns, rows = console.query(store, sql)
    with store.read() as con:
        attributes = {a for (a,) in con.execute("SELECT DISTINCT attribute FROM ratings").fetchall()}
        n_objects = con.execute("SELECT count(DISTINCT object_id) FROM ratings").fetchone()[0]
    assert set(columns) == {"object_id"} | attributes and len(rows) == n_objects
    code, out = _cli(store, "SELECT * FROM (PIVOT ratings ON attribute USING count(*) "
                            "GROUP BY object_id) LIMIT 2", capsys, "--csv")
    assert code == 0 and len(out.strip().splitlines()) == 3, out
    df, total = _app(store, "PIVOT (SELECT attribute, batch FROM ratings) "
                            "ON attribute || '_' || batch USING count(*)")
    assert total == 1 and int(df.sum(axis=1).iloc[0]) == len(console.query(store, "FROM ratings")[1])
    for bad in ["PIVOT (SELECT * FROM read_blob('{db}')) ON content USING count(*)",
                "PIVOT query_table('annotators') ON role USING count(*)"]:
        with pytest.raises(WriteRefused, match="not available"):
            console.query(store, _sql(bad, store))
