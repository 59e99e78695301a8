"""HBEONet: one depth image -> the object's BEO coefficients (Burchfiel & Konidaris 2018).

The target for a view is the projection of the object's *full* voxel grid onto its class's BEO
subspace, so every view of an object regresses to the same point: the embedding the language
grounding uses is viewpoint invariant even though each image shows only part of the object.

Training is a plain loop (nanoGPT style): Adam on the MSE of centred, uniformly scaled
targets, early stopping on dev MSE, best weights kept. Standardisation lives in the model's
buffers, so ``model(x)`` and :func:`predict` answer in BEO coefficient units and a checkpoint
is self-contained. An optional auxiliary head regresses the viewpoint (sin/cos azimuth,
elevation); knowing where the camera was is what lets the network "fill in" the unseen side.
"""
from __future__ import annotations

import contextlib
import copy
import math
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dataset.core.progress import Progress
from training.config import HBEONetConfig
from training.object.preprocess import N_CHANNELS, preprocess_depth, preprocess_many

__all__ = ["HBEONet", "HBEONetConfig", "fit_hbeonet", "predict", "mirror_averaged", "save_model",
           "load_model", "attribute_metric", "metric_basis", "encode_views"]

FORMAT = "hbeonet/1"


def resolve_device(device: str = "auto") -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" \
        else torch.device(device)


def encode_views(views: np.ndarray) -> np.ndarray:
    """(N, 2) azimuth, elevation in degrees (the store's ``views`` table) -> (N, 3) targets.

    sin/cos because azimuth wraps around (359 deg is next to 0 deg); elevation in radians.
    """
    v = np.radians(np.asarray(views, dtype=np.float64))
    if v.ndim != 2 or v.shape[1] != 2:
        raise ValueError(f"views must be (N, 2) azimuth, elevation in degrees, got {v.shape}")
    return np.stack([np.sin(v[:, 0]), np.cos(v[:, 0]), v[:, 1]], axis=1).astype(np.float32)


class HBEONet(nn.Module):
    """Conv-BN-ReLU-maxpool stages, then fully connected layers, then k coefficients."""

    def __init__(self, config: HBEONetConfig, n_outputs: int):
        super().__init__()
        c = config
        if c.image_size % 2 ** len(c.conv_widths):
            raise ValueError(f"image_size {c.image_size} must be divisible by "
                             f"2**{len(c.conv_widths)} (one 2x pool per conv stage)")
        self.config, self.n_outputs = c, int(n_outputs)
        layers, width = [], N_CHANNELS
        for w in c.conv_widths:
            layers += [nn.Conv2d(width, w, 3, padding=1, bias=False), nn.BatchNorm2d(w),
                       nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            width = w
        self.conv = nn.Sequential(*layers)
        # flatten (not global pooling): where the surface is in the crop *is* the shape
        width *= (c.image_size // 2 ** len(c.conv_widths)) ** 2
        fc = []
        for f in c.fc_sizes:
            act = nn.LeakyReLU(c.fc_slope, inplace=True) if c.fc_slope else nn.ReLU(inplace=True)
            fc += [nn.Linear(width, f), act, nn.Dropout(c.dropout)]
            width = f
        self.fc = nn.Sequential(*fc)
        self.coef_head = nn.Linear(width, self.n_outputs)
        self.view_head = nn.Linear(width, 3) if c.view_loss_weight > 0 else None
        self.register_buffer("target_mean", torch.zeros(self.n_outputs))
        self.register_buffer("target_std", torch.ones(self.n_outputs))
        # Maps the basis the loss was taken in back to BEO coefficients (identity unless
        # trained with a ``target_metric``; the product with the identity is exact).
        self.register_buffer("output_basis", torch.eye(self.n_outputs))

    def forward_standardized(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Standardised coefficients (what the loss sees) and the viewpoint head's output."""
        h = self.fc(self.conv(x).flatten(1))
        return self.coef_head(h), (self.view_head(h) if self.view_head is not None else None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._coefficients(self.forward_standardized(x)[0])

    def _coefficients(self, standardized: torch.Tensor) -> torch.Tensor:
        return (standardized * self.target_std + self.target_mean) @ self.output_basis

    def forward_features(self, x: torch.Tensor, layers: Sequence[int] | None = None
                         ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """BEO coefficients (as ``forward``) and, from the same pass, the features of each of
        ``layers`` (indices into the full list, negative ones from its end; default all of
        it, in order): after every conv stage the per-channel mean and standard deviation over
        the image, then the penultimate features ``h`` the coefficient head reads.

        Why one pass: the query's familiarity score (``evaluation.familiarity``) reads a conv
        stage's features, and running the network a second time for them made a query cost
        five times its forward passes (issue 40); why ``layers``: the query needs one stage,
        and the spread of the first, largest stages costs as much as the convolutions."""
        n = len(self.config.conv_widths) + 1
        order = list(range(n)) if layers is None else [int(i) % n for i in layers]
        wanted, found, stage, h = set(order), {}, 0, x
        for module in self.conv:
            h = module(h)
            if isinstance(module, nn.MaxPool2d):   # the end of a conv stage
                if stage in wanted:
                    found[stage] = torch.cat([h.mean((2, 3)), h.flatten(2).std(2)], 1)
                stage += 1
        h = self.fc(h.flatten(1))
        found[n - 1] = h
        return self._coefficients(self.coef_head(h)), [found[i] for i in order]


def _as_input(images: np.ndarray, config: HBEONetConfig) -> torch.Tensor:
    """Raw depth (H, W) / (N, H, W) is preprocessed; an (N, 2, S, S) array is taken as is."""
    a = np.asarray(images)
    if a.ndim == 4:
        want = (N_CHANNELS, config.image_size, config.image_size)
        if a.shape[1:] != want:
            raise ValueError(f"preprocessed images must be (N, {', '.join(map(str, want))}), "
                             f"got {a.shape}")
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    return torch.from_numpy(preprocess_depth(a, config.image_size, config.margin,
                                             config.depth_scale))


#: Per-view targets up to this many floats are expanded and standardised exactly as arrays
#: given per view (bit-identical fits); above it they stay per object, standardised with
#: view-weighted statistics in float64 (equal to ~1e-7), since 300 coefficients per view of
#: the paper's 1.4M car training views would be 1.7 GB per copy.
RESIDENT_TARGETS = 32 << 20


@dataclass(frozen=True)
class ObjectTargets:
    """Targets given per object: view i's target is ``values[rows[i]]`` (``fit_hbeonet``)."""
    values: np.ndarray   # (n_objects, k)
    rows: np.ndarray     # (n_views,) index into values

    def __len__(self) -> int:
        return len(self.rows)


def _unpack_targets(targets) -> tuple[np.ndarray, np.ndarray | None]:
    """(values, rows): rows None for per-view targets, or per-object ones small enough to
    expand (``RESIDENT_TARGETS``)."""
    if not isinstance(targets, ObjectTargets):
        return np.asarray(targets, dtype=np.float32), None
    values = np.asarray(targets.values, dtype=np.float32)
    rows = np.asarray(targets.rows, dtype=np.int64)
    if values.ndim == 2 and len(rows) * values.shape[1] <= RESIDENT_TARGETS:
        return values[rows], None
    return values, rows


@contextlib.contextmanager
def _reproducible(config: HBEONetConfig):
    """Seed everything and ask for deterministic kernels, restoring global torch state after."""
    saved = (torch.are_deterministic_algorithms_enabled(),
             torch.is_deterministic_algorithms_warn_only_enabled(),
             torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic,
             torch.get_num_threads())
    try:
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = False, True
        if config.num_threads > 0:
            torch.set_num_threads(config.num_threads)
        yield
    finally:
        torch.use_deterministic_algorithms(saved[0], warn_only=saved[1])
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = saved[2:4]
        torch.set_num_threads(saved[4])


def fit_hbeonet(config: HBEONetConfig, train_images, train_targets: np.ndarray,
                dev_images=None, dev_targets: np.ndarray | None = None,
                train_views: np.ndarray | None = None, dev_views: np.ndarray | None = None,
                log: Callable[[str], None] | None = print, meta: dict | None = None,
                desc: str = "HBEONet", target_metric: np.ndarray | None = None,
                train_intrinsics: np.ndarray | None = None, dev_intrinsics: np.ndarray | None = None,
                cache_dir: str | os.PathLike | None = None,
                ) -> tuple[HBEONet, dict]:
    """Train HBEONet; returns the model with the best dev weights restored, and the history.

    Images are raw depth (preprocessed here) or already preprocessed (N, 2, S, S), or a
    ``training.loader.Selection`` (views of a snapshot, streamed: decoded and cropped once into
    a view cache in ``cache_dir``, each batch read and normalised, or corrupted, in
    ``DataLoader`` workers; the batches are those the arrays would give). Targets are (N, k)
    BEO coefficients; views are (N, 2) azimuth/elevation in degrees, needed iff
    ``config.view_loss_weight > 0`` (``dev_views`` is accepted for symmetry; early stopping
    watches the coefficient MSE only, the quantity the embedding is for). Without a dev set
    training runs ``max_epochs`` and keeps the last weights. ``meta`` goes into checkpoints.

    ``target_metric`` (k, k), symmetric positive definite, makes the loss the squared error in
    that metric, (y_hat - y)^T G (y_hat - y), instead of the plain one (G = I): the network is
    trained on targets in the basis L = G^(1/2) and the model maps its output back with L^-1,
    so ``model(x)`` still answers in BEO coefficients. (:func:`attribute_metric` builds one.)

    ``config.sensor_noise`` other than "none" trains on raw depth corrupted per batch like that
    sensor's (``training.object.sensor``: fresh noise per epoch and batch, seeded; dev views
    corrupted once); it needs raw (N, H, W) images and their (N, 3, 3) ``*_intrinsics`` (a
    ``Selection`` reads them from its blobs). ``config.occlusion`` > 0 cuts part of the
    silhouette of half the views the same way (``training.object.occlusion``; raw images, no
    intrinsics needed).

    Under ``torchrun`` (``torch.distributed`` initialised with more than one process) the
    model is wrapped in ``DistributedDataParallel`` and each rank trains on its share of every
    global batch (``training.loader.rank_share``); losses are summed over the ranks, so the
    history is the global one, and every rank ends with the same weights.
    """
    c, log = config, (log or (lambda _: None))
    device = resolve_device(c.device)
    y_tr, tr_rows = _unpack_targets(train_targets)
    if y_tr.ndim != 2:
        raise ValueError(f"train_targets must be (N, k), got {y_tr.shape}")
    basis = inverse = None
    if target_metric is not None:
        basis, inverse = metric_basis(target_metric, y_tr.shape[1])
        y_tr = (y_tr @ basis).astype(np.float32)
    use_views = c.view_loss_weight > 0
    if use_views and train_views is None:
        raise ValueError("view_loss_weight > 0 needs train_views (N, 2)")
    has_dev = dev_images is not None and dev_targets is not None
    rank, world = _world()

    with _reproducible(c), contextlib.ExitStack() as stack:
        train = stack.enter_context(_source(c, device, train_images, train_intrinsics,
                                            cache_dir, "training"))
        z_tr, mean, std = _standardised(y_tr, len(train), tr_rows)
        z_tr = _Targets(z_tr, tr_rows, device)
        v_tr = torch.from_numpy(encode_views(train_views)).to(device) if use_views else None
        if has_dev:
            dev_src = stack.enter_context(_source(c, device, dev_images, dev_intrinsics,
                                                  cache_dir, "dev"))
            y_dev, dv_rows = _unpack_targets(dev_targets)
            n_dev = len(dev_src) if dv_rows is None else len(dv_rows)
            if n_dev != len(dev_src) or y_dev.ndim != 2 or y_dev.shape[1] != y_tr.shape[1]:
                raise ValueError(f"dev_targets must be ({len(dev_src)}, {y_tr.shape[1]}), "
                                 f"got {y_dev.shape}")
            if basis is not None:
                y_dev = (y_dev @ basis).astype(np.float32)
            z_dev = _Targets(torch.from_numpy((y_dev - mean) / std), dv_rows, device)

        model = HBEONet(c, y_tr.shape[1]).to(device)
        model.target_mean.copy_(torch.from_numpy(mean))
        model.target_std.copy_(torch.from_numpy(std))
        if inverse is not None:
            model.output_basis.copy_(torch.from_numpy(inverse))
        step = _Standardized(model)
        if world > 1:
            from torch.nn.parallel import DistributedDataParallel
            if device.type == "cuda":  # SyncBatchNorm is GPU-only: on CPUs BN sees rank batches
                step = nn.SyncBatchNorm.convert_sync_batchnorm(step)
            step = DistributedDataParallel(step, device_ids=[device.index or 0]
                                           if device.type == "cuda" else None)
        opt = torch.optim.Adam(model.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        gen = torch.Generator().manual_seed(c.seed)  # shuffling independent of other RNG use
        n = len(train)
        history = {"train_loss": [], "dev_loss": [], "seconds": [], "best_epoch": -1,
                   "best_dev_loss": math.inf, "stopped_early": False}
        best_state, bad_epochs = None, 0

        # One bar per fit on a terminal; plain lines at a bounded rate in a log file.
        # the epochs the fit can run: a step budget may end it sooner (and the bar's ETA with it)
        epochs = c.max_epochs if not c.max_steps else \
            min(c.max_epochs, math.ceil(c.max_steps / max(1, math.ceil(n / c.batch_size))))
        bar = Progress(epochs, desc, "epoch", enabled=c.progress and rank == 0)
        history["steps"] = 0
        for epoch in range(c.max_epochs):
            t0 = time.perf_counter()
            perm = torch.randperm(n, generator=gen)
            batches = [perm[i:i + c.batch_size].numpy() for i in range(0, n, c.batch_size)]
            if c.max_steps:   # the step budget (config.max_steps): the last epoch may end early
                batches = batches[:c.max_steps - history["steps"]]
            history["steps"] += len(batches)
            seen = sum(len(b) for b in batches)
            if world > 1:
                from training.loader import rank_share
                batches = [rank_share(b, rank, world) for b in batches]
            epoch_loss = _train_epoch(step, opt, train, z_tr, v_tr, batches, c, epoch, device) / seen
            history["train_loss"].append(epoch_loss)
            dev = _dev_loss(model, dev_src, z_dev, 4 * c.batch_size, device) if has_dev \
                else math.nan
            history["dev_loss"].append(dev)
            history["seconds"].append(time.perf_counter() - t0)
            log(f"epoch {epoch}: train {epoch_loss:.4f}  dev {dev:.4f}  "
                f"({history['seconds'][-1]:.1f}s)")
            bar.update(train=epoch_loss, dev=dev)

            budget_spent = bool(c.max_steps) and history["steps"] >= c.max_steps
            if not has_dev:
                if budget_spent:
                    break
                continue
            if dev < history["best_dev_loss"]:
                history["best_epoch"], history["best_dev_loss"], bad_epochs = epoch, dev, 0
                best_state = copy.deepcopy(model.state_dict())
                if c.checkpoint_path and rank == 0:
                    save_model(c.checkpoint_path, model, {**(meta or {}), "epoch": epoch,
                                                          "dev_loss": dev})
            else:
                bad_epochs += 1
                if bad_epochs >= c.patience:
                    history["stopped_early"] = True
                    log(f"early stop at epoch {epoch}: no dev improvement for {c.patience} "
                        f"epochs (best {history['best_dev_loss']:.4f} at epoch "
                        f"{history['best_epoch']})")
                    break
            if budget_spent:
                log(f"step budget spent: {history['steps']} steps ({c.max_steps} allowed)")
                break

        bar.close(f"early stop, best epoch {history['best_epoch']}" if history["stopped_early"]
                  else "")
        if c.sensor_noise != "none":
            history["sensor_fallbacks"] = _all_sum(train.fallbacks + (
                dev_src.fallbacks if has_dev else 0))
        if best_state is not None:
            model.load_state_dict(best_state)
        elif c.checkpoint_path and rank == 0:
            save_model(c.checkpoint_path, model, {**(meta or {}), "epoch": epoch})
    model.eval()
    return model, history


class _Standardized(nn.Module):
    """``model.forward_standardized`` as a module's ``forward``: what DistributedDataParallel
    wraps, since it synchronises gradients only of calls that go through ``forward``."""

    def __init__(self, model: HBEONet):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor):
        return self.model.forward_standardized(x)


def _world() -> tuple[int, int]:
    """(rank, world size) of an initialised ``torch.distributed`` group; (0, 1) without."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _all_sum(value: float) -> float:
    """``value`` summed over the ranks (itself in one process)."""
    if _world()[1] == 1:
        return value
    import torch.distributed as dist
    t = torch.tensor([float(value)], dtype=torch.float64)
    dist.all_reduce(t)
    return t.item()


class _Targets:
    """Standardised targets on the device, per view or per object (``rows``: view -> object);
    ``targets[idx]`` are the views' targets."""

    def __init__(self, z: torch.Tensor, rows: np.ndarray | None, device):
        self.z = z.to(device)
        self.rows = None if rows is None else torch.from_numpy(rows).to(device)
        self.n = len(z) if rows is None else len(rows)

    def __getitem__(self, idx: torch.Tensor) -> torch.Tensor:
        return self.z[idx] if self.rows is None else self.z[self.rows[idx]]

    def numel(self) -> int:
        return self.n * self.z.shape[1]


def _standardised(y: np.ndarray, n: int, rows: np.ndarray | None = None):
    """(standardised targets, mean, std) of the training set (``y`` per view, or per object
    with ``rows`` mapping views to objects: statistics weighted by each object's views).

    One scale for every coefficient, not one each: W' is orthonormal, so the squared error in
    coefficient units *is* the squared voxel reconstruction error, and per-coefficient scaling
    would make the network spend itself on the near-noise trailing components."""
    if n != (len(y) if rows is None else len(rows)):
        raise ValueError(f"{n} train images but {len(y) if rows is None else len(rows)} targets")
    if rows is None:
        mean = y.mean(axis=0)
        var = y.var(axis=0)
    else:
        w = np.bincount(rows, minlength=len(y)).astype(np.float64) / len(rows)
        mean64 = w @ y.astype(np.float64)
        var = w @ (y.astype(np.float64) - mean64) ** 2
        mean = mean64.astype(np.float32)
    scale = float(np.sqrt(var.mean()))
    std = np.full(y.shape[1], scale if scale > 1e-8 else 1.0, dtype=np.float32)
    return torch.from_numpy((y - mean) / std), mean, std


class _MemorySource:
    """Inputs already in memory: preprocessed once, whole, on the device (or raw views that a
    sensor corrupts per batch)."""

    def __init__(self, c: HBEONetConfig, device, images, intrinsics, what: str):
        self.c, self.device, self.what = c, device, what
        self.sensor = _sensor_inputs(c, device, images, intrinsics, what)
        if self.sensor is None:
            self.x = _as_input(images, c).to(device)
        else:   # dev views corrupted once; training views per batch
            self.x = self.sensor.dev() if what == "dev" else None
        self.n = len(self.x) if self.x is not None else len(self.sensor.images)

    @property
    def fallbacks(self) -> int:
        return self.sensor.fallbacks if self.sensor is not None else 0

    def __len__(self) -> int:
        return self.n

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def batches(self, epoch: int, batches: list[np.ndarray]):
        make = self.sensor.epoch(epoch) if self.sensor is not None and self.x is None else None
        for b, rows in enumerate(batches):
            idx = torch.from_numpy(np.asarray(rows, dtype=np.int64)).to(self.device)
            yield (self.x[idx] if make is None else make(b, idx)), idx


class _StreamSource:
    """Inputs streamed from a snapshot's views (``training.loader``): a view cache built once,
    batches made in ``DataLoader`` workers, pinned and copied asynchronously to a GPU."""

    def __init__(self, c: HBEONetConfig, device, selection, cache_dir, what: str):
        from training.loader import BatchLoader, Preprocessing, ViewCache, loader_workers
        workers = loader_workers(device)
        self.device = device
        self.cache = ViewCache(selection.views, selection.rows, Preprocessing.of(c), cache_dir,
                               workers, missing_intrinsics=f"hbeonet.sensor_noise "
                               f"{c.sensor_noise!r}: the {what} views' blobs lack camera "
                               f"intrinsics; re-render and snapshot again")
        self.loader = BatchLoader(self.cache, workers, pin=device.type == "cuda")
        self.fallbacks = 0

    def __len__(self) -> int:
        return len(self.cache)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.cache.close()

    def batches(self, epoch: int, batches: list[np.ndarray]):
        for x, fell, pos in self.loader.epoch(epoch, batches):
            self.fallbacks += int(fell)
            yield (x.to(self.device, non_blocking=True),
                   pos.to(self.device, non_blocking=True))


def _source(c: HBEONetConfig, device, images, intrinsics, cache_dir, what: str):
    from training.loader import Selection
    if isinstance(images, Selection):
        return _StreamSource(c, device, images, cache_dir, what)
    return _MemorySource(c, device, images, intrinsics, what)


@torch.no_grad()
def _dev_loss(model: HBEONet, source, z: "_Targets", batch_size: int, device) -> float:
    """Mean squared standardised error over the dev views, read ``batch_size`` at a time in
    order; under torchrun each rank scores its share and the sums are added."""
    model.eval()
    rank, world = _world()
    n = len(source)
    chunks = [np.arange(i, min(n, i + batch_size))[rank::world] for i in range(0, n, batch_size)]
    from training.object.sensor import DEV_EPOCH
    total = 0.0
    for x, idx in source.batches(DEV_EPOCH, chunks):
        if len(idx):
            pred, _ = model.forward_standardized(x)
            total += F.mse_loss(pred, z[idx], reduction="sum").item()
    return _all_sum(total) / z.numel()


class _SensorInputs:
    """Sensor-like or occluded inputs of one fit (``config.sensor_noise``,
    ``config.occlusion``): made per batch for training, once for dev; counts the images that
    fell back to their clean view."""

    def __init__(self, c: HBEONetConfig, device, images: np.ndarray, intrinsics, what="training"):
        from training.object.sensor import check_intrinsics, sensor_params
        self.c, self.device, self.fallbacks = c, device, 0
        self.noisy = c.sensor_noise != "none"
        self.params = sensor_params(c.sensor_noise) if self.noisy else None
        self.images = np.asarray(images)
        if self.images.ndim != 3:
            name = (f"hbeonet.sensor_noise {c.sensor_noise!r} corrupts" if self.noisy else
                    f"hbeonet.occlusion {c.occlusion:g} cuts")
            raise ValueError(f"{name} raw depth: "
                             f"{'train' if what == 'training' else what} images must be "
                             f"(N, H, W), got {self.images.shape}")
        self.intrinsics = check_intrinsics(intrinsics, len(self.images), what) if self.noisy \
            else np.full((len(self.images), 3, 3), np.nan)

    def _make(self, images, intrinsics, rng) -> torch.Tensor:
        c = self.c
        if self.noisy:
            from training.object.sensor import noisy_inputs
            x, fell = noisy_inputs(images, intrinsics, self.params, rng, c.image_size, c.margin,
                                   c.depth_scale, c.occlusion)
        else:
            from training.object.occlusion import occluded_inputs
            x, fell = occluded_inputs(images, c.occlusion, rng, c.image_size, c.margin,
                                      c.depth_scale)
        self.fallbacks += fell
        return torch.from_numpy(x).to(self.device)

    def epoch(self, epoch: int) -> Callable[[int, torch.Tensor], torch.Tensor]:
        from training.object.sensor import batch_rng

        def inputs(batch: int, idx: torch.Tensor) -> torch.Tensor:
            rows = idx.cpu().numpy()
            return self._make(self.images[rows], self.intrinsics[rows],
                              batch_rng(self.c.seed, epoch, batch))
        return inputs

    def dev(self) -> torch.Tensor:
        """The dev views changed once (the same every epoch, so dev losses compare)."""
        from training.object.sensor import DEV_EPOCH, batch_rng
        d, k = self.images, self.intrinsics
        step = 4 * self.c.batch_size
        return torch.cat([self._make(d[i:i + step], k[i:i + step],
                                     batch_rng(self.c.seed, DEV_EPOCH, i // step))
                          for i in range(0, len(d), step)])


def _sensor_inputs(c: HBEONetConfig, device, images, intrinsics, what="training"
                   ) -> _SensorInputs | None:
    changed = c.sensor_noise != "none" or c.occlusion > 0
    return _SensorInputs(c, device, images, intrinsics, what) if changed else None


def _train_epoch(step: nn.Module, opt, source, z: torch.Tensor, views, batches: list[np.ndarray],
                 c: HBEONetConfig, epoch: int, device) -> float:
    """One pass over the training set in ``batches`` (lists of rows); the summed loss (over
    every rank under torchrun). ``step`` is the model's ``_Standardized`` (maybe wrapped)."""
    step.train()
    total = 0.0
    for x, idx in source.batches(epoch, batches):
        pred, view = step(x)
        loss = F.mse_loss(pred, z[idx])
        if views is not None:
            loss = loss + c.view_loss_weight * F.mse_loss(view, views[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        total += loss.item() * len(idx)
    return _all_sum(total)


def metric_basis(metric: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(L, L^-1) with L = L^T and L @ L = ``metric``, for a symmetric positive definite (k, k)
    matrix; raises naming what is wrong otherwise."""
    g = np.asarray(metric, dtype=np.float64)
    if g.shape != (k, k):
        raise ValueError(f"target_metric must be ({k}, {k}), got {g.shape}")
    if not np.isfinite(g).all() or not np.allclose(g, g.T, rtol=1e-6, atol=1e-9):
        raise ValueError("target_metric must be finite and symmetric")
    w, v = np.linalg.eigh((g + g.T) / 2)
    if w.min() <= 0:
        raise ValueError(f"target_metric must be positive definite (smallest eigenvalue {w.min():.3g})")
    return ((v * np.sqrt(w)) @ v.T).astype(np.float32), ((v / np.sqrt(w)) @ v.T).astype(np.float32)


def attribute_metric(coefficients: np.ndarray, ratings: np.ndarray, weight: float) -> np.ndarray:
    """G = I + lam M^T M, the metric :func:`fit_hbeonet` trains in when attributes matter.

    Why: the plain squared error is the voxel error (W' is orthonormal), and details a few
    voxels large carry attributes a sentence names (a car's roof light, how boxy its body is)
    while barely moving it. M (6, k) is a ridge regression from the coefficients to the
    attributes (``ratings``, e.g. mean ratings in [0, 1]; rows with a NaN are left out) on the
    objects given (the training split's), so M (y_hat - y) is the error in predicted
    attributes; lam is set so that, over these objects, the attribute term's variance is
    ``weight`` times the coefficients' total variance (weight 1: equal say)."""
    from sklearn.linear_model import RidgeCV
    c = np.asarray(coefficients, dtype=np.float64)
    r = np.asarray(ratings, dtype=np.float64)
    if c.ndim != 2 or r.ndim != 2 or len(c) != len(r):
        raise ValueError(f"need (N, k) coefficients and (N, a) ratings, got {c.shape}, {r.shape}")
    if weight < 0:
        raise ValueError(f"weight must be >= 0, got {weight}")
    keep = np.isfinite(r).all(axis=1)
    if keep.sum() < 3:
        raise ValueError(f"need at least 3 objects with every rating, got {int(keep.sum())}")
    c, r = c[keep], r[keep]
    mean, std = c.mean(axis=0), c.std(axis=0) + 1e-8
    ridge = RidgeCV(alphas=np.logspace(-2, 4, 13)).fit((c - mean) / std, r)
    # attributes from raw coefficients; (a, k) even for one attribute, where sklearn drops an axis
    m = np.reshape(ridge.coef_, (r.shape[1], -1)) / std
    spread = float((c @ m.T).var(axis=0).sum())
    lam = weight * float(c.var(axis=0).sum()) / spread if spread > 0 else 0.0
    return np.eye(c.shape[1]) + lam * m.T @ m


@torch.no_grad()
def predict(model: HBEONet, images, batch_size: int = 256, rows: np.ndarray | None = None
            ) -> np.ndarray:
    """(N, k) BEO coefficients for raw depth images or preprocessed (N, 2, S, S) inputs, or for
    the views ``rows`` (default all) of a ``training.loader.DepthViews``, streamed: objects are
    read and preprocessed in ``DataLoader`` workers ``batch_size`` views at a time, the same
    batches as for the arrays, so the same numbers."""
    from training.loader import DepthViews, Preprocess, loader_workers, stream_inputs
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    if isinstance(images, DepthViews):
        c = model.config
        pin = device.type == "cuda"
        n = len(images) if rows is None else len(rows)
        chunks = (torch.from_numpy(x) for x in stream_inputs(
            images, Preprocess(c.image_size, c.margin, c.depth_scale), rows, batch_size,
            loader_workers(device)))
        chunks = ((x.pin_memory() if pin else x).to(device, non_blocking=True) for x in chunks)
    else:
        inputs = _as_input(images if rows is None else np.asarray(images)[rows], model.config)
        n = len(inputs)
        chunks = (inputs[i:i + batch_size].to(device) for i in range(0, n, batch_size))
    # filled in place: 2M views x 300 coefficients are 2.4 GB, once (not chunks + a copy). The
    # array branch's generator reads ``inputs`` each time it is advanced: a loop variable of
    # that name once rebound it to the first chunk, and every row past the first batch stayed
    # unwritten (np.empty's leftovers: garbage, NaN, or an earlier array's numbers)
    out, at = np.empty((n, model.n_outputs), np.float32), 0
    for batch in chunks:
        got = model(batch).cpu().numpy()
        out[at:at + len(got)] = got
        at += len(got)
    if at != n:
        raise RuntimeError(f"predict: {at} of {n} rows computed")
    model.train(was_training)
    return out


def mirror_averaged(model: HBEONet, images, predictions: np.ndarray | None = None,
                    rows: np.ndarray | None = None) -> np.ndarray:
    """HBEONet's coefficients averaged over each image and its mirror image (the ``+mirror``
    switch of the evaluation and the query): the rows ``rows`` (default every image) of
    ``predictions`` (default ``predict(model, images)``), each averaged with the prediction for
    its left-right mirror image; other rows are returned as given.

    Why: a left-right symmetric object (most couches, cars and airplanes) mirrored is the same
    object seen from the mirrored azimuth, so the mirror image gives HBEONet a second look at
    the same coefficients (on amt-proxy-v1's dev trials with the attribute-weighted HBEONet:
    2-3% less coefficient error, +0.7 top-1 on average). An asymmetric object (an L-shaped
    sectional) is averaged with its mirror twin, so the switch is scored beside the plain
    rows rather than replacing them.

    ``images`` is raw depth (N, H, W) or a list of 2-D depth images of any sizes (a query's);
    the raw image is mirrored, then preprocessed, as a view rendered from the mirrored side."""
    def inputs(arrays):
        if not isinstance(arrays, list):
            return arrays
        c = model.config
        return preprocess_many(arrays, c.image_size, c.margin, c.depth_scale)

    from training.loader import DepthViews
    many = isinstance(images, (list, tuple))
    images = [np.asarray(d) for d in images] if many else \
        images if isinstance(images, DepthViews) else np.asarray(images)
    out = predict(model, inputs(images)) if predictions is None else \
        np.array(predictions, dtype=np.float32, copy=True)
    rows = np.arange(len(out)) if rows is None else np.unique(rows)
    if len(rows):
        flipped = [np.ascontiguousarray(images[r][..., ::-1]) for r in rows] if many else \
            np.ascontiguousarray(images[rows][..., ::-1])
        out[rows] = (out[rows] + predict(model, inputs(flipped))) / 2
    return out


def save_model(path: str | os.PathLike, model: HBEONet, meta: dict | None = None) -> None:
    """Self-contained checkpoint: weights, target mean/std, config and caller's ``meta``.

    Written to a temporary file and renamed, so a reader never sees half a checkpoint.
    ``meta`` must hold plain Python values (str, numbers, lists, dicts) for safe loading.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "config": asdict(model.config), "n_outputs": model.n_outputs,
               "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
               "target_mean": model.target_mean.cpu().tolist(),
               "target_std": model.target_std.cpu().tolist(), "meta": dict(meta or {})}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_model(path: str | os.PathLike, device: str = "auto") -> tuple[HBEONet, dict]:
    """Rebuild a saved HBEONet (eval mode, on ``device``) and return it with its meta."""
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not an {FORMAT} checkpoint (format={payload.get('format')})")
    known = {f.name for f in fields(HBEONetConfig)}
    cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in payload["config"].items()
           if k in known}
    cfg.setdefault("fc_slope", 0.0)  # checkpoints from before the setting used a plain ReLU
    model = HBEONet(HBEONetConfig(**cfg), payload["n_outputs"])
    state = dict(payload["state_dict"])
    state.setdefault("output_basis", model.output_basis)  # checkpoints from before the metric
    model.load_state_dict(state)
    return model.to(resolve_device(device)).eval(), payload["meta"]
