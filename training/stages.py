"""Stages of a training run, each stored under the fingerprint of what it was made from.

``STORE/models/<snapshot>/<class>/<stage>-<fingerprint>/`` holds a finished stage's files and its
metadata (``training.runs.STAGE_META``: inputs, configuration, code version, wall time). A
stage is built in a hidden temporary folder and appears by one rename, so an interrupted run
leaves nothing that looks finished; the next identical run reuses every finished stage and rebuilds only the rest.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from dataset.core import progress
from dataset.core.fingerprint import fingerprint
from dataset.core.store import pid_alive
from training.distributed import barrier, is_writer, rank0_value, world
from training.runs import STAGE_META, stage_dir


@dataclass
class Stage:
    class_name: str
    name: str
    fingerprint: str
    path: Path
    reused: bool
    seconds: float          # wall time of the build (of the original build when reused)
    info: dict

    def file(self, name: str) -> Path:
        return self.path / name


class StageStore:
    """Finished stages of one snapshot's runs; `run` builds a stage or reuses it."""

    def __init__(self, root: Path, log: Callable[[str], None] = print):
        self.root = Path(root)
        self.log = log

    def run(self, class_name: str, name: str, inputs: dict[str, Any],
            build: Callable[[Path], dict | None], collective: bool = False) -> Stage:
        """The stage for ``inputs`` (its fingerprint), built by ``build(folder)`` if missing.

        ``build`` writes its files into the folder it is given and may return a JSON-able
        summary (epochs, losses) that is stored in the stage's metadata.

        Under ``torchrun`` (``training.distributed``) rank 0 alone builds and writes the
        stage; a ``collective`` build (a data-parallel fit) runs on every rank, the others into
        a scratch folder they delete; every rank then waits for the stage to be stored and
        returns it as rank 0 stored it.
        """
        fp = fingerprint(inputs)
        final = stage_dir(self.root, class_name, name, fp)
        done = final / STAGE_META
        if rank0_value(done.exists()):   # one answer for every rank (training.distributed)
            meta = json.loads(done.read_text())
            self.log(f"[{class_name}] {name}: reused {final.name} (built in {meta['seconds']:.1f}s)")
            return Stage(class_name, name, fp, final, True, meta["seconds"], meta.get("info") or {})
        if world()[1] > 1:
            return self._run_ranked(class_name, name, fp, final, inputs, build, collective)
        return self._build(class_name, name, fp, final, inputs, build)

    def _run_ranked(self, class_name: str, name: str, fp: str, final: Path, inputs: dict,
                    build: Callable[[Path], dict | None], collective: bool) -> Stage:
        if is_writer():
            stage = self._build(class_name, name, fp, final, inputs, build)
            barrier()
            return stage
        if collective:
            scratch = Path(tempfile.mkdtemp(prefix=f".rank-{name}-"))
            try:
                build(scratch)
            finally:
                shutil.rmtree(scratch, ignore_errors=True)
        barrier()
        meta = json.loads((final / STAGE_META).read_text())
        return Stage(class_name, name, fp, final, False, meta["seconds"], meta.get("info") or {})

    def _build(self, class_name: str, name: str, fp: str, final: Path, inputs: dict,
               build: Callable[[Path], dict | None]) -> Stage:
        parent = final.parent
        parent.mkdir(parents=True, exist_ok=True)
        for stale in parent.glob(f".tmp-{name}-*"):
            pid = stale.name.rsplit("-", 1)[-1]
            if pid.isdigit() and not pid_alive(int(pid)):
                shutil.rmtree(stale, ignore_errors=True)  # left by a killed run
        tmp = parent / f".tmp-{name}-{fp}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        t = time.perf_counter()
        try:
            info = build(tmp) or {}
            seconds = time.perf_counter() - t
            (tmp / STAGE_META).write_text(json.dumps(
                {"class": class_name, "stage": name, "fingerprint": fp, "inputs": inputs,
                 "seconds": seconds, "info": info}, indent=2, default=str))
            try:
                os.rename(tmp, final)
            except OSError:  # another run finished the same stage first: same inputs, same result
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.log(f"[{class_name}] {name}: trained in {seconds:.1f}s")
        progress.record(f"{class_name} {name}", f"trained in {seconds:.1f}s, kept for the rerun")
        return Stage(class_name, name, fp, final, False, seconds, info)
