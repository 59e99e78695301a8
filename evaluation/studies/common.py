"""What the run-based studies share: their options, the run they read, and a full-view fit.

A study reads one trained run through the run API (``training.runs.open_run``) and scores with
the evaluation's own functions (``build_condition`` for the trials, ``metrics`` for the hits and
intervals, ``retrieval.model_scores``), so a study's figure and an evaluation row on the same
trials are the same number.
"""
from __future__ import annotations

import argparse
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from dataset.core.cli import command_parser


def parser(name: str, doc: str, variant: str | None = "wordmean:cosine") -> argparse.ArgumentParser:
    p = command_parser(f"python -m evaluation study {name}", doc.strip().split("\n")[0])
    p.add_argument("--run", default="latest", help="a trained run of the store")
    p.add_argument("--class", dest="cls", required=True)
    if variant is not None:
        p.add_argument("--variant", default=variant, help="grounding variant, e.g. wordmean:cosine")
    return p


@dataclass
class Context:
    """One class of one run, loaded once."""
    store: object
    run: object          # training.runs.Run
    cfg: object          # training.config.RunConfig
    data: object         # training.data.ClassData
    vectors: object      # training.language.minilm.SentenceVectors


def open_context(args: argparse.Namespace, store=None, max_views: int | None = None) -> Context:
    from dataset.core.store import Store
    from training.data import load_class
    from training.runs import open_run
    store = store if store is not None else (Store(args.store) if args.store else Store())
    run = open_run(store, args.run)
    if args.cls not in run.classes:
        raise ValueError(f"run {run.run_id} has no {args.cls!r} models; it has {run.classes}")
    data = load_class(run.snapshot(), args.cls, max_views=max_views)
    return Context(store, run, run.config, data, run.sentence_vectors())


def fit_full_view(cfg, data, variant: str, inputs: np.ndarray, vectors):
    """The full-view grounding model trained exactly as ``training.run`` trains it (early
    stopping on dev), on ``inputs`` as every object's input, in a temporary folder; returns
    (model, the stage's info)."""
    from training.language.fit import fit_joint_stage
    from training.runs import read_grounding
    with tempfile.TemporaryDirectory() as tmp:
        info = fit_joint_stage(cfg, data, "full", variant, inputs, None, vectors, Path(tmp))
        return read_grounding(Path(tmp), vectors), info


def top1(hits: np.ndarray) -> dict:
    """Top-1 in percent with its 95% Wilson interval (``evaluation.metrics``)."""
    from evaluation import metrics
    a = metrics.accuracy_with_ci(hits)
    return {"top-1": round(100 * a["value"], 1), "ci": f"[{100 * a['ci_low']:.1f}, "
                                                      f"{100 * a['ci_high']:.1f}]", "n": a["n"]}


def print_table(title: str, table: pd.DataFrame) -> None:
    print(title)
    print(table.to_markdown(index=False, disable_numparse=True) if not table.empty else "(no rows)")
