"""`report --docs DIR --only STUDY`: one study's page and index row regenerated from a store,
every other page left as another store wrote it.

Without it, regenerating docs/results from the store of one study (the AMT proxy store) empties
every other study's page ("No run of this experiment ...") whose runs are in a store that is
gone, such as the demo run's."""
from __future__ import annotations

import json
import shutil

import pandas as pd
import pytest

from conftest import REPO, run_cli
from dataset.core.store import Store
from evaluation import docs, results
from training import config as C

EXPERIMENTS = ("demo", "amt-proxy-real-cars")


def _publish(store: Store, run_id: str, experiment: str, seed: int = 0) -> None:
    cfg = C.to_dict(C.resolve(toml=C.load_toml(REPO / "experiments" / f"{experiment}.toml")))
    cfg["seed"] = seed
    results.write(store, "runs", run_id, pd.DataFrame([{
        "run_id": run_id, "snapshot": cfg["snapshot"], "config": json.dumps(cfg),
        "code_version": "test", "started": pd.Timestamp("2026-12-20 12:00", tz="UTC"),
        "wall_seconds": 60.0, "stages": "{}"}]))
    results.write(store, "metrics", run_id, pd.DataFrame([{
        "run_id": run_id, "class": "car", "condition": "full-view",
        "model": "joint:wordmean:infonce:soft", "metric": "top1", "attribute": None,
        "value": 0.5 + seed / 100, "ci_low": 0.4, "ci_high": 0.6, "n": 100}],
        columns=results.METRIC_COLUMNS))


@pytest.fixture
def experiments(tmp_path):
    folder = tmp_path / "experiments"
    folder.mkdir()
    for name in EXPERIMENTS:
        shutil.copy(REPO / "experiments" / f"{name}.toml", folder)
    return folder


def test_only_rewrites_one_study_and_keeps_the_others(tmp_path, experiments):
    demo, amt = Store(tmp_path / "demo"), Store(tmp_path / "amt")
    _publish(demo, "demo0000aaaaaaaa", "demo")
    for seed in (0, 1):
        _publish(amt, f"amt{seed}000bbbbbbbb", "amt-proxy-real-cars", seed)
    out = tmp_path / "docs"
    docs.write_docs(demo, out, experiments, root=tmp_path)
    demo_page = (out / "demo.md").read_bytes()
    assert b"demo0000aaaaaaaa" in demo_page
    written = docs.write_docs(amt, out, experiments, only=["amt-proxy-real-cars"], root=tmp_path)
    assert sorted(p.name for p in written) == ["amt-proxy-real-cars.md", "index.md"]
    assert (out / "demo.md").read_bytes() == demo_page            # left as the demo store wrote it
    page = (out / "amt-proxy-real-cars.md").read_text()
    assert "amt0000bbbbbbbb" in page and "amt1000bbbbbbbb" in page
    assert "--config experiments/amt-proxy-real-cars.toml --seed 1" in page
    index = (out / "index.md").read_text()
    assert "| [demo](demo.md) | `experiments/demo.toml` | 1 | demo-v1 |" in index
    assert "| [amt-proxy-real-cars](amt-proxy-real-cars.md) | `experiments/amt-proxy-real-cars.toml` " \
           "| 2 | amt-proxy-v1 |" in index
    # a run that matches no experiment: its 'other-' study is outside --only, so no index row
    # links to a page that was not written
    _publish(amt, "odd0000cccccccc", "demo", seed=5)
    results.write(amt, "runs", "odd0000cccccccc", results.read(amt, "runs", "odd0000cccccccc")
                  .assign(config=lambda f: f["config"].str.replace('"lr": 0.001', '"lr": 0.003')))
    docs.write_docs(amt, out, experiments, only=["amt-proxy-real-cars"], root=tmp_path)
    assert "other-" not in (out / "index.md").read_text()
    assert not list(out.glob("other-*.md"))
    # the same again gives the same bytes
    before = {p.name: p.read_bytes() for p in out.glob("*.md")}
    docs.write_docs(amt, out, experiments, only=["amt-proxy-real-cars"], root=tmp_path)
    assert {p.name: p.read_bytes() for p in out.glob("*.md")} == before
    with pytest.raises(ValueError, match=r"--only: no study \['no-such'\]"):
        docs.write_docs(amt, out, experiments, only=["no-such"])
    # without --only the whole folder is the one store's: the demo page is emptied
    docs.write_docs(amt, out, experiments)
    assert "No run of this experiment" in (out / "demo.md").read_text()
    assert "odd0000cccccccc" in (out / "other-demo-v1.md").read_text()   # the odd run is other


def test_only_on_the_command_line(tmp_path, experiments):
    amt = Store(tmp_path / "amt")
    _publish(amt, "amt0000bbbbbbbb", "amt-proxy-real-cars")
    out = tmp_path / "docs"
    proc = run_cli("evaluation", "report", "--docs", str(out), "--experiments", str(experiments),
                   "--only", "amt-proxy-real-cars", store=amt)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.glob("*.md")) == ["amt-proxy-real-cars.md", "index.md"]
    proc = run_cli("evaluation", "report", "--docs", str(out), "--experiments", str(experiments),
                   "--only", "demo,nope", store=amt)
    assert proc.returncode == 2 and "error: --only: no study ['nope']" in proc.stderr


def test_result_tables_are_published_all_or_none(tmp_path):
    """Regression: evaluate_run wrote metrics, trials and runs one after another, so a failure
    on the second (a full disk, a frame parquet cannot hold) left a new metrics file beside the
    old trials and runs. Now all are staged first: a failure publishes none and cleans up."""
    from dataset.core.store import Store
    from evaluation import results
    store = Store(tmp_path / "store")
    old = pd.DataFrame({"run_id": ["r1"], "metric": ["top1"], "value": [0.5]})
    results.write_all(store, "r1", {"runs": pd.DataFrame({"run_id": ["r1"], "wall_seconds": [1.0]}),
                                    "metrics": old})
    bad = pd.DataFrame({"run_id": ["r1"], "value": [object()]})      # parquet cannot store it
    new = pd.DataFrame({"run_id": ["r1"], "metric": ["top1"], "value": [0.9]})
    newer_run = pd.DataFrame({"run_id": ["r1"], "wall_seconds": [2.0]})
    for frames in ({"metrics": new, "trials": bad, "runs": newer_run},
                   {"runs": newer_run, "metrics": new, "trials": bad}):   # runs first: still last
        with pytest.raises(Exception):
            results.write_all(store, "r1", frames)
        assert results.read(store, "metrics", "r1")["value"].tolist() == [0.5]
        assert results.read(store, "runs", "r1")["wall_seconds"].tolist() == [1.0]
        assert results.read(store, "trials", "r1").empty
    leftovers = [p.name for t in results.TABLES for p in results.table_dir(store, t).glob(".*")
                 if results.table_dir(store, t).is_dir()]
    assert leftovers == []
    with pytest.raises(ValueError, match="unknown result table"):
        results.write_all(store, "r1", {"nope": new})


def test_one_run_is_published_by_one_evaluation_at_a_time(tmp_path):
    """Two evaluations of one run (two scene layouts at once) each read the run's rows and
    replace them; without a lock the later one dropped the other's new layout. The second
    waits for the first; a link where the lock file goes is refused, not followed."""
    import threading
    import time
    store = Store(tmp_path / "store")
    entered = threading.Event()

    def second():
        with results.publishing(store, "r1"):
            entered.set()

    with results.publishing(store, "r1"):
        t = threading.Thread(target=second)
        t.start()
        time.sleep(0.3)
        assert not entered.is_set()
        with results.publishing(store, "r2"):   # another run is not held up
            pass
    t.join(5)
    assert entered.is_set()
    lock = results.table_dir(store, "runs").parent / ".r3.lock"
    (tmp_path / "elsewhere").write_text("x")
    lock.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ValueError, match="results lock"):
        with results.publishing(store, "r3"):
            pass
    assert (tmp_path / "elsewhere").read_text() == "x"
