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

Every input is bounded before its pixels are read: at most ``MAX_SIDE`` pixels a side and
``MAX_FILE_BYTES`` a file (from the .npy header / PNG header and the file's size), real numbers
only (no complex, object or structured arrays), and numeric options finite and in range, each
refused with the option's name. Sparse depth (a LiDAR scan projected into a camera, whose rows
lie several pixels apart) is filled inside the object before HBEONet sees it (``fill_sparse``),
since HBEONet was trained on dense renders; depth too sparse to fill is refused, with why.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from dataset.core.errors import GroundingError

from evaluation.retrieval import best_question, question_wording

KINECT_FX_640 = 525.0  # Kinect v1 focal length in pixels at 640 px width
#: Plausible ranges of the query's numeric options: an object's longest side in metres (a toy
#: to a building), a camera's focal length in pixels (a fisheye to a telephoto).
SIZE_RANGE = (0.01, 1000.0)
FOCAL_RANGE = (1.0, 1e6)
#: The principal point, in pixels: anywhere a crop of a frame of up to a million pixels a side
#: may put it.
CENTRE_RANGE = (-1e6, 1e6)
#: The largest metric depth of an object in a .npy, in metres (a LiDAR reaches ~120 m): more
#: is a file in other units (millimetres), not metres.
MAX_DEPTH_M = 1000.0
MAX_SIDE = 4096        # pixels a side of a depth image or mask (a 4096 x 4096 float64 is 128 MiB)
MAX_IMAGES = 16        # images one query ranks
MAX_FILE_BYTES = 8 * MAX_SIDE * MAX_SIDE + 65536   # that image as .npy, with room for its header
DEPTH_KINDS, MASK_KINDS = "uif", "buif"   # numpy dtype kinds: real numbers (masks: also bool)
FILL_MODES = ("auto", "none")
MIN_POINTS = 64        # fewer measured object pixels than this: too little to fill or to rank
MAX_GAP = 48           # px between measured rows or columns beyond which filling would invent shape
MIN_DENSITY = 0.02     # measured share of the filled object below which it is mostly invented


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
    # familiarity per image (``evaluation.familiarity``; higher = less like the training
    # objects), and whether it is above the run's dev threshold; None when the run has no
    # reference (``Grounder.familiarity_note`` says why)
    familiarity: list[float] | None = None
    unfamiliar: list[bool] | None = None
    familiarity_threshold: float | None = None
    warning: str | None = None            # "this does not look like a couch I know" (image i: ...)
    # what the flags were measured against (``evaluation.reference_set``), for the warning
    familiarity_reference: object | None = None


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
        self.familiarity = None        # evaluation.familiarity.Reference, set by load
        self.familiarity_note = "no familiarity reference"
        self.reference_set = None      # evaluation.reference_set.ReferenceSet, set by load

    @classmethod
    def load(cls, store, run: str = "latest", class_name: str = "couch",
             variant: str | None = None, mirror: bool = False) -> "Grounder":
        """The partial-view grounding model of ``run`` (``latest``, or an id or prefix) for a
        class; ``variant`` (e.g. 'wordmean:cosine') defaults to the run's first, the paper's;
        ``mirror`` averages HBEONet over each image and its mirror image, as the evaluation's
        ``+mirror`` rows do (for left-right symmetric objects)."""
        from dataset.core.schema import get_class
        from training.runs import HBEONET, open_run
        try:
            get_class(class_name)
            r = open_run(store, run)
            # A full-view-only run has no HBEONet: it loads, and says so when asked to rank.
            net = r.hbeonet(class_name) if r.has(class_name, HBEONET) else None
            model = r.grounding(class_name, "partial" if net else "full", variant,
                                vectors=r.sentence_vectors(cache=False, progress=False))
        except (KeyError, FileNotFoundError) as exc:
            raise QueryError(str(exc).strip("'\"")) from None
        schema = get_class(class_name)
        grounder = cls(class_name, net, model, schema.attribute_names, schema.attributes,
                       r.config.eval.question_margin, mirror)
        grounder.run_id = r.run_id
        if net is not None:
            grounder.familiarity, grounder.familiarity_note = _familiarity_reference(r, class_name, net)
            from evaluation.reference_set import of_run_or_none
            grounder.reference_set = of_run_or_none(r, class_name)
        return grounder

    def rank(self, text: str, depth_images: list[np.ndarray],
             masks: list[np.ndarray | None] | None = None, fill: str = "auto") -> RankResult:
        """Score each depth image (scene units, background <= 0) against the phrase; at most
        ``MAX_IMAGES`` images of at most ``MAX_SIDE`` pixels a side, real numbers (QueryError
        otherwise); unmeasured pixels inside each object are filled (``fill``, ``fill_sparse``)."""
        import torch

        from training.object.hbeonet import mirror_averaged
        from training.object.preprocess import preprocess_many
        if not isinstance(text, str) or not text.strip():
            raise QueryError("the phrase is empty")
        if len(depth_images) == 0:
            raise QueryError("no depth images to rank")
        refusal = too_many_images(len(depth_images))
        if refusal:
            raise QueryError(refusal)
        masks = masks if masks is not None else [None] * len(depth_images)
        if len(masks) != len(depth_images):
            raise QueryError(f"{len(masks)} masks for {len(depth_images)} images")
        images = [segment(d, m, i, fill) for i, (d, m) in enumerate(zip(depth_images, masks))]
        if self.hbeonet is None:
            raise QueryError(f"run {getattr(self, 'run_id', '')} was trained full-view only: it "
                             f"has no HBEONet to read depth images (train it with "
                             f"--conditions full,partial)")
        c = self.hbeonet.config
        x = preprocess_many(images, c.image_size, c.margin, c.depth_scale)
        from evaluation.familiarity import LAYER
        with torch.inference_mode():   # one pass: the coefficients and familiarity's features
            coeffs, (features,) = self.hbeonet.forward_features(torch.from_numpy(x), [LAYER])
        coeffs = coeffs.numpy()
        if self.mirror:
            coeffs = mirror_averaged(self.hbeonet, images, coeffs)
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
                          question=question, order=order, **self._familiarity(features))

    def rank_scene(self, text, depth_m: np.ndarray, intrinsics=None, **options):
        """The candidates of one metric depth frame (several objects) ranked against a phrase,
        or a list of phrases (one segmentation): ``evaluation.scenes.query.rank_scene``, whose
        SceneResult holds the candidates, their masks, scores, attribute probabilities,
        familiarity and the best one; ``intrinsics`` an ``evaluation.scenes.segment.Intrinsics``
        (None: a Kinect's field of view, with a warning)."""
        from evaluation.scenes.query import rank_scene
        return rank_scene(self, text, depth_m, intrinsics, **options)

    def _familiarity(self, features) -> dict:
        """RankResult's familiarity fields for the segmented images, from the ``LAYER``
        features of the ranking's own HBEONet pass (``HBEONet.forward_features``): each image
        scored against the run's reference and its dev threshold (``evaluation.familiarity``)."""
        from evaluation import familiarity
        ref = self.familiarity
        if ref is None:
            return {}
        s = familiarity.score(ref, features.numpy())
        flags = [bool(f) for f in familiarity.unfamiliar(s, ref.threshold)]
        which = [i for i, f in enumerate(flags) if f]
        warn = None
        if which:
            warn = (f"{familiarity.warning(self.class_name, reference=self.reference_set)} "
                    f"(image{'s' if len(which) > 1 else ''} "
                    f"{', '.join(map(str, which))}: familiarity {', '.join(f'{s[i]:.2f}' for i in which)}"
                    f" > threshold {ref.threshold:.2f})")
        return {"familiarity": [float(v) for v in s], "unfamiliar": flags,
                "familiarity_threshold": float(ref.threshold), "warning": warn,
                "familiarity_reference": self.reference_set}


def _familiarity_reference(run, class_name: str, net):
    """(reference, note): the run's familiarity reference for the class, or None and why not
    (a run without a BEO stage or a snapshot with dev renders still answers, without the
    check, and says so)."""
    from evaluation import familiarity
    try:
        return familiarity.reference(run, class_name, net), "dev-calibrated"
    except (GroundingError, KeyError, FileNotFoundError, ValueError) as exc:  # FamiliarityError too
        return None, "familiarity not available: " + str(exc).strip("'\"")


def too_many_images(n: int, what: str = "depth images") -> str | None:
    """The refusal of a query of more than ``MAX_IMAGES`` candidates (``what`` counts them), or
    None: the one rule the query API, the CLI and the Ground page give before reading any."""
    if n <= MAX_IMAGES:
        return None
    return f"{n} {what}; a query ranks at most {MAX_IMAGES}: remove {n - MAX_IMAGES}"


def check_options(size: float | None = None, fx: float | None = None, fy: float | None = None,
                  cx: float | None = None, cy: float | None = None) -> None:
    """Refuse a numeric option that is not a finite number in range, naming the option.

    ``size`` (metres) is within ``SIZE_RANGE``, the focal lengths ``fx``/``fy`` (pixels)
    within ``FOCAL_RANGE`` and the principal point ``cx``/``cy`` (pixels) within
    ``CENTRE_RANGE``: outside them the scaled depth or the back-projected points overflow or
    vanish. The principal point may lie far outside the image (a crop of a larger frame).
    Pixels further from square than 1:2 are refused: resampling them to square (see
    ``square_pixels``) would discard more than half of a side."""
    for name, value, bounds, unit in (("size", size, SIZE_RANGE, "metres"),
                                      ("fx", fx, FOCAL_RANGE, "pixels"),
                                      ("fy", fy, FOCAL_RANGE, "pixels"),
                                      ("cx", cx, CENTRE_RANGE, "pixels"),
                                      ("cy", cy, CENTRE_RANGE, "pixels")):
        if value is None:
            continue
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise QueryError(f"--{name}: expected a number ({unit}), got {value!r}") from None
        positive = bounds[0] > 0
        if not np.isfinite(v) or (positive and v <= 0):
            need = "a finite number > 0" if positive else "a finite number"
            raise QueryError(f"--{name}: must be {need} ({unit}), got {value!r}")
        if not bounds[0] <= v <= bounds[1]:
            raise QueryError(f"--{name}: {value!r} {unit} is out of range; expected "
                             f"{bounds[0]:g} to {bounds[1]:g}")
    if fy is not None and fx is None:
        raise QueryError("--fy: give --fx as well (the focal length across)")
    if fx is not None and fy is not None and not 0.5 <= fy / fx <= 2.0:
        raise QueryError(f"--fy / --fx = {fy / fx:.3g}: pixels further from square than 1:2 are not "
                         f"supported")


def check_image(array, what: str, kinds: str = DEPTH_KINDS) -> np.ndarray:
    """``array`` as a 2-D numpy array of real numbers at most ``MAX_SIDE`` a side, or QueryError.

    Checked before any conversion: a complex array would lose its imaginary part silently, an
    object array could hold anything, and an unbounded image costs unbounded memory."""
    arr = array if isinstance(array, np.ndarray) else np.asarray(array)
    if arr.dtype.kind not in kinds or arr.dtype.fields is not None:
        raise QueryError(f"{what}: expected real numbers, got dtype {arr.dtype}")
    check_shape(arr.shape, what)
    return arr


def check_shape(shape: tuple, what: str) -> None:
    """A 2-D shape of at most ``MAX_SIDE`` pixels a side (and no empty side), or QueryError."""
    if len(shape) != 2:
        raise QueryError(f"{what}: depth must be a 2-D array (H, W), got shape {tuple(shape)}")
    if min(shape) < 1 or max(shape) > MAX_SIDE:
        raise QueryError(f"{what}: image of {shape[1]} x {shape[0]} pixels; the query takes 1 to "
                         f"{MAX_SIDE} pixels a side")


def _checked_file(path: Path, what: str) -> None:
    """A regular file of at most ``MAX_FILE_BYTES``, checked before it is opened (a FIFO or
    /dev/zero behind the name would block or never end)."""
    import stat
    try:
        st = path.stat()
    except FileNotFoundError:
        raise QueryError(f"{path}: no such {what}") from None
    except OSError as exc:
        raise QueryError(f"{path}: cannot read ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise QueryError(f"{path}: not a regular file")
    if st.st_size > MAX_FILE_BYTES:
        raise QueryError(f"{path}: {st.st_size / 2**20:.0f} MiB; the query reads files of at most "
                         f"{MAX_FILE_BYTES / 2**20:.0f} MiB ({MAX_SIDE} x {MAX_SIDE} pixels)")


def read_npy(source, what: str, kinds: str = DEPTH_KINDS) -> np.ndarray:
    """One 2-D real array from a .npy file object (the app's uploads too), its header checked
    (shape, dtype, size) before its data is read; never unpickles."""
    from numpy.lib import format as npf
    try:
        version = npf.read_magic(source)
        if version == (1, 0):
            shape, fortran, dtype = npf.read_array_header_1_0(source)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = npf.read_array_header_2_0(source)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except (ValueError, OSError, SyntaxError) as exc:
        raise QueryError(f"{what}: not a .npy array ({exc})") from None
    if dtype.hasobject or dtype.kind not in kinds or dtype.fields is not None:
        raise QueryError(f"{what}: expected real numbers, got dtype {dtype}")
    if len(shape) == 3 and 1 in (shape[0], shape[-1]):
        shape = tuple(n for i, n in enumerate(shape) if n != 1 or i == 1)  # (1, H, W) / (H, W, 1)
    check_shape(shape, what)
    n = int(np.prod(shape))
    data = source.read(n * dtype.itemsize + 1)
    if len(data) != n * dtype.itemsize:
        raise QueryError(f"{what}: the .npy header declares {shape} {dtype} ({n * dtype.itemsize} "
                         f"bytes of data), the file holds {len(data)}")
    arr = np.frombuffer(data, dtype=dtype)
    return arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size_checked(path: Path) -> None:
    """Refuse a PNG by the size its IHDR declares, from its first 24 bytes, before PIL opens it:
    a 100000 x 100000 header over one tiny IDAT (a decompression bomb) gets the query's own
    bound and message, not PIL's bomb check (which starts at 179 million pixels)."""
    with open(path, "rb") as f:
        head = f.read(24)
    if not head.startswith(_PNG_SIGNATURE):
        return      # not PNG bytes: PIL says what it is, or that it cannot identify it
    if len(head) < 24 or head[8:16] != b"\0\0\0\x0dIHDR":
        raise QueryError(f"{path}: not a readable PNG (no 13-byte IHDR chunk after the "
                         f"signature: truncated or corrupt)")
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    check_shape((height, width), f"{path}")


def _png_problem(exc: Exception) -> str:
    """What a PIL error while opening or decoding a PNG means, in the user's terms."""
    import struct
    import zlib
    text = str(exc)
    if "MAX_TEXT_CHUNK" in text:   # zTXt, iTXt or iCCP expanding past ImageFile.SAFEBLOCK
        return ("a compressed text or colour-profile chunk (zTXt, iTXt or iCCP) expands past "
                "PIL's 1 MiB limit: a decompression bomb, or metadata no depth image needs; "
                "save the image again without metadata")
    if "MAX_TEXT_MEMORY" in text:
        return ("its text chunks hold more than PIL's 64 MiB limit; save the image again "
                "without metadata")
    return f"{type(exc).__name__}: {text}" if isinstance(exc, (struct.error, zlib.error)) else text


def _read_png(path: Path, what: str, mode: str | None = None) -> np.ndarray:
    """A PNG's pixels, its size checked from the header before they are decoded; ``mode``
    converts (masks: 'L'); without it the image must be 16-bit greyscale (millimetres).

    Every failure of PIL's while opening or decoding is refused naming the file: PIL raises
    ValueError for chunk bombs (a zTXt or iCCP chunk decompressing to 50 MB, issue 37.10), and
    struct, zlib, EOF and syntax errors for corrupt chunks."""
    import struct
    import warnings
    import zlib

    from PIL import Image, UnidentifiedImageError
    _png_size_checked(path)
    try:
        with warnings.catch_warnings():   # PIL's bomb warning: the bound below is tighter
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
        with im:
            w, h = im.size
            check_shape((h, w), f"{path}")
            if mode is not None:
                return np.asarray(im.convert(mode))
            if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise QueryError(f"{path}: a depth PNG must be 16-bit greyscale in millimetres "
                                 f"(mode I;16), got mode {im.mode}")
            return np.asarray(im, dtype=np.float32) / 1000.0
    except QueryError:
        raise
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError, SyntaxError,
            ValueError, EOFError, struct.error, zlib.error) as exc:
        raise QueryError(f"{path}: not a readable {what} ({_png_problem(exc)})") from None


def _gaps(points: np.ndarray) -> tuple[int, int]:
    """Distance (pixels) between consecutive measured pixels down each column and along each
    row, upper quartile: 1 for dense depth, the scan-line spacing for LiDAR. The quartile, not
    the median: LiDAR spacing varies along a row, and closing with the median left streaks."""
    out = []
    for axis in (0, 1):
        p = points if axis == 0 else points.T
        # Dense depth first, without listing the gaps: there are (measured pixels - columns
        # with any) gaps, all >= 1, and the upper quartile is 1 exactly when the ones (pixels
        # measured right below a measured one) reach past its interpolation point (issue 40:
        # listing them was most of a query's segmentation time).
        n = int(p.sum()) - int(p.any(axis=0).sum())
        if n <= 0 or np.count_nonzero(p[1:] & p[:-1]) >= math.ceil(0.75 * (n - 1)) + 1:
            out.append(1)
            continue
        cols, rows = np.nonzero(p.T)          # sorted by column, then row
        step = np.diff(rows)
        same = np.diff(cols) == 0
        g = step[same]
        out.append(int(np.ceil(np.percentile(g, 75))) if len(g) else 1)
    return out[0], out[1]


def fill_sparse(depth: np.ndarray, points: np.ndarray, mask: np.ndarray | None = None,
                index: int | str = 0) -> tuple[np.ndarray, np.ndarray]:
    """Fill the object's unmeasured pixels with the nearest measured depth; (depth, support).

    ``points`` are the measured object pixels. Dense depth (measured rows and columns next to
    each other) keeps its shape: the support is the given mask, so holes inside it (a Kinect's
    missing readings) are filled, and without a mask nothing changes (a render's see-through
    holes are real). Sparse depth (LiDAR rows several pixels apart) is closed with a rectangle
    as large as its median row and column spacing, and enclosed holes (car windows, which
    LiDAR passes through) are filled, within the closed mask. Refused when the object has
    fewer than ``MIN_POINTS`` measured pixels, rows more than ``MAX_GAP`` apart, or when less
    than ``MIN_DENSITY`` of the filled object was measured: the shape would be invented.
    """
    from scipy import ndimage
    n = int(points.sum())
    gv, gh = _gaps(points)
    if max(gv, gh) <= 1:
        support = points if mask is None else mask
    else:
        if n < MIN_POINTS:
            raise QueryError(f"{_label(index)}: depth too sparse to fill: {n} measured pixels on the "
                             f"object, at least {MIN_POINTS} needed (too far or too small)")
        r, c = np.nonzero(points)
        extent = min(np.ptp(r), np.ptp(c)) + 1
        if max(gv, gh) > min(MAX_GAP, extent / 4):
            raise QueryError(f"{_label(index)}: depth too sparse to fill: measured pixels "
                             f"{max(gv, gh)} px apart on an object {extent} px across (at most "
                             f"{MAX_GAP} px and a quarter of the object)")
        pad = max(gv, gh) + 1
        r0, r1 = max(r.min() - pad, 0), min(r.max() + pad + 1, points.shape[0])
        c0, c1 = max(c.min() - pad, 0), min(c.max() + pad + 1, points.shape[1])
        box = np.pad(points[r0:r1, c0:c1], pad)      # padded so the image edge does not erode
        closed = ndimage.binary_fill_holes(ndimage.binary_closing(box, np.ones((gv, gh), bool)))
        support = np.zeros_like(points)
        support[r0:r1, c0:c1] = closed[pad:-pad, pad:-pad] | points[r0:r1, c0:c1]
        if mask is not None:   # a filled mask bounds the support; a sparse one is closed alike
            mbox = np.pad(mask[r0:r1, c0:c1], pad)
            mclosed = ndimage.binary_fill_holes(ndimage.binary_closing(mbox, np.ones((gv, gh), bool)))
            support[r0:r1, c0:c1] &= mclosed[pad:-pad, pad:-pad] | mask[r0:r1, c0:c1]
    if n / support.sum() < MIN_DENSITY:
        raise QueryError(f"{_label(index)}: depth too sparse to fill: {n} measured of "
                         f"{int(support.sum())} object pixels (under {MIN_DENSITY:.0%})")
    missing = support & ~points
    out = np.where(points, depth, 0.0).astype(np.float32)
    if missing.any():
        r, c = np.nonzero(support)
        r0, r1, c0, c1 = r.min(), r.max() + 1, c.min(), c.max() + 1
        _, (ri, ci) = ndimage.distance_transform_edt(~points[r0:r1, c0:c1], return_indices=True)
        nearest = out[r0:r1, c0:c1][ri, ci]
        out[r0:r1, c0:c1] = np.where(missing[r0:r1, c0:c1], nearest, out[r0:r1, c0:c1])
    return out, support


def _label(index: int | str) -> str:
    """How a message names an image: "image 3" (its place in a query) or its file name."""
    return index if isinstance(index, str) else f"image {index}"


def segment(depth: np.ndarray, mask: np.ndarray | None, index: int | str = 0,
            fill: str = "auto") -> np.ndarray:
    """The object's pixels (the mask's, or every finite depth > 0), background 0; with
    ``fill='auto'`` unmeasured pixels inside the object are filled (``fill_sparse``).
    ``index``: the image's place in a query, or (a string) its name, as messages name it."""
    if fill not in FILL_MODES:
        raise QueryError(f"fill must be one of {FILL_MODES}, got {fill!r}")
    depth = check_image(depth, _label(index)).astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        mask = check_image(mask, f"{_label(index)}: mask", MASK_KINDS)
        if mask.shape != depth.shape:
            raise QueryError(f"{_label(index)}: mask shape {mask.shape} differs from the depth "
                             f"image's {depth.shape}")
        mask = mask > 0
        valid &= mask
        if not valid.any():
            raise QueryError(f"{_label(index)}: the mask selects no pixel with depth (empty mask, "
                             f"or it misses the object)")
    elif not valid.any():
        raise QueryError(f"{_label(index)}: no pixel has a depth > 0")
    if fill == "none":
        return np.where(valid, depth, 0.0).astype(np.float32)
    return fill_sparse(depth, valid, mask, index)[0]


def square_pixels(depth: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """The image resampled (nearest) so a pixel spans the same angle both ways, as in the
    renders: the crop to a square then keeps the object's true aspect ratio. Only the finer
    side is resampled, down (rows when fy > fx, columns when fx > fy): the image never grows,
    so it stays within ``MAX_SIDE`` and no pixel is invented."""
    if fx == fy:
        return depth
    h, w = depth.shape
    if fy > fx:
        n = max(1, int(round(h * fx / fy)))
        return np.ascontiguousarray(depth[np.minimum(((np.arange(n) + 0.5) * h / n).astype(np.intp), h - 1)])
    n = max(1, int(round(w * fy / fx)))
    return np.ascontiguousarray(depth[:, np.minimum(((np.arange(n) + 0.5) * w / n).astype(np.intp), w - 1)])


def load_depth(path: str | Path, mask_path: str | Path | None = None, fx: float | None = None,
               size: float | None = None, units: str | None = None, *, fy: float | None = None,
               cx: float | None = None, cy: float | None = None, fill: str = "auto"
               ) -> tuple[np.ndarray, np.ndarray | None]:
    """A depth file in scene units, and the object's mask.

    ``.png``: 16-bit, millimetres (0 = no reading); ``.npy``: metres, or scene units with
    ``units="scene"``. Metric depth is divided by the object's longest side ``size`` in metres;
    without it the size is estimated from the object's measured pixels back-projected with the
    intrinsics ``fx``, ``fy``, ``cx``, ``cy`` (pixels; default a Kinect's focal length scaled to
    the image width, square pixels, the image centre) — a lower bound, since only the visible
    side is measured. Unmeasured pixels inside the object are filled (``fill``, see
    ``fill_sparse``), and the returned mask is the filled object's.
    """
    check_options(size, fx, fy, cx, cy)
    if units not in (None, "metres", "scene"):
        raise QueryError(f"units must be 'metres' or 'scene', got {units!r}")
    if fill not in FILL_MODES:
        raise QueryError(f"fill must be one of {FILL_MODES}, got {fill!r}")
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".png", ".npy"):
        raise QueryError(f"{path}: unsupported depth format {suffix!r}; use a 16-bit .png "
                         f"(millimetres) or a .npy (metres)")
    _checked_file(path, "file")
    if suffix == ".png":
        depth = _read_png(path, "PNG")
    else:
        with open(path, "rb") as f:
            depth = read_npy(f, str(path)).astype(np.float32)
    units = units or "metres"
    mask = None
    if mask_path is not None:
        mask = _read_mask(Path(mask_path), depth.shape)
    if units == "scene":
        return depth, mask
    where = f"{path}" + (f" (mask {mask_path})" if mask_path is not None else "")
    measured = segment(depth, mask, where, fill="none")
    far = float(measured.max())          # the object's pixels only: a far background is fine
    if far > MAX_DEPTH_M:
        raise QueryError(f"{where}: the object's depth reaches {far:.4g}; expected metres (at "
                         f"most {MAX_DEPTH_M:g}) in a .npy, millimetres in a 16-bit .png")
    obj = measured if fill == "none" else fill_sparse(depth, measured > 0, mask, where)[0]
    scale = size if size is not None else estimate_size(measured, fx, fy, cx, cy, where)
    if fx is not None and fy is not None:
        obj = square_pixels(obj, fx, fy)
    return obj / scale, obj > 0


def _read_mask(path: Path, shape) -> np.ndarray:
    _checked_file(path, "mask file")
    if path.suffix.lower() == ".npy":
        with open(path, "rb") as f:
            m = read_npy(f, f"{path}", MASK_KINDS)
    else:
        m = _read_png(path, "mask", mode="L")
    if m.shape != tuple(shape):
        raise QueryError(f"{path}: mask shape {m.shape} differs from the depth image's {shape}")
    if not (m > 0).any():
        raise QueryError(f"{path}: the mask is empty")
    return m > 0


def estimate_size(depth_m: np.ndarray, fx: float | None = None, fy: float | None = None,
                  cx: float | None = None, cy: float | None = None,
                  where: str = "the image") -> float:
    """Longest side (metres) of the box around the object's back-projected pixels (pixel
    centres at integer coordinates, as OpenCV and KITTI count them); ``where`` names the image
    in messages."""
    check_options(fx=fx, fy=fy, cx=cx, cy=cy)
    h, w = depth_m.shape
    fx = fx or KINECT_FX_640 * w / 640.0
    fy = fy or fx
    cx = (w - 1) / 2 if cx is None else cx
    cy = (h - 1) / 2 if cy is None else cy
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u]
    x, y = (u - cx) * z / fx, (v - cy) * z / fy
    pts = np.stack([x, y, z], axis=1)
    lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    size = float((hi - lo).max())
    if not size > 0:
        raise QueryError(f"{where}: cannot estimate the object's size from a single pixel; "
                         f"pass --size")
    return size
