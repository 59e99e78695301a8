"""Issue 37, points 5 and 12: a broken STORE/secrets/ gives one clear message naming the file
and the fix, in the app (AppTest, real pages) and on the command line (a subprocess), and
nothing in it is overwritten, followed or written through."""
from __future__ import annotations

import os
import shutil
import sqlite3
import stat

import pytest

from app.services import sessions, signin
from conftest import APP_CURATOR, APP_PASSWORD
from dataset.core import accounts, credentials
from test_app_pages import page, texts

PASSWORD = "correct-horse-battery"


def _snapshot(path):
    """What a path is (kind, target, bytes) without following it, to check nothing changed."""
    if not os.path.lexists(path):
        return None
    info = os.lstat(path)
    if stat.S_ISLNK(info.st_mode):
        return ("link", os.readlink(path))
    if stat.S_ISREG(info.st_mode):
        return ("file", path.read_bytes())
    return (stat.S_IFMT(info.st_mode),)


# ------------------------------------------------------------------ the app (AppTest)

def _break_key(root, how, tmp_path):
    key = root / "secrets" / "session.key"
    good = key.read_bytes()
    key.unlink()
    if how == "symlink":
        (tmp_path / "elsewhere.key").write_bytes(good)
        os.symlink(tmp_path / "elsewhere.key", key)
    elif how == "3 bytes":
        key.write_bytes(b"abc")
    elif how == "folder":
        key.mkdir()
    elif how == "fifo":
        os.mkfifo(key)
    elif how == "secrets symlink":
        key.write_bytes(good)
        shutil.move(root / "secrets", tmp_path / "moved-secrets")
        os.symlink(tmp_path / "moved-secrets", root / "secrets")
        return root / "secrets"
    return key


def _opened_with(token, name="Home"):
    from streamlit.testing.v1 import AppTest

    from conftest import REPO
    path = REPO / "app" / ("Home.py" if name == "Home" else f"pages/{name}.py")
    at = AppTest.from_file(str(path), default_timeout=60)
    at.query_params[sessions.QUERY_PARAM] = token
    return at.run()


@pytest.mark.parametrize("how", ["symlink", "3 bytes", "folder", "fifo", "secrets symlink"])
def test_37_5_a_broken_session_key_is_one_message_on_every_page_not_a_traceback(app_store, how,
                                                                                 tmp_path):
    token = sessions.start_session(app_store, signin.sign_in_annotator(app_store, "K1")).token
    broken = _break_key(app_store.root, how, tmp_path)
    before = _snapshot(broken)
    for name in ("Home", "1_Annotate"):
        at = _opened_with(token, name)
        assert not at.exception, [e.value for e in at.exception]
        errors = [e.value for e in at.error]
        assert len(errors) == 1, errors
        shown = "STORE/secrets" if how == "secrets symlink" else "STORE/secrets/session.key"
        assert shown in errors[0] and "administrator" in errors[0], errors[0]
        assert str(app_store.root) not in texts(at) and str(tmp_path) not in texts(at)
        assert not at.radio  # nothing of the page ran
    # signing in anew (which makes a session) shows the same message, also for curators
    at = page("Home")
    at.text_input[0].input("K2")
    at = [b for b in at.button if b.label == "Sign in"][0].click().run()
    assert not at.exception and "STORE/secrets" in at.error[0].value
    at = page("Home")
    at.text_input[1].input(APP_CURATOR)
    at.text_input[2].input(APP_PASSWORD)
    at = [b for b in at.button if b.label == "Sign in"][1].click().run()
    assert not at.exception and "STORE/secrets" in at.error[0].value
    assert "principal" not in at.session_state
    assert _snapshot(broken) == before  # nothing replaced, removed or followed


@pytest.mark.parametrize("how", ["random bytes", "wrong schema"])
def test_37_5_a_broken_credentials_file_is_one_message_at_curator_sign_in(app_store, how):
    path = credentials.credentials_path(app_store.root)
    path.unlink()
    if how == "random bytes":
        path.write_bytes(os.urandom(8192))
    else:
        con = sqlite3.connect(path)
        con.execute("CREATE TABLE credentials (annotator_id TEXT, pw TEXT)")
        con.execute("INSERT INTO credentials VALUES ('alice', 'x')")
        con.commit()
        con.close()
    os.chmod(path, 0o600)
    before = path.read_bytes()
    for name in (APP_CURATOR, "nobody"):  # the same for a known and an unknown name
        at = page("Home")
        at.text_input[1].input(name)
        at.text_input[2].input(APP_PASSWORD)
        at = [b for b in at.button if b.label == "Sign in"][1].click().run()
        assert not at.exception, [e.value for e in at.exception]
        assert len(at.error) == 1 and "STORE/secrets/credentials.sqlite" in at.error[0].value
        assert "curator add" in at.error[0].value and str(app_store.root) not in texts(at)
    assert path.read_bytes() == before
    # annotators, who need no credentials, still sign in
    assert signin.sign_in_annotator(app_store, "K3").annotator_id == "K3"


# --------------------------------------------------------------- the command line

def _curator_cli(store, *args, password=PASSWORD):
    import subprocess
    import sys

    from conftest import REPO
    return subprocess.run([sys.executable, "-m", "dataset", "--store", str(store.root), "curator",
                           *args], cwd=REPO, input=password + "\n", capture_output=True, text=True,
                          timeout=120)


def _one_error(proc, *needles):
    assert proc.returncode == 1, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def _broken_credentials(store, how):
    accounts.add_curator(store, "alice", PASSWORD)
    path = credentials.credentials_path(store.root)
    data = path.read_bytes()
    if how == "corrupt":
        path.write_bytes(os.urandom(len(data)))
    elif how == "truncated":
        path.write_bytes(data[:4096])
    elif how == "wrong schema":
        path.unlink()
        con = sqlite3.connect(path)
        con.execute("CREATE TABLE credentials (annotator_id TEXT PRIMARY KEY, hash TEXT)")
        con.commit()
        con.close()
    elif how == "foreign tables":
        con = sqlite3.connect(path)
        con.execute("CREATE TABLE something_else (x)")
        con.commit()
        con.close()
    elif how == "garbage journal":
        path.with_name(path.name + "-journal").write_bytes(os.urandom(2048))
        return path.with_name(path.name + "-journal")
    return path


@pytest.mark.parametrize("how", ["corrupt", "truncated", "wrong schema", "foreign tables",
                                 "garbage journal"])
def test_37_5_curator_list_and_add_name_a_broken_credentials_file(store, how):
    broken = _broken_credentials(store, how)
    path = credentials.credentials_path(store.root)
    before = (path.read_bytes(), _snapshot(broken))
    for args in (("list",), ("add", "bob", "--password-stdin"),
                 ("add", "alice", "--password-stdin", "--replace")):
        proc = _curator_cli(store, *args)
        _one_error(proc, str(broken), "nothing was read or changed")
        assert ("curator add" in proc.stderr) or ("move it out" in proc.stderr), proc.stderr
    assert (path.read_bytes(), _snapshot(broken)) == before
    assert "bob" not in set(store.df("SELECT annotator_id FROM annotators")["annotator_id"])


# ---------------------------------------------------------------------------- point 12

def test_37_12_a_symlinked_secrets_folder_is_refused_even_with_credentials_behind_it(store,
                                                                                     tmp_path):
    accounts.add_curator(store, "alice", PASSWORD)
    shutil.move(store.root / "secrets", tmp_path / "real-secrets")
    os.symlink(tmp_path / "real-secrets", store.root / "secrets")
    for args in (("list",), ("add", "bob", "--password-stdin")):
        _one_error(_curator_cli(store, *args), str(store.root / "secrets"), "symbolic link")
    with pytest.raises(credentials.SecretsError, match="symbolic link"):
        accounts.sign_in_curator(store, "alice", PASSWORD)
    with pytest.raises(credentials.SecretsError, match="symbolic link"):
        accounts.session_key(store)
    assert sorted(p.name for p in (tmp_path / "real-secrets").iterdir()) == ["credentials.sqlite"]


def test_37_12_a_dangling_secrets_link_is_an_error_not_no_password(store, tmp_path):
    accounts.add_curator(store, "alice", PASSWORD)
    shutil.rmtree(store.root / "secrets")
    os.symlink(tmp_path / "gone", store.root / "secrets")
    _one_error(_curator_cli(store, "list"), "symbolic link", "does not exist")
    assert not os.path.exists(tmp_path / "gone")  # not created through the link


def test_37_12_a_plain_file_named_secrets_gets_its_own_message(store):
    store.ensure_schema()
    (store.root / "secrets").write_text("not a folder")
    _one_error(_curator_cli(store, "list"), "is a plain file, not the secrets folder")
    _one_error(_curator_cli(store, "add", "bob", "--password-stdin"), "is a plain file")
    assert (store.root / "secrets").read_text() == "not a folder"


@pytest.mark.parametrize("name", ["credentials.sqlite", "session.key"])
def test_37_12_a_hard_link_to_a_file_outside_the_store_is_not_written_through(store, tmp_path,
                                                                            name):
    accounts.add_curator(store, "alice", PASSWORD)
    accounts.session_key(store)
    inside = store.root / "secrets" / name
    outside = tmp_path / f"outside-{name}"
    os.link(inside, outside)
    before = outside.read_bytes()
    if name == "credentials.sqlite":
        _one_error(_curator_cli(store, "add", "bob", "--password-stdin"), "hard links")
        _one_error(_curator_cli(store, "list"), "hard links")
    else:
        with pytest.raises(credentials.SecretsError, match="hard links"):
            accounts.session_key(store)
    assert outside.read_bytes() == before and os.stat(outside).st_nlink == 2


def test_37_12_a_wide_session_key_is_tightened_and_kept(store):
    key = accounts.session_key(store)
    path = store.root / "secrets" / "session.key"
    os.chmod(path, 0o644)
    os.chmod(path.parent, 0o755)
    assert accounts.session_key(store) == key  # the same key, not a new one
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(path.parent).st_mode) == 0o700


def test_37_12_secret_key_is_one_checked_maker_for_every_server_secret(store):
    a = credentials.secret_key(store.root, "gold.key")
    assert len(a) == credentials.SECRET_KEY_BYTES and a == credentials.secret_key(store.root,
                                                                                    "gold.key")
    assert a != accounts.session_key(store)
    assert not any(p.name.startswith(".") for p in (store.root / "secrets").iterdir())
    for bad in ("../x.key", "credentials.sqlite", "Gold.key", ".key"):
        with pytest.raises(ValueError, match="secret key name"):
            credentials.secret_key(store.root, bad)
