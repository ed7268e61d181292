"""Data-parallel training across processes: torchrun environment, batch sharding, all-reduce.

Launch any training command under torchrun::

    torchrun --nproc_per_node=4 -m facefactor train coma STORE --out RUN

:func:`setup` reads the variables torchrun sets (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR``, ``MASTER_PORT``) and joins the process group (gloo on CPU, NCCL on CUDA).
Without them it is a no-op and everything below works for one process.

How the trainer uses it (no ``DistributedDataParallel`` wrapper, so a method may call any
method of its model, ``encode``/``decode`` included, and several optimizers):

- :class:`ShardedBatchSampler` draws one permutation per epoch from ``(seed, epoch)`` and cuts it
  into global batches of ``batch_size``; each process takes its contiguous share of every
  global batch. The union of the shares is exactly the batch one process would see with the same
  ``batch_size``, and no sample is repeated (unlike torch's ``DistributedSampler``, which pads
  with duplicates).
- after ``loss.backward()``, :func:`all_reduce_gradients` replaces each gradient by the
  sample-weighted mean over processes, ``sum_r (n_r / N) g_r``, which equals the gradient of the
  mean loss over the global batch when each process's loss is the mean over its ``n_r`` samples.
- :func:`broadcast_module` makes every process start from rank 0's parameters and buffers.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

import numpy as np
import torch
from torch import Tensor, nn

__all__ = [
    "DistInfo",
    "setup",
    "cleanup",
    "info",
    "is_main_process",
    "barrier",
    "all_reduce_sum",
    "all_reduce_mean",
    "all_reduce_gradients",
    "broadcast_module",
    "ShardedBatchSampler",
    "epoch_permutation",
]


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands: ``rank`` of ``world_size`` (``local_rank`` on its node)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"environment variable {name}={raw!r} is not an integer") from None


def info() -> DistInfo:
    """The current process group (or a single process when none is initialised)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), _env_int("LOCAL_RANK", 0), dist.get_backend())
    return DistInfo()


def setup(backend: str | None = None, timeout_s: float = 300.0) -> DistInfo:
    """Join the process group that torchrun's environment describes; no-op for one process.

    Args:
        backend: ``"gloo"`` or ``"nccl"``; default NCCL when CUDA is available, else gloo.
        timeout_s: collective timeout.

    Returns:
        The :class:`DistInfo` of this process.

    Raises:
        ValueError: for inconsistent environment variables (e.g. ``RANK >= WORLD_SIZE``).
    """
    import datetime

    import torch.distributed as dist

    world = _env_int("WORLD_SIZE", 1)
    if world <= 1:
        return info()
    if dist.is_initialized():
        return info()
    rank = _env_int("RANK", -1)
    if not 0 <= rank < world:
        raise ValueError(f"environment: RANK={os.environ.get('RANK')!r} with WORLD_SIZE={world}; "
                         f"launch with torchrun, which sets both")
    for name in ("MASTER_ADDR", "MASTER_PORT"):
        if not os.environ.get(name):
            raise ValueError(f"environment: WORLD_SIZE={world} but {name} is not set; launch with torchrun")
    if backend is None:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(_env_int("LOCAL_RANK", 0))
    dist.init_process_group(backend=backend, init_method="env://", rank=rank, world_size=world,
                            timeout=datetime.timedelta(seconds=timeout_s))
    return info()


def cleanup() -> None:
    """Leave the process group if one is initialised."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def is_main_process() -> bool:
    return info().is_main


def barrier() -> None:
    """Wait for every process (no-op for one)."""
    import torch.distributed as dist

    if info().distributed:
        dist.barrier()


def all_reduce_sum(tensor: Tensor) -> Tensor:
    """Sum ``tensor`` over processes, in place; returns it (unchanged for one process)."""
    import torch.distributed as dist

    if info().distributed:
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor


def all_reduce_mean(tensor: Tensor) -> Tensor:
    """Mean of ``tensor`` over processes, in place; returns it."""
    world = info().world_size
    if world > 1:
        all_reduce_sum(tensor)
        tensor.div_(world)
    return tensor


def all_reduce_gradients(params: Iterable[nn.Parameter], weight: float = 1.0) -> None:
    """Replace each gradient by ``sum_r weight_r * grad_r`` over processes.

    With ``weight = n_local / n_global`` this is the gradient of the global-batch mean loss. All
    gradients of one dtype and device go in one flat buffer, so it is one collective per dtype.
    Parameters without a gradient are skipped (every process must skip the same ones, which holds
    when every process runs the same code on its share of the batch).

    Args:
        params: the parameters whose ``.grad`` to reduce.
        weight: this process's weight.
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not info().distributed:
        if weight != 1.0:
            for g in grads:
                g.mul_(weight)
        return
    buckets: dict[tuple, list[Tensor]] = {}
    for g in grads:
        buckets.setdefault((g.dtype, g.device), []).append(g)
    for group in buckets.values():
        flat = torch.cat([g.reshape(-1) for g in group])
        flat.mul_(weight)
        all_reduce_sum(flat)
        offset = 0
        for g in group:
            n = g.numel()
            g.copy_(flat[offset:offset + n].view_as(g))
            offset += n


def broadcast_module(module: nn.Module, src: int = 0) -> None:
    """Copy rank ``src``'s parameters and buffers to every process (no-op for one)."""
    import torch.distributed as dist

    if not info().distributed:
        return
    with torch.no_grad():
        for tensor in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(tensor.data, src=src)


def epoch_permutation(n: int, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
    """The sample order of one epoch, a function of ``(seed, epoch)`` only.

    Args:
        n: number of samples.
        seed: the run's seed.
        epoch: 0-based epoch.
        shuffle: False for ``0..n-1``.

    Returns:
        (n,) int64 permutation.
    """
    if not shuffle:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch)]))
    return rng.permutation(n).astype(np.int64)


class ShardedBatchSampler:
    """Batches of dataset positions for one process: its share of each global batch.

    Args:
        num_samples: dataset length.
        batch_size: the global batch (over all processes).
        seed: run seed; the order of epoch ``e`` is :func:`epoch_permutation` ``(seed, e)``.
        shuffle: shuffle each epoch.
        drop_last: drop the last global batch when it is smaller than ``batch_size``. (It is
            dropped anyway when it has fewer samples than processes.)
        rank: this process (default: from :func:`info`).
        world_size: number of processes (default: from :func:`info`).

    Raises:
        ValueError: if ``batch_size`` is smaller than ``world_size`` or not positive.
    """

    def __init__(self, num_samples: int, batch_size: int, seed: int = 0, shuffle: bool = True,
                 drop_last: bool = False, rank: int | None = None, world_size: int | None = None):
        dist_info = info()
        self.rank = dist_info.rank if rank is None else int(rank)
        self.world_size = dist_info.world_size if world_size is None else int(world_size)
        if batch_size < 1:
            raise ValueError(f"expected a positive batch_size, got {batch_size}")
        if batch_size < self.world_size:
            raise ValueError(f"batch_size {batch_size} is smaller than the {self.world_size} processes")
        self.num_samples = int(num_samples)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def global_batches(self, epoch: int | None = None) -> list[np.ndarray]:
        """All global batches of ``epoch`` (default: the current one), as position arrays."""
        epoch = self.epoch if epoch is None else epoch
        order = epoch_permutation(self.num_samples, self.seed, epoch, self.shuffle)
        batches = [order[i:i + self.batch_size] for i in range(0, self.num_samples, self.batch_size)]
        if batches and (len(batches[-1]) < self.world_size
                        or (self.drop_last and len(batches[-1]) < self.batch_size)):
            batches.pop()
        return batches

    def shard(self, batch: np.ndarray) -> np.ndarray:
        """This process's contiguous share of one global batch (sizes differ by at most one)."""
        return np.array_split(batch, self.world_size)[self.rank]

    def __iter__(self) -> Iterator[list[int]]:
        for batch in self.global_batches():
            yield self.shard(batch).tolist()

    def __len__(self) -> int:
        full, rest = divmod(self.num_samples, self.batch_size)
        keep_rest = rest >= self.world_size and not (self.drop_last and rest)
        return full + (1 if rest and keep_rest else 0)

    def global_sizes(self, epoch: int | None = None) -> Sequence[int]:
        """Size of each global batch of ``epoch``."""
        return [len(b) for b in self.global_batches(epoch)]
