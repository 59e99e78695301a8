"""The scene query: one metric depth frame and a phrase -> which of its objects is meant.

    r = rank_scene(grounder, "the couch with no arms", depth_m, Intrinsics(fx, fy, cx, cy))
    r.best, r.candidates[r.best].mask, r.scores, r.attributes, r.familiarity

``segment.find_candidates`` cuts the frame into candidates; each kept candidate then becomes
exactly the image ``evaluation query FRAME --mask MASK --size S`` would make of it
(``candidate_image``: the frame in metres, the candidate's mask, filled, divided by its size S,
its longest side in its own axes as the frame's support beneath it shows it,
``segment.own_size``, pixels made square), and ``Grounder.rank`` ranks them all in one call.
So a candidate's score is the masked single-image query's. Candidates that do not look like the class (familiarity above
the run's threshold) are set aside with the familiarity warning: ``best`` is the best of the
others, or None when every candidate is unfamiliar (a robot should then pick nothing).
Several phrases share one segmentation of the frame and one set of candidate images.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from evaluation.ground import (MAX_DEPTH_M, QueryError, estimate_size, fill_sparse, segment,
                               square_pixels)
from evaluation.scenes.segment import Candidate, Intrinsics, default_intrinsics, find_candidates


@dataclass
class SceneResult:
    """One phrase's answer over one frame's candidates (indices are into ``candidates``)."""
    text: str
    candidates: list[Candidate]            # kept first, then those set aside by size
    ranked: list[int]                      # the candidates that were ranked (kept by size)
    scores: list[float | None]             # cosine per candidate; None where not ranked
    attributes: list[dict[str, float] | None]
    familiarity: list[float | None]        # None where not ranked or the run has no reference
    unfamiliar: list[bool]                 # set aside as not looking like the class
    best: int | None                       # the best familiar candidate; None if there is none
    order: list[int] = field(default_factory=list)    # ranked candidates, best score first
    text_attributes: dict[str, float] = field(default_factory=dict)
    question: str | None = None
    familiarity_threshold: float | None = None
    warning: str | None = None
    intrinsics: Intrinsics | None = None   # the ones used (the default when none were given)

    @property
    def masks(self) -> list[np.ndarray]:
        return [c.mask for c in self.candidates]


def candidate_image(depth_m: np.ndarray, mask: np.ndarray, intr: Intrinsics,
                    size: float | None = None, fill: str = "auto", where: str = "candidate"
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(depth in scene units, mask) of one candidate: what ``evaluation.ground.load_depth``
    makes of the frame with this mask and these intrinsics, step for step (the object's
    measured pixels, filled, divided by its longest side ``size`` or the estimate, resampled
    to square pixels)."""
    measured = segment(depth_m, mask, where, fill="none")
    far = float(measured.max())
    if far > MAX_DEPTH_M:
        raise QueryError(f"{where}: the object's depth reaches {far:.4g}; expected metres")
    obj = measured if fill == "none" else fill_sparse(depth_m, measured > 0, mask, where)[0]
    scale = size if size is not None else estimate_size(measured, intr.fx, intr.fy, intr.cx,
                                                        intr.cy, where)
    obj = square_pixels(obj, intr.fx, intr.fy)
    return obj / scale, obj > 0


def rank_scene(grounder, text: str | list[str], depth_m: np.ndarray,
               intrinsics: Intrinsics | None = None, *,
               size_range: tuple[float, float] | None = None, fill: str = "auto",
               seed: int = 0, method: str = "components"
               ) -> SceneResult | list[SceneResult]:
    """Rank a frame's candidates against ``text`` (a phrase, or a list: one SceneResult each,
    from one segmentation). QueryError when the frame has no candidate kept by size (the
    message lists why each was set aside) or none can be read (too sparse to fill)."""
    texts = [text] if isinstance(text, str) else list(text)
    if not texts:
        raise QueryError("no phrase to rank the scene's candidates by")
    for t in texts:
        if not isinstance(t, str) or not t.strip():
            raise QueryError("the phrase is empty")
    depth = np.asarray(depth_m)
    if intrinsics is None and getattr(depth, "ndim", 0) == 2:
        intr = default_intrinsics(depth.shape)
        warnings.warn(f"scene frame: no intrinsics given; assuming a Kinect's field of view "
                      f"(fx = fy = {intr.fx:.0f} px, principal point at the centre): sizes "
                      f"in metres scale with the true focal length", stacklevel=2)
    else:
        intr = intrinsics
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # warned once above
        cands = find_candidates(depth, intr, grounder.class_name, size_range=size_range,
                                seed=seed, method=method)
    kept = [i for i, c in enumerate(cands) if c.reason is None]
    if not kept:
        why = "; ".join(f"{c.box}: {c.reason}" for c in cands[:5])
        raise QueryError(f"scene frame: no candidate of a {grounder.class_name}'s size ({why})")
    images, masks, ranked = [], [], []
    unreadable = []
    for i in kept:
        try:
            img, m = candidate_image(depth, cands[i].mask, intr, cands[i].scale_m, fill=fill,
                                     where=f"candidate {i} {cands[i].box}")
        except QueryError as exc:      # too sparse to fill: set aside with the reason
            cands[i].reason = str(exc)
            unreadable.append(i)
            continue
        images.append(img)
        masks.append(m)
        ranked.append(i)
    if not ranked:
        raise QueryError("scene frame: no candidate could be read: "
                         + "; ".join(cands[i].reason for i in unreadable))
    if unreadable:   # keep "kept first": the unreadable ones now count as set aside
        cands[:] = [cands[i] for i in ranked] + [c for i, c in enumerate(cands)
                                                 if i not in ranked]
        ranked = list(range(len(ranked)))
    results = [_answer(grounder, t, cands, ranked, images, masks, fill, intr) for t in texts]
    return results[0] if isinstance(text, str) else results


def _answer(grounder, text: str, cands: list[Candidate], ranked: list[int], images, masks,
            fill: str, intr: Intrinsics) -> SceneResult:
    """One phrase's SceneResult from the grounder's own ranking of the candidate images."""
    r = grounder.rank(text, images, masks, fill=fill)
    n = len(cands)
    scores: list[float | None] = [None] * n
    attrs: list[dict | None] = [None] * n
    fam: list[float | None] = [None] * n
    unfamiliar = [False] * n
    for j, i in enumerate(ranked):
        scores[i] = float(r.scores[j])
        attrs[i] = r.attributes[j]
        if r.familiarity is not None:
            fam[i] = r.familiarity[j]
            unfamiliar[i] = bool(r.unfamiliar[j])
    order = [ranked[j] for j in r.order]
    familiar = [i for i in order if not unfamiliar[i]]
    warning = r.warning
    if r.warning:   # the grounder numbers images by their place in the ranking: say candidate
        from evaluation.familiarity import warning as familiarity_warning
        which = [i for i in order if unfamiliar[i]]
        warning = "; ".join(f"candidate {i} {cands[i].box}: "
                            f"{familiarity_warning(grounder.class_name, fam[i], r.familiarity_threshold)}"
                            for i in which)
    return SceneResult(text=text, candidates=cands, ranked=list(ranked), scores=scores,
                       attributes=attrs, familiarity=fam, unfamiliar=unfamiliar,
                       best=familiar[0] if familiar else None, order=order,
                       text_attributes=r.text_attributes, question=r.question,
                       familiarity_threshold=r.familiarity_threshold, warning=warning,
                       intrinsics=intr)


def draw(depth_m: np.ndarray, result: SceneResult, path) -> None:
    """A PNG of the frame's size: the depth in grey, every candidate outlined (kept: yellow,
    set aside: grey, unfamiliar: orange), the chosen one outlined in green, each numbered."""
    from PIL import Image, ImageDraw
    from scipy import ndimage
    depth = np.asarray(depth_m, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0)
    grey = np.zeros(depth.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        grey[valid] = (255 - 200 * np.clip((depth[valid] - lo) / max(hi - lo, 1e-6), 0, 1)
                       ).astype(np.uint8)
    rgb = np.stack([grey] * 3, axis=-1)
    colours = {"best": (0, 220, 0), "kept": (255, 220, 0), "aside": (150, 150, 150),
               "unfamiliar": (255, 120, 0)}
    width = max(1, min(depth.shape) // 160)
    kinds = []
    for i, c in enumerate(result.candidates):
        kind = ("best" if i == result.best else "unfamiliar" if result.unfamiliar[i]
                else "kept" if i in result.ranked else "aside")
        kinds.append(kind)
        if kind == "best":
            continue
        edge = c.mask & ~ndimage.binary_erosion(c.mask, iterations=width)
        rgb[edge] = colours[kind]
    if result.best is not None:   # drawn last, on top, thicker
        m = result.candidates[result.best].mask
        edge = m & ~ndimage.binary_erosion(m, iterations=2 * width)
        rgb[edge] = colours["best"]
    im = Image.fromarray(rgb)
    pen = ImageDraw.Draw(im)
    for i, c in enumerate(result.candidates):
        r0, c0, r1, c1 = c.box
        pen.rectangle([c0, r0, c1 - 1, r1 - 1], outline=colours[kinds[i]], width=width)
        pen.text((c0 + 2 * width, r0 + 2 * width), str(i) + (" best" if i == result.best else ""),
                 fill=colours[kinds[i]])
    im.save(path, format="PNG")
