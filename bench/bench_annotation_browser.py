"""Enter -> next object ready in Chromium: N annotators at once on the app, with a snapshot loop.

    python bench/bench_annotation_browser.py [--store STORE] [--annotators 8] [--objects 6]
                                             [--no-snapshots] [--quick]

The browser half of issue 38's load measurement (``bench_annotation.py`` is the service half):
the app (``streamlit run app/Home.py``) on a *copy* of ``--store`` (the README job's store; the
user's store is never written), headless Debian Chromium (``/usr/bin/chromium``), one browser
context per annotator, each signing in and rating ``--objects`` objects with the keyboard only
(six digits, the description, Enter), as the hotkey flow of the Annotate page is used. Meanwhile
a loop runs ``python -m dataset snapshot create`` against the same store, as a curator cutting
snapshots while a crowd works would.

It also prints where the CPU went, per submission: the browsers, the app's server, the snapshot
loop (the browsers share these 2 cores with the server, as the goal asks). Per submission it
times Enter -> the response stored (its row in ``STORE/live.sqlite``) and Enter -> the
next object ready (the progress line counts it and question 1 has the focus again). The
baseline in the same run is one annotator alone, without the snapshot loop: the ratio says
what the crowd and the snapshots cost on top of the browser's own work. The goal is the
issue's: a median Enter -> next object of at most 5 s for 8 annotators with the snapshot loop on
these 2 cores (the browsers run on the same machine, so their cost is included).

``--quick`` (what CI runs): 2 annotators x 2 objects on the tiny demo built in a temporary
folder when no ``--store`` is given; its figures are not the benchmark's.
"""
from __future__ import annotations

import asyncio
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from harness import REPO, Bench, CpuByKind

from app.launch import serve, stop as stop_process
from dataset.core.live import live_path

BUDGET_S = 5.0        # issue 38: median Enter -> next object ready, 8 annotators + snapshots
CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
KEYS = "152341"       # one answer per question, as a keyboard user types them
DESCRIPTION = "this {} has a long narrow body, wide flat parts on both sides and a rounded front"
TIMEOUT_MS = 180_000  # one step under load; a stalled app fails the run rather than hanging it
RADIO_FOCUSED = "() => document.activeElement && document.activeElement.type === 'radio'"
POLL_MS = 50         # how often a wait looks at the page (see `_shows`)
HAS_TEXT = "(t) => document.body.textContent.includes(t)"
ANSWERED = """(i) => { const g = document.querySelectorAll('[role="radiogroup"]')[i];
    return !!g && g.querySelector('input:checked') !== null; }"""


@contextmanager
def snapshot_loop(root: Path, enabled: bool):
    """``snapshot create`` again and again on the store while the block runs (one process at a
    time, each in its own process group, stopped at the end); yields a list that counts them."""
    done: list[str] = []
    if not enabled:
        yield done
        return
    finished = False

    def loop():
        k = 0
        while not finished:
            k += 1
            name = f"load-{os.getpid()}-{k}"
            p = subprocess.Popen([sys.executable, "-m", "dataset", "--store", str(root),
                                  "snapshot", "create", name, "--note", "browser load bench"],
                                 cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                 start_new_session=True)
            procs.append(p)
            p.wait()
            if p.returncode == 0:
                done.append(name)

    import threading
    procs: list[subprocess.Popen] = []
    t = threading.Thread(target=loop, daemon=True)
    t.start()
    try:
        yield done
    finally:
        finished = True
        for p in procs:
            if p.poll() is None:
                stop_process(p)
        t.join(timeout=120)


async def _answer(page, i: int, key: str, tries: int = 3) -> None:
    """Answer question ``i`` with ``key``, as a person does: press it, and look that it took.
    A key pressed while the page redraws after the previous answer (each answer is a draft save
    and a rerun) can land on the old page and be lost; a person then sees the question still
    empty and answers it again, so the bench does the same (focusing that question first)."""
    for attempt in range(tries):
        if attempt:
            group = page.get_by_role("radiogroup").nth(i)
            await group.get_by_role("radio").nth(int(key) - 1).focus()
        await page.keyboard.press(key)
        try:
            await page.wait_for_function(ANSWERED, arg=i, timeout=10_000, polling=POLL_MS)
            return
        except Exception:  # playwright's TimeoutError: not answered yet, look again
            continue
    raise RuntimeError(f"question {i + 1} stayed unanswered after {tries} presses of {key!r}")


async def _shows(page, text: str) -> None:
    """Wait until the page holds ``text``, looking every `POLL_MS`.

    Not Playwright's default for ``wait_for_function`` (every animation frame): with 8 pages
    waiting at once, polling each at 60 Hz was the instrument's own load on these 2 cores, a
    cost a real annotator's browser does not have. 50 ms is far below the 5 s being measured."""
    await page.wait_for_function(HAS_TEXT, arg=text, polling=POLL_MS)


async def _stored(live: Path, worker: str, n: int, timeout: float) -> bool:
    """Whether ``worker`` has ``n`` responses in the store (``STORE/live.sqlite``, where a
    submission is stored first) within ``timeout`` seconds, looking every `POLL_MS`. The page
    cannot tell: the previous object's "Stored — thank you." is still on it when Enter is
    pressed."""
    import sqlite3
    con = sqlite3.connect(f"file:{live}?mode=ro", uri=True, timeout=30)
    deadline = time.perf_counter() + timeout
    try:
        while con.execute("SELECT count(*) FROM responses WHERE annotator_id = ?",
                          [worker]).fetchone()[0] < n:
            if time.perf_counter() > deadline:
                return False
            await asyncio.sleep(POLL_MS / 1000)
        return True
    finally:
        con.close()


async def _submit(page, live: Path, worker: str, n: int, cls: str, refused: list[str]) -> None:
    """Enter, then wait for the response to be stored. A submission the page refuses (a key
    that landed while the form redrew, so the server never had that answer) is fixed as a
    person fixes it: answer the questions the page names again and submit once more; each such
    refusal is counted (`refused`), since it is a lost keystroke the crowd would meet too."""
    from dataset.core.schema import get_class
    await page.keyboard.press("Enter")
    for attempt in range(3):
        if await _stored(live, worker, n, TIMEOUT_MS / 1000 / 3):
            return
        body = await page.inner_text("body")
        named = [i for i, a in enumerate(get_class(cls).attributes)
                 if f"{a.question}: choose one of the five answers" in body]
        refused.append(f"{worker} object {n}: not stored; the page named questions "
                       f"{[i + 1 for i in named]}")
        for i in named:
            await page.get_by_role("radiogroup").nth(i).get_by_role("radio").nth(
                int(KEYS[i]) - 1).check()
        await page.get_by_role("button", name="Submit").click()
    raise RuntimeError(f"{worker}: object {n} was not stored after 3 submissions")


async def _annotator(browser, url: str, worker: str, n: int, target: int,
                     stored: list[float], ready: list[float], live: Path,
                     refused: list[str]) -> None:
    """One worker: sign in, open Annotate, rate ``n`` objects with the keyboard."""
    from app.services.completion import progress_text
    from dataset.core.schema import class_names
    ctx = await browser.new_context(viewport={"width": 1280, "height": 900})
    try:
        page = await ctx.new_page()
        page.set_default_timeout(TIMEOUT_MS)
        await page.goto(url)
        await page.get_by_role("textbox", name="Worker id").fill(worker)
        await page.get_by_role("button", name="Sign in").first.click()
        await page.get_by_text(f"Signed in as {worker} (annotator).").wait_for()
        await page.get_by_role("link", name="Annotate", exact=True).click()
        await page.get_by_text("Describe the object").first.wait_for()
        for k in range(n):
            await page.wait_for_function(RADIO_FOCUSED, polling=POLL_MS)
            body = await page.inner_text("body")
            cls = next((c for c in class_names() if f"This object is a {c}." in body), None)
            if cls is None:   # the queue ran out for this worker: nothing more to time
                return
            for i, key in enumerate(KEYS):
                await _answer(page, i, key)
            box = page.get_by_role("textbox", name="Describe the object")
            await box.click()   # focused already after the sixth key, unless one was retried
            await box.press("End")
            await page.keyboard.type(DESCRIPTION.format(cls))
            t0 = time.perf_counter()
            await _submit(page, live, worker, k + 1, cls, refused)
            stored.append(time.perf_counter() - t0)
            await _shows(page, progress_text(k + 1, target))
            if k + 1 < n:
                await page.wait_for_function(RADIO_FOCUSED, polling=POLL_MS)
            ready.append(time.perf_counter() - t0)
    except Exception:
        # what the page showed when a step timed out: the first thing to look at
        out = REPO / "bench" / "out"
        out.mkdir(parents=True, exist_ok=True)
        try:
            await page.screenshot(path=str(out / f"bench_annotation_browser-{worker}.png"))
            (out / f"bench_annotation_browser-{worker}.txt").write_text(
                await page.inner_text("body"))
        except Exception:  # the page itself is gone: the original error says more
            pass
        raise
    finally:
        await ctx.close()


async def _crowd(url: str, workers: list[str], n: int, target: int, live: Path):
    from playwright.async_api import async_playwright
    stored: list[float] = []
    ready: list[float] = []
    refused: list[str] = []
    async with async_playwright() as p:
        browser = await p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS,
                                          headless=True)
        try:
            await asyncio.gather(*(_annotator(browser, url, w, n, target, stored, ready, live,
                                              refused)
                                   for w in workers))
        finally:
            await browser.close()
    return stored, ready, refused


def measure(root: Path, work: Path, annotators: int, objects: int, prefix: str,
            snapshots: bool) -> dict:
    """One load case on the store at ``root``: the app served, the crowd in one browser, the
    snapshot loop beside it when ``snapshots``; the per-submission seconds and counts."""
    from app.ui import DEFAULT_TARGET
    target = DEFAULT_TARGET   # the Annotate page's, without ?target=
    workers = [f"{prefix}-{i}" for i in range(annotators)]
    with serve(root, work / f"streamlit-{prefix}.log") as url, \
            snapshot_loop(root, snapshots) as made, CpuByKind(process_kind) as cpu:
        t0 = time.perf_counter()
        stored, ready, refused = asyncio.run(_crowd(url, workers, objects, target,
                                                    live_path(root)))
        wall = time.perf_counter() - t0
    return {"stored": stored, "ready": ready, "snapshots": len(made), "wall": wall,
            "cpu": cpu.seconds(), "refused": refused}


def process_kind(cmdline: str) -> str:
    """Where the CPU goes: the browsers, the app's server, the snapshot loop, the bench itself
    and Playwright's driver (Chromium renames some of its processes, so an empty command line
    is a browser's; its profile folder is named after Playwright, so Chromium is asked first)."""
    if "streamlit" in cmdline:
        return "app server"
    if "snapshot create" in cmdline:
        return "snapshot loop"
    if "chrom" in cmdline or not cmdline:
        return "browsers"
    if "playwright" in cmdline:
        return "playwright driver"
    return "bench"


def _p90(xs: list[float]) -> float:
    return sorted(xs)[min(len(xs) - 1, int(0.9 * len(xs)))]


def _tiny_store(work: Path) -> Path:
    """The tiny demo preset, built in ``work`` (quick mode without ``--store``)."""
    root = work / "store"
    with open(work / "build-demo.log", "w") as log:
        subprocess.run([sys.executable, "-m", "dataset", "--store", str(root), "build-demo",
                        "--preset", "tiny"], cwd=REPO, check=True, stdout=log, stderr=log)
    return root


def main(argv: list[str] | None = None) -> None:
    bench = Bench("bench_annotation_browser", __doc__, store=True)
    p = bench.parser
    p.add_argument("--annotators", type=int, default=8)
    p.add_argument("--objects", type=int, default=6, help="objects each annotator rates")
    p.add_argument("--no-snapshots", action="store_true", help="no snapshot loop beside them")
    args = bench.parse(argv)
    if not CHROMIUM.exists():
        sys.exit(f"bench_annotation_browser: needs Debian chromium at {CHROMIUM} "
                 f"(apt-get install -y chromium)")
    if args.quick:
        args.annotators, args.objects = min(args.annotators, 2), min(args.objects, 2)
    if not (1 <= args.annotators <= 64 and 1 <= args.objects <= 100):
        sys.exit("bench_annotation_browser: --annotators must be 1..64 and --objects 1..100")
    work = Path(tempfile.mkdtemp(prefix="bench-annotation-browser-"))
    try:
        if args.store:
            root = work / "store"
            # the user's store is never written: the crowd and the snapshots go to a copy
            shutil.copytree(args.store, root, symlinks=True,
                            ignore=shutil.ignore_patterns("models", "cache"))
        else:
            root = _tiny_store(work)
        print(f"app on a copy of {args.store or 'the tiny demo'}; Chromium {CHROMIUM}; "
              f"{os.cpu_count()} cores")
        base = measure(root, work, 1, args.objects, "alone", snapshots=False)
        load = measure(root, work, args.annotators, args.objects, "crowd",
                       snapshots=not args.no_snapshots)
    except BaseException:
        print(f"bench_annotation_browser: failed; the store copy and the app's logs are kept "
              f"in {work}", file=sys.stderr)
        raise
    shutil.rmtree(work, ignore_errors=True)
    print(f"{'case':44s} {'n':>4s} {'stored med/p90 s':>17s} {'next med/p90 s':>15s} "
          f"{'snapshots':>9s}")
    for name, r in (("1 annotator, no snapshots", base),
                    (f"{args.annotators} annotators"
                     f"{'' if args.no_snapshots else ' + snapshot loop'}", load)):
        if not r["ready"]:
            sys.exit(f"bench_annotation_browser: {name}: no submission was timed")
        print(f"{name:44s} {len(r['ready']):4d} {statistics.median(r['stored']):8.2f} / "
              f"{_p90(r['stored']):5.2f} {statistics.median(r['ready']):7.2f} / "
              f"{_p90(r['ready']):5.2f} {r['snapshots']:9d}")
        for line in r["refused"]:
            print(f"{'':4s}refused submission: {line}")
        cpu = r["cpu"]
        print(f"{'':4s}CPU seconds per submission: " + ", ".join(
            f"{k} {v / len(r['ready']):.2f}" for k, v in sorted(cpu.items(), key=lambda kv: -kv[1]))
            + f" (wall {r['wall']:.0f} s, {sum(cpu.values()) / r['wall']:.2f} cores busy)")
        bench.note(**{f"{name} CPU s per submission, {k}": v / len(r["ready"])
                      for k, v in cpu.items()})
        bench.note(**{f"{name} stored median s": statistics.median(r["stored"]),
                      f"{name} stored p90 s": _p90(r["stored"]),
                      f"{name} next median s": statistics.median(r["ready"]),
                      f"{name} next p90 s": _p90(r["ready"]),
                      f"{name} submissions": len(r["ready"]),
                      f"{name} refused submissions": len(r["refused"]),
                      f"{name} snapshots": r["snapshots"]})
    med = statistics.median(load["ready"])
    bench.compare("Enter -> next object, crowd", med, statistics.median(base["ready"]),
                  "one annotator alone")
    bench.compare("Enter -> next object, crowd median", med, BUDGET_S, "the 5 s budget",
                  goal=1.0)
    print(f"\ngoal: median Enter -> next object <= {BUDGET_S:g} s with 8 annotators and the "
          f"snapshot loop (issue 38)")
    bench.finish()


if __name__ == "__main__":
    main()
