"""``torchrun`` support: data-parallel HBEONet with ``torch.distributed``.

``torchrun --nproc-per-node N -m training.run ...`` starts N copies of the run. Each joins one
process group (:func:`init_from_env`: gloo on CPUs, NCCL with a GPU per rank), every rank
takes part in the HBEONet fits (``DistributedDataParallel``, its share of each global batch:
``training.loader.rank_share``), and rank 0 alone writes: stages, predictions, the run
manifest, the evaluation. The other ranks wait at a barrier after each stage and then read
what rank 0 stored, so every rank goes on from the same files. Ray (``--executor ray``) stays
the engine of the dataset jobs (rendering, voxelising); this is for the GPU-bound training.
"""
from __future__ import annotations

import os
from datetime import timedelta

#: How long a rank waits at a barrier for rank 0 (which may be training a stage the others
#: take no part in, a grounding model); a stage that takes longer fails the run there.
BARRIER_TIMEOUT = timedelta(hours=12)


def world() -> tuple[int, int]:
    """(rank, world size) of the initialised process group; (0, 1) without one."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_writer() -> bool:
    """Whether this process writes (rank 0, or the only process)."""
    return world()[0] == 0


def init_from_env() -> bool:
    """Join the process group ``torchrun`` describes (``WORLD_SIZE`` > 1 in the environment);
    False, and nothing done, in a plain run. A rank with a GPU uses the one ``LOCAL_RANK``
    names, with NCCL; otherwise gloo."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    import torch
    import torch.distributed as dist
    if dist.is_initialized():
        return True
    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group("nccl" if cuda else "gloo", timeout=BARRIER_TIMEOUT)
    return True


def barrier() -> None:
    """Wait for every rank (nothing without a process group)."""
    if world()[1] > 1:
        import torch.distributed as dist
        dist.barrier()


def rank0_value(value):
    """Rank 0's ``value`` on every rank (``value`` itself without a process group).

    What decides a collective step (is a stage already stored?) must be one answer for all
    ranks: each looking at the disk for itself races with rank 0's writes, and a rank that
    sees a stage rank 0 has just stored skips the barrier rank 0 waits at (a hang until
    ``BARRIER_TIMEOUT``)."""
    if world()[1] <= 1:
        return value
    import torch.distributed as dist
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def shutdown() -> None:
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
