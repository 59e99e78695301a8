"""Reader for binvox files and resampling of ShapeNet's own voxelizations.

ShapeNet ships ``model_normalized.solid.binvox`` (128^3); bringing it into the
canonical normalized frame gives an independent reference for our voxelizer.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .frames import SOURCE_ROTATIONS


@dataclass(frozen=True)
class Binvox:
    """A binvox grid, indexed [x, y, z] in the model's own (source) axes.

    Voxel i along an axis covers ``translate + [i, i + 1] * scale / dim`` in
    source coordinates (binvox's convention: translate/scale map the unit cube
    back to the model).
    """

    grid: np.ndarray
    translate: np.ndarray
    scale: float

    @property
    def dims(self) -> tuple[int, int, int]:
        return tuple(int(d) for d in self.grid.shape)


def read_binvox(path: str | Path) -> Binvox:
    """Parse a binvox file (header + run-length (value, count) byte pairs)."""
    with open(path, "rb") as fh:
        if not fh.readline().startswith(b"#binvox"):
            raise ValueError(f"{path}: not a binvox file (missing '#binvox' header)")
        dims = translate = scale = None
        while True:
            line = fh.readline()
            if not line:
                raise ValueError(f"{path}: header ended before 'data'")
            key, *vals = line.strip().split()
            if key == b"dim":
                dims = tuple(int(x) for x in vals)
            elif key == b"translate":
                translate = np.array([float(x) for x in vals])
            elif key == b"scale":
                scale = float(vals[0])
            elif key == b"data":
                break
        raw = np.frombuffer(fh.read(), dtype=np.uint8)
    if dims is None or translate is None or scale is None:
        raise ValueError(f"{path}: header lacks dim/translate/scale")
    if raw.size % 2:
        raise ValueError(f"{path}: odd number of run-length bytes")
    flat = np.repeat(raw[0::2].astype(bool), raw[1::2].astype(np.int64))
    if flat.size != int(np.prod(dims)):
        raise ValueError(f"{path}: runs cover {flat.size} voxels, header says {dims}")
    # Stored with x slowest, then z, then y fastest.
    grid = flat.reshape(dims).transpose(0, 2, 1)
    return Binvox(grid=np.ascontiguousarray(grid), translate=translate, scale=scale)


def _axis_overlap(lo: np.ndarray, hi: np.ndarray, resolution: int) -> np.ndarray:
    """(R, n) fraction of each target voxel along one axis covered by each source interval."""
    edges = -0.5 + np.arange(resolution + 1) / resolution
    left = np.maximum(edges[:-1, None], lo[None, :])
    right = np.minimum(edges[1:, None], hi[None, :])
    return np.clip(right - left, 0.0, None) * resolution


def binvox_to_canonical(
    bv: Binvox,
    transform: np.ndarray,
    source: str = "shapenet",
    resolution: int = 64,
    min_fraction: float = 0.0,
) -> np.ndarray:
    """Resample a binvox grid onto our (R, R, R) canonical normalized grid.

    ``transform`` is the 4x4 from ``normalize`` applied to the canonical-frame
    mesh. The chain source → canonical → normalized is a scaled signed axis
    permutation, so the volume of each target voxel covered by occupied binvox
    voxels factorises into one overlap matrix per axis and is computed exactly,
    with no nearest-neighbour snapping. A target voxel is occupied when that
    covered fraction exceeds ``min_fraction``; the default 0 is max-pooling
    (128^3 → 64^3 "any sub-voxel"), which matches ``voxelize``'s "cube meets the
    solid" rule, and reduces to plain 2x2x2 max-pooling when the grids line up.
    """
    affine = transform[:3, :3] @ SOURCE_ROTATIONS[source]
    offset = transform[:3, 3]
    nz = np.abs(affine) > 1e-12 * np.abs(affine).max()
    if not (nz.sum(axis=0) == 1).all() or not (nz.sum(axis=1) == 1).all():
        raise ValueError("only axis-aligned (signed permutation) alignments are supported")
    occ = bv.grid.astype(np.float64)
    weights = []
    src_axes = []
    for a in range(3):
        s = int(np.flatnonzero(nz[a])[0])
        n = bv.grid.shape[s]
        edges = bv.translate[s] + np.arange(n + 1) * bv.scale / n
        mapped = affine[a, s] * edges + offset[a]
        lo, hi = np.minimum(mapped[:-1], mapped[1:]), np.maximum(mapped[:-1], mapped[1:])
        weights.append(_axis_overlap(lo, hi, resolution))
        src_axes.append(s)
    # Put the source grid in canonical axis order, then contract axis by axis.
    occ = occ.transpose(src_axes)
    frac = np.einsum("ai,ijk->ajk", weights[0], occ, optimize=True)
    frac = np.einsum("bj,ajk->abk", weights[1], frac, optimize=True)
    frac = np.einsum("ck,abk->abc", weights[2], frac, optimize=True)
    return frac > max(min_fraction, 1e-6)
