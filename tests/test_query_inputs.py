"""The query's inputs, hostile and real, without a model: bounds checked before pixels are read
(issue 26 point 10), and real frames (issue 27 point 4): intrinsics, masks, sparse LiDAR depth
filled inside the object or refused. Tests on the shared KITTI and Kinect frames skip without
../shared/real."""
from __future__ import annotations

import io
import os
import struct
import time
import zlib

import numpy as np
import pytest
from PIL import Image

from conftest import REPO, SHARED, require_shared, run_cli
from evaluation import ground
from evaluation.ground import (MAX_SIDE, QueryError, check_options, estimate_size, fill_sparse,
                               load_depth, read_npy, segment, square_pixels)

REAL = SHARED / "real" / "depth"
KITTI = dict(fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854)   # ../shared/real/README.md


def _npy_header(path, shape, dtype="<f8") -> None:
    """A .npy whose header declares ``shape`` and whose data is absent (a sparse file would do
    the same for a reader that trusts the header)."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": dtype, "fortran_order": False,
                                                 "shape": shape})


def _png_header(path, width, height) -> None:
    """A PNG whose IHDR declares width x height 16-bit grey, with one tiny IDAT."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))


# --------------------------------------------------------------------- issue 26 point 10

def test_26_10_a_10000_square_npy_is_refused_from_its_header(tmp_path):
    """A 10000 x 10000 float64 .npy (800 MB; sparse here) is refused from its size and its
    header, in milliseconds: the old code read it whole (3.3 GB with the float32 copy)."""
    big = tmp_path / "big.npy"
    _npy_header(big, (10000, 10000))
    with open(big, "r+b") as f:
        f.truncate(big.stat().st_size + 10000 * 10000 * 8)   # sparse: no disk used
    t = time.perf_counter()
    with pytest.raises(QueryError, match=r"big.npy: 763 MiB; the query reads files of at most 128 MiB"):
        load_depth(big)
    assert time.perf_counter() - t < 1.0
    # A file within the byte cap whose header declares the same shape: refused by the header.
    _npy_header(tmp_path / "header.npy", (10000, 10000))
    t = time.perf_counter()
    with pytest.raises(QueryError, match=rf"image of 10000 x 10000 pixels; the query takes 1 to {MAX_SIDE}"):
        load_depth(tmp_path / "header.npy")
    assert time.perf_counter() - t < 1.0
    _npy_header(tmp_path / "long.npy", (2, MAX_SIDE + 1), "<f4")
    with pytest.raises(QueryError, match=f"image of {MAX_SIDE + 1} x 2 pixels"):
        load_depth(tmp_path / "long.npy")


def test_26_10_a_10000_square_png_is_refused_from_its_header(tmp_path):
    _png_header(tmp_path / "big.png", 10000, 10000)
    t = time.perf_counter()
    with pytest.raises(QueryError, match="image of 10000 x 10000 pixels"):
        load_depth(tmp_path / "big.png")
    with pytest.raises(QueryError, match="image of 10000 x 10000 pixels"):
        load_depth(_small_npy(tmp_path), tmp_path / "big.png")   # as a mask
    assert time.perf_counter() - t < 1.0


def _small_npy(tmp_path, value=2.0):
    p = tmp_path / "small.npy"
    a = np.zeros((32, 32), np.float32)
    a[8:24, 8:24] = value
    np.save(p, a)
    return p


@pytest.mark.parametrize("array, dtype", [
    (np.ones((8, 8), np.complex64), "complex64"),
    (np.ones((8, 8), np.complex128), "complex128"),
    (np.array([["a"] * 8] * 8), "<U1"),
    (np.zeros((8, 8), [("z", "<f4"), ("w", "<f4")]), "[('z', '<f4'), ('w', '<f4')]"),
    (np.ones((8, 8), bool), "bool"),
])
def test_26_10_non_real_npy_is_refused(tmp_path, array, dtype):
    """Complex depth lost its imaginary part silently; strings, records and booleans are not
    depth. Refused from the header, by dtype."""
    np.save(tmp_path / "d.npy", array)
    with pytest.raises(QueryError, match=f"expected real numbers, got dtype {dtype}".replace("[", r"\[")
                       .replace("(", r"\(").replace(")", r"\)")):
        load_depth(tmp_path / "d.npy")


def test_26_10_object_npy_is_never_unpickled(tmp_path):
    np.save(tmp_path / "o.npy", np.array([[object()] * 4] * 4, dtype=object), allow_pickle=True)
    with pytest.raises(QueryError, match="expected real numbers, got dtype object"):
        load_depth(tmp_path / "o.npy")
    with pytest.raises(QueryError, match="expected real numbers, got dtype object"):
        load_depth(_small_npy(tmp_path), tmp_path / "o.npy")


def test_26_10_truncated_npy_is_named(tmp_path):
    _npy_header(tmp_path / "t.npy", (64, 64), "<f4")
    with open(tmp_path / "t.npy", "ab") as f:
        f.write(b"\0" * 100)
    with pytest.raises(QueryError, match=r"declares \(64, 64\) float32 \(16384 bytes of data\), the file "
                                         r"holds 100"):
        load_depth(tmp_path / "t.npy")


@pytest.mark.parametrize("option, value, message", [
    ("size", 0.0, "--size: must be a finite number > 0 (metres), got 0.0"),
    ("size", -1.0, "--size: must be a finite number > 0 (metres), got -1.0"),
    ("size", float("nan"), "--size: must be a finite number > 0 (metres), got nan"),
    ("size", float("inf"), "--size: must be a finite number > 0 (metres), got inf"),
    ("fx", float("nan"), "--fx: must be a finite number > 0 (pixels), got nan"),
    ("fx", 0.0, "--fx: must be a finite number > 0 (pixels), got 0.0"),
    ("fx", -500.0, "--fx: must be a finite number > 0 (pixels), got -500.0"),
    ("cx", float("inf"), "--cx: must be a finite number (pixels), got inf"),
    ("cy", float("nan"), "--cy: must be a finite number (pixels), got nan"),
    ("fy", 600.0, "--fy: give --fx as well"),
])
def test_26_10_numeric_options_are_checked_by_name(tmp_path, option, value, message):
    """--size 0 was ignored (the size was estimated), --size -1 ended in "no object pixels",
    --fx nan in "cannot estimate the object's size from a single pixel"."""
    with pytest.raises(QueryError) as err:
        load_depth(_small_npy(tmp_path), **{option: value})
    assert message in str(err.value)


def test_26_10_far_from_square_pixels_are_refused(tmp_path):
    with pytest.raises(QueryError, match=r"--fy / --fx = 3: pixels further from square than 1:2"):
        check_options(fx=500.0, fy=1500.0)


def test_26_10_cli_names_the_option_before_reading_any_file(store, tmp_path):
    for args, message in ((["--size", "0"], "--size: must be a finite number > 0"),
                          (["--fx", "nan"], "--fx: must be a finite number > 0"),
                          (["--size", "-1"], "--size: must be a finite number > 0")):
        proc = run_cli("evaluation", "query", "--class", "couch", "--text", "x",
                       str(tmp_path / "absent.npy"), *args, store=store)
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_26_10_special_files_are_refused_unread(tmp_path):
    os.mkfifo(tmp_path / "fifo.npy")
    os.symlink("/dev/zero", tmp_path / "zero.png")
    t = time.perf_counter()
    for name in ("fifo.npy", "zero.png"):
        with pytest.raises(QueryError, match=f"{name}: not a regular file"):
            load_depth(tmp_path / name)
    with pytest.raises(QueryError, match="fifo.npy: not a regular file"):
        load_depth(_small_npy(tmp_path), tmp_path / "fifo.npy")
    assert time.perf_counter() - t < 1.0


def test_26_10_in_memory_arrays_get_the_same_checks():
    """The Python API (Grounder.rank segments every image with ``segment``)."""
    with pytest.raises(QueryError, match="image 0: expected real numbers, got dtype complex128"):
        segment(np.ones((8, 8), complex), None)
    with pytest.raises(QueryError, match="image 2: expected real numbers, got dtype object"):
        segment(np.array([[None]]), None, 2)
    with pytest.raises(QueryError, match=f"image 0: image of {MAX_SIDE + 1} x 1 pixels"):
        segment(np.ones((1, MAX_SIDE + 1), np.float32), None)
    with pytest.raises(QueryError, match="image 1: mask: expected real numbers, got dtype complex"):
        segment(np.ones((8, 8)), np.ones((8, 8), complex), 1)
    with pytest.raises(QueryError, match="fill must be one of"):
        segment(np.ones((8, 8)), None, fill="magic")


def test_26_10_app_uploads_are_read_through_the_query_checks():
    from app.services.grounding import read_depth_upload
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (10000, 10000)})
    with pytest.raises(ValueError, match="image of 10000 x 10000 pixels"):
        read_depth_upload("big.npy", header.getvalue())
    buf = io.BytesIO()
    np.save(buf, np.ones((8, 8), np.complex64))
    with pytest.raises(ValueError, match="expected real numbers, got dtype complex64"):
        read_depth_upload("c.npy", buf.getvalue())
    buf = io.BytesIO()
    np.save(buf, np.ones((1, 8, 6), np.float16))
    assert read_depth_upload("ok.npy", buf.getvalue()).shape == (8, 6)


def test_26_10_read_npy_keeps_fortran_order():
    a = np.asfortranarray(np.arange(12, dtype=np.float32).reshape(3, 4))
    buf = io.BytesIO()
    np.save(buf, a)
    buf.seek(0)
    np.testing.assert_array_equal(read_npy(buf, "f.npy"), a)


# --------------------------------------------------------------------- issue 27 point 4

def _slanted_box(h=120, w=200, z0=5.0):
    """A dense object: a rectangle of depth rising left to right, background 0."""
    d = np.zeros((h, w), np.float32)
    d[20:100, 30:170] = z0 + np.linspace(0, 1, 140)[None, :]
    return d


def test_27_4_sparse_lidar_rows_are_filled_inside_the_object():
    """Rows 8 px apart, every other column (a LiDAR scan): the filled object covers the dense
    one and its depth is the nearest measurement's."""
    dense = _slanted_box()
    sparse = np.zeros_like(dense)
    sparse[20::8, ::2] = dense[20::8, ::2]
    filled, support = fill_sparse(sparse, sparse > 0)
    truth = dense > 0
    iou = (support & truth).sum() / (support | truth).sum()
    assert iou > 0.9, iou
    assert np.abs(filled[support & truth] - dense[support & truth]).max() < 0.02
    assert (filled[~support] == 0).all()
    # measured pixels are kept as they are
    np.testing.assert_array_equal(filled[sparse > 0], sparse[sparse > 0])


def test_27_4_enclosed_holes_are_filled_like_car_windows():
    dense = _slanted_box()
    sparse = np.zeros_like(dense)
    sparse[20::6, ::2] = dense[20::6, ::2]
    sparse[40:70, 60:120] = 0              # a window LiDAR passes through
    _, support = fill_sparse(sparse, sparse > 0)
    assert support[40:70, 60:120].all()


def test_27_4_too_sparse_depth_is_refused_with_why():
    d = np.zeros((100, 100), np.float32)
    d[10:90:20, 10:90:20] = 5.0              # 16 points
    with pytest.raises(QueryError, match="image 3: depth too sparse to fill: 16 measured pixels on the "
                                         "object, at least 64 needed"):
        segment(d, None, 3)
    d = np.zeros((400, 400), np.float32)
    d[0:400:60, 0:400:2] = 5.0              # rows 60 px apart
    with pytest.raises(QueryError, match="depth too sparse to fill: measured pixels 60 px apart"):
        segment(d, None)
    assert (segment(d, None, fill="none") == d).all()   # fill='none' takes it as it is


def test_27_4_dense_images_keep_their_shape_and_masks_fill_their_holes():
    """A render's see-through hole is real (nothing changes without a mask); missing readings
    inside a given mask are filled, and nothing outside it."""
    d = _slanted_box()
    d[50:60, 80:90] = 0
    np.testing.assert_array_equal(segment(d, None), d)
    rng = np.random.default_rng(0)
    holes = d.copy()
    holes[rng.random(d.shape) < 0.05] = 0          # a Kinect's 5 % missing pixels
    mask = _slanted_box() > 0
    out = segment(holes, mask)
    assert (out[mask] > 0).all() and (out[~mask] == 0).all()
    assert np.abs(out[mask] - _slanted_box()[mask]).max() < 0.05


def test_27_4_intrinsics_set_the_size_estimate():
    """A 1 m x 2 m plane at 4 m, fx 500 and fy 1000: the estimate is 2 m with the intrinsics
    and 4 m with the default square pixels; cx/cy move the rays, not the size of a plane."""
    fx, fy, z = 500.0, 1000.0, 4.0
    h, w = 700, 300
    d = np.zeros((h, w), np.float32)
    cx, cy = 140.0, 330.0
    u0, u1 = int(cx - 0.5 * fx / z), int(cx + 0.5 * fx / z)        # x in [-0.5, 0.5] m
    v0, v1 = int(cy - 1.0 * fy / z), int(cy + 1.0 * fy / z)        # y in [-1, 1] m
    d[v0:v1 + 1, u0:u1 + 1] = z
    assert estimate_size(d, fx, fy, cx, cy) == pytest.approx(2.0, rel=0.03)
    assert estimate_size(d, fx, None, cx, cy) == pytest.approx(4.0, rel=0.03)
    sq = square_pixels(d, fx, fy)
    assert sq.shape == (350, 300)
    rows = np.flatnonzero((sq > 0).any(axis=1))
    cols = np.flatnonzero((sq > 0).any(axis=0))
    assert len(rows) == pytest.approx(2 * len(cols), rel=0.05)     # 2 m tall, 1 m wide


def test_27_4_load_depth_takes_intrinsics_masks_and_sparse_depth(tmp_path):
    """A LiDAR-like PNG in millimetres with a point mask: filled, sized with the intrinsics,
    and the returned mask is the filled object's (so Grounder.rank does not cut it back)."""
    dense = _slanted_box()
    sparse = np.zeros_like(dense)
    sparse[20::8, ::2] = dense[20::8, ::2]
    Image.fromarray(np.round(sparse * 1000).astype(np.uint16)).save(tmp_path / "lidar.png")
    Image.fromarray(((sparse > 0) * 255).astype(np.uint8)).save(tmp_path / "points.png")
    out, mask = load_depth(tmp_path / "lidar.png", tmp_path / "points.png", fx=700.0, fy=700.0,
                           cx=100.0, cy=60.0)
    assert mask.sum() > 8 * (sparse > 0).sum() and (out[mask] > 0).all() and (out[~mask] == 0).all()
    size = estimate_size(np.where(sparse > 0, sparse, 0), 700.0, 700.0, 100.0, 60.0)
    assert np.median(out[mask]) == pytest.approx(np.median(dense[dense > 0]) / size, rel=0.05)
    np.testing.assert_array_equal(segment(out, mask), out)   # rank's own segmentation keeps it
    raw, raw_mask = load_depth(tmp_path / "lidar.png", tmp_path / "points.png", fill="none",
                               fx=700.0)
    assert raw_mask.sum() == (sparse > 0).sum()


# --------------------------------------------------------------------- the shared real frames

def test_27_4_shared_kitti_cars_fill_or_refuse():
    """KITTI 000008 with its intrinsics: the whole near cars are filled to many times their
    LiDAR points; car4 (33 m, 41 points) and car5 (20 m, 48 px across) are refused as too
    sparse, with why."""
    kitti = require_shared(REAL / "kitti_000008")
    depth = kitti / "depth_lidar_mm.png"
    for car in ("car1_z7.9m", "car3_z14.4m"):
        out, mask = load_depth(depth, kitti / f"mask_{car}.png", **KITTI)
        points = load_depth(depth, kitti / f"mask_{car}.png", fill="none", **KITTI)[1]
        assert mask.sum() > 5 * points.sum() and (mask >= points).all()
        assert np.isfinite(out).all() and (out[mask] > 0).all()
        z = np.asarray(Image.open(depth), np.float32)[points] / 1000
        assert float(car.split("_z")[1][:-1]) == pytest.approx(np.median(z), rel=0.25)
    with pytest.raises(QueryError, match="41 measured pixels on the object, at least 64"):
        load_depth(depth, kitti / "mask_car4_z33.2m.png", **KITTI)
    with pytest.raises(QueryError, match="depth too sparse to fill"):
        load_depth(depth, kitti / "mask_car5_z20.0m.png", **KITTI)


def test_27_4_shared_kinect_sofa_masked_and_whole():
    """The Kinect sofa: masked, every mask pixel gets a depth (its 5 % missing readings filled);
    the whole room without a mask is dense and passes unchanged but for scale."""
    sofa = require_shared(REAL / "kinect2_sofa")
    out, mask = load_depth(sofa / "depth.png", sofa / "mask.png")
    given = np.asarray(Image.open(sofa / "mask.png")) > 0
    np.testing.assert_array_equal(mask, given)
    assert (out[given] > 0).all() and (out[~given] == 0).all()
    room, room_mask = load_depth(sofa / "depth.png", fill="none")
    filled_room, _ = load_depth(sofa / "depth.png")
    np.testing.assert_array_equal(room, filled_room)
    assert room_mask.mean() == pytest.approx(0.95, abs=0.02)


def test_26_10_bounds_are_documented():
    """The README's query paragraph states the bounds the code enforces."""
    text = (REPO / "README.md").read_text()
    assert f"{MAX_SIDE} × {MAX_SIDE}" in text and f"{ground.MAX_FILE_BYTES // 2**20} MiB" in text


def test_load_depth_errors_name_the_file_and_mask(tmp_path):
    """Regression: errors from segment/fill_sparse inside load_depth said "image 0" whatever
    the file (the third of three, a mask of the second); they now name the file and mask."""
    box = _small_npy(tmp_path)
    miss = tmp_path / "miss.npy"
    m = np.zeros((32, 32), np.uint8)
    m[0:4, 0:4] = 1                                   # outside the object
    np.save(miss, m)
    with pytest.raises(QueryError) as err:
        load_depth(box, miss)
    assert str(err.value).startswith(f"{box} (mask {miss}): the mask selects no pixel"), err.value
    sparse = tmp_path / "sparse.npy"
    a = np.zeros((400, 400), np.float32)
    a[::60, ::60] = 3.0                               # LiDAR rows 60 px apart
    np.save(sparse, a)
    with pytest.raises(QueryError, match=rf"^{sparse}: depth too sparse to fill"):
        load_depth(sparse)


@pytest.mark.parametrize("options, message", [
    ({"size": 1e-300}, "--size: 1e-300 metres is out of range; expected 0.01 to 1000"),
    ({"size": 1e30}, "--size: 1e+30 metres is out of range"),
    ({"fx": 1e-300}, "--fx: 1e-300 pixels is out of range; expected 1 to 1e+06"),
    ({"fx": 1e300, "fy": 1e300}, "--fx: 1e+300 pixels is out of range"),
    ({"fx": 500.0, "cx": 1e308}, "--cx: 1e+308 pixels is out of range; expected -1e+06 to 1e+06"),
    ({"fx": 500.0, "cy": -1e7}, "--cy: -10000000.0 pixels is out of range"),
])
def test_extreme_options_are_refused_by_name(tmp_path, options, message):
    """Regression: --size 1e-300, --fx 1e-300 or 1e300 overflowed the scaled depth (numpy
    warnings, then a false "the mask selects no pixel" with no mask given); --cx 1e308 ended in
    "cannot estimate the object's size from a single pixel" for an object of many pixels."""
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")                # no numpy warning reaches the console
        with pytest.raises(QueryError) as err:
            load_depth(_small_npy(tmp_path), **options)
    assert message in str(err.value), err.value


def test_metric_npy_of_huge_depth_is_refused_as_not_metres(tmp_path):
    """Regression: a .npy of 3e38 m overflowed when scaled; it is refused as not metres. Only
    the object's pixels count: a far background outside the mask (stereo's sky) is no reading."""
    p = _small_npy(tmp_path, value=3e38)
    with pytest.raises(QueryError, match=r"small\.npy: the object's depth reaches 3e\+38; expected metres"):
        load_depth(p)
    assert load_depth(_small_npy(tmp_path, value=900.0), size=2.0)[0].max() == pytest.approx(450.0)
    a = np.zeros((32, 32), np.float32)
    a[8:24, 8:24] = 3.0
    a[0, 0] = 5000.0                                   # outside the mask
    np.save(tmp_path / "sky.npy", a)
    m = (a == 3.0).astype(np.uint8)
    np.save(tmp_path / "m.npy", m)
    out, mask = load_depth(tmp_path / "sky.npy", tmp_path / "m.npy", size=2.0)
    assert out.max() == pytest.approx(1.5) and mask.sum() == 256


def test_a_crop_with_its_principal_point_outside_is_accepted(tmp_path):
    """A crop of a wide frame puts the principal point far outside it (KITTI's cx 609.6, a crop
    from column 941: cx -331.4); the size estimate is the uncropped frame's."""
    fx, z = 721.5377, 8.0
    full = np.zeros((375, 1242), np.float32)
    full[150:250, 1000:1200] = z
    crop = full[100:300, 941:1242]
    sizes = [estimate_size(full, fx, fx, 609.5593, 172.854),
             estimate_size(crop, fx, fx, 609.5593 - 941, 172.854 - 100)]
    assert sizes[0] == pytest.approx(sizes[1]) and sizes[0] == pytest.approx(200 * z / fx, rel=0.05)


def test_square_pixels_never_grows_the_image(tmp_path):
    """Regression: fx = 2 fy stretched the rows to twice the height, so a 2500 x 2500 image
    was refused as "2500 x 5000 pixels" by the query it had passed. Now the finer side is
    resampled down: the columns here, keeping the object's aspect ratio."""
    d = np.zeros((100, 300), np.float32)
    d[20:60, 50:250] = 2.0                            # 40 rows x 200 columns at fx 1000, fy 500
    sq = square_pixels(d, 1000.0, 500.0)
    assert sq.shape == (100, 150)
    rows = np.flatnonzero((sq > 0).any(axis=1))
    cols = np.flatnonzero((sq > 0).any(axis=0))
    assert (len(rows), len(cols)) == (40, 100)
    big = tmp_path / "big.npy"
    a = np.zeros((MAX_SIDE, MAX_SIDE // 2), np.float32)
    a[1000:2000, 500:1500] = 3.0
    np.save(big, a)
    out, mask = load_depth(big, fx=1000.0, fy=500.0, size=2.0)
    assert out.shape == (MAX_SIDE, MAX_SIDE // 4) and mask.sum() > 0


# --------------------------------------------------------------------- issue 37 point 10

def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _depth_png(before: bytes = b"", after: bytes = b"", size: int = 32) -> bytes:
    """A valid 16-bit grey depth PNG (1.5 m everywhere) with extra chunks around its IDAT."""
    ihdr = struct.pack(">IIBBBBB", size, size, 16, 0, 0, 0, 0)
    rows = b"".join(b"\0" + np.full(size, 1500, ">u2").tobytes() for _ in range(size))
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + before
            + _chunk(b"IDAT", zlib.compress(rows)) + after + _chunk(b"IEND", b""))


_BOMB = zlib.compress(b"\0" * (50 << 20), 9)   # 50 MB of metadata in 51 kB
CHUNK_BOMBS = {
    "ztxt.png": dict(before=_chunk(b"zTXt", b"Comment\0\0" + _BOMB)),
    "ztxt-after-idat.png": dict(after=_chunk(b"zTXt", b"Comment\0\0" + _BOMB)),  # read at decode
    "itxt.png": dict(before=_chunk(b"iTXt", b"Comment\0\1\0\0\0" + _BOMB)),
    "iccp.png": dict(before=_chunk(b"iCCP", b"icc\0\0" + _BOMB)),
}


@pytest.mark.parametrize("name", sorted(CHUNK_BOMBS))
def test_37_10_png_chunk_bombs_are_refused_naming_the_file(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(_depth_png(**CHUNK_BOMBS[name]))
    expected = r"not a readable {}.*\(zTXt, iTXt or iCCP\) expands past PIL's 1 MiB limit"
    with pytest.raises(QueryError, match=rf"{name}: " + expected.format("PNG")):
        load_depth(path)
    with pytest.raises(QueryError, match=rf"{name}: " + expected.format("mask")):
        load_depth(_small_npy(tmp_path), path)          # the same file as a mask
    from app.services.grounding import read_depth_upload
    with pytest.raises(ValueError, match=rf"^upload-{name}: " + expected.format("PNG")):
        read_depth_upload(f"upload-{name}", path.read_bytes())


def test_37_10_the_clean_png_of_those_bombs_is_read():
    from app.services.grounding import read_depth_upload
    depth = read_depth_upload("clean.png", _depth_png(before=_chunk(b"zTXt", b"Comment\0\0" +
                                                                    zlib.compress(b"fine"))))
    assert depth.shape == (32, 32) and depth.max() > 0


def test_37_10_too_much_text_and_corrupt_headers_are_named(tmp_path):
    many = tmp_path / "many-text.png"
    many.write_bytes(_depth_png(before=b"".join(_chunk(b"tEXt", b"k%d\0" % i + b"x" * 900_000)
                                                for i in range(80))))
    with pytest.raises(QueryError, match="many-text.png: not a readable PNG .*more than PIL's "
                                         "64 MiB limit"):
        load_depth(many)
    short = tmp_path / "short-ihdr.png"   # PIL: a bare "ValueError: Truncated IHDR chunk"
    short.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", b"\0" * 5) + _chunk(b"IEND", b""))
    with pytest.raises(QueryError, match="short-ihdr.png: not a readable PNG .*no 13-byte IHDR"):
        load_depth(short)


def test_37_10_pixel_bombs_are_refused_from_the_header_before_pil_opens_them(tmp_path,
                                                                             monkeypatch):
    # 100000 x 100000: past PIL's own bomb check too, whose message was shown instead of ours
    _png_header(tmp_path / "bomb.png", 100000, 100000)
    _png_header(tmp_path / "zero.png", 0, 7)
    opened = []
    monkeypatch.setattr(Image, "open", lambda *a, **k: opened.append(a))
    t = time.perf_counter()
    with pytest.raises(QueryError, match="bomb.png: image of 100000 x 100000 pixels; the query "
                                         f"takes 1 to {MAX_SIDE} pixels a side"):
        load_depth(tmp_path / "bomb.png")
    with pytest.raises(QueryError, match="zero.png: image of 0 x 7 pixels"):
        load_depth(_small_npy(tmp_path), tmp_path / "zero.png")
    from app.services.grounding import read_depth_upload
    with pytest.raises(ValueError, match="^up.png: image of 100000 x 100000 pixels"):
        read_depth_upload("up.png", (tmp_path / "bomb.png").read_bytes())
    assert opened == [] and time.perf_counter() - t < 1.0


def test_37_10_cli_query_names_the_bomb_and_exits_refused(store, tmp_path):
    bomb = tmp_path / "kinect.png"
    bomb.write_bytes(_depth_png(**CHUNK_BOMBS["iccp.png"]))
    proc = run_cli("evaluation", "query", "--class", "couch", "--text", "x", str(bomb),
                   store=store)
    assert proc.returncode == 2, proc.stderr
    assert f"{bomb}: not a readable PNG (a compressed text or colour-profile chunk" in proc.stderr
    assert "Traceback" not in proc.stderr
