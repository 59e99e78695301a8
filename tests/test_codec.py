"""Blob codecs (dataset.core.codec): lossless round trips, and readable with plain tools."""
import numpy as np
import pytest

from dataset.core.codec import load_npz, npz_bytes, pack_voxels, unpack_voxels

R = 64


def test_voxel_pack_roundtrip():
    rng = np.random.default_rng(3)
    vox = rng.random((R, R, R)) < 0.3
    data = pack_voxels(vox)
    assert isinstance(data, bytes) and len(data) == R**3 // 8
    assert np.array_equal(unpack_voxels(data, R), vox)
    odd = rng.random((5, 5, 5)) < 0.5
    assert np.array_equal(unpack_voxels(pack_voxels(odd), 5), odd)
    with pytest.raises(ValueError, match="not a packed"):
        unpack_voxels(data[:-1], R)


def test_blob_is_a_zstd_npz_and_old_deflated_blobs_still_load():
    import io

    import zstandard

    arrays = {"depth": np.arange(24, dtype=np.float16).reshape(2, 3, 4), "k": np.eye(3)}
    blob = npz_bytes(arrays)
    with np.load(io.BytesIO(zstandard.ZstdDecompressor().decompress(blob))) as z:  # `zstd -d` + numpy
        assert np.array_equal(z["depth"], arrays["depth"])
    old = io.BytesIO()
    np.savez_compressed(old, **arrays)  # blobs written before the switch to zstd
    for data in (blob, old.getvalue()):
        out = load_npz(data)
        assert out.keys() == arrays.keys() and all(np.array_equal(out[k], arrays[k]) for k in arrays)
