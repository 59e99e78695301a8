"""Data-parallel HBEONet with torch.distributed (issue 35.3): two CPU processes (gloo) against
one process on the same global batches, and a real ``torchrun`` of ``training.run``."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

SMALL = dict(image_size=16, conv_widths=(4, 8), fc_sizes=(16,), num_threads=1, progress=False,
             device="cpu", max_epochs=3, batch_size=16, patience=5)
REPO = Path(__file__).resolve().parents[1]


def _data(n: int = 64):
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:32, :32]
    depth = np.zeros((n, 32, 32), np.float32)
    targets = rng.normal(size=(n, 3)).astype(np.float32)
    for i in range(n):   # discs of varying size and depth: something to learn
        r = 5 + 4 * (targets[i, 0] > 0) + rng.integers(0, 3)
        depth[i][(yy - 16) ** 2 + (xx - 16) ** 2 < r * r] = 2.5 + 0.2 * targets[i, 1]
    return depth, targets


def _rank(rank: int, world: int, port: int, out: str) -> None:
    import torch.distributed as dist

    from training.config import HBEONetConfig
    from training.object.hbeonet import fit_hbeonet
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        depth, y = _data()
        model, hist = fit_hbeonet(HBEONetConfig(**SMALL), depth[:48], y[:48], depth[48:], y[48:],
                                  log=None)
        flat = torch.cat([p.detach().flatten() for p in model.parameters()])
        Path(out, f"rank{rank}.json").write_text(json.dumps(
            {"train": hist["train_loss"], "dev": hist["dev_loss"],
             "weights": flat.double().sum().item(), "first": flat[:5].tolist()}))
    finally:
        dist.destroy_process_group()


def _spawn(fn, *args) -> None:
    """``torch.multiprocessing.spawn`` of 2 ranks from a clean ``__main__``. Spawned children
    re-run the parent's ``__main__``, and after an AppTest in the same pytest process that is an
    app page (Streamlit's script runner installs the page as ``__main__``): the ranks then ran
    the Annotate page and died, in the full suite only."""
    import types
    main = sys.modules["__main__"]
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        torch.multiprocessing.spawn(fn, args=(2, _free_port(), *args), nprocs=2, join=True)
    finally:
        sys.modules["__main__"] = main


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_processes_train_like_one_on_the_same_global_batches(tmp_path):
    """Each rank takes every 2nd view of each global batch of 16 (DistributedSampler's
    striding), DDP averages the gradients: the global batches and the optimiser steps are the
    single process's. What differs: BatchNorm normalises each rank's 8 images by their own
    statistics (SyncBatchNorm is GPU-only), so losses agree within 2% (measured: 0.43% at most)
    rather than bit for bit. Every rank ends with the same weights (gradients synchronised)."""
    from training.config import HBEONetConfig
    from training.object.hbeonet import fit_hbeonet
    _spawn(_rank, str(tmp_path))
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r0 == r1   # same losses (summed over ranks) and the same weights on both ranks
    depth, y = _data()
    _, one = fit_hbeonet(HBEONetConfig(**SMALL), depth[:48], y[:48], depth[48:], y[48:], log=None)
    assert np.allclose(r0["train"], one["train_loss"], rtol=0.02)
    assert np.allclose(r0["dev"], one["dev_loss"], rtol=0.02)
    assert r0["train"][-1] < r0["train"][0]   # it learns


def test_torchrun_trains_a_run_and_rank_zero_writes_it(tiny_demo, tmp_path):
    """``torchrun --nproc-per-node 2 -m training.run``: one manifest, HBEONet and monolithic
    stage, the same kind of artefact a single process stores (weights, predictions for every
    view; the monolithic model)."""
    from dataset.core.store import Store
    from training import runs
    store = Store(shutil.copytree(tiny_demo[0].root, tmp_path / "store"))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
         "-m", "training.run", "--store", str(store.root), "--snapshot", "demo-v1",
         "--class", "couch", "--conditions", "partial", "--hbeonet.max-epochs", "2",
         "--joint.max-epochs", "1", "--monolithic.max-epochs", "1", "--no-eval"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    run = runs.open_run(store)
    stage = run.path("couch", runs.HBEONET)
    assert (stage / "stage.json").is_file() and run.hbeonet("couch") is not None
    data = run.class_data("couch")
    assert run.predictions("couch").shape[0] == len(data.depth)
    assert not list(stage.parent.glob(".tmp-*")) and not list(stage.rglob(".views*"))
    assert proc.stdout.count("stages reused") == 1   # rank 0 alone reports the run
    mono = run.path("couch", runs.mono_stage("all"))   # the data-parallel monolithic CNN
    assert (mono / "stage.json").is_file() and run.monolithic("couch") is not None
    assert not list(mono.parent.glob(".tmp-mono-*")) and not list(mono.rglob(".views*"))


def _stage_rank(rank: int, world: int, port: int, root: str) -> None:
    """Rank 1 comes late to a stage rank 0 builds alone, then both build a collective one."""
    import time
    from datetime import timedelta

    import torch.distributed as dist

    from training.stages import StageStore
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=timedelta(seconds=30))
    try:
        stages = StageStore(Path(root), log=lambda _: None)
        if rank == 1:
            time.sleep(3)   # rank 0 has built and stored stage "a" by the time rank 1 looks
        stages.run("couch", "a", {"k": 1}, lambda folder: {"built": True})

        def collective(folder):
            t = torch.ones(1) * (rank + 1)
            dist.all_reduce(t)
            return {"sum": float(t)}
        b = stages.run("couch", "b", {"k": 2}, collective, collective=True)
        Path(root, f"rank{rank}.json").write_text(json.dumps(b.info))
    finally:
        dist.destroy_process_group()


def test_a_late_rank_follows_rank_zero_on_whether_a_stage_is_stored(tmp_path):
    """Regression: each rank looked at the disk for itself, so a rank that arrived after rank 0
    had stored a stage reused it and skipped the barrier rank 0 waited at: the torchrun test
    hung for its whole timeout in the full suite. Now rank 0's answer is every rank's."""
    _spawn(_stage_rank, str(tmp_path))
    assert [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)] == \
        [{"sum": 3.0}, {"sum": 3.0}]


# ----------------------------------------------------------------- the monolithic CNN (35.3)

MONO_CNN = dict(image_size=16, conv_widths=(4, 8), fc_sizes=(16,), num_threads=1,
                progress=False, device="cpu")


def _mono_data():
    """24 objects, 4 depth inputs (2 x 16 x 16, as preprocessed) and 2 sentences each: 16
    training and 8 dev objects; attribute labels that the images and words both carry."""
    from training.language.joint import GroundingData
    rng = np.random.default_rng(1)
    n, views = 24, 4
    labels = (rng.random((n, 6)) > 0.5).astype(np.float32)
    yy, xx = np.mgrid[:16, :16]
    images = np.zeros((n * views, 2, 16, 16), np.float32)
    for j in range(n * views):
        o = j // views
        r = 3 + 3 * labels[o, 0] + rng.integers(0, 2)
        disc = (yy - 8) ** 2 + (xx - 8) ** 2 < r * r
        images[j, 0][disc] = 1.0 + 0.5 * labels[o, 1]
        images[j, 1][disc] = 1.0
    words = [("long", "short"), ("tall", "low"), ("boxy", "round")]
    texts, text_object = [], []
    for o in range(n):
        for k in range(2):
            texts.append(" ".join(w[int(labels[o, i])] for i, w in enumerate(words)) +
                         (" couch" if k else " sofa"))
            text_object.append(o)
    text_object = np.array(text_object)
    input_object = np.repeat(np.arange(n), views)

    def split(objs):
        keep_t, keep_i = np.isin(text_object, objs), np.isin(input_object, objs)
        return GroundingData([t for t, k in zip(texts, keep_t) if k], text_object[keep_t],
                             images[keep_i], input_object[keep_i], labels)
    return split(np.arange(16)), split(np.arange(16, 24)), texts


class _CountedInputs:
    """Depth inputs read per batch (as ``training.loader.CachedInputs``) that count the images
    read: under DDP each rank must read only its share of every batch."""
    cache = None   # what marks streamed inputs (``joint._streamed``)

    def __init__(self, images: np.ndarray):
        self.images, self.shape, self.reads = images, images.shape, 0

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, positions) -> torch.Tensor:
        positions = np.asarray(positions).reshape(-1)
        self.reads += len(positions)
        return torch.from_numpy(self.images[positions])


def _mono_fit(folder: str):
    from training.config import HBEONetConfig
    from training.language.joint import GroundingModel
    train, dev, texts = _mono_data()
    train.inputs, dev.inputs = _CountedInputs(train.inputs), _CountedInputs(dev.inputs)
    model = GroundingModel(object_input="image", cnn=HBEONetConfig(**MONO_CNN), max_epochs=4,
                           patience=10, batch_size=16, num_threads=1, progress=False,
                           word_vectors=str(Path(folder, "words.txt")))
    model.fit(train, dev, vocabulary_texts=texts)
    return model, train.inputs.reads + dev.inputs.reads


def _word_vectors(folder: Path) -> None:
    """A tiny GloVe-format file, so the word table needs no MiniLM model."""
    rows = ["long 1 0 0 0", "short -1 0 0 0", "tall 0 1 0 0", "low 0 -1 0 0", "boxy 0 0 1 0",
            "round 0 0 -1 0", "couch 0 0 0 1", "sofa 0 0 0 -1"]
    Path(folder, "words.txt").write_text("\n".join(rows) + "\n")


def _mono_rank(rank: int, world: int, port: int, out: str) -> None:
    import torch.distributed as dist
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        model, reads = _mono_fit(out)
        state = model.module_.state_dict()
        Path(out, f"rank{rank}.json").write_text(json.dumps(
            {"reads": reads, "train": model.history_["train_loss"], "dev": model.history_["dev_loss"],
             "weights": sum(v.double().sum().item() for v in state.values()),
             "first": state["object.embed.weight"].flatten()[:5].tolist()}))
    finally:
        dist.destroy_process_group()


#: How close the 2-process losses come to one process's on the same global batches: each rank
#: scores its own half of a batch with its own BatchNorm statistics (SyncBatchNorm is GPU-only)
#: and pairs each sentence with the next image of its half, not of the whole batch, for the
#: unmatched pair; measured in the test's own message.
MONO_RTOL = 0.05


def test_two_gloo_processes_train_the_monolithic_cnn_like_one(tmp_path):
    """Issue 35.3: the monolithic CNN is data-parallel under torchrun, like HBEONet. Each rank
    takes every 2nd item of each global batch of 16 (rank_share), DDP averages the gradients;
    both ranks end with the same weights and report the global losses (averaged over ranks).
    Before, rank 0 alone trained it, on whole batches, while the other ranks waited: here each
    rank would then read every image itself (the read count below fails)."""
    _word_vectors(tmp_path)
    _spawn(_mono_rank, str(tmp_path))
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    reads = r0.pop("reads"), r1.pop("reads")
    assert r0 == r1   # same (global) losses and the same weights on both ranks
    model, one_reads = _mono_fit(str(tmp_path))
    one = model.history_
    # the ranks' shares partition every batch: together they read what one process reads
    # (a process that trained alone on every batch, as before, reads all of it itself)
    assert sum(reads) == one_reads and max(reads) < one_reads, (reads, one_reads)
    gap = max(max(abs(a / b - 1) for a, b in zip(r0["train"], one["train_loss"])),
              max(abs(a / b - 1) for a, b in zip(r0["dev"], one["dev_loss"])))
    print(f"monolithic 2-rank vs 1-process loss gap: {gap:.4%}")
    assert gap < MONO_RTOL, (gap, r0, one)
    assert r0["train"][-1] < r0["train"][0]   # it learns
