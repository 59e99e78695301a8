"""The annotation-queue study (evaluation.studies.annotation_queue) on a tiny full-view run."""
from __future__ import annotations


import numpy as np
import pandas as pd
import pytest

from conftest import run_cli


@pytest.fixture(scope="module")
def full_view_run(ci_tiny_run):
    """A store whose latest run has ci-tiny's full-view couch model: conftest's session run of
    experiments/ci-tiny.toml (every condition and class; the studies read its couch stages and
    retrain only in memory, so sharing it is read-only)."""
    from training.runs import open_run
    assert "joint-full-wordmean-cosine" in open_run(ci_tiny_run, "latest").stages("couch")
    return ci_tiny_run


def test_annotated_subset_drops_unannotated_objects_and_their_sentences(full_view_run):
    from evaluation.studies.annotation_queue import UNANNOTATED, annotated_subset
    from training.data import load_class
    from training.runs import open_run
    data = load_class(open_run(full_view_run, "latest").snapshot(), "couch", max_views=1)
    train = data.objects_in("train")
    sub = annotated_subset(data, train[:3])
    assert sub.objects_in("train").tolist() == train[:3].tolist()
    assert set(sub.objects_in(UNANNOTATED)) == set(train[3:])
    assert set(sub.sentences["object"]) & set(train[3:]) == set()
    assert len(sub.sentences_in("test")) == len(data.sentences_in("test"))   # test untouched
    with pytest.raises(ValueError, match="training objects"):
        annotated_subset(data, data.objects_in("test")[:1])


def test_study_writes_curves_summary_and_page(full_view_run, tmp_path):
    proc = run_cli("evaluation", "study", "annotation-queue", "--run", "latest", "--class", "couch",
                   "--seeds", "0,1", "--fractions", "0.2,0.5", "--out", str(tmp_path / "out"),
                   "--docs", str(tmp_path / "docs"), store=full_view_run, check=True, timeout=600)
    points = pd.read_csv(tmp_path / "out" / "couch" / "points.csv")
    assert set(points["policy"]) == {"full", "random", "active"}
    assert points.groupby(["policy", "seed"]).size().to_dict() == {
        ("active", 0): 2, ("active", 1): 2, ("full", 0): 1, ("full", 1): 1,
        ("random", 0): 2, ("random", 1): 2}
    assert points["top1"].between(0, 100).all()
    first = points[points["objects"] == points["objects"].min()]
    # both policies start from the seed's same random share
    for seed in (0, 1):
        f = first[first["seed"] == seed].set_index("policy")["top1"]
        assert f["active"] == f["random"]
    assert (tmp_path / "out" / "couch" / "learning-curves.png").stat().st_size > 1000
    page = (tmp_path / "docs" / "annotation-queue-couch.md").read_text()
    assert page.startswith("<!-- generated") and "figures/annotation-queue-couch.png" in page
    assert "Objects needed" in proc.stdout


def test_active_picks_differ_from_random(full_view_run):
    """The active policy's batch is chosen by the model, not the seed's order."""
    from evaluation.studies import annotation_queue as aq
    from evaluation.studies.common import open_context
    import argparse
    ctx = open_context(argparse.Namespace(run="latest", cls="couch", store=str(full_view_run.root)),
                       max_views=1)
    coeffs = ctx.run.coefficients("couch")
    scorer = aq.Scorer(ctx.data, ctx.cfg, coeffs)
    n = len(ctx.data.objects_in("train"))
    chosen = {}
    orig = aq.annotated_subset

    def spy(data, ids):
        chosen.setdefault(policy, []).append(np.sort(ids))
        return orig(data, ids)

    aq.annotated_subset = spy
    try:
        for policy in ("random", "active"):
            aq.learning_curve(ctx, "wordmean:infonce:soft", policy, 0, [3, n - 2], 0.5, scorer,
                              log=lambda m: None)
    finally:
        aq.annotated_subset = orig
    assert chosen["random"][0].tolist() == chosen["active"][0].tolist()
    assert chosen["random"][1].tolist() != chosen["active"][1].tolist()


@pytest.mark.parametrize("args, msg", [(["--policies", "best"], "--policies"),
                                       (["--fractions", "0,2"], "--fractions"),
                                       (["--diversity", "2"], "--diversity")])
def test_bad_options_are_refused(full_view_run, args, msg):
    proc = run_cli("evaluation", "study", "annotation-queue", "--class", "couch", *args,
                   store=full_view_run)
    assert proc.returncode == 2 and msg in proc.stderr, proc.stderr


def test_label_source_study_trains_on_each_source(full_view_run):
    """label-source: the mean, the worker model and the truth as training targets; truth's
    labels are exact and, with 30 % spammers, the mean's are not."""
    proc = run_cli("evaluation", "study", "label-source", "--run", "latest", "--class", "couch",
                   "--seeds", "0,1", store=full_view_run, check=True, timeout=600)
    cells = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
             for line in proc.stdout.splitlines() if line.startswith("| ")}
    assert {"mean", "model", "truth", "model − mean, top1"} <= set(cells), proc.stdout
    assert cells["truth"][1].startswith("100.0")
    assert float(cells["mean"][1].split("±")[0]) < 100.0


def test_label_source_needs_true_scores(full_view_run, tmp_path):
    from evaluation.studies.label_source import true_scores
    from training.data import load_class
    from training.runs import open_run
    snap = open_run(full_view_run, "latest").snapshot()
    data = load_class(snap, "couch", max_views=1)
    assert len(true_scores(data, snap)) == len(data.object_ids)

    class NoTruth:
        version = "x"

        def table(self, name):
            return snap.table(name).drop(columns="true_scores")

    with pytest.raises(ValueError, match="stores no true scores"):
        true_scores(data, NoTruth())
