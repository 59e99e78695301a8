"""Curator passwords (salted scrypt), annotator sign-in by worker id, bans, and old stores."""
from __future__ import annotations

import hashlib
import subprocess
import sys

import duckdb
import pytest

from conftest import REPO, run_cli
from dataset.core import accounts, credentials
from dataset.core.accounts import Principal, SignInError
from dataset.core.store import Store

PASSWORD = "correct-horse-battery"


def _credentials(store, sql="SELECT * FROM credentials"):
    """The secrets file's rows as dicts (it is SQLite, outside store.duckdb)."""
    import sqlite3
    path = credentials.credentials_path(store.root)
    if not path.exists():
        return []
    con = sqlite3.connect(path)
    con.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in con.execute(sql)]
    finally:
        con.close()


def test_cli_adds_a_curator_with_a_salted_scrypt_hash_only(store):
    proc = _add(store, "alice", "")
    assert proc.returncode == 2 and "at least 8 characters" in proc.stderr
    assert _credentials(store) == []
    proc = _add(store, "alice", PASSWORD)
    assert proc.returncode == 0, proc.stderr
    row = _credentials(store)[0]
    assert row["annotator_id"] == "alice" and row["algorithm"] == "scrypt"
    salt = bytes.fromhex(row["salt"])
    assert len(salt) == 16
    expected = hashlib.scrypt(PASSWORD.encode(), salt=salt, n=int(row["n"]), r=int(row["r"]),
                              p=int(row["p"]), dklen=int(row["dklen"]))
    assert row["password_hash"] == expected.hex()
    assert PASSWORD.encode() not in store.db_path.read_bytes()  # never stored in clear
    path = credentials.credentials_path(store.root)
    assert PASSWORD.encode() not in path.read_bytes()
    assert row["password_hash"].encode() not in store.db_path.read_bytes()  # not in the store db
    assert store.df("SELECT role FROM annotators WHERE annotator_id = 'alice'")["role"][0] == "curator"
    accounts.add_curator(store, "bob", PASSWORD)
    salts = _credentials(store, "SELECT salt, password_hash FROM credentials ORDER BY 1")
    assert len({r["salt"] for r in salts}) == 2 and len({r["password_hash"] for r in salts}) == 2


def _add(store, name, password, *extra):
    return subprocess.run([sys.executable, "-m", "dataset", "--store", str(store.root), "curator",
                           "add", name, "--password-stdin", *extra], cwd=REPO,
                          input=password + "\n", capture_output=True, text=True, timeout=60)


def test_cli_refuses_short_passwords_duplicates_and_annotator_ids(store):
    accounts.add_curator(store, "alice", PASSWORD)
    proc = _add(store, "alice", "another-password")
    assert proc.returncode == 2 and "already has a password" in proc.stderr
    assert _add(store, "alice", "another-password", "--replace").returncode == 0
    accounts.sign_in_curator(store, "alice", "another-password")
    with pytest.raises(ValueError, match="at least 8"):
        accounts.add_curator(store, "carol", "short")
    with pytest.raises(SignInError):
        accounts.sign_in_curator(store, "alice", PASSWORD)
    accounts.sign_in_annotator(store, "W123")
    with pytest.raises(ValueError, match="annotator's worker id"):
        accounts.add_curator(store, "W123", PASSWORD)
    with pytest.raises(ValueError, match="not valid"):
        accounts.add_curator(store, "../evil", PASSWORD)
    listing = run_cli("dataset", "curator", "list", store=store, check=True).stdout
    assert "alice" in listing and "True" in listing


def test_wrong_password_and_unknown_name_are_refused_alike(store):
    accounts.add_curator(store, "alice", PASSWORD)
    assert accounts.sign_in_curator(store, " alice ", PASSWORD) == Principal("alice", "curator")
    messages = set()
    for name, password in [("alice", PASSWORD + "x"), ("alicia", PASSWORD), ("alice", ""),
                           ("", PASSWORD), ("x' OR 1=1 --", PASSWORD)]:
        with pytest.raises(SignInError) as err:
            accounts.sign_in_curator(store, name, password)
        messages.add(str(err.value))
    assert messages == {accounts.SIGN_IN_REFUSED}
    assert "name or" in accounts.SIGN_IN_REFUSED  # says neither which part was wrong


def test_annotator_sign_in_registers_ids_and_protects_curator_names(store):
    accounts.add_curator(store, "alice", PASSWORD)
    assert accounts.sign_in_annotator(store, "A1B2C3") == Principal("A1B2C3", "annotator")
    assert accounts.sign_in_annotator(store, "A1B2C3").role == "annotator"  # again: same person
    assert store.df("SELECT role FROM annotators WHERE annotator_id = 'A1B2C3'")["role"][0] == \
        "annotator"
    with pytest.raises(SignInError, match="curator password"):
        accounts.sign_in_annotator(store, "alice")
    for bad in ["", " ", "a", "x" * 65, "semi;colon", "../../etc", "amt:anonymous"]:
        with pytest.raises(ValueError, match="not valid"):
            accounts.sign_in_annotator(store, bad)


def test_bans_need_a_curator_a_reason_and_an_annotator(store):
    accounts.add_curator(store, "alice", PASSWORD)
    cur = accounts.sign_in_curator(store, "alice", PASSWORD)
    ann = accounts.sign_in_annotator(store, "W1")
    accounts.sign_in_annotator(store, "W2")
    with pytest.raises(PermissionError, match="curator"):
        accounts.ban(store, ann, "W2", "spam")
    with pytest.raises(PermissionError, match="curator"):
        accounts.ban(store, Principal("W1", "curator"), "W2", "spam")  # forged role: store says no
    with pytest.raises(ValueError, match="reason"):
        accounts.ban(store, cur, "W2", "  ")
    with pytest.raises(KeyError, match="unknown annotator"):
        accounts.ban(store, cur, "nobody", "spam")
    with pytest.raises(ValueError, match="only annotators"):
        accounts.ban(store, cur, "alice", "spam")
    accounts.ban(store, cur, "W2", "straight-lining")
    with pytest.raises(ValueError, match="banned since"):
        accounts.ban(store, cur, "W2", "again")
    bans = accounts.list_bans(store)
    assert bans[["annotator_id", "banned_by", "reason"]].values.tolist() == \
        [["W2", "alice", "straight-lining"]]


def test_an_old_store_gains_the_new_tables_on_open(tmp_path):
    root = tmp_path / "old"
    root.mkdir()
    con = duckdb.connect(str(root / "store.duckdb"))
    con.execute("CREATE TABLE annotators (annotator_id VARCHAR PRIMARY KEY, role VARCHAR NOT NULL "
                "CHECK (role IN ('annotator', 'curator')), created_at TIMESTAMP NOT NULL DEFAULT "
                "current_timestamp, note VARCHAR)")
    con.execute("INSERT INTO annotators (annotator_id, role) VALUES ('old-worker', 'annotator')")
    con.close()
    store = Store(root)
    tables = set(store.df("SELECT table_name FROM information_schema.tables")["table_name"])
    assert {"bans", "curation_decisions", "response_times", "human_trials"} <= tables
    assert "curator_credentials" not in tables  # kept in STORE/secrets/, not in the database
    assert store.df("SELECT annotator_id FROM annotators")["annotator_id"].tolist() == ["old-worker"]


def _old_store_with_credentials(root, name="alice", password=PASSWORD):
    """A store as made before issue 26.1: the hashes in a `curator_credentials` table."""
    store = Store(root)
    accounts.add_curator(store, name, password)
    row = _credentials(store)[0]
    credentials.credentials_path(root).unlink()
    con = duckdb.connect(str(store.db_path))
    con.execute("CREATE TABLE curator_credentials (annotator_id VARCHAR PRIMARY KEY, algorithm "
                "VARCHAR NOT NULL, salt VARCHAR NOT NULL, password_hash VARCHAR NOT NULL, n INTEGER "
                "NOT NULL, r INTEGER NOT NULL, p INTEGER NOT NULL, dklen INTEGER NOT NULL, created_at "
                "TIMESTAMP NOT NULL, updated_at TIMESTAMP NOT NULL)")
    con.execute("INSERT INTO curator_credentials VALUES (?, ?, ?, ?, ?, ?, ?, ?, now(), now())",
                [row[k] for k in ("annotator_id", "algorithm", "salt", "password_hash", "n", "r", "p",
                                  "dklen")])
    con.close()
    assert row["password_hash"].encode() in store.db_path.read_bytes()
    return row


def test_26_1_an_old_stores_credentials_move_to_the_secrets_file_on_open(tmp_path):
    root = tmp_path / "old"
    row = _old_store_with_credentials(root)
    store = Store(root)  # a fresh handle: its first open migrates
    assert accounts.sign_in_curator(store, "alice", PASSWORD) == Principal("alice", "curator")
    tables = set(store.df("SELECT table_name FROM duckdb_tables()")["table_name"])
    assert "curator_credentials" not in tables
    assert _credentials(store)[0]["password_hash"] == row["password_hash"]
    # the dropped table's bytes are overwritten too, not only unlinked from the catalog
    data = store.db_path.read_bytes()
    assert row["password_hash"].encode() not in data and row["salt"].encode() not in data
    path = credentials.credentials_path(root)
    assert path.stat().st_mode & 0o777 == 0o600 and path.parent.stat().st_mode & 0o777 == 0o700


def test_26_1_a_credentials_file_that_is_not_a_plain_file_is_refused_unread(tmp_path):
    import os
    store = Store(tmp_path / "s")
    store.ensure_schema()
    credentials.secrets_dir(store.root)
    os.symlink("/etc/passwd", credentials.credentials_path(store.root))
    with pytest.raises(PermissionError, match="symbolic link"):
        accounts.add_curator(store, "alice", PASSWORD)
    with pytest.raises(PermissionError, match="symbolic link"):
        credentials.get(store.root, "alice")
