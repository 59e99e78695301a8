"""The SQL box of the Results page (curators): `dataset.snapshot.sql`'s console for the app."""
from __future__ import annotations

import pandas as pd

from app.services.common import released
from dataset.core.store import Store


HIDDEN_TABLES = ("curator_credentials",)


def run_query(store: Store, sql: str, max_rows: int = 1000) -> tuple[pd.DataFrame, int]:
    """The SQL box: `dataset.snapshot.sql.run_sql`'s guard (read-only, no files outside the store).

    The credentials table is refused on top of that: even salted hashes are not for display.
    Returns the first `max_rows` rows and the total row count.
    """
    import duckdb

    from dataset.snapshot.sql import WriteRefused, run_sql
    try:
        tables = {t.lower().rsplit(".", 1)[-1] for t in duckdb.get_table_names(sql)}
    except duckdb.Error:
        tables = set()  # run_sql reports the parse error itself
    if tables & set(HIDDEN_TABLES) or any(h in sql.lower() for h in HIDDEN_TABLES):
        raise WriteRefused("refused: curator credentials are not readable from the app")
    with released(store):
        try:
            df = run_sql(store, sql)
        except duckdb.PermissionException as exc:  # DuckDB's sandbox: files outside the store
            raise WriteRefused(f"refused: this console reads only the store's tables ({exc})") \
                from None
    return df.head(max_rows), len(df)
