"""Train the whole grounding chain from one snapshot, then evaluate it.

    python -m training.run --snapshot v3 [--preset demo|paper] [--config run.toml]
                           [--class couch] [--conditions full,partial,transfer] [--FLAG ...]

Per class, top to bottom (each stage is reused when its inputs, configuration and code are
unchanged; see ``training.stages``):

  1. beo             VBPCA over the training objects' voxel vectors: W' = orth([W, mu]),
                     coefficients o' = W'^T o of every object (the full-view input).
  2. hbeonet         HBEONet on every view of the training objects -> full-view coefficients,
                     early-stopped on dev views; its predictions for every view are kept.
  3. hbeonet-frontal the same on frontal views only (the stricter view transfer).
  4. joint-*         the grounding model per condition and variant: full-view on the BEO
                     coefficients, partial-view on HBEONet vectors of five views per training
                     object, view-transfer on HBEONet vectors of frontal views only -- from the
                     all-view HBEONet (the paper's: the object network learns from unlabeled
                     meshes) and from the frontal one (``joint.transfer_hbeonet``).
  5. mono-*          the monolithic baseline: a CNN from depth straight into the joint space.

Then the evaluation, ``python -m evaluation run --run RUN_ID`` on the same store, scores
everything on the test split and publishes the result tables (SQL: results.runs,
results.metrics, results.trials). It runs as a child process because evaluation sits above
training: training knows nothing of it, and the evaluation reads the run only through the run
API (``training.runs``), as it does for any run evaluated later.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from dataset import snapshot as snapshots
from dataset.core.catalog import check_version_name
from dataset.core.cli import add_store_argument, command_parser, refusing, run_command
from dataset.core import progress
from dataset.core.errors import Refused
from dataset.core.fingerprint import code_fingerprint, fingerprint, snapshot_identity, source_digest
from dataset.core.store import Store
from training import config as C
from training import runs
from training.distributed import init_from_env, is_writer
from training.data import HOLDOUT, ClassData, class_object_ids, hold_out, load_class, unknown_holdout
from training.language.fit import fit_joint_stage, fit_monolithic_stage, monolithic_model_config
from training.object.fit import fit_beo, fit_hbeonet_stage
from training.stages import Stage, StageStore

# Each kind of stage and the function that builds it: its fingerprint hashes the source of
# every package that function runs (derived from the imports, ``code_fingerprint``).
BUILDERS = {"beo": fit_beo, "hbeonet": fit_hbeonet_stage, "joint": fit_joint_stage,
            "mono": fit_monolithic_stage}


def stage_code() -> dict[str, dict]:
    return {kind: code_fingerprint([build]) for kind, build in BUILDERS.items()}


def hbeonet_inputs(cfg: C.RunConfig, base: dict, code: dict, beo: str,
                   labels: tuple[str, ...] | None) -> dict:
    """What an HBEONet stage is made from: the BEO stage, the run's section and the resolved
    network (``ObjectNetConfig.hbeonet``: the architecture's widths included), its views, code."""
    return {**base, "code": code["hbeonet"], "beo": beo, "hbeonet": asdict(cfg.hbeonet),
            "network": asdict(cfg.hbeonet.hbeonet(cfg.seed)),
            "views": list(labels) if labels else "all"}


# ----------------------------------------------------------------------------- the run

class ClassTraining:
    """Every stage of one class, in order (``run``), each built or reused by fingerprint."""

    def __init__(self, cfg: C.RunConfig, snap, data: ClassData, stages: StageStore,
                 sentence_vectors, code: dict):
        self.cfg, self.data, self.stages, self.vectors, self.code = (cfg, data, stages,
                                                                     sentence_vectors, code)
        self.cls = data.class_name
        self.base = {"snapshot": snapshot_identity(snap.manifest), "class": self.cls,
                     "seed": cfg.seed}
        held = sorted(np.asarray(data.object_ids, dtype=object)[data.objects_in(HOLDOUT)])
        if held:   # only then: the stages of a run without a holdout keep their fingerprints
            self.base["holdout"] = held
        self.out: dict[str, Stage] = {}

    def stage(self, name: str, inputs: dict, build) -> Stage:
        # HBEONet and monolithic CNN fits are data-parallel under torchrun: every rank takes
        # part (training.distributed)
        self.out[name] = self.stages.run(self.cls, name, inputs, build,
                                         collective=name.startswith((runs.HBEONET, runs.mono_stage(""))))
        return self.out[name]

    def run(self) -> dict[str, Stage]:
        cfg = self.cfg
        beo = self.stage(runs.BEO, {**self.base, "code": self.code["beo"], "beo": asdict(cfg.beo)},
                         lambda d: fit_beo(cfg, self.data, d))
        coeffs = runs.read_coefficients(beo.path)
        nets = self.hbeonets(beo, coeffs)
        for condition in cfg.conditions:
            self.joint(condition, beo, coeffs, nets)
        if cfg.monolithic.enabled:
            self.monolithic()
        return self.out

    def hbeonets(self, beo: Stage, coeffs: np.ndarray) -> dict[str, Stage]:
        """The HBEONets some condition reads: 'all' views and/or 'frontal' ones."""
        cfg, nets = self.cfg, {}
        transfer = C.transfer_nets(cfg)
        wanted = {"all": "partial" in cfg.conditions or cfg.monolithic.enabled or "all" in transfer,
                  "frontal": "frontal" in transfer}
        for net, labels in (("all", None), ("frontal", C.FRONTAL)):
            if wanted[net]:
                views = "frontal views" if labels else "all views"
                nets[net] = self.stage(
                    runs.hbeonet_stage(net), hbeonet_inputs(cfg, self.base, self.code,
                                                            beo.fingerprint, labels),
                    lambda d, lb=labels, v=views: fit_hbeonet_stage(
                        cfg, self.data, coeffs, lb, d, f"[{self.cls}] HBEONet {v}"))
        return nets

    def joint(self, condition: str, beo: Stage, coeffs: np.ndarray, nets: dict) -> None:
        """One grounding model per variant (and per HBEONet, for view-transfer)."""
        cfg = self.cfg
        joint = {k: v for k, v in asdict(cfg.joint).items() if k not in ("variants",
                                                                            "transfer_hbeonet")}
        sources = {"full": [None], "partial": ["all"]}.get(condition, C.transfer_nets(cfg))
        for source, variant in ((s, v) for s in sources for v in cfg.joint.variants):
            net = nets[source] if source else None
            name = runs.joint_stage(condition, variant, source)
            variant = C.trained_variant(condition, variant)
            if name in self.out:
                continue  # another variant's model (full-view 'X:noise' is 'X')
            self.stage(name, {**self.base, "code": self.code["joint"],
                              "upstream": (net or beo).fingerprint, "joint": joint,
                              "condition": condition, "variant": variant},
                       lambda d, c=condition, v=variant, n=net: fit_joint_stage(
                           cfg, self.data, c, v, coeffs, n, self.vectors, d))

    def monolithic(self) -> None:
        cfg = self.cfg
        mono = {**self.base, "code": self.code["mono"], "monolithic": asdict(cfg.monolithic),
                "network": asdict(cfg.hbeonet.hbeonet(cfg.seed)),
                "model": asdict(monolithic_model_config(cfg))}
        wanted = [("all", None)] if {"full", "partial"} & set(cfg.conditions) else []
        if "transfer" in cfg.conditions:
            wanted.append(("frontal", C.FRONTAL))
        for tag, labels in wanted:
            self.stage(runs.mono_stage(tag), {**mono, "views": list(labels or ["all"])},
                       lambda d, lb=labels: fit_monolithic_stage(cfg, self.data, lb,
                                                                 self.vectors, d))


class RunRefused(Refused, ValueError):
    """A run refused before anything is written (exit 2); still a ValueError for callers of
    ``train`` that catch the settings' errors."""


def run_id_for(cfg: C.RunConfig, snap) -> str:
    return fingerprint(snapshot_identity(snap.manifest), C.to_dict(cfg), source_digest("training"))


def train(cfg: C.RunConfig, snap, log=print) -> dict:
    """Train (or reuse) every stage for every class; write and return the run manifest."""
    from training.language.minilm import SentenceVectors
    store = snap.store
    have = snap.manifest["counts"]["objects_by_class"]
    classes = cfg.classes or tuple(sorted(have))
    unknown = set(classes) - set(have)
    if unknown:
        raise RunRefused(f"snapshot {snap.version} has no class {sorted(unknown)}; it has "
                         f"{sorted(have)}")
    if cfg.holdout:   # before anything is written (the stage and vector folders below)
        unknown = unknown_holdout(cfg.holdout, (o for c in classes
                                                for o in class_object_ids(snap, c)))
        if unknown:
            raise RunRefused(f"holdout: {len(unknown)} id(s) are no object of the classes "
                             f"{list(classes)} in snapshot {snap.version}: {unknown[:5]}")
    run_id = run_id_for(cfg, snap)
    t0 = time.perf_counter()
    stages = StageStore(runs.models_dir(store, snap.version), log)
    vectors = SentenceVectors(runs.sentence_vectors_dir(store))
    manifest = {"run_id": run_id, "snapshot": snap.version,
                "snapshot_identity": snapshot_identity(snap.manifest),
                "code_version": source_digest("training"), "config": C.to_dict(cfg),
                "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "classes": {}}
    code = stage_code()
    for cls in classes:
        data = _load(snap, cls, log, cfg.holdout)
        done = ClassTraining(cfg, snap, data, stages, vectors, code).run()
        manifest["classes"][cls] = {n: {"fingerprint": s.fingerprint,
                                        "path": str(Path(s.path).resolve()),
                                        "reused": s.reused, "seconds": round(s.seconds, 2),
                                        "info": s.info} for n, s in done.items()}
        data = None   # one class resident: dropped before the next one loads
    manifest["train_wall_seconds"] = round(time.perf_counter() - t0, 1)
    trained = sum(not s["reused"] for c in manifest["classes"].values() for s in c.values())
    total = sum(len(c) for c in manifest["classes"].values())
    log(f"run {run_id}: {total - trained} of {total} stages reused, {trained} trained "
        f"({manifest['train_wall_seconds']}s)" + ("; nothing to train" if trained == 0 else ""))
    if is_writer():   # under torchrun, rank 0 alone
        runs.write_manifest(store, manifest)
    return manifest


def _load(snap, cls: str, log, holdout: tuple[str, ...] = ()) -> ClassData:
    t = time.perf_counter()
    loaded = load_class(snap, cls)
    data = hold_out(loaded, holdout)
    log(f"[{cls}] {len(data.object_ids)} objects, {len(data.depth)} views, "
        f"{len(data.sentences)} sentences loaded in {time.perf_counter() - t:.1f}s")
    if holdout:
        log(f"[{cls}] held out of training: {len(data.objects_in(HOLDOUT))} objects")
        if len(data.objects_in("dev")) == 0 < len(loaded.objects_in("dev")):
            raise ValueError(f"{cls}: the holdout leaves no dev objects (early stopping and "
                             f"the familiarity threshold need some); hold out fewer")
    if len(data.objects_in("train")) < 2 or len(data.objects_in("test")) == 0:
        raise ValueError(f"{cls}: need train and test objects, got "
                         f"{len(data.objects_in('train'))} train / "
                         f"{len(data.objects_in('test'))} test")
    return data


# ----------------------------------------------------------------------------- the command

def evaluate(store: Store, run_id: str) -> int:
    """The command's last stage: ``python -m evaluation run --run RUN_ID`` on the same store, in
    a child process (its output is this command's). Ctrl-C reaches it too; it publishes a run's
    result tables all together or not at all, and the trained run is kept either way."""
    sys.stdout.flush()
    sys.stderr.flush()
    child = subprocess.Popen([sys.executable, "-m", "evaluation", "--store",
                              str(Path(store.root).resolve()), "run", "--run", run_id])
    try:
        return child.wait()
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # one Ctrl-C is enough: let the child finish
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if progress.stop_signal() == signal.SIGTERM and child.poll() is None:
            child.send_signal(signal.SIGTERM)  # `kill PID` reached this process alone
        try:
            child.wait(timeout=60)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
        print(f"\ninterrupted during the evaluation: the trained run {run_id} is kept; evaluate "
              f"it with `python -m evaluation --store {store.root} run --run {run_id}`",
              file=sys.stderr)
        return progress.interrupted_exit_code()


def main(argv: list[str] | None = None) -> int:
    return run_command(_main, argv, "training.run")


def _main(argv: list[str]) -> int:
    p = command_parser("python -m training.run", __doc__.split("\n")[0], store=False)
    add_store_argument(p, dest="_store")  # flags named after config fields share the namespace
    p.add_argument("--preset", dest="_preset", default="demo", choices=sorted(C.PRESETS),
                   help="named settings applied before --config and the flags (default demo)")
    p.add_argument("--config", dest="_config", default=None, metavar="FILE",
                   help="TOML file of settings")
    p.add_argument("--no-eval", dest="_no_eval", action="store_true",
                   help="train only; evaluate later with `python -m evaluation run`")
    p.add_argument("--dry-run", dest="_dry_run", action="store_true",
                   help="print the plan (objects, views, disk, estimated time) and stop; "
                        "writes nothing")
    C.add_flags(p)
    args = p.parse_args(argv)
    # The request is checked whole before any data loads: the settings (types, ranges, the TOML
    # file), then the snapshot's name and presence. What fails here is refused (exit 2).
    with refusing():
        cfg = C.resolve(args._preset, C.load_toml(args._config) if args._config else None,
                        C.flag_values(args))
    if not cfg.snapshot:
        p.error("--snapshot is required")
    store = Store(args._store) if args._store else Store()
    with refusing():
        check_version_name(cfg.snapshot)
        if not (store.snapshots_dir / cfg.snapshot).is_dir():
            snapshots.load(cfg.snapshot, store)   # refused by name, listing the versions there
    snap = snapshots.load(cfg.snapshot, store)
    from dataset.core.plan import announce
    from training.plan import plan_run
    if announce(plan_run(cfg, snap, runs.models_dir(store, snap.version)), args._dry_run):
        return 0
    if init_from_env() and not is_writer():   # torchrun: rank 0 logs, writes, evaluates
        train(cfg, snap, log=lambda _: None)
        return 0
    manifest = train(cfg, snap)
    return 0 if args._no_eval else evaluate(store, manifest["run_id"])


if __name__ == "__main__":
    sys.exit(main())
