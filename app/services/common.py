"""What every page's services share: the store handle, form tokens, the snapshot cache.

Concurrency: Streamlit serves every session from a thread of one process; `app.appstore.AppStore`
serialises their store access and shares one briefly held connection (see there); across
processes (a snapshot or an import from the command line) the store's wait-and-retry on the
file lock applies. The Annotate page's writes (drafts, submissions, skips, sessions) never take
that lock: they go to the live store (`dataset.core.live`, SQLite in WAL mode), and the mover
(`dataset.core.mover`) takes answers on into store.duckdb when it is free (issue 38). Each
submission is one transaction keyed by a token issued when its form was shown, so a double
submit stores one response.
"""
from __future__ import annotations

import re
import secrets
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

from app.appstore import AppStore
from dataset.core.store import Store


def open_store(root: str | Path | None = None) -> AppStore:
    store = AppStore(root)
    store.ensure_schema()
    return store


def new_token(prefix: str) -> str:
    """An unguessable id for one form instance; it becomes the stored row's key."""
    return f"{prefix}-{secrets.token_hex(12)}"


TOKEN_RE = re.compile(r"^(app|trial)-[0-9a-f]{24}$")


@contextmanager
def released(store: Store):
    """Code that opens the store file itself runs without the app's lingering connection."""
    if isinstance(store, AppStore):
        with store.released():
            yield
    else:
        yield


@lru_cache(maxsize=8)
def _snapshot(store_root: str, version: str):
    """A verified snapshot, loaded once per process (snapshots never change)."""
    from dataset import snapshot
    return snapshot.load(version, Store(store_root))


def load_snapshot(store: Store, version: str):
    return _snapshot(str(store.root), version)
