"""Annotation at crowd scale: N simulated annotators submit while snapshots and an import run.

    python bench/bench_annotation.py [--annotators 8,50] [--objects 6] [--think 0.05] [--quick]

Each annotator is a thread of this process calling `app.services` as the Streamlit server's
threads do (one `AppStore`, no browser): sign in, take an object (`new_assignment`), answer the
six questions one click at a time (each click a `save_draft`, as the page saves the form), then
`submit_annotation` and take the next object. Meanwhile two other processes write the store:
a loop of ``python -m dataset snapshot create`` and a loop of ``python -m dataset import-amt``
(issue 38's conditions). Measured per submission:

* submit -> stored: the `submit_annotation` call (it returns once the response is durable);
* submit -> next: from the submit until the next assignment is in hand;
* lost / duplicated: after the writers stop, the store's app responses are compared with those
  the annotators were told were stored (a stored one missing, or a token or a (worker, object)
  pair stored twice).

Goals (issue 38, full mode at N = 50): submit -> stored p90 <= 0.5 s, submit -> next p90 <= 1 s,
0 lost, 0 duplicated; each is recorded as a ratio to its budget (lost and duplicated: to one
response, goal 0). The store is a temporary one (``--objects-in-store`` accepted couches with
shaded turntable rows and three imported ratings each), so the figures do not depend on a demo
store. The same file drives an older checkout's services (`--repo`), which is how issue 38's
"before" figure was taken: it only uses functions whose names did not change.
"""
from __future__ import annotations

import os
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from harness import REPO, Bench

TEXT = "a long low couch with thin square arms, three seat cushions and short legs"


def make_store(root: Path, n_objects: int) -> None:
    """A store of accepted couches with shaded turntable rows and a few imported ratings."""
    from dataset.core.store import Store
    from dataset.sources import amt as amt_import
    amt = root / "amt"
    amt.mkdir(parents=True)
    rows = "".join(f"bench{i:04d},{1 + i % 5},2,3,4,5,1,\"A couch with two seats and arms.\"\n"
                   for i in range(n_objects) for _ in range(3))
    (amt / "couch_train.csv").write_text(rows)
    more = root / "amt-more"   # what the import loop imports again and again
    more.mkdir()
    (more / "couch_train.csv").write_text("".join(
        f"extra{i:03d},{1 + i % 5},2,3,4,5,1,\"Another couch with a high back.\"\n"
        for i in range(30) for _ in range(3)))
    store = Store(root / "store")
    amt_import.import_amt(str(amt), store)
    blob = store.put_blob(b"GIF89a bench turntable")
    with store.write() as con:
        con.execute("UPDATE objects SET status = 'accepted', mesh_checksum = 'm-' || object_id")
        con.execute("INSERT INTO renders SELECT object_id, mesh_checksum, 'shaded', 'bench', 8, "
                    "64, 64, ? FROM objects", [blob])


def writer_loop(kind: str, store: Path, root: Path, repo: Path, stop: threading.Event,
                counts: dict) -> None:
    """Run `snapshot create` (a new version each time) or `import-amt` until `stop`."""
    env = {**os.environ, "GBEO_STORE": str(store), "PYTHONPATH": str(repo)}
    i = 0
    while not stop.is_set():
        i += 1
        args = (["snapshot", "create", f"bench-{i}"] if kind == "snapshot"
                else ["import-amt", str(root / "amt-more")])
        proc = subprocess.run(["nice", "-n", "5", sys.executable, "-m", "dataset", *args],
                              cwd=repo, env=env, capture_output=True, text=True)
        counts[kind] = counts.get(kind, 0) + 1
        if proc.returncode not in (0, 3):
            counts[f"{kind} failed"] = counts.get(f"{kind} failed", 0) + 1
            counts[f"{kind} error"] = proc.stderr.strip()[-300:]


def annotator(services, annotation, store, who: str, n: int, think: float, out: dict,
              start: threading.Barrier) -> None:
    """One simulated worker: n objects, six clicks each, then submit and take the next."""
    from dataset.core.schema import get_class
    rnd = random.Random(who)
    p = services.sign_in_annotator(store, who)
    start.wait()
    a = annotation.new_assignment(store, p)
    while a is not None and len(out["stored"]) < n:
        cls = get_class(a.class_name)
        answers = {}
        for attr in cls.attributes:
            time.sleep(think * rnd.uniform(0.5, 1.5))
            answers[attr.name] = attr.labels[rnd.randrange(5)]
            annotation.save_draft(store, p, a, answers, TEXT[:len(answers) * 12])
        t0 = time.perf_counter()
        r = annotation.submit_annotation(store, p, a, answers, TEXT)
        t1 = time.perf_counter()
        if r.stored:
            out["stored"].append((r.response_id, who, a.object_id))
            out["to_stored"].append(t1 - t0)
        else:
            out["refused"].append(r.errors or "duplicate")
        a = annotation.new_assignment(store, p)
        out["to_next"].append(time.perf_counter() - t0)


def _quiesce(store) -> None:
    """Let the background mover finish and close the app's lingering connection, so nothing
    touches the store while its folder is removed or the interpreter exits."""
    try:
        from dataset.core import mover
        mover.settle(store)
    except ImportError:
        pass   # a checkout from before the live store: no mover
    lease = getattr(store, "_lease", None)
    if lease is not None:
        time.sleep(2 * getattr(store, "linger", 0.1))
        lease.close()


def p(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q * (len(values) - 1))))]


def run_load(repo: Path, n_annotators: int, per_annotator: int, n_objects: int, think: float,
             writers: bool) -> dict:
    """One load run in a fresh temporary store; the figures of `run_load`'s docstring."""
    from app import services
    from app.services import annotation
    from app.services.common import open_store
    with tempfile.TemporaryDirectory(prefix="bench-annotation-") as tmp:
        root = Path(tmp)
        make_store(root, n_objects)
        store = open_store(root / "store")
        stop, counts = threading.Event(), {}
        loops = [threading.Thread(target=writer_loop, args=(k, root / "store", root, repo, stop,
                                                            counts), daemon=True)
                 for k in (("snapshot", "import") if writers else ())]
        for t in loops:
            t.start()
        if writers:
            time.sleep(1.0)   # the loops are running before the first submission
        results = {f"w{i:02d}": {"stored": [], "to_stored": [], "to_next": [], "refused": []}
                   for i in range(n_annotators)}
        start = threading.Barrier(n_annotators)
        threads = [threading.Thread(target=annotator, args=(services, annotation, store, who,
                                                            per_annotator, think, out, start))
                   for who, out in results.items()]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - t0
        stop.set()
        for t in loops:
            t.join()
        flush = getattr(annotation, "flush", None)
        if flush is not None:   # the live store's answers into store.duckdb (issue 38's mover)
            flush(store)
        stored = [s for out in results.values() for s in out["stored"]]
        with store.read() as con:
            rows = con.execute("SELECT response_id, annotator_id, object_id FROM sentences "
                               "WHERE batch = 'app'").fetchall()
            n_ratings = con.execute("SELECT count(*) FROM ratings WHERE batch = 'app'").fetchone()[0]
        _quiesce(store)
        told = {s[0] for s in stored}
        there = [r[0] for r in rows]
        lost = len(told - set(there))
        dup = (len(there) - len(set(there))) + (len(rows) - len({(r[1], r[2]) for r in rows}))
        to_stored = [x for out in results.values() for x in out["to_stored"]]
        to_next = [x for out in results.values() for x in out["to_next"]]
        refused = [x for out in results.values() for x in out["refused"]]
    return {"annotators": n_annotators, "responses": len(stored), "ratings": int(n_ratings),
            "in_store": len(there), "lost": lost, "duplicated": dup, "refused": len(refused),
            "stored_p50": p(to_stored, 0.5), "stored_p90": p(to_stored, 0.9),
            "next_p50": p(to_next, 0.5), "next_p90": p(to_next, 0.9),
            "stored_max": max(to_stored, default=float("nan")), "wall_s": wall,
            "writers": {k: v for k, v in counts.items()}}


def main(argv: list[str] | None = None) -> None:
    bench = Bench("bench_annotation", __doc__)
    bench.parser.add_argument("--annotators", default="8,50",
                              help="comma-separated crowd sizes (default 8,50)")
    bench.parser.add_argument("--objects", type=int, default=6,
                              help="objects each annotator submits (default 6)")
    bench.parser.add_argument("--objects-in-store", type=int, default=400)
    bench.parser.add_argument("--think", type=float, default=0.05,
                              help="seconds between two clicks, on average (default 0.05)")
    bench.parser.add_argument("--no-writers", action="store_true",
                              help="no snapshot and import loops (the quiet baseline)")
    bench.parser.add_argument("--repo", default=str(REPO),
                              help="the checkout whose services and CLI are measured")
    args = bench.parse(argv)
    repo = Path(args.repo).resolve()
    if str(repo) != str(sys.path[0]):
        sys.path.insert(0, str(repo))
    sizes = [int(x) for x in args.annotators.split(",") if x.strip()]
    if args.quick:
        sizes, args.objects, args.objects_in_store = [3], 2, 40
    rows = []
    for n in sizes:
        r = run_load(repo, n, args.objects, args.objects_in_store, args.think,
                     writers=not args.no_writers)
        rows.append(r)
        print(f"N={n:3d}: {r['responses']} responses ({r['in_store']} in store, {r['lost']} lost, "
              f"{r['duplicated']} duplicated, {r['refused']} refused) in {r['wall_s']:.1f} s; "
              f"submit->stored p50 {r['stored_p50']:.3f} s p90 {r['stored_p90']:.3f} s; "
              f"submit->next p50 {r['next_p50']:.3f} s p90 {r['next_p90']:.3f} s; "
              f"writers {r['writers']}", flush=True)
    top = max(rows, key=lambda r: r["annotators"])
    label = f"N={top['annotators']}"
    bench.compare(f"{label} submit->stored p90", top["stored_p90"], 0.5, "0.5 s budget", goal=1.0)
    bench.compare(f"{label} submit->next p90", top["next_p90"], 1.0, "1 s budget", goal=1.0)
    bench.compare(f"{label} responses lost", sum(r["lost"] for r in rows), 1, "one response",
                  unit="responses", goal=0.0)
    bench.compare(f"{label} responses duplicated", sum(r["duplicated"] for r in rows), 1,
                  "one response", unit="responses", goal=0.0)
    bench.note(runs=rows, repo=str(repo), think_s=args.think, objects=args.objects,
               writers=not args.no_writers,
               median_stored_s=statistics.median([r["stored_p50"] for r in rows]))
    bench.finish()


if __name__ == "__main__":
    main()
