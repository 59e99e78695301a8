"""The SQL box of the Results page (curators): `dataset.snapshot.sql`'s console for the app.

The fences are the console's own (one owner, the same for `python -m dataset sql`): read-only
statements, an allow-list of table functions, no file but the store's Parquet, no credentials
(they are not in the store's database at all), and a time and memory limit, here the app's
tighter ones (`dataset.snapshot.sql.limits("app")`: 10 s and 1GB unless $GBEO_APP_SQL_TIMEOUT /
$GBEO_APP_SQL_MEMORY say otherwise). Only the rows shown are kept in memory; the rest is counted.

Each query runs in its own child process (`dataset.snapshot.sandbox`), started as a fresh
interpreter, never forked from this server's many threads: it has an OS cap on its memory and
is killed at its deadline, so one curator's query can neither stall nor kill the server.
"""
from __future__ import annotations

import pandas as pd

from app.services.common import released
from dataset.core.store import Store


def run_query(store: Store, sql: str, max_rows: int = 1000) -> tuple[pd.DataFrame, int]:
    """The first `max_rows` rows of a console query and its total row count.

    WriteRefused for what the console refuses (DuckDB's file sandbox included), QueryLimitError
    when the query runs past the app's time or memory limit, LimitRefused (a ValueError: the
    page shows its message) when $GBEO_APP_SQL_TIMEOUT / $GBEO_APP_SQL_MEMORY are out of their
    range, before anything runs.
    """
    import duckdb

    from dataset.snapshot.sql import WriteRefused, limits, preview
    with released(store):
        try:
            return preview(store, sql, max_rows, limits("app"), start="spawn")
        except duckdb.PermissionException as exc:  # DuckDB's sandbox: files outside the store
            raise WriteRefused(f"refused: this console reads only the store's tables ({exc})") \
                from None
