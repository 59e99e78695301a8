"""Read-only SQL over the live store, every snapshot and the published result tables.

Live tables are reachable by their plain names (`objects`, `ratings`, …); snapshot tables as
`<version>.<table>` (quote versions that are not plain identifiers: `"demo-v1".labels`); result
tables of training and evaluation runs as `results.<table>` (e.g. `results.beo_metrics`).

The console will sit behind a web app, so `query` and `run_sql` are its only entries and both
hold two independent fences:

* **Statements.** DuckDB's own parser classifies each statement; only SELECT, EXPLAIN of a
  statement that passes this same check (`EXPLAIN ANALYZE` runs what it explains) and a few
  read-only PRAGMAs run. A SELECT is also checked in DuckDB's own syntax tree
  (`json_serialize_sql`), so a DELETE, UPDATE or INSERT hidden in a CTE is refused too.
* **Files.** The session sees the store's database (attached read-only), the Parquet files of
  its snapshots and result tables and nothing else on disk: they are DuckDB's `allowed_paths`,
  external access is then switched off (no other file, folder, URL or extension can be read or
  loaded) and the configuration is locked so no statement can switch it back on. Content blobs
  and manifests are not readable from SQL (the Python API serves them, verified).

The write fence matters even with the file fence: DuckDB lets an allowed path be written as well
as read, so the statement check is what keeps a snapshot's Parquet files immutable.
"""
from __future__ import annotations

import json
import re
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import duckdb

from dataset.core import progress
from dataset.core.catalog import RESERVED_NAMES, scan_versions
from dataset.core.store import Store
from dataset.core.errors import Refused

if TYPE_CHECKING:
    import pandas as pd

READ_ONLY_TYPES = {"SELECT", "EXPLAIN", "PRAGMA"}
READ_ONLY_PRAGMAS = {"show_tables", "show_tables_expanded", "table_info", "database_list", "show"}
# Query nodes of DuckDB's syntax tree that only read; anything else (DELETE_QUERY_NODE,
# UPDATE_QUERY_NODE, INSERT_QUERY_NODE, …) is a write, wherever in the statement it sits.
READ_NODES = {"SELECT_NODE", "SET_OPERATION_NODE", "RECURSIVE_CTE_NODE", "CTE_NODE"}
STORE_CATALOG = "store"


class WriteRefused(Refused, ValueError):
    pass


def check_read_only(sql: str, con: duckdb.DuckDBPyConnection | None = None) -> None:
    """Raise WriteRefused unless every statement in `sql` only reads (ValueError: no SQL)."""
    own = con is None
    con = con or duckdb.connect(":memory:")
    try:
        statements = _parse(con, sql)
        if not statements:
            raise ValueError("no SQL statement given")
        for st in statements:
            _check_statement(con, st.type.name, st.query.strip())
    finally:
        if own:
            con.close()


def _parse(con: duckdb.DuckDBPyConnection, sql: str) -> list:
    try:
        return con.extract_statements(sql)
    except duckdb.Error as exc:
        raise ValueError(f"SQL does not parse: {exc}") from exc


def _check_statement(con: duckdb.DuckDBPyConnection, kind: str, text: str) -> None:
    if kind == "EXPLAIN":
        inner = _explained(text)
        try:
            statements = _parse(con, inner) if inner else []
        except ValueError:
            statements = []
        if len(statements) != 1:
            raise WriteRefused(f"refused: cannot tell what this EXPLAIN explains: {text[:80]!r}")
        # EXPLAIN ANALYZE executes the statement, so it is allowed exactly when the statement is.
        _check_statement(con, statements[0].type.name, statements[0].query.strip())
        return
    if kind == "PRAGMA":
        name = re.match(r"(?is)pragma\s+([a-z_]+)\s*(\(.*\))?\s*;?\s*$", text)
        if not name or name.group(1).lower() not in READ_ONLY_PRAGMAS:
            raise WriteRefused(f"refused: only the read-only PRAGMAs {sorted(READ_ONLY_PRAGMAS)} "
                               f"are allowed here: {text[:80]!r}")
        return
    if kind not in READ_ONLY_TYPES:
        raise WriteRefused(f"refused: this is read-only SQL; a {kind} statement "
                           f"({text[:60]!r}) would change data or settings. Use the "
                           f"dataset/annotation commands to modify the store.")
    tree = json.loads(con.execute("SELECT json_serialize_sql(?)", [text]).fetchone()[0])
    if tree.get("error"):
        raise WriteRefused(f"refused: this statement cannot be checked as read-only "
                           f"({tree.get('error_message')}): {text[:80]!r}")
    writes = sorted(_node_types(tree) - READ_NODES)
    if writes:
        verbs = ", ".join(t.removesuffix("_QUERY_NODE").removesuffix("_NODE") for t in writes)
        raise WriteRefused(f"refused: this is read-only SQL; the statement contains a {verbs} "
                           f"(e.g. inside a WITH clause) that would change data: {text[:80]!r}")


def _explained(text: str) -> str:
    """The statement after `EXPLAIN [ANALYZE] [(options)]`, found with DuckDB's tokenizer."""
    tokens = duckdb.tokenize(text)
    words = [(off, text[off:(tokens[i + 1][0] if i + 1 < len(tokens) else len(text))].strip())
             for i, (off, kind) in enumerate(tokens) if kind != duckdb.token_type.comment]
    i = 1  # words[0] is EXPLAIN
    if i < len(words) and words[i][1].upper() in ("ANALYZE", "ANALYSE"):
        i += 1
    if i < len(words) and words[i][1].startswith("("):
        depth = 0
        while i < len(words):
            depth += words[i][1].count("(") - words[i][1].count(")")
            i += 1
            if depth <= 0:
                break
    return text[words[i][0]:] if i < len(words) else ""


def _node_types(tree: Any) -> set[str]:
    """Every query-node type anywhere in a serialized syntax tree."""
    out: set[str] = set()
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            t = node.get("type")
            if isinstance(t, str) and t.endswith("_NODE"):
                out.add(t)
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)
    return out


def _quote_ident(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _quote_str(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


@contextmanager
def _session(store: Store, sql: str, notes: list[str] | None) -> Iterator[duckdb.DuckDBPyConnection]:
    """An in-memory session that has checked `sql`, attached everything and been locked down.

    A store that exists is attached as it is: a read-only console does not migrate tables, and
    skipping the write connection that would take halves the start-up of a query.
    """
    notes = notes if notes is not None else []
    con = duckdb.connect(":memory:")
    try:
        check_read_only(sql, con)
        if not store.db_path.exists():
            store.ensure_schema()
        _attach_store(con, store)
        files = _attach_snapshots(con, store, notes) + _attach_tables(con, store, notes)
        _lock_down(con, files)
        con.execute(f"USE {STORE_CATALOG}")
        yield con
    finally:
        con.close()


def _attach_store(con: duckdb.DuckDBPyConnection, store: Store) -> None:
    # Attaching takes the same file lock as connecting, so it waits the same way.
    attach = f"ATTACH {_quote_str(str(store.db_path))} AS {STORE_CATALOG} (READ_ONLY)"
    store.retry_on_lock(lambda: con.execute(attach))


def _attach_snapshots(con: duckdb.DuckDBPyConnection, store: Store, notes: list[str]) -> list[Path]:
    """One catalog per snapshot; returns the Parquet files its views read."""
    manifests, broken = scan_versions(store)
    notes += [str(b) for b in broken]
    recorded = {v for (v,) in con.execute(
        f"SELECT version FROM {STORE_CATALOG}.main.snapshots").fetchall()}
    if {m["version"] for m in manifests} - recorded:
        _record_published(con, store, notes)
    files: list[Path] = []
    taken = {n.lower() for n in RESERVED_NAMES}
    for m in manifests:
        version = m["version"]
        if version.lower() in taken:
            notes.append(f"snapshot {version!r} is not reachable in SQL: its name collides with "
                         f"another catalog (names are case-insensitive; reserved: "
                         f"{sorted(RESERVED_NAMES)}); load it with dataset.snapshot.load")
            continue
        taken.add(version.lower())
        con.execute(f"ATTACH ':memory:' AS {_quote_ident(version)}")
        for file in m["files"]:
            path = store.snapshots_dir / version / file
            files.append(path)
            con.execute(f"CREATE VIEW {_quote_ident(version)}.main.{_quote_ident(file.removesuffix('.parquet'))} "
                        f"AS SELECT * FROM read_parquet({_quote_str(str(path))})")
    return files


def _record_published(con: duckdb.DuckDBPyConnection, store: Store, notes: list[str]) -> None:
    """A published snapshot lacks its `snapshots` row (its writer was killed between the two):
    let the store record it, which needs a brief write connection, then attach again."""
    con.execute(f"DETACH {STORE_CATALOG}")
    try:
        Store(store.root, lock_timeout=min(store.lock_timeout, 5.0)).ensure_schema()
    except Exception as exc:  # a busy or read-only store still answers queries
        notes.append(f"could not record published snapshots in the snapshots table: {exc}")
    _attach_store(con, store)


def _attach_tables(con: duckdb.DuckDBPyConnection, store: Store, notes: list[str]) -> list[Path]:
    """Published result tables: every `tables/<schema>/<name>/*.parquet` as `<schema>.<name>`.

    Later stages (training, evaluation) append one Parquet file per run; the store only knows
    the folder convention, not who writes there. Only regular files inside the store count
    (a symlink could point anywhere on the machine).
    """
    root = store.root / "tables"
    if not root.is_dir():
        return []
    inside = store.root.resolve()
    taken = {n.lower() for n in RESERVED_NAMES - {"results"}}
    taken |= {d[0].lower() for d in con.execute("SELECT database_name FROM duckdb_databases()").fetchall()}
    files: list[Path] = []
    for schema in sorted(p for p in root.iterdir() if p.is_dir() and not p.is_symlink()):
        if schema.name.lower() in taken:
            notes.append(f"result schema {schema.name!r} is not reachable in SQL: its name "
                         f"collides with a snapshot or another catalog")
            continue
        taken.add(schema.name.lower())
        con.execute(f"ATTACH ':memory:' AS {_quote_ident(schema.name)}")
        for table in sorted(p for p in schema.iterdir() if p.is_dir() and not p.is_symlink()):
            parts = sorted(f for f in table.glob("*.parquet") if f.is_file() and not f.is_symlink()
                           and f.resolve().is_relative_to(inside))
            if not parts:
                continue
            files += parts
            listed = ", ".join(_quote_str(str(f)) for f in parts)
            con.execute(f"CREATE VIEW {_quote_ident(schema.name)}.main.{_quote_ident(table.name)} AS "
                        f"SELECT * FROM read_parquet([{listed}], union_by_name = true)")
    return files


def _lock_down(con: duckdb.DuckDBPyConnection, files: list[Path]) -> None:
    """From here on DuckDB opens only `files` (and the attached store), and nobody can change that."""
    paths = ", ".join(_quote_str(str(f)) for f in files)
    for setting in (f"allowed_paths = [{paths}]", "allowed_directories = []",
                    "temp_directory = ''",  # else DuckDB allows ./.tmp/ for spilling
                    "autoinstall_known_extensions = false", "autoload_known_extensions = false",
                    "enable_external_access = false", "lock_configuration = true"):
        con.execute(f"SET {setting}")


def query(store: Store, sql: str, notes: list[str] | None = None
          ) -> tuple[list[str], list[tuple[Any, ...]]]:
    """Column names and rows of a read-only query (no pandas: the CLI path stays light).

    Snapshots or result schemas that cannot be shown (broken manifest, colliding name) are
    skipped and described in `notes`, when a list is given.
    """
    with _session(store, sql, notes) as con, progress.stoppable(con.interrupt):
        cur = con.execute(sql)
        return [d[0] for d in cur.description or []], cur.fetchall()


def run_sql(store: Store, sql: str, notes: list[str] | None = None) -> "pd.DataFrame":
    """The same query as a DataFrame, for code that goes on computing with the result."""
    with _session(store, sql, notes) as con, progress.stoppable(con.interrupt):
        return con.execute(sql).df()
