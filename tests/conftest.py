"""Shared fixtures. Reference data comes from ../shared (never copied into the repository)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
AMT_DIR = SHARED / "amt"
FIXTURE_V2 = SHARED / "fixtures" / "shapenet" / "v2"


def require_shared(path: Path = SHARED) -> Path:
    if not path.exists():
        pytest.skip(f"reference data {path} is absent (it lives beside the checkout in ../shared; "
                    f"CI always has it)")
    return path


@pytest.fixture
def store(tmp_path):
    from dataset.core.store import Store
    return Store(tmp_path / "store")


def run_cli(module: str, *args: str, store=None, env=None, check=False, timeout=300):
    """Run `python -m module args…` the way a user would, returning the CompletedProcess."""
    full_env = {**os.environ, **(env or {})}
    if store is not None:
        full_env["GBEO_STORE"] = str(store.root)
    proc = subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=full_env,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{module} {args} failed ({proc.returncode}):\n{proc.stdout}\n"
                             f"{proc.stderr}")
    return proc


@pytest.fixture(scope="session")
def tiny_demo(tmp_path_factory):
    """The embedded default at the `tiny` preset, built once per test session (read-only use)."""
    from dataset.demo import build_demo
    from dataset.core.executor import LocalExecutor
    from dataset.core.store import Store
    store = Store(tmp_path_factory.mktemp("tiny-demo") / "store")
    result = build_demo(store, "tiny", LocalExecutor(2))
    return store, result


@pytest.fixture(scope="session")
def ci_tiny_run(tiny_demo, tmp_path_factory):
    """experiments/ci-tiny.toml trained and evaluated by the real CLI on a copy of the tiny demo,
    once per session: the results pages (test_report_docs) and the studies that read a run
    (test_annotation_queue_study) use it read-only; a study writes only to its --out/--docs."""
    import shutil

    from dataset.core.store import Store
    src, _ = tiny_demo
    store = Store(tmp_path_factory.mktemp("ci-run") / "store")
    shutil.copytree(src.root, store.root)
    run_cli("training.run", "--config", "experiments/ci-tiny.toml", store=store, check=True,
            timeout=900)
    return store


APP_CURATOR, APP_PASSWORD, APP_VERSION = "alice", "correct-horse-battery", "app-v1"


@pytest.fixture(scope="session")
def app_template(tiny_demo, tmp_path_factory):
    """The tiny demo copied, with a curator (APP_CURATOR/APP_PASSWORD) and snapshot APP_VERSION
    whose test split holds three objects per class (the tiny preset has one, and a retrieval
    trial needs three)."""
    import shutil

    from dataset.core import accounts
    from dataset import snapshot
    from dataset.core.store import Store
    src, _ = tiny_demo
    root = tmp_path_factory.mktemp("app-template") / "store"
    shutil.copytree(src.root, root)
    store = Store(root)
    with store.write() as con:
        con.execute("UPDATE splits SET split = 'test' WHERE object_id IN (SELECT object_id FROM "
                    "(SELECT object_id, row_number() OVER (PARTITION BY class ORDER BY object_id) "
                    "AS k FROM objects) WHERE k <= 3)")
    accounts.add_curator(store, APP_CURATOR, APP_PASSWORD)
    snapshot.create(store, APP_VERSION, note="app tests")
    return root


@pytest.fixture
def app_store(app_template, tmp_path, monkeypatch):
    """A private copy of `app_template` as the app's store ($GBEO_STORE points at it)."""
    import shutil

    from app import services
    root = tmp_path / "store"
    shutil.copytree(app_template, root)
    monkeypatch.setenv("GBEO_STORE", str(root))
    return services.open_store(root)


METRIC_COLUMNS = ["run_id", "class", "condition", "model", "metric", "value", "ci_low", "ci_high",
                  "n"]


def publish_results(store, rows: list[tuple], snapshot: str = APP_VERSION) -> None:
    """Result tables of one run `r1` of `snapshot` in the store, as an evaluation publishes
    them: `rows` are results.metrics rows in ``METRIC_COLUMNS`` order."""
    import pandas as pd
    root = store.root / "tables" / "results"
    (root / "runs").mkdir(parents=True)
    (root / "metrics").mkdir()
    pd.DataFrame({"run_id": ["r1"], "snapshot": [snapshot], "config": ["{}"],
                  "code_version": ["t"], "started": [pd.Timestamp("2026-01-01")],
                  "wall_seconds": [1.0]}).to_parquet(root / "runs" / "r1.parquet")
    pd.DataFrame(rows, columns=METRIC_COLUMNS).to_parquet(root / "metrics" / "r1.parquet")
