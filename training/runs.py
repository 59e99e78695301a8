"""A training run's layout, in one place: what it is called, where it lives, how it is read back.

Training writes through this module and evaluation, the app and bench read through it; no other
module knows a stage's or a file's name (``tests/test_run_api.py`` greps for them).

In a store::

    models/<snapshot>/<class>/<stage>-<fingerprint>/   a finished stage (``training.stages``):
                                                        its files below and STAGE_META
    models/<snapshot>/runs/<run_id>.json               a run's manifest: every stage it used per
                                                        class, its configuration, snapshot
                                                        identity and code version
    cache/<name>/                                       caches (MiniLM sentence vectors)
    tables/results/<table>/<run_id>.parquet            published results (``evaluation.results``)
    reports/runs/<run_id>/                              Markdown reports (``evaluation.report``)

Stages and their files:

    beo              vbpca.joblib (the fitted VBPCA), coefficients.npy (every object's o')
    hbeonet[-frontal] hbeonet.pt, predictions.npy (coefficients for every view)
    joint-*, mono-*  model.pt (a ``GroundingModel``)

Nothing is stored that is not finite: the writers refuse NaN or infinite weights and outputs
(``StageError``), so a diverged fit fails its stage instead of being reused by every later run.
A model is only ever read back through a manifest (:func:`open_run`), so it is always traceable
to its data.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from dataset.core.errors import GroundingError
from dataset.core.store import Store, atomic_write_bytes

# ----------------------------------------------------------------------------- names

BEO = "beo"
HBEONET = "hbeonet"                 # HBEONet on every view ("all")
HBEONET_FRONTAL = "hbeonet-frontal"  # HBEONet on frontal views only ("frontal")
STAGE_META = "stage.json"

_VBPCA = "vbpca.joblib"
_COEFFICIENTS = "coefficients.npy"
_HBEONET = "hbeonet.pt"
_PREDICTIONS = "predictions.npy"
_MODEL = "model.pt"
_SENTENCE_VECTORS = "sentence-vectors"
_MODELS = "models"


class StageError(GroundingError, ValueError):
    """A stage that cannot be stored or read: a non-finite model, a missing stage."""


def hbeonet_stage(net: str) -> str:
    """The HBEONet stage a grounding model reads: 'all' -> 'hbeonet', 'frontal' ->
    'hbeonet-frontal'."""
    if net not in ("all", "frontal"):
        raise ValueError(f"HBEONet {net!r}: expected 'all' or 'frontal'")
    return HBEONET if net == "all" else HBEONET_FRONTAL


def mono_stage(views: str) -> str:
    """The monolithic baseline's stage: 'all' (every view) or 'frontal'."""
    return f"mono-{views}"


def joint_stage(condition: str, variant: str, net: str | None = None) -> str:
    """The stage name of one grounding model: 'joint-partial-wordmean-cosine'.

    The name is that of the model actually trained (``training.config.trained_variant``), so two
    variants that train the same model share one stage. View-transfer names which HBEONet it
    read (``net``, see ``training.config.TRANSFER_NETS``): the frontal one keeps the plain name,
    which runs from before the switch used for it, so their manifests still mean what they
    meant; the all-view one is 'joint-transfer-allviews-...'."""
    from training.config import trained_variant
    tag = "allviews-" if condition == "transfer" and net == "all" else ""
    return f"joint-{condition}-{tag}{trained_variant(condition, variant).replace(':', '-')}"


def legacy_stage_alias(name: str) -> str | None:
    """Today's name of a stage that runs from before ``trained_variant`` trained separately:
    'joint-full-minilm-cosine-noise' -> 'joint-full-minilm-cosine'; None for any other name."""
    if name.startswith("joint-full-") and "-noise" in name:
        return name.replace("-noise", "", 1)
    return None


# ----------------------------------------------------------------------------- store folders

def models_dir(store: Store, snapshot: str | None = None) -> Path:
    """``STORE/models`` (or one snapshot's folder in it): every trained stage and manifest."""
    root = Path(store.root) / _MODELS
    return root / snapshot if snapshot else root


def cache_dir(store: Store, name: str) -> Path:
    return Path(store.root) / "cache" / name


def sentence_vectors_dir(store: Store) -> Path:
    """Where MiniLM's sentence vectors are cached (``training.language.minilm``)."""
    return cache_dir(store, _SENTENCE_VECTORS)


def results_dir(store: Store, table: str) -> Path:
    """``STORE/tables/results/<table>``: published result tables, one Parquet file per run."""
    return Path(store.root) / "tables" / "results" / table


def reports_dir(store: Store, run_id: str | None = None) -> Path:
    """``STORE/reports/runs`` (or one run's report folder in it)."""
    root = Path(store.root) / "reports" / "runs"
    return root / run_id if run_id else root


def stage_dir(snapshot_models: Path, class_name: str, stage: str, fingerprint: str) -> Path:
    """A finished stage's folder under a snapshot's ``models_dir``."""
    return Path(snapshot_models) / class_name / f"{stage}-{fingerprint}"


def manifest_path(store: Store, snapshot: str, run_id: str) -> Path:
    return models_dir(store, snapshot) / "runs" / f"{run_id}.json"


# ----------------------------------------------------------------------------- writing

def _nonfinite(arrays: Iterable[np.ndarray]) -> tuple[int, int]:
    bad = total = 0
    for a in arrays:
        a = np.asarray(a)
        if np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.complexfloating):
            bad += int(a.size - np.count_nonzero(np.isfinite(a)))
        total += int(a.size)
    return bad, total


def check_finite(what: str, arrays: Iterable[np.ndarray], hint: str = "") -> None:
    """Refuse to store a model or output with NaN or infinite values (``StageError``)."""
    bad, total = _nonfinite(arrays)
    if bad:
        raise StageError(f"{what}: {bad:,} of {total:,} values are not finite (NaN or inf); "
                         f"nothing stored{'; ' + hint if hint else ''}")


def _tensors(module) -> list[np.ndarray]:
    return [v.detach().cpu().numpy() for v in module.state_dict().values()]


DIVERGED = "the fit diverged: try a smaller learning rate"


def save_beo(folder: Path, beo, coefficients: np.ndarray) -> None:
    """A finished BEO stage: the VBPCA estimator and every object's coefficients."""
    import joblib
    check_finite("beo (VBPCA)", [beo.components_, beo.mean_, coefficients])
    joblib.dump(beo, Path(folder) / _VBPCA)
    np.save(Path(folder) / _COEFFICIENTS, np.asarray(coefficients, dtype=np.float32))


def save_hbeonet(folder: Path, net, meta: dict, predictions: np.ndarray) -> None:
    """A finished HBEONet stage: the network and its predictions for every view."""
    from training.object.hbeonet import save_model
    check_finite(f"hbeonet {meta.get('class', '')}".strip(), [*_tensors(net), predictions],
                 DIVERGED + " (--hbeonet.lr)")
    save_model(Path(folder) / _HBEONET, net, meta)
    np.save(Path(folder) / _PREDICTIONS, np.asarray(predictions, dtype=np.float32))


def save_grounding(folder: Path, model, meta: dict) -> None:
    """A finished grounding (or monolithic) stage: the model, weights and vocabulary."""
    check_finite(model.desc, _tensors(model.module_), DIVERGED)
    model.save(Path(folder) / _MODEL, meta)


def read_coefficients(folder: Path) -> np.ndarray:
    return np.load(Path(folder) / _COEFFICIENTS)


def read_predictions(folder: Path) -> np.ndarray:
    return np.load(Path(folder) / _PREDICTIONS)


def read_grounding(folder: Path, sentence_vectors=None):
    """The grounding (or monolithic) model a stage folder holds (``save_grounding``)."""
    from training.language.joint import GroundingModel
    return GroundingModel.load(Path(folder) / _MODEL, sentence_vectors)


def write_manifest(store: Store, manifest: dict) -> Path:
    """Publish a run's manifest (atomically), stage paths relative to the store's root, so a
    store opened from another folder, or moved, still finds its models."""
    root = Path(store.root).resolve()
    out = dict(manifest, classes={})
    for cls, stages in manifest["classes"].items():
        out["classes"][cls] = {n: dict(s, path=Path(s["path"]).resolve().relative_to(root)
                                       .as_posix()) for n, s in stages.items()}
    path = manifest_path(store, manifest["snapshot"], manifest["run_id"])
    atomic_write_bytes(path, json.dumps(out, indent=2, default=str).encode())
    return path


# ----------------------------------------------------------------------------- reading

def run_manifests(store: Store) -> list[dict]:
    """Every training run's manifest in the store, oldest first."""
    out = []
    for path in models_dir(store).glob("*/runs/*.json"):
        try:
            manifest = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue  # a damaged manifest hides only its own run
        out.append(_located(manifest, Path(store.root)))
    return sorted(out, key=lambda m: (m["started"], m["run_id"]))


def _located(manifest: dict, root: Path) -> dict:
    """Stage paths as absolute paths under the store being read.

    A stage lives in ``models/<snapshot>/<class>/<stage>-<fingerprint>`` of its store, so its
    path follows from the manifest wherever the store now is; manifests store it relative to
    the store's root (older ones: relative to the folder the run started in, or absolute). The
    first of those places that exists wins; if none does, the first is kept, so the error names
    where the stage was expected.
    """
    for cls, stages in manifest.get("classes", {}).items():
        for name, s in stages.items():
            given = Path(s.get("path", ""))
            places = []
            if "fingerprint" in s:
                places.append(stage_dir(root / _MODELS / manifest.get("snapshot", ""), cls, name,
                                        s["fingerprint"]))
            if not given.is_absolute():
                places.append(root / given)
            places.append(given)
            s["path"] = str(next((p for p in places if p.is_dir()), places[0]).resolve())
    return manifest


def resolve(runs: list[tuple[Any, str]], run: str, what: str = "trained") -> str:
    """The run id ``run`` means among ``(started, run_id)`` pairs: ``latest`` (the newest
    started), a full id, or a unique prefix. The one place "latest" is decided, for trained
    runs (manifests) and evaluated ones (``results.runs``) alike."""
    if not runs:
        raise FileNotFoundError(f"no {what} runs yet; run `python -m training.run --snapshot "
                                f"NAME` first")
    ids = sorted({str(r) for _, r in runs})
    if run == "latest":
        return str(max(runs, key=lambda p: (p[0], p[1]))[1])
    match = [r for r in ids if r.startswith(run)]
    if len(match) != 1:
        raise FileNotFoundError(f"run {run!r} matches {len(match)} {what} runs"
                                + (f": {match[:5]}" if match else f"; known: {ids[-5:]}"))
    return match[0]


def run_manifest(store: Store, run: str = "latest") -> dict:
    """The manifest of a run: ``latest``, a full id, or a unique id prefix."""
    manifests = run_manifests(store)
    if not manifests:
        raise FileNotFoundError(f"no trained runs under {models_dir(store)}; run "
                                f"`python -m training.run --snapshot NAME` first")
    rid = resolve([(m["started"], m["run_id"]) for m in manifests], run)
    return next(m for m in manifests if m["run_id"] == rid)


def stored_stage(stages: dict, name: str) -> str:
    """The key a run's ``stages`` hold stage ``name`` under: ``name`` itself, or for a run from
    before full-view ':noise' models were folded into their plain variant, the name it had
    then; ``name`` if neither is there."""
    if name in stages:
        return name
    return next((n for n in stages if legacy_stage_alias(n) == name), name)


def stage_path(manifest: dict, class_name: str, stage: str) -> Path:
    classes = manifest["classes"]
    if class_name not in classes:
        raise KeyError(f"run {manifest['run_id']} has no {class_name!r} models; it has "
                       f"{sorted(classes)}")
    stage = stored_stage(classes[class_name], stage)
    if stage not in classes[class_name]:
        raise KeyError(f"run {manifest['run_id']} has no stage {stage!r} for {class_name}; "
                       f"it has {sorted(classes[class_name])}")
    return Path(classes[class_name][stage]["path"])


@dataclass
class Run:
    """One trained run of a store, read through its manifest: the only way models are loaded."""
    store: Store
    manifest: dict

    @property
    def run_id(self) -> str:
        return self.manifest["run_id"]

    @property
    def snapshot_version(self) -> str:
        return self.manifest["snapshot"]

    @property
    def config(self):
        """The run's resolved configuration (``training.config.RunConfig``)."""
        from training import config as C
        return C.update(C.RunConfig(), self.manifest["config"], "run config")

    @property
    def classes(self) -> list[str]:
        return list(self.manifest["classes"])

    def snapshot(self):
        from dataset import snapshot as snapshots
        return snapshots.load(self.snapshot_version, self.store)

    def class_data(self, class_name: str, max_views: int | None = None):
        """One class of the run's snapshot as the run trained on it: its ``holdout`` objects in
        the held-out split (``training.data.hold_out``)."""
        from training.data import hold_out, load_class
        return hold_out(load_class(self.snapshot(), class_name, max_views), self.config.holdout)

    def stages(self, class_name: str) -> dict:
        """Stage name -> {fingerprint, path, reused, seconds, info} of one class."""
        if class_name not in self.manifest["classes"]:
            raise KeyError(f"run {self.run_id} has no {class_name!r} models; it has "
                           f"{sorted(self.manifest['classes'])}")
        return self.manifest["classes"][class_name]

    def has(self, class_name: str, stage: str) -> bool:
        return stored_stage(self.stages(class_name), stage) in self.stages(class_name)

    def path(self, class_name: str, stage: str) -> Path:
        return stage_path(self.manifest, class_name, stage)

    def beo(self, class_name: str):
        """The class's fitted VBPCA (``training.object.vbpca.VBPCA``)."""
        import joblib
        return joblib.load(self.path(class_name, BEO) / _VBPCA)

    def coefficients(self, class_name: str) -> np.ndarray:
        """Every object's BEO coefficients (the full-view input), in ``ClassData`` row order."""
        return read_coefficients(self.path(class_name, BEO))

    def hbeonet(self, class_name: str, net: str = "all", device: str = "cpu"):
        """The class's HBEONet, 'all' views or 'frontal' ones, in eval mode."""
        from training.object.hbeonet import load_model
        model, _ = load_model(self.path(class_name, hbeonet_stage(net)) / _HBEONET, device=device)
        return model

    def predictions(self, class_name: str, net: str = "all") -> np.ndarray:
        """HBEONet's coefficients for every view, in ``ClassData`` view order."""
        return read_predictions(self.path(class_name, hbeonet_stage(net)))

    def sentence_vectors(self, cache: bool = True, progress: bool = True):
        """MiniLM sentence vectors, cached in the store (``cache=False``: not cached, as for a
        query's one new phrase)."""
        from training.language.minilm import SentenceVectors
        return SentenceVectors(sentence_vectors_dir(self.store) if cache else None,
                               progress=progress)

    def grounding(self, class_name: str, condition: str = "partial", variant: str | None = None,
                  net: str = "all", vectors=None):
        """The grounding model of one class, condition and variant (default: the run's first,
        the paper's recipe); for view-transfer, ``net`` says which HBEONet's vectors it learned
        from ('all', 'frontal')."""
        variant = variant or self.manifest["config"]["joint"]["variants"][0]
        return self._model(self.path(class_name, joint_stage(condition, variant, net)), vectors)

    def monolithic(self, class_name: str, views: str = "all", vectors=None):
        """The monolithic baseline of one class ('all' views or 'frontal')."""
        return self._model(self.path(class_name, mono_stage(views)), vectors)

    def _model(self, folder: Path, vectors):
        return read_grounding(folder, vectors or self.sentence_vectors())


def open_run(store: Store, run: str = "latest") -> Run:
    """The run ``run`` means (``latest``, a full id or a unique prefix) of a store."""
    return Run(store, run_manifest(store, run))


def load_beo(store: Store, class_name: str, run: str = "latest", frontal: bool = False) -> tuple:
    """(vbpca, hbeonet, manifest) of one class of a run; hbeonet is None for a run that trained
    none (full-view only)."""
    r = open_run(store, run)
    stage = HBEONET_FRONTAL if frontal else HBEONET
    net = r.hbeonet(class_name, "frontal" if frontal else "all", device="auto") \
        if r.has(class_name, stage) else None
    return r.beo(class_name), net, r.manifest


def load_grounding(store: Store, class_name: str, run: str = "latest", condition: str = "partial",
                   variant: str | None = None, cache: bool = True, net: str = "all"):
    """The grounding model of one class, condition and variant of a run (``Run.grounding``)."""
    r = open_run(store, run)
    return r.grounding(class_name, condition, variant, net,
                       r.sentence_vectors(cache=cache, progress=False))
