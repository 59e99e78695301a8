"""The language side's stages of a run: the grounding models and the monolithic baseline.

Each ``fit_*`` function builds one stage into the folder it is given (``training.stages``) and
writes only through the run API (``training.runs``). The models take their configuration as
the dataclass it is (``training.config.GroundingConfig``), nothing forwarded field by field.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from training import config as C
from training import runs
from training.data import ClassData
from training.distributed import is_writer
from training.stages import Stage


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
    return runs.read_predictions(net.path)[views], data.view_object[views]


def grounding_data(data: ClassData, split: str, inputs: np.ndarray, rows: np.ndarray,
                   soft: bool = False):
    """Sentences of a split paired with object inputs; attribute targets are the binarized
    labels, or (``soft``) the mean ratings rescaled to [0, 1] (``ClassData.soft_labels``)."""
    from training.language.joint import GroundingData
    s = data.sentences_in(split)
    return GroundingData(list(s["text"]), s["object"].to_numpy(), inputs, rows,
                         data.soft_labels() if soft else data.labels)


def fit_joint_stage(cfg: C.RunConfig, data: ClassData, condition: str, variant: str,
                    coeffs: np.ndarray, net: Stage | None, sentence_vectors, out: Path) -> dict:
    from training.language.joint import GroundingModel
    v = C.parse_variant(variant)
    per = cfg.joint.views_per_object
    train = grounding_data(data, "train", *object_inputs(condition, data, "train", coeffs, net,
                                                          per, cfg.seed), soft=v.soft)
    dev = grounding_data(data, "dev", *object_inputs(condition, data, "dev", coeffs, net, per,
                                                      cfg.seed + 1), soft=v.soft)
    noise = calibrated_noise(train, dev, coeffs) if v.noise and condition != "full" else None
    model = GroundingModel(cfg.joint.model(), encoder=v.encoder, loss=v.loss,
                           random_state=cfg.seed,
                           desc=f"[{data.class_name}] joint {condition} {variant}")
    model.fit(train, dev, vocabulary_texts=list(data.sentences["text"]),
              sentence_vectors=sentence_vectors, input_noise=noise)
    runs.save_grounding(out, model, {"class": data.class_name, "condition": condition,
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


def monolithic_model_config(cfg: C.RunConfig) -> C.GroundingConfig:
    """The monolithic baseline's grounding settings: the ``[joint]`` section's size, dropout and
    attribute weight, with its own optimisation (``[monolithic]``)."""
    m = cfg.monolithic
    return cfg.joint.model(lr=m.lr, batch_size=m.batch_size, max_epochs=m.max_epochs,
                           patience=m.patience)


def fit_monolithic_stage(cfg: C.RunConfig, data: ClassData, labels: tuple[str, ...] | None,
                         sentence_vectors, out: Path) -> dict:
    import shutil

    from training.language.joint import GroundingModel
    from training.loader import CachedInputs, Preprocessing, ViewCache
    m, hb = cfg.monolithic, cfg.hbeonet.hbeonet(cfg.seed)
    views, scratch, caches = data.views(), out / ".views", []
    prep = Preprocessing(hb.image_size, hb.margin, hb.depth_scale)

    def split_data(split):   # the split's views, cropped once, normalised per batch
        rows = data.views_of(split, labels, m.max_views, cfg.seed)
        caches.append(ViewCache(views, rows, prep, scratch))
        return grounding_data(data, split, CachedInputs(caches[-1]), data.view_object[rows])

    try:
        train, dev = split_data("train"), split_data("dev")
        model = GroundingModel(monolithic_model_config(cfg), encoder=m.encoder, loss="cosine",
                               object_input="image", cnn=hb, random_state=cfg.seed,
                               desc=f"[{data.class_name}] monolithic "
                                    f"{'frontal' if labels else 'all'}")
        model.fit(train, dev, vocabulary_texts=list(data.sentences["text"]),
                  sentence_vectors=sentence_vectors)
    finally:
        for cache in caches:
            cache.close()
        shutil.rmtree(scratch, ignore_errors=True)
    if is_writer():   # under torchrun every rank trains it (data-parallel); rank 0 stores it
        runs.save_grounding(out, model, {"class": data.class_name, "views": list(labels or [])})
    h = model.history_
    return {"train_images": int(len(train.inputs)), "epochs": len(h["train_loss"]),
            "best_epoch": int(h["best_epoch"]), "best_dev_loss": float(h["best_dev_loss"])}
