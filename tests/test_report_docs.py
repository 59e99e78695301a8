"""The generated results pages (evaluation.docs), the checked-in experiment files, and the
maintained studies (evaluation.studies), on one real tiny run trained by the CLI."""
from __future__ import annotations

import argparse
import json
import re
import shlex

import numpy as np
import pandas as pd
import pytest

from conftest import REPO, run_cli
from evaluation import docs
from training import config as C

EXPERIMENTS = REPO / "experiments"


def parse_command(command: str) -> dict:
    """The configuration ``python -m training.run ARGS`` resolves to, as training.run parses it."""
    words = shlex.split(command)
    assert words[:3] == ["python", "-m", "training.run"], command
    p = argparse.ArgumentParser()
    p.add_argument("--preset", dest="_preset", default="demo")
    p.add_argument("--config", dest="_config", default=None)
    C.add_flags(p)
    args = p.parse_args(words[3:])
    toml = C.load_toml(REPO / args._config) if args._config else None
    return C.to_dict(C.resolve(args._preset, toml, C.flag_values(args)))


def test_every_experiment_is_a_self_contained_run_config():
    """Each experiments/*.toml loads with training.config, names its snapshot, and gives the same
    configuration whichever preset is applied first, so `--config` alone reproduces the study
    even after the default preset changes."""
    files = sorted(EXPERIMENTS.glob("*.toml"))
    names = {f.stem for f in files}
    assert {"demo", "ci-tiny", "amt-proxy-benchmark", "amt-proxy-attribute-weight"} <= names
    for path in files:
        toml = C.load_toml(path)
        resolved = {p: C.to_dict(C.resolve(p, toml)) for p in C.PRESETS}
        first = next(iter(resolved.values()))
        assert first["snapshot"], path
        for preset, cfg in resolved.items():
            assert cfg == first, f"{path.name} depends on preset {preset}: set every field"
        assert path.read_text().startswith("# Study"), f"{path.name}: say what the study is"


@pytest.mark.parametrize("preset, flags", [
    ("demo", {}),
    ("benchmark", {"conditions": "full", "monolithic": {"enabled": "false"},
                   "joint": {"variants": "wordmean:cosine,wordmean:infonce:soft",
                             "dropout": "0.3"}}),
    ("paper", {"seed": "2", "classes": "car", "hbeonet": {"attribute_weight": "1"},
               "eval": {"mirror": "false", "question_margin": "0.0001"}}),
])
def test_a_runs_command_resolves_to_the_runs_configuration(preset, flags):
    """command_for rebuilds an ad-hoc run's command (preset + differing flags) exactly."""
    cfg = C.to_dict(C.resolve(preset, None, {"snapshot": "v3", **flags}))
    command = docs.command_for(cfg)
    assert parse_command(command) == cfg, command


def test_a_run_of_an_experiment_is_named_by_its_file_and_seed():
    study = next(s for s in docs.load_experiments(EXPERIMENTS) if s.name == "amt-proxy-benchmark")
    cfg = C.to_dict(C.update(C.resolve(toml=C.load_toml(study.path)),
                             {"seed": 2, "classes": ["car"]}))
    assert docs._matches(cfg, study)
    command = docs.command_for(cfg, study, REPO)
    assert command == ("python -m training.run --config experiments/amt-proxy-benchmark.toml "
                       "--classes car --seed 2")
    assert parse_command(command) == cfg
    other = C.to_dict(C.update(C.resolve(toml=C.load_toml(study.path)), {"joint": {"lr": 1e-3}}))
    assert not docs._matches(other, study)


def _run(run_id: str, seed: int, started: str) -> dict:
    cfg = C.to_dict(C.resolve("demo", None, {"snapshot": "demo-v1", "seed": seed}))
    return {"run_id": run_id, "snapshot": "demo-v1", "config": json.dumps(cfg),
            "code_version": "x", "started": pd.Timestamp(started), "wall_seconds": 1.0}


def test_seeds_table_means_spreads_and_per_seed_drops():
    """Known answer: two seeds, top-1 full-view 0.60/0.64, view-transfer 0.55/0.63 -> full
    62.0 ± 2.8, transfer 59.0 ± 5.7, drop per seed -5 and -1 -> -3.0 ± 2.8; a newer run at the
    same seed replaces the older one's rows."""
    runs = [_run("a", 0, "2026-01-01"), _run("b", 1, "2026-01-02"), _run("c", 1, "2026-01-03")]
    rows = []
    for run, full, transfer in (("a", .60, .55), ("b", .10, .10), ("c", .64, .63)):
        for cond, v in (("full-view", full), ("view-transfer", transfer)):
            rows.append({"run_id": run, "class": "car", "condition": cond, "model": "joint:x",
                         "metric": "top1", "attribute": None, "value": v, "ci_low": v - .05,
                         "ci_high": v + .05, "n": 100})
    study = docs.Study("s", None, runs=[pd.Series(r) for r in runs])
    t = docs.seeds_table(study, pd.DataFrame(rows)).set_index("model")
    assert t.loc["joint:x", "full-view"] == "62.0 ± 2.8"
    assert t.loc["joint:x", "view-transfer"] == "59.0 ± 5.7"
    assert t.loc["joint:x", "full → transfer"] == "-3.0 ± 2.8"
    assert t.loc["joint:x", "seeds"] == "0, 1"
    one = docs.Study("s", None, runs=[pd.Series(runs[0])])
    t1 = docs.seeds_table(one, pd.DataFrame(rows)).set_index("model")
    assert t1.loc["joint:x", "full-view"] == "60.0 [55.0, 65.0]"
    assert t1.loc["joint:x", "full → transfer"] == "-5.0"


def test_scene_seeds_table_pairs_scene_and_image_per_seed():
    """Known answer: seeds 0 and 1, scene top-1 0.50/0.40 against per-image 0.52/0.46 on the
    same trials -> scene 45.0 ± 7.1, image 49.0 ± 4.2, difference per seed -2 and -6 ->
    -4.0 ± 2.8, worst -6.0; recall 1.00/0.98 -> 99.0 ± 1.4; an older run at seed 1 is ignored,
    and the study page carries the table."""
    runs = [_run("a", 0, "2026-01-01"), _run("b", 1, "2026-01-02"), _run("c", 1, "2026-01-03")]
    rows = []

    def row(run, model, metric, v):
        rows.append({"run_id": run, "class": "couch", "condition": "scene", "model": model,
                     "metric": metric, "attribute": None, "value": v, "ci_low": v - .05,
                     "ci_high": v + .05, "n": 300})
    for run, scene, image, recall, lost in (("a", .50, .52, 1.0, 0.0), ("b", .9, .1, .5, .5),
                                            ("c", .40, .46, .98, .01)):
        row(run, "joint:x", "top1", scene)
        row(run, "joint:x", "top1_per_image", image)
        row(run, "segmentation", "recall", recall)
        row(run, "segmentation", "lost_to_segmentation", lost)
    study = docs.Study("s", None, runs=[pd.Series(r) for r in runs])
    t = docs.scene_seeds_table(study, pd.DataFrame(rows)).set_index("model")
    assert list(t.index) == ["joint:x"]
    assert t.loc["joint:x", "scene top-1"] == "45.0 ± 7.1"
    assert t.loc["joint:x", "per-image top-1, same trials"] == "49.0 ± 4.2"
    assert t.loc["joint:x", "scene − image"] == "-4.0 ± 2.8"
    assert t.loc["joint:x", "worst seed"] == "-6.0"
    assert t.loc["joint:x", "segmentation recall"] == "99.0 ± 1.4"
    assert t.loc["joint:x", "trials lost to segmentation"] == "0.5 ± 0.7"
    assert t.loc["joint:x", "seeds"] == "0, 1"
    page = docs.study_page(study, pd.DataFrame(rows), None)
    assert "## Scenes against single images (%), over seeds" in page
    assert "| -4.0 ± 2.8 " in page
    no_scene = pd.DataFrame([r for r in rows if r["model"] == "segmentation"])
    assert docs.scene_seeds_table(study, no_scene).empty


def test_a_run_scored_on_another_snapshot_names_both_commands():
    """'V@RUN' rows come from `evaluation run --run RUN --snapshot V` after the training."""
    run = pd.Series(_run("real-v1@r1", 0, "2026-01-01"))
    table = docs._runs_table(docs.Study("s", None, runs=[run]), None)
    command = table.iloc[0]["command"]
    assert command.startswith("`python -m training.run --preset demo --snapshot demo-v1")
    assert command.endswith("`, then `python -m evaluation run --run r1 --snapshot real-v1`")


@pytest.fixture(scope="module")
def ci_run(ci_tiny_run):
    """experiments/ci-tiny.toml trained and evaluated by the real CLI on a copy of the tiny demo
    (conftest's session run), with its one run's row and its metrics."""
    from evaluation import results
    return (ci_tiny_run, results.read(ci_tiny_run, "runs").iloc[0],
            results.read(ci_tiny_run, "metrics"))


def test_pages_are_regenerated_from_a_real_tiny_run(ci_run, tmp_path):
    """CI's quick mode of the results pages: generate them from the ci-tiny run and check that
    they name the run, the command that reproduces it, and exactly the numbers in
    results.metrics; regenerating gives the same bytes."""
    store, run, m = ci_run
    out = tmp_path / "docs"
    proc = run_cli("evaluation", "report", "--docs", str(out), "--figures", store=store,
                   check=True)
    assert "wrote" in proc.stdout
    page = (out / "ci-tiny.md").read_text()
    assert page.startswith(docs.HEADER)
    command = "python -m training.run --config experiments/ci-tiny.toml"
    assert f"| {run['run_id']} |" in page and f"`{command}`" in page
    assert parse_command(command) == docs._resolved(json.loads(run["config"]))
    assert (out / "figures" / f"{run['run_id']}.png").stat().st_size > 1000
    want = m[(m["class"] == "couch") & (m["model"] == "joint:wordmean:cosine")
             & (m["condition"] == "full-view") & (m["metric"] == "top1")].iloc[0]
    row = next(line for line in page.splitlines()
               if re.match(r"\|\s*couch\s*\|\s*joint:wordmean:cosine\s*\|", line))
    assert f"{100 * want['value']:.1f} [{100 * want['ci_low']:.1f}, {100 * want['ci_high']:.1f}]" in row
    index = (out / "index.md").read_text()
    assert "[ci-tiny](ci-tiny.md) | `experiments/ci-tiny.toml` | 1 | demo-v1 |" in index
    assert "No run of this experiment" in (out / "amt-proxy-benchmark.md").read_text()
    before = {p.name: p.read_bytes() for p in out.glob("*.md")}
    run_cli("evaluation", "report", "--docs", str(out), "--figures", store=store, check=True)
    assert {p.name: p.read_bytes() for p in out.glob("*.md")} == before


def test_docs_of_an_empty_store_is_a_clear_error(store):
    proc = run_cli("evaluation", "report", "--docs", str(store.root / "docs"), store=store)
    assert proc.returncode == 2 and "no evaluated runs" in proc.stderr
    assert not (store.root / "docs").exists()


def test_seed_spread_uses_the_sample_standard_deviation():
    assert docs._mean_sd(np.array([1.0, 2.0, 3.0])) == "2.0 ± 1.0"


# ----------------------------------------------------------------------------- studies

def _cells(out: str, first: str) -> list[str]:
    """The cells after the first column of the Markdown row starting with ``first``."""
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] == first:
            return cells[1:]
    raise AssertionError(f"no row {first!r} in:\n{out}")


def test_every_study_is_a_command():
    from evaluation.studies import names
    assert {"ceiling", "transfer-inputs", "dev-sweep", "hbeonet-attributes"} <= set(names())
    proc = run_cli("evaluation", "study", "nonesuch")
    assert proc.returncode != 0 and "invalid choice" in proc.stderr


def test_transfer_inputs_scores_as_the_evaluation_does(ci_run):
    """The study's top-1 of the view-transfer model on HBEONet's one-view inputs, on the test
    trials, is the evaluation's own view-transfer row; its command reads the dev split."""
    from evaluation.studies import common, transfer_inputs
    store, run, m = ci_run
    args = common.parser("transfer-inputs", "x").parse_args(["--run", run["run_id"],
                                                             "--class", "couch"])
    ctx = common.open_context(args, store)
    table = transfer_inputs.transfer_inputs(ctx, "wordmean:cosine", split="test")
    want = m[(m["class"] == "couch") & (m["condition"] == "view-transfer")
             & (m["model"] == "joint:wordmean:cosine") & (m["metric"] == "top1")]["value"]
    got = table.set_index("grounding model trained on").loc["view-transfer", "HBEONet, one view"]
    assert len(want) == 1 and got == f"{100 * want.iloc[0]:.1f}"
    out = run_cli("evaluation", "study", "transfer-inputs", "--run", run["run_id"], "--class",
                  "couch", store=store, check=True).stdout
    assert "dev split" in out
    for model in ("full-view", "view-transfer"):
        cells = [float(c) for c in _cells(out, model)]
        assert len(cells) == 3 and all(0 <= c <= 100 for c in cells), out


def test_ceiling_reads_the_runs_own_rows_and_adds_the_oracle_per_seed(ci_run):
    """The shape and yardstick rows are the run's results.metrics rows (read, not recomputed);
    the ratings oracle is trained once per seed asked."""
    store, run, m = ci_run
    out = run_cli("evaluation", "study", "ceiling", "--run", run["run_id"], "--class", "couch",
                  "--variant", "wordmean:cosine", "--seeds", "0,1", store=store, check=True).stdout
    full = m[(m["class"] == "couch") & (m["condition"] == "full-view") & (m["metric"] == "top1")]
    for model in ("joint:wordmean:cosine", "yardstick:tfidf-lr+true-labels",
                  "yardstick:tfidf-lr+true-labels:ties-win"):
        want = full[full["model"] == model].iloc[0]
        assert _cells(out, f"{model} (results.metrics)")[0] == f"{100 * want['value']:.1f}", out
    oracle = [line for line in out.splitlines() if "from the true mean ratings, seed" in line]
    assert [re.search(r"seed (\d)", line).group(1) for line in oracle] == ["0", "1"], out
    assert _cells(out, "yardstick TF-IDF-LR, mean ratings in [0, 1] (no ties)")


def test_dev_sweep_and_hbeonet_attributes_run_on_the_dev_split(ci_run):
    store, run, _ = ci_run
    out = run_cli("evaluation", "study", "dev-sweep", "--run", run["run_id"], "--class", "car",
                  "--field", "dropout", "--values", "0.1,0.3", store=store, check=True).stdout
    assert "dev trials" in out
    assert [float(_cells(out, v)[0]) <= 100 for v in ("0.1", "0.3")] == [True, True], out
    out = run_cli("evaluation", "study", "hbeonet-attributes", "--run", run["run_id"], "--class",
                  "car", store=store, check=True).stdout
    for name in ("true coefficients", "HBEONet, one view", "HBEONet, all views"):
        assert len(_cells(out, name)) == 7, out   # six attributes and their mean


def test_checked_in_results_pages_are_the_generators():
    """docs/results/ holds generated pages only (and the labelled hand-written history): each
    starts with the generator's header, and there is one page per experiment file, so a new
    experiment without its page, or a hand-edited page, shows here."""
    folder = REPO / "docs" / "results"
    pages = {p.stem for p in folder.glob("*.md")} - {"history"}
    assert {"index"} | {p.stem for p in EXPERIMENTS.glob("*.toml")} <= pages
    for name in pages:
        assert (folder / f"{name}.md").read_text().startswith(docs.HEADER), name
        assert name in {"index"} | {p.stem for p in EXPERIMENTS.glob("*.toml")} \
            or name.startswith("other-"), name
    assert "hand-written" in (folder / "history.md").read_text().split("\n")[0]


def test_study_pages_index_reads_no_fifo_device_or_foreign_link(tmp_path):
    """Regression: the study index read every *.md in the --docs folder whole, so a FIFO there
    hung the study forever and a link to /dev/zero read until memory ran out. Now only regular
    files inside the folder are read (4 KiB of each), the rest left out of the index."""
    import os
    from evaluation.studies.common import page_header, write_page
    docs_dir = tmp_path / "studies"
    write_page(docs_dir, "first", "x", "First", "body\n")   # a study folder (issue 37.8)
    os.mkfifo(docs_dir / "pipe.md")
    (docs_dir / "zero.md").symlink_to("/dev/zero")
    outside = tmp_path / "outside.md"
    outside.write_text(page_header("x") + "\n\n# Outside\n")
    (docs_dir / "link.md").symlink_to(outside)
    (docs_dir / "old.md").write_text(page_header("old") + "\n\n# Old page\n" + "x" * 100_000)
    page = write_page(docs_dir, "new-page", "real-cars", "New title", "body\n")
    assert page.read_text().startswith(page_header("real-cars"))
    index = (docs_dir / "index.md").read_text()
    assert "[New title](new-page.md)" in index and "[Old page](old.md)" in index
    assert "pipe.md" not in index and "zero.md" not in index and "Outside" not in index


def test_an_experiment_file_that_is_no_regular_file_is_refused_unread(tmp_path):
    """Regression: load_experiments read each *.toml whole before load_toml's check: a FIFO
    among the experiments hung `report --docs`."""
    import os
    (tmp_path / "a.toml").write_text('# about a\nsnapshot = "demo-v1"\n')
    os.mkfifo(tmp_path / "b.toml")
    with pytest.raises(ValueError, match=r"experiment file .*b\.toml: is a FIFO"):
        docs.load_experiments(tmp_path)
    os.remove(tmp_path / "b.toml")
    (tmp_path / "c.toml").write_bytes(b"# \xff\xfe\n")
    with pytest.raises(ValueError, match=r"c\.toml: not UTF-8"):
        docs.load_experiments(tmp_path)
    os.remove(tmp_path / "c.toml")
    [study] = docs.load_experiments(tmp_path)
    assert study.about == "about a" and study.config["snapshot"] == "demo-v1"
