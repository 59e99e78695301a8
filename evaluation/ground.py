"""The query API a robot calls: a phrase and a few depth images -> which object is meant.

    g = Grounder.load(store, "latest", "couch")
    result = g.rank("the couch with no arms", [depth_a, depth_b, depth_c])
    result.best, result.scores, result.attributes, result.question

Each depth image goes through exactly what training used: the object is segmented (the given
mask, or every pixel with depth), cropped to a square around it, resampled to HBEONet's input
and normalised (``training.object.preprocess``); HBEONet gives its BEO coefficients, the
grounding model embeds them and the phrase, and cosine similarity ranks the images.

Images are z-depth in *scene units* (the unit-cube units of the training renders). Files from a
sensor are converted by ``load_depth``: 16-bit PNG in millimetres (as a Kinect writes them) or
``.npy`` in metres, scaled by the object's size so that its longest side is 1, as in training.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from dataset.core.errors import GroundingError

from evaluation.retrieval import best_question, question_wording

KINECT_FX_640 = 525.0  # Kinect v1 focal length in pixels at 640 px width


class QueryError(GroundingError, ValueError):
    """A query the grounder cannot answer: a bad image, mask, class or run."""


@dataclass
class RankResult:
    scores: np.ndarray                    # cosine similarity per image
    best: int                             # index of the best image
    attributes: list[dict[str, float]]    # P(attribute = last label) per image
    text_attributes: dict[str, float]     # the same, predicted from the phrase
    question: str | None = None           # asked when the top two are within the margin
    order: list[int] = field(default_factory=list)


class Grounder:
    """One class of one trained run, loaded once, answering many queries."""

    def __init__(self, class_name: str, hbeonet, model, attributes, schema_attributes,
                 margin: float = 0.05, mirror: bool = False):
        self.class_name = class_name
        self.hbeonet = hbeonet
        self.model = model
        self.attributes = list(attributes)
        self.schema_attributes = schema_attributes
        self.margin = margin
        self.mirror = mirror   # average HBEONet over each image and its mirror image (+mirror)

    @classmethod
    def load(cls, store, run: str = "latest", class_name: str = "couch",
             variant: str | None = None, mirror: bool = False) -> "Grounder":
        """The partial-view grounding model of ``run`` (``latest``, or an id or prefix) for a
        class; ``variant`` (e.g. 'wordmean:cosine') defaults to the run's first, the paper's;
        ``mirror`` averages HBEONet over each image and its mirror image, as the evaluation's
        ``+mirror`` rows do (for left-right symmetric objects)."""
        from dataset.core.schema import get_class
        from training import artifacts
        try:
            get_class(class_name)
            manifest = artifacts.run_manifest(store, run)
            net = artifacts.load_hbeonet(store, class_name, manifest["run_id"])
            model = artifacts.load_grounding(store, class_name, manifest["run_id"], "partial",
                                             variant, cache=False)
        except (KeyError, FileNotFoundError) as exc:
            raise QueryError(str(exc).strip("'\"")) from None
        schema = get_class(class_name)
        return cls(class_name, net, model, schema.attribute_names, schema.attributes,
                   manifest["config"]["eval"]["question_margin"], mirror)

    def rank(self, text: str, depth_images: list[np.ndarray],
             masks: list[np.ndarray | None] | None = None) -> RankResult:
        """Score each depth image (scene units, background <= 0) against the phrase."""
        import torch

        from training.object.preprocess import preprocess_depth
        if not isinstance(text, str) or not text.strip():
            raise QueryError("the phrase is empty")
        if len(depth_images) == 0:
            raise QueryError("no depth images to rank")
        masks = masks if masks is not None else [None] * len(depth_images)
        if len(masks) != len(depth_images):
            raise QueryError(f"{len(masks)} masks for {len(depth_images)} images")
        images = [segment(np.asarray(d, dtype=np.float32), m, i)
                  for i, (d, m) in enumerate(zip(depth_images, masks))]
        c = self.hbeonet.config
        mirrored = [np.ascontiguousarray(d[:, ::-1]) for d in images] if self.mirror else []
        x = np.concatenate([preprocess_depth(d, c.image_size, c.margin, c.depth_scale)
                            for d in images + mirrored])
        with torch.inference_mode():
            coeffs = self.hbeonet(torch.from_numpy(x)).numpy()
        if mirrored:
            coeffs = (coeffs[:len(images)] + coeffs[len(images):]) / 2
        obj_emb, obj_attr = self.model.embed_objects(coeffs)
        text_emb, text_attr = self.model.embed_texts([text])
        scores = obj_emb @ text_emb[0]
        order = [int(i) for i in np.argsort(-scores, kind="stable")]
        question = None
        if len(order) > 1 and scores[order[0]] - scores[order[1]] <= self.margin:
            pair = obj_attr[[order[0], order[1]]]
            a = best_question(pair)
            spec = self.schema_attributes[a]
            question = question_wording(spec.question, spec.labels, pair[0, a], pair[1, a])
        return RankResult(scores=scores, best=order[0],
                          attributes=[dict(zip(self.attributes, map(float, p))) for p in obj_attr],
                          text_attributes=dict(zip(self.attributes, map(float, text_attr[0]))),
                          question=question, order=order)


def segment(depth: np.ndarray, mask: np.ndarray | None, index: int = 0) -> np.ndarray:
    """The object's pixels (the mask's, or every finite depth > 0), background 0."""
    if depth.ndim != 2:
        raise QueryError(f"image {index}: depth must be a 2-D array, got shape {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != depth.shape:
            raise QueryError(f"image {index}: mask shape {mask.shape} differs from the depth "
                             f"image's {depth.shape}")
        valid &= mask > 0
        if not valid.any():
            raise QueryError(f"image {index}: the mask selects no pixel with depth (empty mask, "
                             f"or it misses the object)")
    elif not valid.any():
        raise QueryError(f"image {index}: no pixel has a depth > 0")
    return np.where(valid, depth, 0.0).astype(np.float32)


def load_depth(path: str | Path, mask_path: str | Path | None = None, fx: float | None = None,
               size: float | None = None, units: str | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """A depth file in scene units, and its mask.

    ``.png``: 16-bit, millimetres (0 = no reading); ``.npy``: metres, or scene units with
    ``units="scene"``. Metric depth is divided by the object's longest side ``size`` in metres;
    without it the size is estimated from the object's back-projected pixels (focal length
    ``fx`` in pixels, default a Kinect's scaled to the image width) — a lower bound, since only
    the visible side is measured.
    """
    path = Path(path)
    if not path.exists():
        raise QueryError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".png":
        from PIL import Image, UnidentifiedImageError
        try:
            with Image.open(path) as im:
                if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
                    raise QueryError(f"{path}: a depth PNG must be 16-bit greyscale in millimetres "
                                     f"(mode I;16), got mode {im.mode}")
                depth = np.asarray(im, dtype=np.float32) / 1000.0
        except (UnidentifiedImageError, OSError) as exc:
            raise QueryError(f"{path}: not a readable PNG ({exc})") from None
        units = units or "metres"
    elif suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False).astype(np.float32)
        except (ValueError, OSError) as exc:
            raise QueryError(f"{path}: not a readable .npy array ({exc})") from None
        units = units or "metres"
    else:
        raise QueryError(f"{path}: unsupported depth format {suffix!r}; use a 16-bit .png "
                         f"(millimetres) or a .npy (metres)")
    if depth.ndim != 2:
        raise QueryError(f"{path}: depth must be one 2-D image, got shape {depth.shape}")
    mask = None
    if mask_path is not None:
        mask = _read_mask(Path(mask_path), depth.shape)
    if units == "scene":
        return depth, mask
    obj = segment(depth, mask)
    scale = size or estimate_size(obj, fx)
    return obj / scale, mask


def _read_mask(path: Path, shape) -> np.ndarray:
    if not path.exists():
        raise QueryError(f"{path}: no such mask file")
    try:
        if path.suffix.lower() == ".npy":
            m = np.load(path, allow_pickle=False)
        else:
            from PIL import Image
            with Image.open(path) as im:
                m = np.asarray(im.convert("L"))
    except Exception as exc:  # PIL raises many kinds
        raise QueryError(f"{path}: not a readable mask ({exc})") from None
    if m.shape != tuple(shape):
        raise QueryError(f"{path}: mask shape {m.shape} differs from the depth image's {shape}")
    if not (m > 0).any():
        raise QueryError(f"{path}: the mask is empty")
    return m > 0


def estimate_size(depth_m: np.ndarray, fx: float | None = None) -> float:
    """Longest side (metres) of the box around the object's back-projected pixels."""
    h, w = depth_m.shape
    fx = fx or KINECT_FX_640 * w / 640.0
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u]
    x, y = (u + 0.5 - w / 2) * z / fx, (v + 0.5 - h / 2) * z / fx
    pts = np.stack([x, y, z], axis=1)
    lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    size = float((hi - lo).max())
    if not size > 0:
        raise QueryError("cannot estimate the object's size from a single pixel; pass --size")
    return size
