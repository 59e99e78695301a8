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

Then the evaluation stage (``evaluation.evaluate``) scores everything on the test split and
publishes the result tables (SQL: results.runs, results.metrics, results.trials).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from dataset import snapshot as snapshots
from dataset.core.fingerprint import (code_fingerprint, fingerprint, snapshot_identity,
                                 source_digest)
from dataset.core.store import ChecksumError, Store, atomic_write_bytes
from training import config as C
from training.data import ClassData, load_class
from training.stages import Stage, StageStore


# ----------------------------------------------------------------------------- stages

def fit_beo(cfg: C.RunConfig, data: ClassData, out) -> dict:
    import joblib

    from training.object.vbpca import VBPCA
    train = data.objects_in("train")
    k = min(cfg.beo.n_components, len(train) - 1)
    beo = VBPCA(n_components=k, max_iter=cfg.beo.max_iter, random_state=cfg.seed)
    beo.fit(data.X()[train])
    joblib.dump(beo, out / "vbpca.joblib")
    np.save(out / "coefficients.npy", transform_in_batches(beo, data))
    return {"n_components": int(beo.n_components_), "n_basis": int(beo.components_.shape[0]),
            "n_iter": int(beo.n_iter_), "train_objects": int(len(train))}


def transform_in_batches(beo, data: ClassData, batch: int = 256) -> np.ndarray:
    """o' = W'^T o for every object, without a float copy of all voxel grids at once."""
    flat = data.voxels.reshape(len(data.voxels), -1)
    return np.concatenate([beo.transform(flat[i:i + batch].astype(np.float32))
                           for i in range(0, len(flat), batch)]).astype(np.float32)


def fit_hbeonet_stage(cfg: C.RunConfig, data: ClassData, coeffs: np.ndarray,
                      labels: tuple[str, ...] | None, out, desc: str) -> dict:
    from training.object.hbeonet import attribute_metric, fit_hbeonet, predict, save_model
    tr = data.views_of("train", labels, cfg.hbeonet.max_views, cfg.seed)
    dv = data.views_of("dev", labels, cfg.hbeonet.max_views, cfg.seed)
    if len(tr) == 0:
        raise ValueError(f"{data.class_name}: no training views for {desc}")
    if len(dv) == 0:
        dv = tr  # tiny snapshots: early stopping on training views
    metric = None
    if cfg.hbeonet.attribute_weight > 0:
        train = data.objects_in("train")
        metric = attribute_metric(coeffs[train], data.soft_labels()[train],
                                  cfg.hbeonet.attribute_weight)
    net, history = fit_hbeonet(cfg.hbeonet.hbeonet(cfg.seed), data.depth[tr],
                               coeffs[data.view_object[tr]], data.depth[dv],
                               coeffs[data.view_object[dv]], log=None, desc=desc,
                               target_metric=metric)
    save_model(out / "hbeonet.pt", net, {"class": data.class_name, "views": list(labels or [])})
    np.save(out / "predictions.npy", predict(net, data.depth).astype(np.float32))
    return {"train_views": int(len(tr)), "epochs": len(history["train_loss"]),
            "best_epoch": int(history["best_epoch"]),
            "best_dev_loss": float(history["best_dev_loss"])}


def object_inputs(condition: str, data: ClassData, split: str, coeffs: np.ndarray,
                  net: Stage | None, per_object: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(inputs, object rows) the grounding model sees for a split under a condition: the BEO
    coefficients (full-view), or ``net``'s HBEONet vectors of sampled views of every object
    (partial-view: any view; view-transfer: frontal views)."""
    if condition == "full":
        objs = data.objects_in(split)
        return coeffs[objs], objs
    labels = None if condition == "partial" else C.FRONTAL
    views = data.views_of(split, labels, per_object, seed)
    return np.load(net.file("predictions.npy"))[views], data.view_object[views]


def grounding_data(data: ClassData, split: str, inputs: np.ndarray, rows: np.ndarray,
                   soft: bool = False):
    """Sentences of a split paired with object inputs; attribute targets are the binarized
    labels, or (``soft``) the mean ratings rescaled to [0, 1] (``ClassData.soft_labels``)."""
    from training.language.joint import GroundingData
    s = data.sentences_in(split)
    return GroundingData(list(s["text"]), s["object"].to_numpy(), inputs, rows,
                         data.soft_labels() if soft else data.labels)


def fit_joint_stage(cfg: C.RunConfig, data: ClassData, condition: str, variant: str,
                    coeffs: np.ndarray, net: Stage | None, sentence_vectors, out) -> dict:
    from training.language.joint import GroundingModel
    j = cfg.joint
    v = C.parse_variant(variant)
    per = j.views_per_object
    train = grounding_data(data, "train", *object_inputs(condition, data, "train", coeffs, net,
                                                          per, cfg.seed), soft=v.soft)
    dev = grounding_data(data, "dev", *object_inputs(condition, data, "dev", coeffs, net, per,
                                                      cfg.seed + 1), soft=v.soft)
    noise = calibrated_noise(train, dev, coeffs) if v.noise and condition != "full" else None
    model = GroundingModel(
        encoder=v.encoder, loss=v.loss, hidden=j.hidden, embed=j.embed, leaky_slope=j.leaky_slope,
        dropout=j.dropout, lr=j.lr, weight_decay=j.weight_decay, batch_size=j.batch_size,
        max_epochs=j.max_epochs, patience=j.patience, attr_weight=j.attr_weight,
        temperature=j.temperature, hard_negatives=j.hard_negatives, word_vectors=j.word_vectors,
        random_state=cfg.seed, desc=f"[{data.class_name}] joint {condition} {variant}")
    model.fit(train, dev, vocabulary_texts=list(data.sentences["text"]),
              sentence_vectors=sentence_vectors, input_noise=noise)
    model.save(out / "model.pt", {"class": data.class_name, "condition": condition,
                                  "variant": variant})
    h = model.history_
    return {"train_sentences": len(train.texts), "train_inputs": int(len(train.inputs)),
            "epochs": len(h["train_loss"]), "best_epoch": int(h["best_epoch"]),
            "best_dev_loss": float(h["best_dev_loss"])}


def calibrated_noise(train, dev, coeffs: np.ndarray) -> np.ndarray:
    """Per coefficient: how much worse HBEONet is on dev views than on training views.

    The grounding model learns from HBEONet's predictions for *training* views, which are
    closer to the truth than its predictions for new views will be; noise of the size of the
    difference (measured on dev, never on test) shows it the error it will meet.
    """
    def err_var(d):
        return ((d.inputs - coeffs[d.input_object]) ** 2).mean(axis=0)
    return np.sqrt(np.maximum(err_var(dev) - err_var(train), 0.0)).astype(np.float32)


def fit_monolithic_stage(cfg: C.RunConfig, data: ClassData, labels: tuple[str, ...] | None,
                         sentence_vectors, out) -> dict:
    from training.language.joint import GroundingModel
    from training.object.preprocess import preprocess_depth
    m, hb = cfg.monolithic, cfg.hbeonet.hbeonet(cfg.seed)

    def split_data(split):
        views = data.views_of(split, labels, m.max_views, cfg.seed)
        images = preprocess_depth(data.depth[views], hb.image_size, hb.margin, hb.depth_scale)
        return grounding_data(data, split, images, data.view_object[views])

    train, dev = split_data("train"), split_data("dev")
    model = GroundingModel(
        encoder=m.encoder, loss="cosine", object_input="image", hidden=cfg.joint.hidden,
        embed=cfg.joint.embed, leaky_slope=cfg.joint.leaky_slope, dropout=cfg.joint.dropout,
        lr=m.lr, batch_size=m.batch_size, max_epochs=m.max_epochs, patience=m.patience,
        attr_weight=cfg.joint.attr_weight, word_vectors=cfg.joint.word_vectors, cnn=hb,
        random_state=cfg.seed, desc=f"[{data.class_name}] monolithic {'frontal' if labels else 'all'}")
    model.fit(train, dev, vocabulary_texts=list(data.sentences["text"]),
              sentence_vectors=sentence_vectors)
    model.save(out / "model.pt", {"class": data.class_name, "views": list(labels or [])})
    h = model.history_
    return {"train_images": int(len(train.inputs)), "epochs": len(h["train_loss"]),
            "best_epoch": int(h["best_epoch"]), "best_dev_loss": float(h["best_dev_loss"])}


# What each stage's result depends on, for its fingerprint: the functions that build it here
# and the modules they call into.
STAGE_CODE = {
    "beo": ([fit_beo, transform_in_batches], ["training.object.vbpca"]),
    "hbeonet": ([fit_hbeonet_stage],
                ["training.object.hbeonet", "training.object.preprocess"]),
    "joint": ([fit_joint_stage, object_inputs, grounding_data, calibrated_noise],
              ["training.language"]),
    "mono": ([fit_monolithic_stage, grounding_data],
             ["training.language", "training.object.hbeonet", "training.object.preprocess"]),
}


# ----------------------------------------------------------------------------- the run

def train_class(cfg: C.RunConfig, snap, data: ClassData, stages: StageStore,
                sentence_vectors) -> dict[str, Stage]:
    """Every stage of one class, in order; returns them by name."""
    cls = data.class_name
    base = {"snapshot": snapshot_identity(snap.manifest), "class": cls, "seed": cfg.seed}
    code = {name: code_fingerprint(fns, ["training.data", *mods]) for name, (fns, mods) in
            STAGE_CODE.items()}
    out: dict[str, Stage] = {}
    out["beo"] = stages.run(cls, "beo", {**base, "code": code["beo"], "beo": asdict(cfg.beo)},
                            lambda d: fit_beo(cfg, data, d))
    coeffs = np.load(out["beo"].file("coefficients.npy"))
    hb = {**base, "code": code["hbeonet"], "beo": out["beo"].fingerprint,
          "hbeonet": asdict(cfg.hbeonet)}
    nets: dict[str, Stage] = {}
    transfer = C.transfer_nets(cfg)
    if "partial" in cfg.conditions or cfg.monolithic.enabled or "all" in transfer:
        nets["all"] = out["hbeonet"] = stages.run(
            cls, "hbeonet", {**hb, "views": "all"},
            lambda d: fit_hbeonet_stage(cfg, data, coeffs, None, d, f"[{cls}] HBEONet all views"))
    if "frontal" in transfer:
        nets["frontal"] = out["hbeonet-frontal"] = stages.run(
            cls, "hbeonet-frontal", {**hb, "views": list(C.FRONTAL)},
            lambda d: fit_hbeonet_stage(cfg, data, coeffs, C.FRONTAL, d,
                                        f"[{cls}] HBEONet frontal views"))
    joint = {k: v for k, v in asdict(cfg.joint).items() if k not in ("variants",
                                                                        "transfer_hbeonet")}
    for condition in cfg.conditions:
        sources = {"full": [None], "partial": ["all"]}.get(condition, transfer)
        for source, variant in ((s, v) for s in sources for v in cfg.joint.variants):
            net = nets[source] if source else None
            name, variant = (C.joint_stage(condition, variant, source),
                             C.trained_variant(condition, variant))
            if name in out:
                continue  # another variant's model (full-view 'X:noise' is 'X')
            out[name] = stages.run(
                cls, name, {**base, "code": code["joint"],
                            "upstream": (net or out["beo"]).fingerprint, "joint": joint,
                            "condition": condition, "variant": variant},
                lambda d, c=condition, v=variant, n=net: fit_joint_stage(
                    cfg, data, c, v, coeffs, n, sentence_vectors, d))
    if cfg.monolithic.enabled:
        mono = {**base, "code": code["mono"], "monolithic": asdict(cfg.monolithic),
                "hbeonet": asdict(cfg.hbeonet),
                "joint": {k: joint[k] for k in ("hidden", "embed", "leaky_slope", "dropout",
                                                "attr_weight", "word_vectors")}}
        wanted = [("all", None)] if {"full", "partial"} & set(cfg.conditions) else []
        if "transfer" in cfg.conditions:
            wanted.append(("frontal", C.FRONTAL))
        for tag, labels in wanted:
            out[f"mono-{tag}"] = stages.run(
                cls, f"mono-{tag}", {**mono, "views": list(labels or ["all"])},
                lambda d, lb=labels: fit_monolithic_stage(cfg, data, lb, sentence_vectors, d))
    return out


def stored_form(manifest: dict, store: Store) -> dict:
    """The manifest as written: stage paths relative to the store's root, so a store opened
    from another folder, or moved, still finds its models (``training.artifacts`` resolves
    them against the store it reads from)."""
    root = Path(store.root).resolve()
    out = dict(manifest, classes={})
    for cls, stages in manifest["classes"].items():
        out["classes"][cls] = {n: dict(s, path=Path(s["path"]).resolve().relative_to(root)
                                       .as_posix()) for n, s in stages.items()}
    return out


def run_id_for(cfg: C.RunConfig, snap) -> str:
    return fingerprint(snapshot_identity(snap.manifest), C.to_dict(cfg), source_digest("training"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.run", description=__doc__.split("\n")[0])
    p.add_argument("--store", dest="_store", default=None, metavar="DIR",
                   help="store folder (default ./store)")
    p.add_argument("--preset", dest="_preset", default="demo", choices=sorted(C.PRESETS),
                   help="named settings applied before --config and the flags (default demo)")
    p.add_argument("--config", dest="_config", default=None, metavar="FILE",
                   help="TOML file of settings")
    p.add_argument("--no-eval", dest="_no_eval", action="store_true",
                   help="train only; evaluate later with `python -m evaluation run`")
    C.add_flags(p)
    args = p.parse_args(argv)
    try:
        cfg = C.resolve(args._preset, C.load_toml(args._config) if args._config else None,
                        C.flag_values(args))
        if not cfg.snapshot:
            p.error("--snapshot is required")
        store = Store(args._store) if args._store else Store()
        snap = snapshots.load(cfg.snapshot, store)
        result = train(cfg, snap)
        if not args._no_eval:
            # The last stage of the command: evaluation scores what was just trained.
            from evaluation.evaluate import evaluate_run
            evaluate_run(store, snap, result, cfg, data=result.pop("_data"))
    except (ValueError, snapshots.SnapshotError, ChecksumError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ninterrupted: finished stages are kept; rerun the same command to resume",
              file=sys.stderr)
        return 130
    return 0


def train(cfg: C.RunConfig, snap, log=print) -> dict:
    """Train (or reuse) every stage for every class; write and return the run manifest."""
    from training.language.minilm import SentenceVectors
    store = snap.store
    classes = cfg.classes or tuple(sorted(snap.manifest["counts"]["objects_by_class"]))
    unknown = set(classes) - set(snap.manifest["counts"]["objects_by_class"])
    if unknown:
        raise ValueError(f"snapshot {snap.version} has no class {sorted(unknown)}; it has "
                         f"{sorted(snap.manifest['counts']['objects_by_class'])}")
    run_id = run_id_for(cfg, snap)
    started = datetime.now(timezone.utc)
    t0 = time.perf_counter()
    stages = StageStore(store.root / "models" / snap.version, log)
    vectors = SentenceVectors(store.root / "cache" / "sentence-vectors")
    manifest = {"run_id": run_id, "snapshot": snap.version,
                "snapshot_identity": snapshot_identity(snap.manifest),
                "code_version": source_digest("training"), "config": C.to_dict(cfg),
                "started": started.isoformat(timespec="seconds"), "classes": {}}
    data_by_class = {}
    for cls in classes:
        t = time.perf_counter()
        data = load_class(snap, cls)
        log(f"[{cls}] {len(data.object_ids)} objects, {len(data.depth)} views, "
            f"{len(data.sentences)} sentences loaded in {time.perf_counter() - t:.1f}s")
        if len(data.objects_in("train")) < 2 or len(data.objects_in("test")) == 0:
            raise ValueError(f"{cls}: need train and test objects, got "
                             f"{len(data.objects_in('train'))} train / "
                             f"{len(data.objects_in('test'))} test")
        done = train_class(cfg, snap, data, stages, vectors)
        manifest["classes"][cls] = {n: {"fingerprint": s.fingerprint,
                                        "path": str(Path(s.path).resolve()),
                                        "reused": s.reused, "seconds": round(s.seconds, 2),
                                        "info": s.info} for n, s in done.items()}
        data_by_class[cls] = data
    manifest["train_wall_seconds"] = round(time.perf_counter() - t0, 1)
    trained = sum(not s["reused"] for c in manifest["classes"].values() for s in c.values())
    total = sum(len(c) for c in manifest["classes"].values())
    log(f"run {run_id}: {total - trained} of {total} stages reused, {trained} trained "
        f"({manifest['train_wall_seconds']}s)" + ("; nothing to train" if trained == 0 else ""))
    path = store.root / "models" / snap.version / "runs" / f"{run_id}.json"
    atomic_write_bytes(path, json.dumps(stored_form(manifest, store), indent=2,
                                        default=str).encode())
    manifest["_data"] = data_by_class
    return manifest


if __name__ == "__main__":
    sys.exit(main())
