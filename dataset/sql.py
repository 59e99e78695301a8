"""Read-only SQL over the live store and every snapshot.

Live tables are reachable by their plain names (`objects`, `ratings`, …); snapshot tables as
`<version>.<table>` (quote versions that are not plain identifiers: `"demo-v1".labels`); result
tables of training and evaluation runs as `results.<table>` (e.g. `results.beo_metrics`). Only
statements that read are run: DuckDB's own parser classifies each statement, so writes hidden in
odd spellings are refused too, and the store is attached read-only as a second line of defence.
"""
from __future__ import annotations

import re
from typing import TYPE_CHECKING, Any

import duckdb

from dataset.catalog import list_versions
from dataset.store import Store

if TYPE_CHECKING:
    import pandas as pd

READ_ONLY_TYPES = {"SELECT", "EXPLAIN", "PRAGMA"}
READ_ONLY_PRAGMAS = ("show_tables", "table_info", "database_list", "show")


class WriteRefused(ValueError):
    pass


def check_read_only(sql: str) -> None:
    try:
        statements = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise ValueError(f"SQL does not parse: {exc}") from exc
    if not statements:
        raise ValueError("no SQL statement given")
    for st in statements:
        kind = st.type.name
        text = st.query.strip()
        pragma = re.sub(r"^pragma\s+", "", text.lower())
        if kind == "PRAGMA" and not pragma.startswith(READ_ONLY_PRAGMAS):
            raise WriteRefused(f"refused: only read-only PRAGMAs are allowed here: {text[:80]!r}")
        if kind not in READ_ONLY_TYPES:
            raise WriteRefused(f"refused: this is read-only SQL; a {kind} statement "
                               f"({text[:60]!r}) would change data. Use the dataset/annotation "
                               f"commands to modify the store.")


def connect(store: Store) -> duckdb.DuckDBPyConnection:
    """An in-memory session with the store attached read-only and one schema per snapshot.

    A store that exists is attached as it is: a read-only console does not migrate tables, and
    skipping the write connection that would take halves the start-up of a query.
    """
    if not store.db_path.exists():
        store.ensure_schema()
    con = duckdb.connect(":memory:")
    path = str(store.db_path).replace("'", "''")
    # Attaching takes the same file lock as connecting, so it waits the same way.
    store.retry_on_lock(lambda: con.execute(f"ATTACH '{path}' AS store (READ_ONLY)"))
    con.execute("USE store")
    for m in list_versions(store):
        v = m["version"].replace('"', '""')
        con.execute(f"ATTACH ':memory:' AS \"{v}\"")
        for file in m["files"]:
            table = file.removesuffix(".parquet")
            p = str(store.snapshots_dir / m["version"] / file).replace("'", "''")
            con.execute(f"CREATE VIEW \"{v}\".main.\"{table}\" AS SELECT * FROM read_parquet('{p}')")
    _attach_tables(con, store)
    return con


def _attach_tables(con: duckdb.DuckDBPyConnection, store: Store) -> None:
    """Published result tables: every `tables/<schema>/<name>/*.parquet` as `<schema>.<name>`.

    Later stages (training, evaluation) append one Parquet file per run; the store only knows
    the folder convention, not who writes there.
    """
    root = store.root / "tables"
    if not root.exists():
        return
    for schema in sorted(p for p in root.iterdir() if p.is_dir()):
        name = schema.name.replace('"', '""')
        con.execute(f"ATTACH ':memory:' AS \"{name}\"")
        for table in sorted(p for p in schema.iterdir() if p.is_dir() and any(p.glob("*.parquet"))):
            glob = str(table / "*.parquet").replace("'", "''")
            tname = table.name.replace('"', '""')
            con.execute(f"CREATE VIEW \"{name}\".main.\"{tname}\" AS "
                        f"SELECT * FROM read_parquet('{glob}', union_by_name = true)")


def query(store: Store, sql: str) -> tuple[list[str], list[tuple[Any, ...]]]:
    """Column names and rows of a read-only query (no pandas: the CLI path stays light)."""
    check_read_only(sql)
    con = connect(store)
    try:
        cur = con.execute(sql)
        return [d[0] for d in cur.description or []], cur.fetchall()
    finally:
        con.close()


def run_sql(store: Store, sql: str) -> "pd.DataFrame":
    """The same query as a DataFrame, for code that goes on computing with the result."""
    check_read_only(sql)
    con = connect(store)
    try:
        return con.execute(sql).df()
    finally:
        con.close()
