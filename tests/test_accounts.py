"""Curator passwords (salted scrypt), annotator sign-in by worker id, bans, and old stores."""
from __future__ import annotations

import hashlib
import subprocess
import sys

import duckdb
import pytest

from conftest import REPO, run_cli
from dataset.core import accounts
from dataset.core.accounts import Principal, SignInError
from dataset.core.store import Store

PASSWORD = "correct-horse-battery"


def test_cli_adds_a_curator_with_a_salted_scrypt_hash_only(store):
    proc = _add(store, "alice", "")
    assert proc.returncode == 1 and "at least 8 characters" in proc.stderr
    assert store.df("SELECT count(*) AS n FROM curator_credentials")["n"][0] == 0
    proc = _add(store, "alice", PASSWORD)
    assert proc.returncode == 0, proc.stderr
    row = store.df("SELECT * FROM curator_credentials").iloc[0]
    assert row["annotator_id"] == "alice" and row["algorithm"] == "scrypt"
    salt = bytes.fromhex(row["salt"])
    assert len(salt) == 16
    expected = hashlib.scrypt(PASSWORD.encode(), salt=salt, n=int(row["n"]), r=int(row["r"]),
                              p=int(row["p"]), dklen=int(row["dklen"]))
    assert row["password_hash"] == expected.hex()
    assert PASSWORD.encode() not in store.db_path.read_bytes()  # never stored in clear
    assert store.df("SELECT role FROM annotators WHERE annotator_id = 'alice'")["role"][0] == "curator"
    accounts.add_curator(store, "bob", PASSWORD)
    salts = store.df("SELECT salt, password_hash FROM curator_credentials ORDER BY 1")
    assert salts["salt"].nunique() == 2 and salts["password_hash"].nunique() == 2  # per-user salt


def _add(store, name, password, *extra):
    return subprocess.run([sys.executable, "-m", "dataset", "--store", str(store.root), "curator",
                           "add", name, "--password-stdin", *extra], cwd=REPO,
                          input=password + "\n", capture_output=True, text=True, timeout=60)


def test_cli_refuses_short_passwords_duplicates_and_annotator_ids(store):
    accounts.add_curator(store, "alice", PASSWORD)
    proc = _add(store, "alice", "another-password")
    assert proc.returncode == 1 and "already has a password" in proc.stderr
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
    assert {"curator_credentials", "bans", "curation_decisions", "response_times",
            "human_trials"} <= tables
    assert store.df("SELECT annotator_id FROM annotators")["annotator_id"].tolist() == ["old-worker"]
