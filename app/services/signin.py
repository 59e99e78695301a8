"""Sign-in: annotators by worker id, curators by password (`dataset.core.accounts` decides)."""
from __future__ import annotations

from dataset.core import accounts
from dataset.core.accounts import Principal, SignInError, require_curator
from dataset.core.store import Store

__all__ = ["Principal", "SignInError", "sign_in_annotator", "sign_in_curator", "check_curator"]


def sign_in_annotator(store: Store, worker_id: str) -> Principal:
    return accounts.sign_in_annotator(store, worker_id)


def sign_in_curator(store: Store, name: str, password: str) -> Principal:
    return accounts.sign_in_curator(store, name, password)


def check_curator(store: Store, principal: Principal | None) -> None:
    """PermissionError unless `principal` is a curator now (pages call it before anything)."""
    with store.read() as con:
        require_curator(con, principal)
