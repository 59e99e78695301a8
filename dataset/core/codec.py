"""Blob codecs: how arrays become bytes in the store and back. Light on purpose.

Everything here needs only numpy and zstandard, so commands that merely read the store (SQL,
snapshots, training's data loading) never pay for the mesh and rendering libraries (Open3D,
trimesh, manifold3d) that produce these blobs.

* ``npz_bytes`` / ``load_npz``: a dict of arrays as one zstd-compressed ``.npz`` (depth views,
  shaded turntables, meshes).
* ``pack_voxels`` / ``unpack_voxels``: occupancy grids bit-packed, 64^3 -> 32 KiB.
* ``pack_mesh`` / ``unpack_mesh`` / ``mesh_checksum``: a normalized mesh, losslessly, and the
  content hash that names it.
"""
from __future__ import annotations

import hashlib
import io

import numpy as np
import zstandard

_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def npz_bytes(arrays: dict[str, np.ndarray], level: int = 1) -> bytes:
    """An uncompressed .npz compressed as a whole with zstd (a ``.npz.zst``), as blob bytes.

    Depth maps are mostly flat background; zstd at level 1 packs them ~15% smaller than
    deflate and 4-6x faster (0.6 vs 2.5-4 ms for 20 views of 128^2), which keeps storage
    well below the cost of the ray cast. Anyone can read a blob with
    ``zstd -d blob -o x.npz`` and ``numpy.load``, or ``load_npz``.
    """
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asanyarray(a) for k, a in arrays.items()})
    return zstandard.ZstdCompressor(level=level).compress(buf.getbuffer())


def load_npz(data: bytes) -> dict[str, np.ndarray]:
    """Arrays of a ``npz_bytes`` blob; also reads plain (deflated) .npz written before zstd."""
    if data[:4] == _ZSTD_MAGIC:
        data = zstandard.ZstdDecompressor().decompress(data)
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def pack_voxels(vox: np.ndarray) -> bytes:
    """Bit-pack a boolean grid (C order) for storage: 64^3 → 32 KiB."""
    return np.packbits(np.asarray(vox, dtype=bool).ravel()).tobytes()


def unpack_voxels(data: bytes, resolution: int = 64) -> np.ndarray:
    """Inverse of ``pack_voxels`` for a cubic grid of the given resolution."""
    n = int(resolution) ** 3
    if len(data) != (n + 7) // 8:
        raise ValueError(f"{len(data)} bytes is not a packed {resolution}^3 grid ({(n + 7) // 8} expected)")
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8), count=n)
    return bits.astype(bool).reshape((resolution,) * 3)


_PACK_VERSION = 1


def _canonical(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integers, got {f.dtype}")
    return (np.ascontiguousarray(v, dtype="<f8") + 0.0, np.ascontiguousarray(f, dtype="<i8"))


def mesh_checksum(vertices: np.ndarray, faces: np.ndarray) -> str:
    """sha256 hex of the mesh exactly as stored: shapes, float64 vertices, int64 faces, all LE.

    ``pack_mesh`` is lossless, so a mesh and its unpacked copy have the same checksum.
    """
    v, f = _canonical(vertices, faces)
    h = hashlib.sha256(b"mesh-v1")
    h.update(np.array([*v.shape, *f.shape], dtype="<i8").tobytes())
    h.update(v.tobytes())
    h.update(f.tobytes())
    return h.hexdigest()


def pack_mesh(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """A zstd-compressed npz (see ``npz_bytes``); float64/int64 are kept so the checksum
    survives a round trip."""
    v, f = _canonical(vertices, faces)
    return npz_bytes({"version": np.array(_PACK_VERSION), "vertices": v, "faces": f})


def unpack_mesh(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``pack_mesh``; raises ``ValueError`` on bytes that are not a packed mesh."""
    try:
        z = load_npz(data)  # also reads the deflated npz blobs written before zstd
        version, v, f = int(z["version"]), z["vertices"], z["faces"]
    except Exception as e:
        raise ValueError(f"not a packed mesh ({type(e).__name__}: {e})") from None
    if version != _PACK_VERSION:
        raise ValueError(f"packed mesh version {version}, expected {_PACK_VERSION}")
    if v.dtype != np.float64 or f.dtype != np.int64:
        raise ValueError(f"packed mesh has dtypes {v.dtype}/{f.dtype}, expected float64/int64")
    v, f = _canonical(v, f)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("packed mesh has face indices outside its vertex array")
    return v, f
