"""Depth views streamed from a snapshot's blobs: what training and evaluation read them through.

Why: the paper's 600 views per mesh make 2 million views of one class, 466 GB as the float32
arrays a whole-class load made. Here nothing per view is resident except the view index
(``training.data.ClassData``: object row, label, angles, ~50 B a view); the depth is read
object by object from the store's blobs (one zstd ``.npz`` per object, ``dataset.core.codec``).

Three readers, one source of bytes (:class:`DepthViews`):

* ``DepthViews[rows]`` reads only the objects those rows belong to (a small LRU of decoded
  objects makes chunked reads of neighbouring rows cheap). Counted: ``blobs_read``,
  ``views_read``, so a test can see what ``max_views`` saves.
* :func:`stream_inputs` preprocesses views in order, object by object in ``DataLoader``
  workers, for prediction over every view (HBEONet's stored vectors, evaluation).
* :class:`ViewCache` serves random batches for training: each chosen view is decoded and
  cropped once per fit into a temporary file (the crop, exact in float16, and its median: 8 KiB
  a 64x64 view; or, for sensor noise, the raw depth and intrinsics), and each batch is read back
  with ``os.pread`` and normalised (or corrupted and preprocessed) in ``DataLoader`` workers.
  Reads go through the page cache, not a memory map, so no process's resident memory grows
  with the epoch. The shuffle is a permutation of every chosen view of every object, the same
  permutation an in-memory training set was drawn with, so a streamed fit sees the same
  batches, bit for bit, as the in-memory one (``tests/test_view_loader.py``).

Under ``torchrun`` (``torch.distributed`` initialised), :func:`rank_share` gives each rank
every ``world``-th view of each global batch, as ``DistributedSampler`` strides a dataset, so
the ranks' local batches together are the single-process batch.
"""
from __future__ import annotations

import copy
import os
import tempfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

#: Decoded objects each process keeps (bytes of float16 depth): a chunked read of consecutive
#: rows touches an object at most twice, and one object at 600 views of 128^2 is 19 MiB.
DECODED_CACHE_BYTES = 64 << 20


def loader_workers(device: torch.device | str = "cpu") -> int:
    """``DataLoader`` worker processes: ``$GBEO_LOADER_WORKERS`` if set; else none on a CPU
    (torch's threads already use every core, and a normalised batch costs far less than its
    step) and up to 8 beside a GPU, which needs its batches made while it computes. How many
    never changes a result: batches are made whole, by index, in the same order."""
    env = os.environ.get("GBEO_LOADER_WORKERS", "").strip()
    if env:
        if not env.isdigit():
            raise ValueError(f"GBEO_LOADER_WORKERS must be a whole number >= 0, got {env!r}")
        return int(env)
    return 0 if torch.device(device).type == "cpu" else max(1, min(8, (os.cpu_count() or 2) - 1))


class DepthViews:
    """The depth views of one class in the view index's order, read from blobs on demand.

    ``counts[i]`` views of object ``object_ids[i]`` (its first stored ones), consecutive from
    row ``starts[i]``. Indexing returns float16 arrays as stored: ``views[rows]`` (N, H, W),
    ``views[row]`` (H, W)."""

    def __init__(self, snap, object_ids: list[str], counts: np.ndarray, shape: tuple[int, int]):
        self.snap, self.object_ids = snap, list(object_ids)
        self.counts = np.asarray(counts, dtype=np.int64)
        self.starts = np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int64)
        self.image_shape = tuple(int(s) for s in shape)
        self.blobs_read = 0
        self.views_read = 0
        self.field = "depth"
        self._decoded: OrderedDict[int, dict] = OrderedDict()

    def __len__(self) -> int:
        return int(self.counts.sum())

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self),) + (self.image_shape if self.field == "depth" else (3, 3))

    @property
    def dtype(self):
        return np.dtype(np.float16 if self.field == "depth" else np.float32)

    def __getstate__(self) -> dict:  # to a worker: no decoded objects
        return {**self.__dict__, "_decoded": OrderedDict()}

    def object_of(self, rows: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.starts, rows, side="right") - 1

    def blob(self, obj: int) -> dict[str, np.ndarray]:
        """Object ``obj``'s decoded blob (its stored views: depth, intrinsics, ...)."""
        hit = self._decoded.get(obj)
        if hit is not None:
            self._decoded.move_to_end(obj)
            return hit
        from dataset.core.store import ChecksumError
        from dataset.snapshot import SnapshotError
        try:
            blob = self.snap.depth_views(self.object_ids[obj], dtype=np.float16)
        except (ChecksumError, SnapshotError) as exc:
            raise ValueError(str(exc)) from exc
        self.blobs_read += 1
        if len(blob["depth"]) < self.counts[obj]:
            raise ValueError(f"snapshot {self.snap.version}: the depth-view blob of "
                             f"{self.object_ids[obj]} holds {len(blob['depth'])} views, its "
                             f"views table {self.counts[obj]}; snapshot again")
        self._decoded[obj] = blob
        while len(self._decoded) > 1 and sum(b["depth"].nbytes for b in self._decoded.values()) \
                > DECODED_CACHE_BYTES:
            self._decoded.popitem(last=False)
        return blob

    def object_views(self, obj: int, local: np.ndarray | None = None,
                     field: str = "depth") -> np.ndarray | None:
        """Views ``local`` (indices within the object; default all indexed) of object ``obj``:
        its depth, or another array of its blob (``intrinsics``: None where it has none)."""
        blob = self.blob(obj)
        local = np.arange(self.counts[obj]) if local is None else np.asarray(local)
        a = blob.get(field)
        if a is None or np.shape(a)[:1] != np.shape(blob["depth"])[:1]:
            return None
        self.views_read += len(local) if field == "depth" else 0
        a = np.asarray(a)[local]
        return a if field == "depth" else a.astype(np.float32)

    def read(self, rows, field: str = "depth") -> np.ndarray | None:
        """``field`` of the views at ``rows`` (any order), reading each object once."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if len(rows) and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(f"view rows must be in [0, {len(self)}), got {rows.min()}..{rows.max()}")
        if not len(rows):
            return np.zeros((0,) + self.image_shape, np.float16) if field == "depth" else None
        order = np.argsort(rows, kind="stable")
        srt = rows[order]
        objs = self.object_of(srt)
        cuts = np.flatnonzero(np.r_[True, objs[1:] != objs[:-1], True])
        parts = []
        for a, b in zip(cuts[:-1], cuts[1:]):
            got = self.object_views(int(objs[a]), srt[a:b] - self.starts[objs[a]], field)
            if got is None:
                return None
            parts.append(got)
        out = np.empty_like(np.concatenate(parts[:1]), shape=(len(rows),) + parts[0].shape[1:])
        out[order] = np.concatenate(parts)
        return out

    def with_field(self, field: str) -> "DepthViews":
        """The same views' ``field`` (e.g. "intrinsics", (M, 3, 3) float32) by the same
        indexing, sharing this reader's decoded objects."""
        other = copy.copy(self)
        other.field = field
        return other

    def __getitem__(self, key):
        if isinstance(key, tuple):   # views[rows, ...]: the rows, then the rest on the result
            return self[key[0]][(slice(None),) * (not isinstance(key[0], (int, np.integer)))
                                + key[1:]]
        if isinstance(key, (int, np.integer)):
            return self.read([int(key) % len(self)], self.field)[0]
        if isinstance(key, slice):
            key = np.arange(len(self))[key]
        key = np.asarray(key)
        if key.dtype == bool:
            key = np.flatnonzero(key)
        return self.read(key, self.field)

    def __array__(self, dtype=None, copy=None):
        """Every view at once: what the streamed readers exist to avoid; kept so a small
        class still works with code that wants an array."""
        a = self.read(np.arange(len(self)), self.field)
        return a if dtype is None else a.astype(dtype)

    def has_intrinsics(self) -> bool:
        """Whether the blobs hold camera intrinsics (checked on the first object; a later one
        without them stops the sensor-noise cache build with the same advice)."""
        return len(self) == 0 or self.object_views(0, np.arange(1), "intrinsics") is not None


class ArrayViews(DepthViews):
    """``DepthViews`` over arrays already in memory (tests, small callers): the same readers
    for data that never came from a snapshot. ``view_object`` must be sorted."""

    def __init__(self, depth: np.ndarray, view_object: np.ndarray,
                 intrinsics: np.ndarray | None = None, n_objects: int | None = None):
        obj = np.asarray(view_object, dtype=np.int64)
        if len(obj) and (np.diff(obj) < 0).any():
            raise ValueError("ArrayViews needs views sorted by object")
        n = int(n_objects if n_objects is not None else (obj.max() + 1 if len(obj) else 0))
        d = np.asarray(depth)
        super().__init__(None, [str(i) for i in range(n)], np.bincount(obj, minlength=n),
                         d.shape[1:])
        self.depth, self.intrinsics = d, intrinsics

    def blob(self, obj: int) -> dict[str, np.ndarray]:
        a, b = self.starts[obj], self.starts[obj] + self.counts[obj]
        self.blobs_read += 1
        out = {"depth": self.depth[a:b]}
        if self.intrinsics is not None:
            out["intrinsics"] = np.asarray(self.intrinsics)[a:b]
        return out


def as_views(depth, view_object: np.ndarray, intrinsics=None) -> DepthViews:
    """``depth`` as a ``DepthViews``: itself, or arrays wrapped (``ArrayViews``)."""
    if isinstance(depth, DepthViews):
        return depth
    k = None if intrinsics is None or isinstance(intrinsics, DepthViews) else intrinsics
    return ArrayViews(depth, view_object, k)


@dataclass(frozen=True)
class Selection:
    """Rows of a ``DepthViews``: what a fit trains on, read through the loader."""
    views: DepthViews
    rows: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)


# ----------------------------------------------------------------------------- in-order streaming

class _ObjectChunks(Dataset):
    """Item i: the preprocessed views of group i of (object, local indices) pieces."""

    def __init__(self, views: DepthViews, groups: list[list[tuple[int, np.ndarray]]], prep):
        self.views, self.groups, self.prep = views, groups, prep

    def __len__(self) -> int:
        return len(self.groups)

    def __getitem__(self, i: int):
        group = self.groups[i]
        depth = np.concatenate([self.views.object_views(o, loc) for o, loc in group])
        if not getattr(self.prep, "needs_intrinsics", False):
            return self.prep(depth)
        ks = [self.views.object_views(o, loc, "intrinsics") for o, loc in group]
        if any(k is None for k in ks):
            bad = next(self.views.object_ids[o] for (o, _), k in zip(group, ks) if k is None)
            raise ValueError(f"{self.prep.missing} (object {bad})")
        return self.prep(depth, np.concatenate(ks))


def _groups(views: DepthViews, rows: np.ndarray, chunk: int) -> list[list[tuple[int, np.ndarray]]]:
    """``rows`` (in order) cut into pieces of one object each, grouped into about ``chunk``
    views a group without splitting a run of one object's rows more than needed."""
    objs = views.object_of(rows)
    cuts = np.flatnonzero(np.r_[True, (objs[1:] != objs[:-1]) | (np.diff(rows) != 1), True])
    groups, cur, size = [], [], 0
    for a, b in zip(cuts[:-1], cuts[1:]):
        for s in range(a, b, chunk):
            e = min(b, s + chunk)
            cur.append((int(objs[s]), rows[s:e] - views.starts[objs[s]]))
            size += e - s
            if size >= chunk:
                groups.append(cur)
                cur, size = [], 0
    return groups + ([cur] if cur else [])


class Preprocess:
    """``preprocess_depth`` with fixed settings, as a picklable callable for workers."""

    def __init__(self, size: int = 64, margin: float = 0.05, depth_scale: float = 0.5):
        self.size, self.margin, self.depth_scale = size, margin, depth_scale

    def __call__(self, depth: np.ndarray) -> np.ndarray:
        from training.object.preprocess import preprocess_depth
        return preprocess_depth(depth, self.size, self.margin, self.depth_scale)


def _own_generator() -> torch.Generator:
    """A ``DataLoader``'s own generator: without one, each iterator draws its workers' seed
    from torch's global generator, and a streamed fit would initialise its network from a
    different random state than the same fit in memory."""
    return torch.Generator().manual_seed(0)


def _as_is(item):
    return item


def stream_inputs(views: DepthViews, prep, rows: np.ndarray | None = None, batch: int = 256,
                  workers: int = 0) -> Iterator[np.ndarray]:
    """``prep(depth)`` of the views at ``rows`` (default all), in order, yielded ``batch`` at a
    time (the last may be short). Objects are read and preprocessed in ``workers`` processes;
    at most a few chunks are in flight, so memory is bounded whatever the class's size."""
    rows = np.arange(len(views)) if rows is None else np.asarray(rows, dtype=np.int64)
    if not len(rows):
        return
    loader = DataLoader(_ObjectChunks(views, _groups(views, rows, batch), prep), batch_size=None,
                        collate_fn=_as_is, num_workers=workers, generator=_own_generator(),
                        prefetch_factor=2 if workers else None)
    pending, have = [], 0
    for x in loader:
        pending.append(x)
        have += len(x)
        while have >= batch:
            cat = np.concatenate(pending) if len(pending) > 1 else pending[0]
            yield cat[:batch]
            rest = cat[batch:]
            pending, have = ([rest] if len(rest) else []), len(rest)
    if have:
        yield np.concatenate(pending)


# ----------------------------------------------------------------------------- the training cache

@dataclass(frozen=True)
class Preprocessing:
    """How views become network inputs: ``training.object.preprocess`` settings, the sensor
    noise (a name from ``training.object.sensor``, or "none") and the occlusion
    (``training.object.occlusion``: the largest share of a silhouette cut, 0 for none)."""
    size: int = 64
    margin: float = 0.05
    depth_scale: float = 0.5
    sensor_noise: str = "none"
    seed: int = 0
    occlusion: float = 0.0

    @classmethod
    def of(cls, config) -> "Preprocessing":
        """Those settings of an ``HBEONetConfig`` (any object with its fields)."""
        return cls(config.image_size, config.margin, config.depth_scale,
                   getattr(config, "sensor_noise", "none"), getattr(config, "seed", 0),
                   getattr(config, "occlusion", 0.0))

    @property
    def noisy(self) -> bool:
        return self.sensor_noise != "none"

    @property
    def raw(self) -> bool:
        """Whether batches are made from the raw views (changed per batch, then cropped)."""
        return self.noisy or self.occlusion > 0


class ViewCache:
    """The views ``rows`` of ``views``, decoded and cropped once into a temporary file in
    ``folder``, read back a batch at a time. Position p is row ``rows[p]``.

    ``batch(positions, epoch, index)`` gives the (n, 2, S, S) float32 inputs (normalised crops;
    with sensor noise, the raw views corrupted with ``batch_rng(seed, epoch, index)`` and
    preprocessed, as ``fit_hbeonet`` always drew them; with occlusion, some cut by
    ``training.object.occlusion``) and how many fell back to clean views.
    The file is deleted by ``close`` (or when the object is collected)."""

    def __init__(self, views: DepthViews, rows: np.ndarray, prep: Preprocessing,
                 folder: str | os.PathLike | None = None, workers: int = 0,
                 missing_intrinsics: str = "the depth-view blobs lack camera intrinsics"):
        self.prep, self.rows = prep, np.asarray(rows, dtype=np.int64)
        self.n = len(self.rows)
        h, w = views.image_shape
        self.record = np.dtype([("depth", "<f2", (h, w)), ("k", "<f4", (3, 3))]) if prep.raw \
            else np.dtype([("crop", "<f2", (prep.size, prep.size)), ("median", "<f4")])
        folder = Path(folder) if folder else Path(tempfile.gettempdir())
        folder.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=".views-", suffix=".bin", dir=folder)
        self.path, self._fd, self._pid = Path(name), None, None
        try:
            with os.fdopen(fd, "wb") as f:
                for part in stream_inputs(views, _Recorder(prep, self.record, missing_intrinsics),
                                          self.rows, 256, workers):
                    f.write(part.tobytes())
        except BaseException:
            self.path.unlink(missing_ok=True)
            raise

    def __len__(self) -> int:
        return self.n

    def _file(self) -> int:
        if self._fd is None or self._pid != os.getpid():  # one descriptor per process
            self._fd, self._pid = os.open(self.path, os.O_RDONLY), os.getpid()
        return self._fd

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_fd": None, "_pid": None}

    def records(self, positions) -> np.ndarray:
        """The stored records at ``positions``, in that order; consecutive ones in one read."""
        pos = np.asarray(positions, dtype=np.int64).reshape(-1)
        if len(pos) and (pos.min() < 0 or pos.max() >= self.n):
            raise IndexError(f"cache positions must be in [0, {self.n})")
        order = np.argsort(pos, kind="stable")
        srt = pos[order]
        out = np.empty(len(pos), self.record)
        size, fd = self.record.itemsize, self._file()
        cuts = np.flatnonzero(np.r_[True, np.diff(srt) != 1, True])
        got = []
        for a, b in zip(cuts[:-1], cuts[1:]):
            data = os.pread(fd, size * int(b - a), int(srt[a]) * size)
            if len(data) != size * (b - a):
                raise OSError(f"{self.path}: short read (the view cache was truncated)")
            got.append(np.frombuffer(data, self.record))
        out[order] = np.concatenate(got) if got else out[:0]
        return out

    def batch(self, positions, epoch: int = 0, index: int = 0) -> tuple[np.ndarray, int]:
        rec = self.records(positions)
        p = self.prep
        if not p.raw:
            from training.object.preprocess import normalise_crops
            return normalise_crops(rec["crop"], rec["median"], p.depth_scale), 0
        from training.object.sensor import batch_rng, noisy_inputs, sensor_params
        rng = batch_rng(p.seed, epoch, index)
        if not p.noisy:
            from training.object.occlusion import occluded_inputs
            return occluded_inputs(rec["depth"], p.occlusion, rng, p.size, p.margin,
                                   p.depth_scale)
        return noisy_inputs(rec["depth"], rec["k"], sensor_params(p.sensor_noise), rng,
                            p.size, p.margin, p.depth_scale, p.occlusion)

    def close(self) -> None:
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)
        self._fd = None
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> "ViewCache":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Recorder:
    """Views of one object -> cache records (a picklable callable, for worker processes)."""

    def __init__(self, prep: Preprocessing, record: np.dtype, missing: str):
        self.prep, self.record, self.missing = prep, record, missing
        self.needs_intrinsics = prep.noisy   # the sensor model projects; a cut does not

    def __call__(self, depth: np.ndarray, intrinsics: np.ndarray | None = None) -> np.ndarray:
        out = np.empty(len(depth), self.record)
        if self.prep.raw:
            out["depth"] = depth
            out["k"] = intrinsics if intrinsics is not None else np.nan
        else:
            from training.object.preprocess import crop_depth
            crops, out["median"] = crop_depth(depth, self.prep.size, self.prep.margin)
            out["crop"] = crops
        return out


# ----------------------------------------------------------------------------- batches

class _Batches(Dataset):
    """Item (epoch, index, positions) -> (inputs, fallbacks) made by a ``ViewCache``."""

    def __init__(self, cache: ViewCache):
        self.cache = cache

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, item):
        epoch, index, positions = item
        x, fell = self.cache.batch(positions, epoch, index)
        return torch.from_numpy(x), fell, torch.from_numpy(np.asarray(positions))


class _Plan(torch.utils.data.Sampler):
    """The (epoch, index, positions) items of the epoch set by ``set``."""

    def __init__(self):
        self.items: list = []

    def set(self, items: list) -> None:
        self.items = items

    def __iter__(self):
        return iter(self.items)

    def __len__(self) -> int:
        return len(self.items)


class BatchLoader:
    """Batches of a ``ViewCache`` through one ``DataLoader`` (workers kept across epochs):
    ``epoch(e, batches)`` yields (inputs, fallbacks, positions) for each list of positions,
    in order; inputs pinned when they are going to a CUDA device."""

    def __init__(self, cache: ViewCache, workers: int = 0, pin: bool = False):
        self.plan = _Plan()
        self.loader = DataLoader(_Batches(cache), batch_size=None, sampler=self.plan,
                                 num_workers=workers, pin_memory=pin,
                                 persistent_workers=workers > 0, generator=_own_generator(),
                                 prefetch_factor=4 if workers else None)

    def epoch(self, epoch: int, batches: list[np.ndarray]):
        self.plan.set([(epoch, i, b) for i, b in enumerate(batches)])
        yield from self.loader


def rank_share(positions: np.ndarray, rank: int, world: int) -> np.ndarray:
    """Rank ``rank``'s part of a global batch: every ``world``-th position from its own, as
    ``DistributedSampler`` strides. The parts of all ranks together are the global batch."""
    return np.asarray(positions)[rank::world]


class CachedInputs:
    """A ``ViewCache`` as the monolithic baseline's image inputs (``GroundingData.inputs``):
    ``inputs[positions]`` is the (n, 2, S, S) float32 tensor of those views, read and
    normalised per batch, so no split's images are resident."""

    def __init__(self, cache: ViewCache):
        self.cache = cache
        self.shape = (len(cache), 2, cache.prep.size, cache.prep.size)

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, positions) -> torch.Tensor:
        return torch.from_numpy(self.cache.batch(np.asarray(positions).reshape(-1))[0])
