"""The run API (``training.runs``) owns a run's layout; stage fingerprints follow the code and
configuration they were made from (issue 28, points 1 and 2)."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

# Every name a stage's files or a run's folders go by; only training/runs.py may spell them.
LAYOUT_NAMES = ("model.pt", "predictions.npy", "coefficients.npy", "vbpca.joblib", "hbeonet.pt",
                "stage.json", "sentence-vectors")
OWNER = REPO / "training" / "runs.py"


def _python_files() -> list[Path]:
    skip = {"tests", ".git", "store", "node_modules", ".venv", "build"}
    out = []
    for path in REPO.rglob("*.py"):
        rel = path.relative_to(REPO)
        if rel.parts[0] in skip or any(p.startswith(".") or p.endswith(".egg-info")
                                       for p in rel.parts):
            continue
        out.append(path)
    return out


def test_no_stage_file_name_outside_the_run_api():
    files = _python_files()
    assert OWNER in files and len(files) > 40, "the scan would not see the repository"
    pattern = re.compile("|".join(re.escape(n) for n in LAYOUT_NAMES))
    found = [f"{p.relative_to(REPO)}:{i}: {line.strip()}"
             for p in files if p != OWNER
             for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
             if pattern.search(line)]
    assert not found, "stage file names outside training/runs.py:\n" + "\n".join(found)
    # ... and the owner really defines them (the scan tests something).
    owner = OWNER.read_text()
    assert all(f'"{n}"' in owner for n in LAYOUT_NAMES)


def test_the_scan_finds_a_literal(tmp_path):
    """The pattern is not vacuous: a line as the old evaluation wrote it is caught."""
    line = 'beo = joblib.load(Path(stages["beo"]["path"]) / "vbpca.joblib")'
    assert re.search("|".join(re.escape(n) for n in LAYOUT_NAMES), line)


def test_constants_have_one_definition():
    """CONDITION_NAMES, FRONTAL, TRANSFER_TEST and the condition labels are defined once."""
    defs = {name: [] for name in ("CONDITION_NAMES", "FRONTAL", "TRANSFER_TEST", "VIEW_LABELS")}
    spelled = []
    for p in _python_files():
        text = p.read_text(errors="replace")
        for name in defs:
            if re.search(rf"^{name}\s*=", text, flags=re.MULTILINE):
                defs[name].append(p.relative_to(REPO).as_posix())
        if re.search(r'\("full-view", "partial-view", "view-transfer"\)', text):
            spelled.append(p.relative_to(REPO).as_posix())
    assert all(v == ["training/config.py"] for v in defs.values()), defs
    assert spelled == [], spelled


def test_latest_is_one_rule_for_trained_and_evaluated_runs():
    from training.runs import resolve
    pairs = [("2026-01-02T00:00:00", "bbb222"), ("2026-01-03T00:00:00", "aaa111"),
             ("2026-01-01T00:00:00", "ccc333")]
    assert resolve(pairs, "latest") == "aaa111"
    assert resolve(pairs, "bb") == "bbb222"
    with pytest.raises(FileNotFoundError, match="matches 0"):
        resolve(pairs, "zzz")
    with pytest.raises(FileNotFoundError, match="no evaluated runs"):
        resolve([], "latest", "evaluated")


def _hbeonet_fingerprints(*roots: Path) -> list[str]:
    """The HBEONet stage's fingerprint for a fixed snapshot and the demo configuration, computed
    by the code under each root in its own fresh interpreter (nothing cached); the interpreters
    run side by side (each spends seconds importing torch)."""
    code = ("from dataset.core.fingerprint import fingerprint\n"
            "from training import config as C, run\n"
            "cfg = C.resolve('demo', {'snapshot': 'v1'})\n"
            "base = {'snapshot': {'version': 'v1'}, 'class': 'couch', 'seed': 0}\n"
            "print(fingerprint(run.hbeonet_inputs(cfg, base, run.stage_code(), 'beo-fp', None)))\n")
    procs = [subprocess.Popen([sys.executable, "-c", code], cwd=root,
                              env={**os.environ, "PYTHONPATH": str(root)}, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for root in roots]
    outs = []
    for proc in procs:
        try:
            out, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            for other in procs:
                other.kill()
            raise
        assert proc.returncode == 0, err
        outs.append(out.strip())
    return outs


def _copy_tree(tmp_path: Path, name: str = "repo") -> Path:
    root = tmp_path / name
    for pkg in ("dataset", "training"):
        shutil.copytree(REPO / pkg, root / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return root


def test_changing_archs_changes_the_hbeonet_fingerprint(tmp_path):
    """Regression (issue 28.2): STAGE_CODE listed each stage's modules by hand and missed
    training/config.py, so a changed ARCHS["small"] trained a different network under the old
    fingerprint and a rerun silently reused the stale model."""
    same, narrow, comment = (_copy_tree(tmp_path, name) for name in ("repo", "narrow", "comment"))
    before, again = _hbeonet_fingerprints(same, same)
    assert before == again                               # deterministic
    text = (same / "training" / "config.py").read_text()
    small = '"small": dict(conv_widths=(16, 32, 64, 128), fc_sizes=(256,))'
    assert small in text
    (narrow / "training" / "config.py").write_text(
        text.replace(small, '"small": dict(conv_widths=(16, 32, 64, 128), fc_sizes=(128,))'))
    # The code alone counts too: a comment in config.py (the network unchanged) is new code.
    (comment / "training" / "config.py").write_text(text + "\n# an edit\n")
    changed, commented = _hbeonet_fingerprints(narrow, comment)
    assert changed != before
    assert commented not in (before, changed)


def test_changing_archs_in_process_changes_the_resolved_network(monkeypatch):
    from dataset.core.fingerprint import fingerprint
    from training import config as C
    from training import run
    cfg = C.resolve("demo", {"snapshot": "v1"})
    base = {"snapshot": {"version": "v1"}, "class": "couch", "seed": 0}
    code = run.stage_code()
    before = fingerprint(run.hbeonet_inputs(cfg, base, code, "beo", None))
    monkeypatch.setitem(C.ARCHS, "small", dict(conv_widths=(8, 16, 32, 64), fc_sizes=(64,)))
    assert fingerprint(run.hbeonet_inputs(cfg, base, code, "beo", None)) != before


def test_stage_code_is_derived_from_imports():
    """Each stage hashes whole packages it runs, found from its builder's imports."""
    from training import run
    code = run.stage_code()
    assert {"training.config", "training.data", "training.object", "training.runs"} <= set(code["hbeonet"])
    assert "training.language" not in code["hbeonet"]       # a language edit keeps HBEONet
    assert {"training.language", "training.config"} <= set(code["joint"])
    assert "training.run" not in code["joint"]              # the command's own code is not a stage's
