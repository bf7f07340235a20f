"""Data-parallel training under ``torchrun``: process-group set-up and rank helpers.

``torchrun --nproc-per-node N -m tdm_mbrl train ...`` starts N processes with ``RANK``,
``WORLD_SIZE``, ``LOCAL_RANK`` and ``MASTER_ADDR``/``MASTER_PORT`` in their environment.
:func:`init_from_env` joins them in one process group (gloo on CPU, nccl on CUDA), and
:func:`~tdm_mbrl.train.train_world_model` then trains with ``DistributedDataParallel``. The
batch size is the global batch: every rank draws the same global batch from the same
generator state and keeps its own contiguous share (rank r of W: windows r*B/W to
(r+1)*B/W). From an episode store a rank reads only its share's windows; from a TorchRL
replay buffer every rank's sampler draws the same steps (driven by the training generator,
not the global RNG) and the rank keeps its share. Either way the ranks' windows together are
the one-process batch of that step, and DDP averages the ranks' gradients.

That makes N ranks take exactly the steps of one process (up to floating-point summation
order) when no step of a window is masked and the model has no dropout: every rank's loss is
then a mean over the same number of steps, so the average of the ranks' means is the global
mean. With padded windows (episodes shorter than the window, or False entries in the mask)
it is only close: a rank's loss is the mean over its own real steps, the ranks hold different
numbers of them, and the mean of per-rank means is not the mean over all real steps of the
batch. Dropout, too, is drawn per rank. Rank 0 alone logs and writes checkpoints, in the
ordinary single-model format.

Example (one process, no ``torchrun``: nothing to join)::

    >>> init_from_env(), rank(), world_size(), is_main()
    (False, 0, 1, True)
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

__all__ = ["barrier", "cleanup", "init_from_env", "is_main", "rank", "world_size"]


def is_initialized() -> bool:
    return dist.is_available() and dist.is_initialized()


def rank() -> int:
    """This process's rank in the group (0 without one)."""
    return dist.get_rank() if is_initialized() else 0


def world_size() -> int:
    """Processes in the group (1 without one)."""
    return dist.get_world_size() if is_initialized() else 1


def is_main() -> bool:
    """Whether this process logs and saves (rank 0)."""
    return rank() == 0


def barrier() -> None:
    """Wait for every rank (no-op without a group)."""
    if is_initialized():
        dist.barrier()


def init_from_env(backend: str | None = None) -> bool:
    """Join the process group that ``torchrun`` describes in the environment.

    Does nothing (and returns False) unless ``WORLD_SIZE`` is above 1. ``backend`` defaults
    to nccl when CUDA is available and gloo otherwise; with nccl each process takes the GPU
    of its ``LOCAL_RANK``. Returns True once this process is in a group.
    """
    if is_initialized():
        return True
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    missing = [k for k in ("RANK", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise ValueError(
            f"WORLD_SIZE is set but {', '.join(missing)} is not: start the job with torchrun"
        )
    backend = backend or ("nccl" if torch.cuda.is_available() else "gloo")
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend=backend)
    return True


def cleanup() -> None:
    """Leave the process group, if this process is in one."""
    if is_initialized():
        dist.destroy_process_group()
