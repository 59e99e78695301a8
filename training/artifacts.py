"""Saved models: where a run's stages live and how later code loads them without retraining.

A run's manifest, ``STORE/models/<snapshot>/runs/<run_id>.json``, names every stage it used
per class (``STORE/models/<snapshot>/<class>/<stage>-<fingerprint>/``, see
``training.stages``) with the full configuration, the snapshot's identity and the code version.
A model is only ever read back through a manifest, so it is always traceable to its data.
"""
from __future__ import annotations

import json
from pathlib import Path

from dataset.core.store import Store


def run_manifests(store: Store) -> list[dict]:
    """Every training run's manifest in the store, oldest first."""
    out = []
    for path in (Path(store.root) / "models").glob("*/runs/*.json"):
        try:
            manifest = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue  # a damaged manifest hides only its own run
        out.append(_located(manifest, Path(store.root)))
    return sorted(out, key=lambda m: (m["started"], m["run_id"]))


def _located(manifest: dict, root: Path) -> dict:
    """Stage paths as absolute paths under the store being read.

    A stage trained by ``training.run`` lives in ``models/<snapshot>/<class>/<stage>-<fingerprint>``
    of its store, so its path follows from the manifest wherever the store now is; manifests
    store it relative to the store's root (older ones: relative to the folder the run started
    in, or absolute). The first of those places that exists wins; if none does, the first is
    kept, so the error names where the stage was expected.
    """
    for cls, stages in manifest.get("classes", {}).items():
        for name, s in stages.items():
            given = Path(s.get("path", ""))
            places = []
            if "fingerprint" in s:
                places.append(root / "models" / manifest.get("snapshot", "") / cls /
                              f"{name}-{s['fingerprint']}")
            if not given.is_absolute():
                places.append(root / given)
            places.append(given)
            s["path"] = str(next((p for p in places if p.is_dir()), places[0]).resolve())
    return manifest


def run_manifest(store: Store, run: str = "latest") -> dict:
    """The manifest of a run: ``latest``, a full id, or a unique id prefix."""
    runs = run_manifests(store)
    if not runs:
        raise FileNotFoundError(f"no trained runs under {Path(store.root) / 'models'}; run "
                                f"`python -m training.run --snapshot NAME` first")
    if run == "latest":
        return runs[-1]
    match = [m for m in runs if m["run_id"].startswith(run)]
    if len({m["run_id"] for m in match}) != 1:
        raise FileNotFoundError(f"run {run!r} matches {len(match)} trained runs; known: "
                                f"{[m['run_id'] for m in runs][-5:]}")
    return match[0]


def stored_stage(stages: dict, name: str) -> str:
    """The key a run's ``stages`` hold stage ``name`` under: ``name`` itself, or for a run from
    before full-view ':noise' models were folded into their plain variant
    (``training.config.trained_variant``), the name it had then; ``name`` if neither is there."""
    from training.config import legacy_stage_alias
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


def load_beo(store: Store, class_name: str, run: str = "latest", frontal: bool = False
             ) -> tuple:
    """(vbpca, hbeonet, manifest) of one class of a run."""
    import joblib

    from training.object.hbeonet import load_model
    m = run_manifest(store, run)
    vbpca = joblib.load(stage_path(m, class_name, "beo") / "vbpca.joblib")
    net, _ = load_model(stage_path(m, class_name, "hbeonet-frontal" if frontal else "hbeonet")
                        / "hbeonet.pt")
    return vbpca, net, m


def load_hbeonet(store: Store, class_name: str, run: str = "latest", frontal: bool = False):
    """The HBEONet of one class of a run (all views, or frontal views only)."""
    from training.object.hbeonet import load_model
    m = run_manifest(store, run)
    net, _ = load_model(stage_path(m, class_name, "hbeonet-frontal" if frontal else "hbeonet")
                        / "hbeonet.pt", device="cpu")
    return net


def load_grounding(store: Store, class_name: str, run: str = "latest", condition: str = "partial",
                   variant: str | None = None, cache: bool = True, net: str = "all"):
    """The grounding model of one class, condition and variant (default: the paper's recipe);
    for view-transfer, ``net`` says which HBEONet's vectors it learned from ('all', 'frontal').

    ``cache=False`` encodes MiniLM phrases without the store's sentence cache (query time:
    one new phrase per query is not worth a cache file)."""
    from training.config import joint_stage
    from training.language.joint import GroundingModel
    from training.language.minilm import SentenceVectors
    m = run_manifest(store, run)
    variant = variant or m["config"]["joint"]["variants"][0]
    path = stage_path(m, class_name, joint_stage(condition, variant, net))
    cache_dir = Path(store.root) / "cache" / "sentence-vectors" if cache else None
    return GroundingModel.load(path / "model.pt", SentenceVectors(cache_dir, progress=False))
