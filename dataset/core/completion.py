"""Completion codes: what a crowd worker pastes back into MTurk or Prolific to be paid.

A worker who reaches their session's target is shown one code for that session. The curator
must be able to tell a code the app issued from one a worker made up, altered (a bigger
target, another worker's id) or copied from a forum, without trusting anything a worker or
the SQL console could have written. So a code carries what it is about (worker, session,
target) and an HMAC-SHA256 of exactly that under STORE/secrets/completion.key (made on first
use by `credentials.secret_key`: a 0600 file outside every console's reach, as the session
and gold keys are). Nothing about codes is kept in store.duckdb: verifying needs only the code
and the key.

Format: ``WORKER:SESSION:TARGET:MAC`` (``:`` occurs in none of the parts: worker ids follow
`accounts.ID_RE`, session ids are URL-safe base64). MAC is the first 20 hex digits (80 bits)
of the HMAC; a guess succeeds once in 2**80, and every guess needs the curator to try it.
"""
from __future__ import annotations

import hashlib
import hmac
import re
from dataclasses import dataclass
from pathlib import Path

from dataset.core.errors import Refused

KEY_FILE = "completion.key"
MAC_HEX = 20
MAX_TARGET = 1000   # the app's ?target= bound (app.ui.session_target)
_WORKER = r"[A-Za-z0-9][A-Za-z0-9_.-]{1,63}"   # accounts.ID_RE
_SESSION = r"[A-Za-z0-9_-]{24}"                # sessions.start_session's ids
CODE_RE = re.compile(rf"({_WORKER}):({_SESSION}):([1-9][0-9]{{0,3}}):([0-9a-fA-F]{{{MAC_HEX}}})")


class CodeRefused(Refused):
    """A completion code that does not verify; the message says which part is wrong."""


@dataclass(frozen=True)
class Completion:
    """What a verified code says: this worker reached this target in this session."""
    worker: str
    session_id: str
    target: int


def _mac(key: bytes, worker: str, session_id: str, target: int) -> str:
    msg = "\x1f".join(["gbeo-completion-v1", worker, session_id, str(int(target))]).encode()
    return hmac.new(key, msg, hashlib.sha256).hexdigest()[:MAC_HEX]


def _key(root: str | Path) -> bytes:
    from dataset.core.credentials import secret_key
    return secret_key(root, KEY_FILE)


def completion_code(root: str | Path, worker: str, session_id: str, target: int) -> str:
    """The code for `worker` having reached `target` responses in session `session_id`.

    The same inputs always give the same code (a reload shows the worker the same code);
    a bad part is a ValueError naming it, since a code that could never verify is a bug."""
    if not re.fullmatch(_WORKER, str(worker)):
        raise ValueError(f"worker id {worker!r}: expected letters, digits, '_', '.' or '-'")
    if not re.fullmatch(_SESSION, str(session_id)):
        raise ValueError(f"session id {session_id!r}: expected 24 URL-safe characters")
    if not isinstance(target, int) or not 1 <= target <= MAX_TARGET:
        raise ValueError(f"target {target!r}: expected a whole number from 1 to {MAX_TARGET}")
    return f"{worker}:{session_id}:{target}:{_mac(_key(root), worker, session_id, target)}"


def verify_code(root: str | Path, code: str) -> Completion:
    """The worker, session and target a genuine code names; CodeRefused for anything else.

    Blanks around the code (a paste) are ignored and the MAC's hex digits may be upper case;
    every other change (a digit of the target, a letter of the worker id) fails the MAC."""
    text = str(code).strip()
    m = CODE_RE.fullmatch(text)
    if m is None:
        shown = text if len(text) <= 120 else text[:117] + "..."
        raise CodeRefused(f"{shown!r} is not a completion code: expected WORKER:SESSION:TARGET:"
                          f"MAC (a worker id, a 24-character session id, the target 1-"
                          f"{MAX_TARGET}, {MAC_HEX} hex digits)")
    worker, session_id, target, mac = m.group(1), m.group(2), int(m.group(3)), m.group(4).lower()
    from dataset.core.credentials import secrets_dir
    folder = secrets_dir(root, create=False)
    if folder is None or not (folder / KEY_FILE).exists():
        raise CodeRefused(f"this store has no completion key (STORE/secrets/{KEY_FILE}): it "
                          f"never issued a completion code, so {worker}'s code is not from it")
    if target > MAX_TARGET or not hmac.compare_digest(_mac(_key(root), worker, session_id,
                                                           target), mac):
        raise CodeRefused(f"the code for worker {worker}, session {session_id}, target {target} "
                          f"does not verify: this store's app did not issue it, or a part of it "
                          f"was changed (pay only for a code that verifies)")
    return Completion(worker, session_id, target)
