"""Does the paper's 600 views per object buy accuracy? (issue 35.7)

HBEONet on all 600 depth views of every training couch against the 20-view default
(``--hbeonet.max-views 20``), for the same budget of gradient steps (``hbeonet.max_steps`` in
``experiments/paper-views-couch.toml``), each trained by ``training.run`` with that experiment
file and scored by its evaluation. Each run goes under ``/usr/bin/time -v``: peak RSS (the
largest process of the run's tree: the training, then its evaluation child), wall time, and the
manifest's wall time per stage; the store's size on disk after each run; voxel IoU of HBEONet's
predictions and partial-view top-1 from the published results (``results.metrics``).

A run's measurements are kept in ``STORE/studies/paper-views/<views>.json`` once it has ended,
so a rerun measures only the runs still missing. A run whose stages were stored by an earlier
attempt reuses them: its stage times are those recorded when they were built (marked "reused"),
and its peak RSS is the evaluation's alone (marked so). ``--build-time FILE`` adds the build's own
``/usr/bin/time -v`` figures (``build-demo --preset paper --classes couch``).
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd

from dataset.core.cli import command_parser

STUDY = "paper-views"
EXPERIMENT = Path(__file__).resolve().parents[2] / "experiments" / "paper-views-couch.toml"
#: (label, extra flags): the paper's views, then the default
RUNS = (("600", []), ("20", ["--hbeonet.max-views", "20"]))
PAGE = "paper-views-couch"


def main(argv: list[str] | None = None, store=None) -> int:
    p = command_parser(f"python -m evaluation study {STUDY}", __doc__.strip().split("\n")[0])
    p.add_argument("--experiment", default=str(EXPERIMENT), help="the experiment file")
    p.add_argument("--build-time", default=None, metavar="FILE",
                   help="the build's `/usr/bin/time -v` output, for the build's row")
    p.add_argument("--only", choices=[r for r, _ in RUNS], default=None,
                   help="measure only this run (the page shows what has been measured)")
    p.add_argument("--docs", default=None, metavar="FOLDER", help="write the page there")
    args = p.parse_args(argv)
    if store is None:
        p.error("give the store before the command: python -m evaluation --store STORE study ...")
    out = Path(store.root) / "studies" / STUDY
    out.mkdir(parents=True, exist_ok=True)
    for label, flags in RUNS:
        if args.only and label != args.only:
            continue
        if not (out / f"{label}.json").is_file():
            measure(store, label, flags, args.experiment, out)
    body = page(store, out, args.build_time, args.experiment)
    print(body)
    if args.docs:
        from evaluation.studies.common import write_page
        write_page(Path(args.docs), PAGE, STUDY, "The paper's 600 views per object: couches",
                   body)
    return 0


def measure(store, label: str, flags: list[str], experiment: str, out: Path) -> dict:
    """Train and evaluate one run under ``/usr/bin/time -v``; its figures, kept in ``out``."""
    log = out / f"{label}.log"
    cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "training.run", "--store",
           str(store.root), "--config", experiment, *flags]
    with open(log, "w") as f:
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT)
    text = log.read_text(errors="replace")
    if proc.returncode != 0:
        raise SystemExit(f"{STUDY}: the {label}-view run failed (exit {proc.returncode}); "
                         f"see {log}")
    run_id = _run_id(store, text)
    from training.runs import open_run
    manifest = open_run(store, run_id).manifest
    # a stage another run stored (the BEO subspace both runs share) cost this run nothing
    stages = {name: None if s["reused"] else s["seconds"]
              for name, s in manifest["classes"]["couch"].items()}
    # what a reused stage took when it was built (by the other run, or an earlier attempt)
    built = {name: s["seconds"] for name, s in manifest["classes"]["couch"].items()
             if s["reused"]}
    infos = {name: s["info"] for name, s in manifest["classes"]["couch"].items()}
    figures = {"label": label, "flags": flags, "run_id": run_id, **time_figures(text),
               "train_wall_seconds": manifest["train_wall_seconds"], "stages": stages,
               "stages_built": built,
               "hbeonet": infos.get("hbeonet", {}), "disk": _du(store.root)}
    (out / f"{label}.json").write_text(json.dumps(figures, indent=2))
    return figures


def _run_id(store, log_text: str) -> str:
    from training.runs import open_run
    found = re.findall(r"\brun ([0-9a-f]{16})\b", log_text)
    return found[-1] if found else open_run(store, "latest").run_id


def time_figures(text: str) -> dict:
    """Peak RSS (GB) and wall seconds from GNU time's ``-v`` report."""
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", text)
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): ([\d:.]+)", text)
    seconds = None
    if wall:
        parts = [float(x) for x in wall.group(1).split(":")]
        seconds = sum(v * 60 ** i for i, v in enumerate(reversed(parts)))
    return {"peak_rss_gb": int(rss.group(1)) * 1024 / 1e9 if rss else None,
            "wall_seconds": seconds}


def _du(root) -> str:
    return subprocess.run(["du", "-sh", str(root)], capture_output=True, text=True).stdout.split()[0]


def _metric_row(store, run_id: str, condition: str, model: str, metric: str):
    """The run's couch row of ``metric`` (no attribute) in ``results.metrics``, or None."""
    from evaluation import results
    m = results.read(store, "metrics", run_id)
    if m is None or m.empty:
        return None
    m = m[(m["class"] == "couch") & (m["condition"] == condition) & (m["model"] == model)
          & (m["metric"] == metric) & m["attribute"].isna()]
    return None if m.empty else m.iloc[0]


def _metric(store, run_id: str, condition: str, model: str, metric: str) -> float | None:
    r = _metric_row(store, run_id, condition, model, metric)
    return None if r is None else float(r["value"])


def _top1(store, run_id: str) -> str:
    """Partial-view top-1 of the grounding model, in % with its 95% interval."""
    r = _metric_row(store, run_id, "partial-view", "joint:wordmean:cosine", "top1")
    if r is None:
        return ""
    return f"{100 * r['value']:.1f} [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}]"


def page(store, out: Path, build_time: str | None, experiment: str) -> str:
    from training import config as C
    cfg = C.resolve("demo", C.load_toml(experiment))
    rows = []
    for label, _ in RUNS:
        path = out / f"{label}.json"
        if not path.is_file():
            rows.append({"views/object": label, "steps": cfg.hbeonet.max_steps,
                         "peak RSS": "not run yet"})
            continue
        f = json.loads(path.read_text())
        st, hb, built = f["stages"], f["hbeonet"], f.get("stages_built", {})
        rows.append({
            "views/object": label,
            "training views": f"{hb.get('train_views', 0):,}",
            "steps": f"{hb.get('steps', cfg.hbeonet.max_steps):,}" if hb.get("steps")
            else f"{cfg.hbeonet.max_steps:,} (budget)",
            "peak RSS": f"{f['peak_rss_gb']:.2f} GB" + (
                " (evaluation only: every stage reused)"
                if st and all(v is None for v in st.values()) else ""),
            "disk after": f["disk"],
            "wall: beo": _mins(st.get("beo"), built.get("beo")),
            "wall: hbeonet": _mins(st.get("hbeonet"), built.get("hbeonet")),
            "wall: joint": _joint_mins(st, built),
            "wall: eval + start": _mins(f["wall_seconds"] - f["train_wall_seconds"]),
            "wall: total": _mins(f["wall_seconds"]) + (
                f", and {_mins(sum(built.values()))} of reused stages" if built else ""),
            "voxel IoU": _fmt(_metric(store, f["run_id"], "partial-view", "hbeonet", "iou")),
            "partial top-1 % [95% CI]": _top1(store, f["run_id"]),
            "run": f["run_id"]})
    parts = [f"Experiment: `{Path(experiment).name}` ({cfg.hbeonet.max_steps:,} HBEONet steps "
             f"of {cfg.hbeonet.batch_size} images); each run: `python -m training.run --config "
             f"{Path(experiment).name}` (the 20-view run adds `--hbeonet.max-views 20`), under "
             "`/usr/bin/time -v`. Single seed (0): no interval between seeds.",
             "",
             f"Both runs take {cfg.hbeonet.max_steps:,} steps, so both train on "
             f"{cfg.hbeonet.max_steps * cfg.hbeonet.batch_size:,} images: the 20-view run on "
             "each of its views about once, the 600-view run on a sample of its views drawn "
             "across every object. What differs is which views, not how much work. Peak RSS is "
             "the largest single process of the run (GNU time's `ru_maxrss`: the training, or "
             "the evaluation it starts), not their sum; disk is the whole store after the run "
             "(`du -sh`); wall times are the stages' own, on a shared 2-core machine.",
             "", pd.DataFrame(rows).fillna("").to_markdown(index=False)]
    if build_time:
        b = time_figures(Path(build_time).read_text(errors="replace"))
        if b["peak_rss_gb"] is None or b["wall_seconds"] is None:
            raise SystemExit(f"{STUDY}: {build_time} holds no `/usr/bin/time -v` report "
                             "(expected 'Maximum resident set size' and 'Elapsed (wall clock)')")
        steps = re.findall(r"^build-demo \(.*?\): .*$", Path(build_time).read_text(
            errors="replace"), re.M)
        parts += ["", f"Build (`build-demo --preset paper --classes couch`): peak RSS "
                      f"{b['peak_rss_gb']:.2f} GB, wall {_mins(b['wall_seconds'])}"
                      + (f"; `{steps[-1]}`" if steps else "") + "."]
    return "\n".join(parts) + "\n"


def _joint_mins(stages: dict, built: dict) -> str:
    names = [k for k in stages if k.startswith("joint")]
    if names and all(stages[k] is None for k in names):
        return _mins(None, sum(built[k] for k in names) if all(k in built for k in names) else None)
    return _mins(sum(stages[k] or 0 for k in names))


def _mins(seconds, built=None) -> str:
    """Minutes; a reused stage (``seconds`` None) says what its build took, where known."""
    if seconds is None:
        return "reused" if built is None else f"{built / 60:.1f} min (reused)"
    return f"{seconds / 60:.1f} min"


def _fmt(v) -> str:
    return "" if v is None else f"{v:.3f}"
