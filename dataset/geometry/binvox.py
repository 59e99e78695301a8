"""Reader for binvox files and ShapeNet's own voxelizations in the canonical frame.

ShapeNet ships ``model_normalized.solid.binvox`` (128^3), an independent
reference for our voxelizer. Its cube starts at the model's bounding-box
minimum while ours is centred, so the two lattices are offset by a fraction of
a voxel (on the fixture 0.27 of a 64^3 voxel in two axes). Two ways to compare:

* ``binvox_in_frame``: the reference pooled to 64^3 and turned into the
  canonical axes, together with its lattice, so ``voxelize(..., lower, size)``
  can fill exactly the same cells: no resampling, a measure of the voxelizer;
* ``binvox_to_canonical``: the reference resampled onto our centred grid, the
  grid the store holds. Resampling thin parts by a sub-voxel offset costs more
  than the voxelizer's own error: our voxelizer run on both lattices and
  compared this way agrees with itself only to IoU 0.84 on the fixture.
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


def _axis_map(transform: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Affine part (3x3) and offset of source → normalized canonical, checked axis-aligned."""
    affine = transform[:3, :3] @ SOURCE_ROTATIONS[source]
    nz = np.abs(affine) > 1e-12 * np.abs(affine).max()
    if not (nz.sum(axis=0) == 1).all() or not (nz.sum(axis=1) == 1).all():
        raise ValueError("only axis-aligned (signed permutation) alignments are supported")
    return affine, transform[:3, 3]


def binvox_in_frame(
    bv: Binvox, transform: np.ndarray, source: str = "shapenet", pool: int = 2
) -> tuple[np.ndarray, np.ndarray, float]:
    """The grid max-pooled ``pool``x``pool``x``pool`` and in canonical axis order, with its lattice.

    Returns ``(grid, lower, size)``: ``grid[i, j, k]`` is canonical x, y, z and
    covers ``lower + [i, i+1] * size / R``, in the normalized canonical
    coordinates that ``transform`` (from ``normalize``) produces. Pass ``lower``
    and ``size`` to ``voxelize`` to fill the same cells.
    """
    dims = np.array(bv.dims)
    if (dims % pool).any() or len(set(bv.dims)) != 1:
        raise ValueError(f"binvox dims {bv.dims} are not a cube divisible by pool={pool}")
    affine, offset = _axis_map(transform, source)
    n = int(dims[0]) // pool
    grid = bv.grid.reshape(n, pool, n, pool, n, pool).any(axis=(1, 3, 5))
    src = [int(np.flatnonzero(np.abs(affine[a]) > 1e-12 * np.abs(affine).max())[0]) for a in range(3)]
    grid = grid.transpose(src)
    corners = np.stack([affine @ bv.translate + offset, affine @ (bv.translate + bv.scale) + offset])
    for a in range(3):
        if affine[a, src[a]] < 0:
            grid = np.flip(grid, axis=a)
    sizes = np.abs(affine[np.arange(3), src]) * bv.scale
    if not np.allclose(sizes, sizes[0], rtol=1e-9):
        raise ValueError(f"non-uniform scale {sizes}: not a cube in the canonical frame")
    return np.ascontiguousarray(grid), corners.min(axis=0), float(sizes[0])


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
    (128^3 → 64^3 "any sub-voxel"), as binvox_in_frame pools, and reduces to
    plain 2x2x2 max-pooling when the grids line up.
    """
    affine, offset = _axis_map(transform, source)
    nz = np.abs(affine) > 1e-12 * np.abs(affine).max()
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
