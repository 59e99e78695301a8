"""The end of a crowd worker's session: the target reached, its completion code, the time left.

MTurk and Prolific pay a worker who pastes back a code the task gave them, and Prolific states
a study's length in minutes; a worker who cannot tell how much is left, or who passes the
target without being told, either stops early or works unpaid. The code itself (an HMAC under
a key in STORE/secrets/) is `dataset.core.completion`'s; this module says what the Annotate
page shows.
"""
from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from datetime import datetime, timezone

from dataset.core import completion
from dataset.core.store import Store

MIN_OWN = 3          # responses of this session before its own pace is trusted over the crowd's
CROWD_SAMPLE = 500   # the crowd's latest responses the fallback median is taken over
MAX_SECONDS = 3600   # a form left open longer (a lunch break) says nothing about the pace


@dataclass(frozen=True)
class Estimate:
    """About `minutes` for the `remaining` objects, at `per_object` seconds each (a median)."""
    minutes: int
    remaining: int
    per_object: float
    source: str  # "this session" or "other annotators"

    def text(self) -> str:
        objects = "object" if self.remaining == 1 else f"{self.remaining} objects"
        return (f"About {self.minutes} min for the remaining {objects} (a median of "
                f"{self.per_object:.0f} s per object, from {self.source})")


def estimate(own: list[float], crowd: list[float], remaining: int) -> Estimate | None:
    """The time left, from this session's own times once it has `MIN_OWN`, else the crowd's;
    None when nothing is left or no time was ever measured. Whole minutes, at least 1."""
    if remaining <= 0:
        return None
    own = [s for s in own if 0 < s <= MAX_SECONDS]
    crowd = [s for s in crowd if 0 < s <= MAX_SECONDS]
    times, source = (own, "this session") if len(own) >= MIN_OWN else (crowd, "other annotators")
    if not times:
        return None
    per = float(statistics.median(times))
    return Estimate(max(1, math.floor(per * remaining / 60 + 0.5)), remaining, per, source)


def session_estimate(store: Store, annotator_id: str, since: datetime | None,
                     remaining: int) -> Estimate | None:
    """`estimate` from the stored times on task: this worker's since `since` (their session's
    start, UTC; None: none of theirs) and the crowd's latest, banned workers left out.

    Read from the live store (STORE/live.sqlite, where submissions land first and stay), so
    neither waits for store.duckdb's writer; the crowd's older times, from before the live
    store, come from store.duckdb's `response_times` only if that file is free right now."""
    from app.services import liveview
    from dataset.core.live import StoreBusy, live_store, without_waiting
    if remaining <= 0:
        return None
    with live_store(store.root).read() as con:
        own = [] if since is None else [r[0] for r in con.execute(
            "SELECT seconds FROM responses WHERE annotator_id = ? AND submitted_at >= ?",
            [annotator_id, since.replace(tzinfo=timezone.utc).timestamp()]).fetchall()]
        if len(own) >= MIN_OWN:
            return estimate(own, [], remaining)
        crowd = con.execute("SELECT response_id, annotator_id, seconds FROM responses ORDER BY "
                            "submitted_at DESC LIMIT ?", [CROWD_SAMPLE]).fetchall()
    if len(crowd) < CROWD_SAMPLE:
        try:
            with without_waiting(store) as con:
                crowd += con.execute("SELECT response_id, annotator_id, seconds FROM "
                                     "response_times ORDER BY submitted_at DESC LIMIT ?",
                                     [CROWD_SAMPLE]).fetchall()
        except StoreBusy:
            pass  # the live store's times suffice; the page must not wait
    banned = liveview.current(store).bans
    seen: set[str] = set()
    times = []
    for rid, who, seconds in crowd:
        if rid not in seen and who not in banned:
            seen.add(rid)
            times.append(float(seconds))
    return estimate(own, times[:CROWD_SAMPLE], remaining)


def progress_text(done: int, target: int) -> str:
    """The progress bar's line: never "21 of 20" without a word; past the target it says so."""
    if done < target:
        return f"{done} of {target} this session"
    extra = f" ({done - target} more than the target)" if done > target else ""
    return f"{done} rated this session — the target of {target} is reached{extra}"


def target_reached_text(done: int, target: int, code: str | None) -> str:
    """What a worker at the target is told, plainly: the target, the code, what to do next."""
    rated = f"You have rated {min(done, target)} of {target}" + \
        (f" (and {done - target} more)" if done > target else "")
    if code is None:
        return f"{rated} — the target is reached, thank you. You may go on or close the tab."
    return (f"{rated} — the target is reached, thank you. Here is your completion code (paste "
            f"it into the task page to be paid); you may go on or close the tab.")


def code_for_session(store: Store, annotator_id: str, session_id: str | None, done: int,
                     target: int) -> str | None:
    """The session's completion code once `done` reaches `target`; None before, and None
    without a session (a code names its session, or the curator could not tell it apart)."""
    if session_id is None or done < target:
        return None
    return completion.completion_code(store.root, annotator_id, session_id, target)


def verify_for_curator(store: Store, principal, code: str) -> completion.Completion:
    """`dataset.core.completion.verify_code` for the Curate page: curators only (a worker who
    could try codes here could search for one), CodeRefused when the code does not verify."""
    from app.services.signin import check_curator
    check_curator(store, principal)
    return completion.verify_code(store.root, code)
