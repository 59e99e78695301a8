"""Read-only SQL over the live store, every snapshot and the published result tables.

Live tables are reachable by their plain names (`objects`, `ratings`, …); snapshot tables as
`<version>.<table>` (quote versions that are not plain identifiers: `"demo-v1".labels`); result
tables of training and evaluation runs as `results.<table>` (e.g. `results.beo_metrics`).

The console sits behind a web app, so `query`, `run_sql` and `preview` are its only entries and
all hold the same fences:

* **Statements.** DuckDB's own parser classifies each statement; only SELECT, EXPLAIN of a
  statement that passes this same check (`EXPLAIN ANALYZE` runs what it explains) and a few
  read-only PRAGMAs run. A SELECT is also checked in DuckDB's own syntax tree
  (`json_serialize_sql`), so a DELETE, UPDATE or INSERT hidden in a CTE is refused too.
* **Files.** The session sees the store's database (attached read-only), the Parquet files of
  its snapshots and result tables and nothing else on disk: they are DuckDB's `allowed_paths`,
  external access is then switched off (no other file, folder, URL or extension can be read or
  loaded) and the configuration is locked so no statement can switch it back on. Content blobs
  and manifests are not readable from SQL (the Python API serves them, verified). DuckDB still
  lets any table function open an allowed path, the database file included, so only the table
  functions in ALLOWED_TABLE_FUNCTIONS may be called (no `read_blob`, `query_table`, ...), and a
  file named as a table must be Parquet.
* **Secrets.** Curator credentials are not in the store's database at all (they live in
  STORE/secrets/, see `dataset.core.credentials`, never attached nor allowed); a store that
  still holds the old table is migrated before it is attached, or the query is refused.
* **Time and memory.** `query` (the command line) and `preview` (the app's SQL box) run each
  query in a child process under `Limits` (`dataset.snapshot.sandbox`): an OS cap on its
  address space (RLIMIT_AS) and DuckDB's `memory_limit` (no spilling) stop it when it needs
  more memory, and it is killed at its deadline, because DuckDB's interrupt and memory limit do
  not reach inside one expression (`list_sum(range(150000000))`). The command line's defaults
  are looser than the app's (`limits("cli")`, `limits("app")`). `run_sql` is for the
  project's own queries and runs in this process, under DuckDB's interrupt and memory limit.

The write fence matters even with the file fence: DuckDB lets an allowed path be written as well
as read, so the statement check is what keeps a snapshot's Parquet files immutable.
"""
from __future__ import annotations

import json
import re
import sys
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import duckdb

from dataset.core import progress
from dataset.core.catalog import RESERVED_NAMES, scan_versions
from dataset.core.store import Store
from dataset.core.credentials import LEGACY_TABLE
from dataset.core.errors import GroundingError, Refused
from dataset.snapshot import sandbox
from dataset.snapshot.sqllimits import (LIMIT_PRESETS, MEMORY_RE, Limits,  # noqa: F401 - API
                                        QueryLimitError, limits)

if TYPE_CHECKING:
    import pandas as pd

READ_ONLY_TYPES = {"SELECT", "EXPLAIN", "PRAGMA"}
READ_ONLY_PRAGMAS = {"show_tables", "show_tables_expanded", "table_info", "database_list", "show"}
# Query nodes of DuckDB's syntax tree that only read; anything else (DELETE_QUERY_NODE,
# UPDATE_QUERY_NODE, INSERT_QUERY_NODE, …) is a write, wherever in the statement it sits.
READ_NODES = {"SELECT_NODE", "SET_OPERATION_NODE", "RECURSIVE_CTE_NODE", "CTE_NODE"}
STORE_CATALOG = "store"
# Table functions a query may call: generators, Parquet (the only files the console reads) and
# the catalog's own listings. Anything else is refused by name before it runs, because DuckDB
# lets every table function open any allowed path, and the store's database file is one: the
# file readers (`read_blob`, `read_text`, `read_csv`, `read_duckdb`, `glob`, ...) would return
# its raw bytes, `query`/`query_table` run SQL built at run time that no check can see, and
# others start logging, checkpoint, or scan Python objects. An allow-list, so that a function
# added by a later DuckDB is refused until someone has looked at it.
ALLOWED_TABLE_FUNCTIONS = frozenset({
    "range", "generate_series", "unnest", "repeat", "repeat_row", "json_each", "json_tree",
    "read_parquet", "parquet_scan", "parquet_metadata", "parquet_schema", "parquet_file_metadata",
    "parquet_kv_metadata", "duckdb_columns", "duckdb_constraints", "duckdb_databases",
    "duckdb_dependencies", "duckdb_functions", "duckdb_indexes", "duckdb_keywords",
    "duckdb_schemas", "duckdb_sequences", "duckdb_tables", "duckdb_types", "duckdb_views",
    "pragma_table_info", "pragma_show", "pragma_database_size", "pragma_storage_info",
    "pragma_version", "pragma_collations", "pg_timezone_names", "icu_calendar_names"})
# Scalar functions refused: the session's settings name the server's files and folders.
REFUSED_FUNCTIONS = frozenset({"current_setting"})
# DuckDB's own views over refused table functions (settings, logs).
REFUSED_VIEWS = frozenset({"pg_settings", "duckdb_settings", "duckdb_logs"})
# Names a query may not mention even though they no longer exist (clearer than "not found").
SECRET_TABLES = frozenset({"curator_credentials"})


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
        raise ValueError(f"SQL does not parse: {_console_message(str(exc))}") from exc


_DEPTH_RE = re.compile(r'Max expression depth limit of (\d+) exceeded\. Use "SET '
                       r'max_expression_depth TO x" to increase the maximum expression depth\.')


def _console_message(message: str) -> str:
    """DuckDB's message with its advice fitted to this console (issue 37.18).

    DuckDB tells a too-deep expression to `SET max_expression_depth`, a statement this console
    refuses (settings are locked); the message says what works here instead.
    """
    return _DEPTH_RE.sub(lambda m: (
        f"an expression is nested more than {m.group(1)} levels deep, DuckDB's limit, which "
        f"this console does not let you raise (SET is refused); nest less: compute parts in a "
        f"WITH clause or subquery, or use a list function (list_sum, list_reduce, IN (...)) "
        f"instead of one long chain of operators"), message)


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
        name = re.match(r"(?is)pragma\s+([a-z_]+)\s*(\(.*\))?\s*;?\s*$",
                        _without_comments(text).strip())
        if not name or name.group(1).lower() not in READ_ONLY_PRAGMAS:
            raise WriteRefused(f"refused: only the read-only PRAGMAs {sorted(READ_ONLY_PRAGMAS)} "
                               f"are allowed here: {text[:80]!r}")
        return
    if kind == "MULTI" and _pivots(text):
        # PIVOT without `IN (...)` values: DuckDB runs a first pass for the values, so it is not
        # one SELECT and has no syntax tree. The same PIVOT with a placeholder value list has
        # one, holding every table, function and subquery of the original: that is checked.
        checked = _pivot_with_values(text)
        try:
            statements = _parse(con, checked)
        except ValueError:
            statements = []
        if len(statements) != 1 or statements[0].type.name != "SELECT":
            raise WriteRefused(f"refused: cannot check this PIVOT as read-only; name its values "
                               f"(PIVOT t ON col IN ('a', 'b') USING count(*)): {text[:80]!r}")
        _check_statement(con, "SELECT", checked)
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
    _check_reads(tree, text)


def _check_reads(tree: Any, text: str) -> None:
    """Refuse what a read-only statement must not read: see ALLOWED_TABLE_FUNCTIONS."""
    tables, functions, names = _references(tree)
    secret = sorted(n for n in names if n.lower().rsplit(".", 1)[-1] in SECRET_TABLES)
    if secret:
        raise WriteRefused("refused: curator credentials are not readable from any console (they "
                           "are kept outside the store's database)")
    bad = sorted(tables - ALLOWED_TABLE_FUNCTIONS)
    if bad:
        raise WriteRefused(f"refused: table function {', '.join(bad)} is not available in this "
                           f"console, which offers generators (range, unnest, ...), read_parquet "
                           f"and the catalog listings (duckdb_tables, ...), not file readers, "
                           f"SQL built at run time, or settings; use the store's tables, "
                           f"`<version>.<table>` or `results.<table>`: {text[:80]!r}")
    bad = sorted(functions & REFUSED_FUNCTIONS
                 | {f"{n}" for n in names if n.lower() in REFUSED_VIEWS})
    if bad:
        raise WriteRefused(f"refused: {', '.join(bad)} is not available in this console (the "
                           f"settings and logs name the server's files): {text[:80]!r}")
    files = sorted(n for n in names if _looks_like_file(n))
    if files:
        raise WriteRefused(f"refused: this console reads files only as Parquet (the snapshots' "
                           f"and result tables'); {files[0]!r} is not one: {text[:80]!r}")


def _looks_like_file(name: str) -> bool:
    """A table name that DuckDB would open as a file (`FROM 'x.csv'`, `FROM 'store.duckdb'`)."""
    return any(c in name for c in "./\\:") and not name.lower().endswith(".parquet")


def _references(tree: Any) -> tuple[set[str], set[str], set[str]]:
    """(table function names, every function name, base table names) in a syntax tree."""
    tables: set[str] = set()
    functions: set[str] = set()
    names: set[str] = set()
    for node in _nodes(tree):
        kind = node.get("type")
        if kind == "TABLE_FUNCTION" and isinstance(node.get("function"), dict):
            tables.add(str(node["function"].get("function_name", "")).lower())
        elif kind == "BASE_TABLE":
            names.add(str(node.get("table_name", "")))
        if node.get("class") == "FUNCTION" and "function_name" in node:
            functions.add(str(node["function_name"]).lower())
    return tables, functions, names


def _spans(text: str) -> list[tuple[str, Any]]:
    """The statement as (text, kind) per DuckDB token, each with the blanks that follow it."""
    tokens = duckdb.tokenize(text)
    return [(text[off:(tokens[i + 1][0] if i + 1 < len(tokens) else len(text))], kind)
            for i, (off, kind) in enumerate(tokens)]


def _without_comments(text: str) -> str:
    """`text` with every comment (`/* */`, `--`) a blank, found by DuckDB's tokenizer."""
    return "".join(" " if kind == duckdb.token_type.comment else part
                   for part, kind in _spans(text))


PIVOT_WORDS = {"PIVOT", "PIVOT_WIDER"}
PIVOT_ENDS = {"USING", "GROUP", "ORDER", "LIMIT", "OFFSET", ";"}


def _pivots(text: str) -> bool:
    return any(part.strip().upper() in PIVOT_WORDS for part, _ in _spans(text))


def _pivot_with_values(text: str) -> str:
    """`text` with each PIVOT ... ON entry that lists no values as `(entry) IN ('?')`.

    Only text is added, never removed, so the result still holds every part of the original.
    """
    spans = [(part, part.strip().upper(), kind) for part, kind in _spans(text)]
    insert_before: set[int] = set()
    insert_after: set[int] = set()
    depth_at = []
    depth = 0
    for part, word, kind in spans:
        depth_at.append(depth)
        if kind == duckdb.token_type.operator:
            depth += word.count("(") - word.count(")")
    for i, (_, word, kind) in enumerate(spans):
        if word not in PIVOT_WORDS or kind == duckdb.token_type.comment:
            continue
        d = depth_at[i]
        j = i + 1
        while j < len(spans) and not (depth_at[j] == d and spans[j][1] == "ON"):
            if depth_at[j] < d:
                break
            j += 1
        if j >= len(spans) or spans[j][1] != "ON":
            continue
        has_in, j = False, j + 1
        start = j
        while j <= len(spans):
            end = j == len(spans) or depth_at[j] < d or (depth_at[j] == d and (
                spans[j][1] in PIVOT_ENDS or spans[j][1].startswith(")")))
            if end or (depth_at[j] == d and spans[j][1] == ","):
                if not has_in and j > start:
                    insert_before.add(start)
                    insert_after.add(j - 1)
                has_in, start = False, j + 1
                if end:
                    break
            elif depth_at[j] == d and spans[j][1] == "IN":
                has_in = True
            j += 1
    return "".join(("(" if i in insert_before else "")
                   + (part.rstrip() + ") IN ('?') " if i in insert_after else part)
                   for i, (part, _, _) in enumerate(spans))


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


def _nodes(tree: Any) -> Iterator[dict]:
    """Every object (dict) anywhere in a serialized syntax tree."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            yield node
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)


def _node_types(tree: Any) -> set[str]:
    """Every query-node type anywhere in a serialized syntax tree."""
    return {t for node in _nodes(tree) if isinstance(t := node.get("type"), str) and t.endswith("_NODE")}


def _quote_ident(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _quote_str(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


@contextmanager
def _session(store: Store, sql: str, notes: list[str] | None, limit: Limits | None = None,
             on_connect: Any = None, threads: int | None = None
             ) -> Iterator[duckdb.DuckDBPyConnection]:
    """An in-memory session that has checked `sql`, attached everything and been locked down.

    `on_connect(con)` runs once the connection is open, before `sql` is even parsed (the
    sandbox's child caps its memory there). `threads`: DuckDB's worker threads from the start
    (the child's few: the arenas of a thread per core, started and then stopped, would stay
    mapped under its memory cap); None is DuckDB's default, one per core.

    A store that exists is attached as it is: a read-only console does not migrate tables, and
    skipping the write connection that would take halves the start-up of a query. The one
    exception is an old store that still holds curator credentials: they are moved out first
    (`dataset.core.credentials`), and if that cannot be done the query is refused.
    """
    notes = notes if notes is not None else []
    limit = limit or limits()
    con = duckdb.connect(":memory:", config={} if threads is None else {"threads": threads})
    try:
        if on_connect is not None:
            on_connect(con)
        check_read_only(sql, con)
        if not store.db_path.exists():
            store.ensure_schema()
        _attach_store(con, store)
        _without_credentials(con, store)
        files = _attach_snapshots(con, store, notes) + _attach_tables(con, store, notes)
        _lock_down(con, files, limit)
        con.execute(f"USE {STORE_CATALOG}")
        yield con
    finally:
        con.close()


def _has_legacy_credentials(con: duckdb.DuckDBPyConnection) -> bool:
    return bool(con.execute("SELECT count(*) FROM duckdb_tables() WHERE database_name = ? AND "
                            "table_name = ?", [STORE_CATALOG, LEGACY_TABLE]).fetchone()[0])


def _without_credentials(con: duckdb.DuckDBPyConnection, store: Store) -> None:
    """Never attach a store database that still holds curator credentials (a store from before
    they moved to STORE/secrets/): let the store move them, or refuse."""
    if not _has_legacy_credentials(con):
        return
    con.execute(f"DETACH {STORE_CATALOG}")
    try:
        Store(store.root, lock_timeout=min(store.lock_timeout, 5.0)).ensure_schema()
    except Exception:  # a busy or read-only store: the check below refuses
        pass
    _attach_store(con, store)
    if _has_legacy_credentials(con):
        raise WriteRefused(f"refused: {store.db_path} still holds curator credentials, which no "
                           f"console may read; run any `python -m dataset` command with write "
                           f"access to the store once to move them to STORE/secrets/")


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


def _lock_down(con: duckdb.DuckDBPyConnection, files: list[Path], limit: Limits) -> None:
    """From here on DuckDB opens only `files` (and the attached store), and nobody can change that.

    The settings that would name the server's folders (home, secrets, extensions) are emptied,
    and the memory limit is set; spilling to disk is off (no temp directory).
    """
    paths = ", ".join(_quote_str(str(f)) for f in files)
    for setting in (f"allowed_paths = [{paths}]", "allowed_directories = []",
                    "temp_directory = ''",  # else DuckDB allows ./.tmp/ for spilling
                    "home_directory = ''", "secret_directory = ''", "extension_directory = ''",
                    f"memory_limit = {_quote_str(limit.memory.strip())}",
                    "autoinstall_known_extensions = false", "autoload_known_extensions = false",
                    "enable_external_access = false", "lock_configuration = true"):
        con.execute(f"SET {setting}")


@contextmanager
def _bounded(con: duckdb.DuckDBPyConnection, limit: Limits) -> Iterator[None]:
    """Ctrl-C and the time limit both interrupt the query; the limits' errors say which."""
    fired = threading.Event()

    def stop() -> None:
        fired.set()
        try:
            con.interrupt()
        except duckdb.Error:
            pass  # the query ended and the session closed in the meantime

    timer = threading.Timer(limit.seconds, stop)
    timer.daemon = True
    try:
        with progress.stoppable(con.interrupt):
            timer.start()
            yield
    except Exception as exc:  # DuckDB's own errors, or the same wrapped by Arrow (OSError)
        if fired.is_set() and not progress.stop_requested():
            raise limit.time_exceeded() from None
        if _out_of_memory(exc):
            raise limit.memory_exceeded() from None
        raise
    finally:
        timer.cancel()


def _out_of_memory(exc: BaseException) -> bool:
    """DuckDB's out-of-memory error, or an allocation refused by the OS cap (bad_alloc)."""
    text = str(exc)
    return isinstance(exc, (duckdb.OutOfMemoryException, MemoryError)) or any(
        s in text for s in ("Out of Memory Error", "bad_alloc", "bad allocation"))


def query(store: Store, sql: str, notes: list[str] | None = None, limit: Limits | None = None,
          start: str = "auto") -> tuple[list[str], list[tuple[Any, ...]]]:
    """Column names and rows of a read-only query (no pandas: the CLI path stays light).

    The query runs in a child process (`dataset.snapshot.sandbox`; `start`: how it starts),
    whose time and memory `limit` bounds (default: `limits("cli")`): QueryLimitError when
    either is hit, however the query spends them. Snapshots or result schemas that cannot be
    shown (broken manifest, colliding name) are skipped and described in `notes`, when a list
    is given.
    """
    limit = limit or limits()
    columns: list[str] = []
    rows: list[tuple[Any, ...]] = []
    held, budget = 0, limit.memory_bytes
    for frame in sandbox.run(f"{__name__}:_query_job", _job_args(store, sql), limit, start):
        if frame[0] == "columns":
            columns = frame[1]
        elif frame[0] == "rows":
            rows += frame[1]
            # the rows as Python objects here, not only their bytes in the pipe, stay in budget
            held += len(frame[1]) * _row_bytes(frame[1])
            if held > budget:
                raise limit.result_exceeded()
        else:
            _other_frame(frame, notes)
    return columns, rows


def _job_args(store: Store, sql: str, **more: Any) -> dict:
    return {"root": str(store.root), "lock_timeout": store.lock_timeout, "sql": sql, **more}


def _other_frame(frame: tuple, notes: list[str] | None) -> None:
    """A frame every job sends: its notes, or its error (raised here as what it was)."""
    if frame[0] == "notes":
        if notes is not None:
            notes += frame[1]
    elif frame[0] == "error":
        raise _rebuilt(frame[1], frame[2])
    else:
        raise sandbox.ChildFailed(f"unexpected frame {frame[0]!r} from the query's process")


CHILD_ERRORS: dict[str, type[BaseException]] = {
    "WriteRefused": WriteRefused, "QueryLimitError": QueryLimitError, "Refused": Refused,
    "GroundingError": GroundingError, "ValueError": ValueError, "PermissionError": PermissionError,
    "FileNotFoundError": FileNotFoundError, "KeyError": KeyError}


def _rebuilt(kind: str, message: str) -> BaseException:
    """The child's error as the same class here (DuckDB's by name), or ChildFailed for a bug."""
    if kind.startswith("duckdb."):
        cls = getattr(duckdb, kind.removeprefix("duckdb."), None)
        if not (isinstance(cls, type) and issubclass(cls, duckdb.Error)):
            cls = duckdb.Error
        return cls(message)
    if kind in CHILD_ERRORS:
        return CHILD_ERRORS[kind](message)
    return sandbox.ChildFailed(f"the query's process failed:\n{message}")


def _capped(limit: Limits) -> Any:
    """`on_connect` for the child's session: DuckDB's threads set to `sandbox.CHILD_THREADS`
    (its default, one per core, made the cap's margin grow with the host), then the OS memory
    cap, sized for them."""
    def cap(con: duckdb.DuckDBPyConnection) -> None:
        con.execute(f"SET threads = {sandbox.CHILD_THREADS}")
        threads = int(con.execute("SELECT current_setting('threads')").fetchone()[0])
        sandbox.cap_memory(limit, threads)
    return cap


@contextmanager
def _child_session(emit: Any, limit: Limits, root: str, lock_timeout: float,
                   sql: str) -> Iterator[duckdb.DuckDBPyConnection]:
    """The job's session in the child; its notes are sent whatever happens, and running out of
    memory, however it shows, becomes the limit's message."""
    notes: list[str] = []
    sent = False
    try:
        with _session(Store(root, lock_timeout=lock_timeout), sql, notes, limit,
                      on_connect=_capped(limit), threads=sandbox.CHILD_THREADS) as con:
            yield con
            sent = True
            emit(("notes", notes))
            emit(("done",))  # the parent takes the answer and kills us, session still open
    except duckdb.Error as exc:
        if _out_of_memory(exc):
            raise limit.memory_exceeded() from None
        message = _console_message(str(exc))
        if message != str(exc):
            raise type(exc)(message) from None
        raise
    except MemoryError:
        raise limit.memory_exceeded() from None
    finally:
        if not sent:
            emit(("notes", notes))


def _query_job(emit: Any, limit: Limits, root: str, lock_timeout: float, sql: str) -> None:
    """In the child: the query's columns, then its rows in batches."""
    with _child_session(emit, limit, root, lock_timeout, sql) as con:
        cur = con.execute(sql)
        emit(("columns", [d[0] for d in cur.description or []]))
        while batch := cur.fetchmany(FETCH_BATCH):
            emit(("rows", batch))


FETCH_BATCH = 1 << 14


def _row_bytes(batch: list[tuple[Any, ...]], sample: int = 16) -> int:
    """Python's size of a row of `batch` (mean of a few rows): tuple, values, list slot."""
    rows = batch[:: max(1, len(batch) // sample)][:sample]
    return sum(sys.getsizeof(r) + 8 + sum(sys.getsizeof(v) for v in r) for r in rows) // len(rows)


def run_sql(store: Store, sql: str, notes: list[str] | None = None,
            limit: Limits | None = None) -> "pd.DataFrame":
    """The same query as a DataFrame, for code that goes on computing with the result."""
    limit = limit or limits()
    with _session(store, sql, notes, limit) as con, _bounded(con, limit):
        return con.execute(sql).df()


PREVIEW_BATCH = 1 << 16  # rows per Arrow batch while counting a preview's rows


def preview(store: Store, sql: str, max_rows: int, limit: Limits | None = None,
            notes: list[str] | None = None, start: str = "auto") -> tuple["pd.DataFrame", int]:
    """The first `max_rows` rows as a DataFrame and the total row count, keeping no more than
    that in memory: the rest is counted batch by batch (the app's SQL box). Like `query`, it
    runs in a child process bounded by `limit`; the app's server starts it afresh (`spawn`),
    never by forking its many threads."""
    import pyarrow as pa
    limit = limit or limits()
    answer: tuple[bytes | None, int] = (None, 0)
    for frame in sandbox.run(f"{__name__}:_preview_job", _job_args(store, sql, max_rows=max_rows),
                             limit, start):
        if frame[0] == "arrow":
            answer = frame[1], frame[2]
        else:
            _other_frame(frame, notes)
    data, total = answer
    if data is None:  # a statement without a result
        return _empty_frame(), 0
    return pa.ipc.open_stream(data).read_all().to_pandas(), total


def _preview_job(emit: Any, limit: Limits, root: str, lock_timeout: float, sql: str,
                 max_rows: int) -> None:
    """In the child: the first `max_rows` rows as an Arrow IPC stream, and the row count."""
    import pyarrow as pa
    with _child_session(emit, limit, root, lock_timeout, sql) as con:
        rel = con.sql(sql)
        if rel is None:
            emit(("arrow", None, 0))
            return
        reader = rel.to_arrow_reader(PREVIEW_BATCH)
        kept, total = [], 0
        for batch in reader:
            if total < max_rows:
                kept.append(batch.slice(0, max_rows - total))
            total += batch.num_rows
        table = pa.Table.from_batches(kept, schema=reader.schema)
        sink = pa.BufferOutputStream()
        with pa.ipc.new_stream(sink, table.schema) as writer:
            writer.write_table(table)
        emit(("arrow", sink.getvalue().to_pybytes(), total))


def _empty_frame() -> "pd.DataFrame":
    import pandas as pd
    return pd.DataFrame()
