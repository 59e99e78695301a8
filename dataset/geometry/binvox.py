"""Reader for binvox files and ShapeNet's own voxelizations in the canonical frame.

ShapeNet ships ``model_normalized.solid.binvox`` (128^3), an independent
reference for our voxelizer. Its cube starts at the model's bounding-box
minimum while ours is centred, so the two lattices are offset by a fraction of
a voxel (on the fixture 0.27 of a 64^3 voxel in two axes). Two ways to compare:

* ``binvox_in_frame``: the reference pooled to 64^3 and turned into the
  canonical axes, together with its lattice, so ``voxelize(..., lower, size)``
  can fill exactly the same cells: no resampling, a measure of the voxelizer;
* ``binvox_to_canonical``: the reference resampled onto our centred grid by exact
  overlap (any covered fraction: max-pooling). Resampling thin parts by a sub-voxel
  offset costs more than the voxelizer's own error: our voxelizer run on both
  lattices and compared this way agrees with itself only to IoU 0.84 on the fixture.

The grid the store holds for a binvox-only model is ``binvox_to_grid`` (the
voxelizer's occupancy: its 2x lattice sampled) on the placement ``binvox_bounds``
gives (the model's bounding box, as the mesh path centres on), issue 39; see
docs/guide/data.md and ``python -m evaluation study binvox-grids``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .frames import SOURCE_ROTATIONS
from .normalize import MAX_EXTENT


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


# The `method` of voxel grids resampled from a model's own binvox instead of voxelized from its
# mesh (binvox-only ShapeNet models): the voxelize job keeps them as current, and an import
# redoes a binvox whose stored grid has another method. "binvox-resampled" (before issue 39)
# max-pooled every overlapping sub-voxel (a one-voxel shell fatter) and centred the model on its
# occupied voxels; "binvox-sampled2-placed" samples the voxelizer's 2x lattice and centres on the
# model's own bounds (``binvox_to_grid``, ``binvox_bounds``; docs/guide/data.md).
BINVOX_METHOD = "binvox-sampled2-placed"
MAX_BINVOX_DIM = 1024  # a side; ShapeNet ships 128^3, ShapeNetVox32 32^3
#: The voxel budget, checked from the header before anything is allocated: 256^3 voxels, 16 MiB
#: as bools. ShapeNet's solid.binvox is 128^3 (1/8 of it) and ShapeNetVox32 32^3; 256^3 is the
#: finest grid binvox users commonly write. Reading, the surface and the resampling each hold at
#: most a few grids of this size (issue 37.6: a 1024^3 header alone asked for 6.5 GB).
MAX_BINVOX_VOXELS = 256 ** 3
#: A binvox file of that budget is at most two bytes a voxel plus its header.
MAX_HEADER_BYTES = 4096
MAX_BINVOX_BYTES = 2 * MAX_BINVOX_VOXELS + MAX_HEADER_BYTES
#: Boundary faces ``solid_surface`` makes at most: 524,288 squares (1,048,576 triangles, twice
#: the curation's `face_count_high` flag). ShapeNet's 128^3 solids have at most about 67,000
#: (the real cars and planes in ../shared), a full 256^3 cube 393,216; voxels alternating along
#: a 256^3 grid give 16.9 million (issue 37.6: 6 GB and 398 s before this bound).
MAX_SURFACE_QUADS = 1 << 19
#: The finest store grid a binvox is resampled onto (its (R, n, n) intermediate is bounded too).
MAX_RESAMPLE_RESOLUTION = 256
MIN_SCALE = 1e-6       # the smallest grid edge, in model units (MAX_EXTENT: the largest)
_RUN_CHUNK = 1 << 16   # run pairs decoded at a time: at most 16 MiB of voxels, 512 KiB of counts


def voxel_budget_text() -> str:
    """The voxel budget in words, for refusals and the guide."""
    return f"at most {MAX_BINVOX_VOXELS:,} voxels (256^3, {MAX_BINVOX_VOXELS >> 20} MiB)"


def read_binvox(path: str | Path, root: str | Path | None = None,
                max_bytes: int = 1 << 30) -> Binvox:
    """Parse a binvox file (header + run-length (value, count) byte pairs), checked before it is
    read: a regular file of at most ``max_bytes`` (and ``MAX_BINVOX_BYTES``, the most a file of
    the voxel budget can need) inside ``root`` (default: its own folder), links followed only
    within it (``dataset.core.safefile``)."""
    from dataset.core.safefile import read_checked
    p = Path(path)
    data = read_checked(p, p.parent if root is None else root, min(max_bytes, MAX_BINVOX_BYTES))
    return parse_binvox(data, path)


def parse_binvox(data: bytes, name: str | Path = "binvox", allow_empty: bool = True) -> Binvox:
    """Parse binvox bytes, refusing before allocating: the header's dims must fit the voxel
    budget (``MAX_BINVOX_VOXELS``), the runs must cover exactly the declared grid (a header can
    claim any size, and runs can expand 255-fold), and with ``allow_empty=False`` at least one
    voxel must be occupied. The runs are decoded a chunk at a time into the one grid, so the
    memory is the grid plus the file, whatever the runs."""
    if not data.startswith(b"#binvox"):
        raise ValueError(f"{name}: not a binvox file (missing '#binvox' header)")
    dims = translate = scale = None
    first = data.find(b"\n")
    if first < 0:
        raise ValueError(f"{name}: header ended before 'data' (no line after '#binvox')")
    pos = first + 1
    while True:
        end = data.find(b"\n", pos)
        if end < 0 or end - pos > 1000:
            raise ValueError(f"{name}: header ended before 'data'")
        if end >= MAX_HEADER_BYTES:
            raise ValueError(f"{name}: header longer than {MAX_HEADER_BYTES} bytes without a "
                             f"'data' line")
        key, *vals = data[pos:end].strip().split() or [b""]
        pos = end + 1
        try:
            if key == b"dim":
                dims = tuple(int(x) for x in vals)
            elif key == b"translate":
                translate = np.array([float(x) for x in vals])
            elif key == b"scale":
                scale = float(vals[0])
            elif key == b"data":
                break
        except (ValueError, IndexError):
            raise ValueError(f"{name}: malformed header line {key.decode('ascii', 'replace')!r}") \
                from None
    missing = [k for k, v in (("dim", dims), ("translate", translate), ("scale", scale)) if v is None]
    if missing:
        raise ValueError(f"{name}: header lacks {'/'.join(missing)}")
    if len(dims) != 3 or not all(1 <= d <= MAX_BINVOX_DIM for d in dims):
        raise ValueError(f"{name}: dim {dims} is not three sizes of 1-{MAX_BINVOX_DIM}")
    n_voxels = dims[0] * dims[1] * dims[2]
    if n_voxels > MAX_BINVOX_VOXELS:
        raise ValueError(f"{name}: dim {dims} declares {n_voxels:,} voxels, over the budget of "
                         f"{voxel_budget_text()}; resample it to 256^3 or coarser (ShapeNet's "
                         f"own grids are 128^3)")
    if len(translate) != 3:
        raise ValueError(f"{name}: translate has {len(translate)} numbers, expected 3")
    if not (np.isfinite(translate).all() and (np.abs(translate) <= MAX_EXTENT).all()):
        raise ValueError(f"{name}: translate {tuple(float(t) for t in translate)} out of range "
                         f"(finite, at most {MAX_EXTENT:g} in size)")
    if not (np.isfinite(scale) and MIN_SCALE <= scale <= MAX_EXTENT):
        raise ValueError(f"{name}: scale {scale:g} out of range ({MIN_SCALE:g} to {MAX_EXTENT:g})")
    raw = np.frombuffer(data, dtype=np.uint8, offset=pos)
    if raw.size % 2:
        raise ValueError(f"{name}: odd number of run-length bytes")
    values, counts = raw[0::2], raw[1::2]            # views: nothing copied yet
    if counts.size > n_voxels:
        raise ValueError(f"{name}: {counts.size:,} runs for the {n_voxels:,} voxels the header "
                         f"declares (dim {dims}); more runs than voxels")
    covered = int(counts.sum(dtype=np.int64))
    if covered != n_voxels:
        raise ValueError(f"{name}: runs cover {covered} voxels, header says {dims}")
    if not allow_empty and not (values.astype(bool) & counts.astype(bool)).any():
        raise ValueError(f"{name}: binvox grid has no occupied voxel")
    flat = np.empty(n_voxels, dtype=bool)
    at = 0
    for start in range(0, counts.size, _RUN_CHUNK):
        c = counts[start:start + _RUN_CHUNK]
        k = int(c.sum(dtype=np.int64))
        flat[at:at + k] = np.repeat(values[start:start + _RUN_CHUNK].astype(bool), c)
        at += k
    # Stored with x slowest, then z, then y fastest.
    grid = flat.reshape(dims).transpose(0, 2, 1)
    return Binvox(grid=np.ascontiguousarray(grid), translate=translate, scale=scale)


def solid_surface(bv: Binvox, max_quads: int = MAX_SURFACE_QUADS) -> tuple[np.ndarray, np.ndarray]:
    """The closed boundary of the occupied voxels as a triangle mesh in source coordinates.

    Every face between an occupied and an empty voxel becomes two triangles, wound so their
    normals point out of the solid. It is the exact surface of the grid (voxelizing it again on
    the same lattice gives the grid back), made with numpy alone, so binvox-only models
    (ShapeNet's `solid.binvox`, ShapeNetVox32) get a mesh for renders without a marching-cubes
    library. Corners are shared (welded by lattice index). The faces are counted first and more
    than ``max_quads`` refused (ValueError) before any is built: a grid of scattered voxels has
    up to six faces a voxel, and each face costs about 200 bytes on the way.
    """
    occ = np.pad(np.asarray(bv.grid, bool), 1)
    n_quads = sum(int(np.count_nonzero(_boundary(occ, a, s))) for a in range(3) for s in (1, -1))
    if n_quads > max_quads:
        raise ValueError(f"its voxels have {n_quads:,} boundary faces, over the limit of "
                         f"{max_quads:,} (scattered voxels: noise, not a solid)")
    quads = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for sign in (1, -1):
            cells = np.argwhere(_boundary(occ, a, sign))  # (n, 3) in (a, b, c) order, padded coords
            plane = cells[:, 0] + (sign > 0)
            corners = []
            for db, dc in ((0, 0), (1, 0), (1, 1), (0, 1)):  # b x c = a: +a normal when sign > 0
                p = np.empty_like(cells)
                p[:, a], p[:, b], p[:, c] = plane, cells[:, 1] + db, cells[:, 2] + dc
                corners.append(p)
            del cells
            q = np.stack(corners, axis=1)
            quads.append(q if sign > 0 else q[:, ::-1])
    quads = np.concatenate(quads) - 1  # undo the padding: lattice points 0..dim
    if len(quads) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    # Weld by one integer key per lattice point (in lexicographic order, as a row-wise unique
    # would sort them, at a fraction of its time and memory).
    side = np.asarray(bv.dims, np.int64) + 1
    corner = quads.reshape(-1, 3)
    key = (corner[:, 0] * side[1] + corner[:, 1]) * side[2] + corner[:, 2]
    del quads, corner
    ukey, index = np.unique(key, return_inverse=True)
    del key
    points = np.stack([ukey // (side[1] * side[2]), ukey // side[2] % side[1], ukey % side[2]],
                      axis=1)
    index = index.reshape(-1, 4)
    faces = np.concatenate([index[:, [0, 1, 2]], index[:, [0, 2, 3]]])
    step = bv.scale / np.asarray(bv.dims, dtype=np.float64)
    return bv.translate + points * step, faces.astype(np.int64)


def _boundary(occ: np.ndarray, a: int, sign: int) -> np.ndarray:
    """(a, b, c)-ordered mask of the padded grid's cells that are occupied with an empty
    neighbour at ``sign`` along axis a (the padding layers never are): one grid-sized array."""
    inside = occ.transpose(a, (a + 1) % 3, (a + 2) % 3)
    out = np.zeros(inside.shape, bool)
    if sign > 0:
        np.greater(inside[:-1], inside[1:], out=out[:-1])
    else:
        np.greater(inside[1:], inside[:-1], out=out[1:])
    return out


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
    if not (isinstance(resolution, (int, np.integer)) and
            1 <= resolution <= MAX_RESAMPLE_RESOLUTION):
        raise ValueError(f"resolution {resolution!r}: a binvox is resampled onto grids of 1 to "
                         f"{MAX_RESAMPLE_RESOLUTION} a side")
    affine, offset = _axis_map(transform, source)
    nz = np.abs(affine) > 1e-12 * np.abs(affine).max()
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
    # Put the source grid in canonical axis order (a view), then contract axis by axis, the
    # longest first. That first contraction goes a slab at a time, so no float copy of the
    # whole grid is made: the largest array is its (R, n, m) result, R / (longest side) of the
    # grid's voxel count as float64 (at most MAX_BINVOX_VOXELS, for R = 256 on a 256^3 grid).
    occ = bv.grid.transpose(src_axes)
    order = sorted(range(3), key=lambda ax: -occ.shape[ax])
    moved = np.moveaxis(occ, order[0], 0)
    slab = max(1, (8 << 20) // (8 * moved.shape[1] * moved.shape[2]))  # 8 MiB of float64
    frac = np.zeros((resolution,) + moved.shape[1:])
    for start in range(0, moved.shape[0], slab):
        block = moved[start:start + slab].astype(np.float64)
        frac += np.tensordot(weights[order[0]][:, start:start + slab], block, axes=(1, 0))
        del block
    axes_now = [order[0]] + [ax for ax in range(3) if ax != order[0]]
    for ax in order[1:]:
        frac = np.tensordot(frac, weights[ax], axes=(axes_now.index(ax), 1))
        axes_now = [x for x in axes_now if x != ax] + [ax]
    frac = frac.transpose([axes_now.index(ax) for ax in range(3)])
    return frac > max(min_fraction, 1e-6)


def model_extents(data: bytes, name: str | Path = "model_normalized.json") -> np.ndarray:
    """The bounding-box extents (x, y, z, source axes) that ShapeNet's ``model_normalized.json``
    states, checked: ``min`` and ``max`` lists of three finite numbers with max >= min and a
    positive longest side. They are the model's bounds before ShapeNet normalized it (another
    scale and origin), so only their proportions carry over to ``model_normalized.*``: with the
    binvox header (``translate`` = the normalized mesh's minimum, ``scale`` = its longest side)
    they give the mesh's whole bounding box, which the occupied voxels do not when binvox
    dropped a thin part (24d7494c's top: 3 voxels of 64)."""
    import json
    try:
        meta = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{name}: not JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{name}: expected an object with 'min' and 'max', got "
                         f"{type(meta).__name__}")
    ends = []
    for key in ("min", "max"):
        v = meta.get(key)
        if not (isinstance(v, list) and len(v) == 3 and
                all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise ValueError(f"{name}: field {key!r} must be a list of three numbers, got {v!r:.80}")
        ends.append(np.asarray(v, dtype=np.float64))
    extents = ends[1] - ends[0]
    if not (np.isfinite(extents).all() and (extents >= 0).all() and extents.max() > 0):
        raise ValueError(f"{name}: 'max' {ends[1].tolist()} minus 'min' {ends[0].tolist()} is not "
                         f"a box with a positive longest side")
    return extents


def binvox_bounds(bv: Binvox, extents: np.ndarray | None = None) -> np.ndarray:
    """The model's (2, 3) bounding box [lo, hi] in source coordinates, as the mesh path would
    centre it (``normalize``: the bounding box of the mesh, not of its voxels).

    binvox's header puts the cube's corner at the mesh's minimum and its side at the mesh's
    longest extent, so ``lo = translate`` and the longest axis's ``hi`` are exact. The other
    two ``hi`` come from ``extents`` (``model_extents``: ShapeNet's json) when given, else from
    the occupied voxels (exact to one binvox voxel unless a thin part was dropped). Extents whose
    box does not hold the occupied voxels (to a voxel) belong to another model: refused."""
    occ = np.asarray(bv.grid, bool)
    step = bv.scale / np.asarray(bv.dims, dtype=np.float64)
    per_axis = [np.flatnonzero(occ.any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
    if any(len(i) == 0 for i in per_axis):
        raise ValueError("binvox grid has no occupied voxel: it has no bounds")
    cell_lo = bv.translate + np.array([i[0] for i in per_axis]) * step
    cell_hi = bv.translate + (np.array([i[-1] for i in per_axis]) + 1) * step
    if extents is None:
        return np.stack([cell_lo, cell_hi])
    ext = np.asarray(extents, dtype=np.float64)
    hi = bv.translate + bv.scale * ext / ext.max()
    if ((cell_hi > hi + step * 1.001) | (cell_lo < bv.translate - 1e-9)).any():
        raise ValueError(f"the extents {ext.tolist()} give a box {bv.translate.tolist()} to "
                         f"{hi.tolist()} that does not hold the occupied voxels (up to "
                         f"{cell_hi.tolist()}): not this binvox's model")
    return np.stack([bv.translate.astype(np.float64), hi])


def box_transform(bounds: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The 4x4 ``normalize`` gives a model whose source-frame bounding box is ``bounds``
    (2, 3), rotated by ``rotation`` into the canonical frame: what places a binvox-only model
    as its mesh would be placed (``binvox_bounds``)."""
    from .normalize import normalize
    b = np.asarray(bounds, dtype=np.float64)
    corners = np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1) for j in (0, 1)
                        for k in (0, 1)])
    return normalize(corners @ np.asarray(rotation, dtype=np.float64).T)[1]


def _sample_axis(arr: np.ndarray, axis: int, index: np.ndarray, resolution: int,
                 supersample: int) -> np.ndarray:
    """``arr`` with ``axis`` replaced by ``resolution`` cells, each set when any of its
    ``supersample`` samples (source indices, -1 outside the source) hits a set source cell."""
    moved = np.moveaxis(arr, axis, 0)
    out = np.zeros((resolution,) + moved.shape[1:], dtype=bool)
    for t in range(resolution):
        picks = np.unique(index[t * supersample:(t + 1) * supersample])
        picks = picks[picks >= 0]
        if len(picks):
            np.any(moved[picks], axis=0, out=out[t])
    return np.moveaxis(out, 0, axis)


def binvox_to_grid(
    bv: Binvox,
    transform: np.ndarray,
    source: str = "shapenet",
    resolution: int = 64,
    supersample: int = 2,
) -> np.ndarray:
    """The (R, R, R) canonical grid the voxelizer would make, from a binvox (the store's grid
    for binvox-only models; method ``BINVOX_METHOD``).

    The voxelizer marks a voxel when the surface meets one of its ``supersample``^3 columns'
    lattice cells and fills what the outside cannot reach, i.e. it is a 128^3 solid on *our*
    lattice pooled 2x2x2. So this samples the binvox at the centres of that 2x lattice (the
    binvox voxel holding each centre) and sets a voxel when any of its 8 samples is solid. When
    the lattices line up this is plain 2x2x2 max-pooling; when they are offset by a fraction
    of a voxel (every axis but the longest: binvox's cube starts at the model's minimum, ours
    is centred) it keeps one 128^3 layer per side where overlap-pooling (``binvox_to_canonical``)
    keeps every partly covered one: on the shared mesh+binvox models IoU with the voxelizer
    0.92-0.94 and volume within 5 %, against 0.81-0.91 and +9 to +23 % (centre sampling at 64^3
    and a sub-voxel majority: 0.69-0.87, -9 to -31 %). Memory: one (R, n, n) bool at a time.
    """
    if not (isinstance(resolution, (int, np.integer)) and
            1 <= resolution <= MAX_RESAMPLE_RESOLUTION):
        raise ValueError(f"resolution {resolution!r}: a binvox is resampled onto grids of 1 to "
                         f"{MAX_RESAMPLE_RESOLUTION} a side")
    if not (isinstance(supersample, (int, np.integer)) and 1 <= supersample <= 4):
        raise ValueError(f"supersample {supersample!r}: expected 1 to 4")
    affine, offset = _axis_map(transform, source)
    nz = np.abs(affine) > 1e-12 * np.abs(affine).max()
    m = resolution * supersample
    centres = -0.5 + (np.arange(m) + 0.5) / m          # canonical normalized coordinates
    src_axes, indices = [], []
    for a in range(3):
        s = int(np.flatnonzero(nz[a])[0])
        n = bv.grid.shape[s]
        at = (centres - offset[a]) / affine[a, s]       # back into source coordinates
        i = np.floor((at - bv.translate[s]) * (n / bv.scale)).astype(np.int64)
        # binvox's cube starts at the model's minimum (and ends at its maximum along the
        # longest side): a surface on the cube's face lies in a voxel of ours that meets the
        # cube, whose samples may fall just outside it; they read the face's binvox voxel.
        ends = (np.array([0.0, bv.scale]) + bv.translate[s]) * affine[a, s] + offset[a]
        voxel = np.arange(m) // supersample
        meets = ((-0.5 + (voxel + 1) / resolution > ends.min()) &
                 (-0.5 + voxel / resolution < ends.max()))
        indices.append(np.where(meets, np.clip(i, 0, n - 1), -1))
        src_axes.append(s)
    occ = bv.grid.transpose(src_axes)                   # canonical axis order (a view)
    # Longest source side first, so the first (largest) intermediate is (R, n, n).
    for ax in sorted(range(3), key=lambda ax: -occ.shape[ax]):
        occ = _sample_axis(occ, ax, indices[ax], resolution, supersample)
    return np.ascontiguousarray(occ)


def grid_agreement(reference: np.ndarray, other: np.ndarray) -> dict:
    """How ``other`` differs from ``reference`` (two same-shape bool grids, [x, y, z]): IoU,
    occupied volume ratio, per-axis extents (first, last occupied index), centroid offset (in
    voxels) and shell thickness, the net extra volume over the reference's surface area (in
    voxels: +1 is one whole extra layer all round, 0 no net shell)."""
    a, b = np.asarray(reference, bool), np.asarray(other, bool)
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"grids of shapes {a.shape} and {b.shape}: expected two equal 3D grids")
    if not a.any() or not b.any():
        raise ValueError("an empty grid has no extents or centroid to compare")

    def extents(g: np.ndarray) -> list[tuple[int, int]]:
        out = []
        for ax in range(3):
            i = np.flatnonzero(g.any(axis=tuple(x for x in range(3) if x != ax)))
            out.append((int(i[0]), int(i[-1])))
        return out

    padded = np.pad(a, 1)
    inner = padded.copy()
    for ax in range(3):
        for d in (1, -1):
            inner &= np.roll(padded, d, axis=ax)
    surface = int(a.sum() - inner[1:-1, 1:-1, 1:-1].sum())
    return {"iou": float((a & b).sum() / (a | b).sum()),
            "volume_ratio": float(b.sum() / a.sum()),
            "extents_reference": extents(a), "extents_other": extents(b),
            "centroid_offset": [float(x) for x in np.argwhere(b).mean(0) - np.argwhere(a).mean(0)],
            "shell_voxels": float((int(b.sum()) - int(a.sum())) / max(surface, 1))}
