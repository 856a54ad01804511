"""Distributed data parallel (DDP) helpers: one code path for 1 process and for ``torchrun``.

``torchrun --nproc_per_node N -m scantalk train CONFIG`` sets ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``; :func:`init_distributed` reads them
and joins the process group (``nccl`` on CUDA, ``gloo`` on CPU). Without them it returns a
single-process :class:`DistInfo` and nothing else changes.

* Data: :func:`shard_indices` gives each rank a disjoint shard of the (shuffled) sequence
  order, padded so that every rank runs the same number of steps (as
  ``torch.utils.data.DistributedSampler``), which keeps the gradient all-reduces in step.
* Gradients: :func:`wrap_model` wraps the trained module in ``DistributedDataParallel``,
  which averages gradients over the ranks during ``backward``.
* Only rank 0 writes checkpoints and logs (:attr:`DistInfo.is_main`).
"""

from __future__ import annotations

import datetime
import logging
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from scantalk.errors import ConfigError

__all__ = [
    "DistInfo",
    "init_distributed",
    "shutdown_distributed",
    "shard_indices",
    "wrap_model",
    "unwrap_model",
    "barrier",
    "all_reduce_mean",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in the run.

    Attributes:
        rank: global rank (0 ... world_size - 1).
        world_size: number of processes.
        local_rank: rank on this machine (selects the CUDA device).
        backend: ``gloo``, ``nccl`` or ``""`` when not distributed.
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str = ""

    @property
    def distributed(self) -> bool:
        """True when a process group with more than one process is active."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """True on rank 0 (the only rank that writes checkpoints and logs)."""
        return self.rank == 0


def _env_int(name: str) -> int | None:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return None
    try:
        return int(raw)
    except ValueError as exc:
        raise ConfigError(f"environment variable {name}={raw!r} is not an integer") from exc


def init_distributed(device: torch.device, *, timeout_s: float = 1800.0) -> DistInfo:
    """Join the process group described by torchrun's environment variables, if any.

    Args:
        device: the device this process trains on; CUDA -> ``nccl``, otherwise ``gloo``.
        timeout_s: collective timeout.

    Returns:
        The :class:`DistInfo`; ``world_size == 1`` without torchrun (no process group).

    Raises:
        ConfigError: inconsistent RANK / WORLD_SIZE variables.
    """
    world = _env_int("WORLD_SIZE")
    rank = _env_int("RANK")
    local = _env_int("LOCAL_RANK")
    if world is None or world <= 1:
        return DistInfo(0, 1, 0 if local is None else local, "")
    if rank is None or not 0 <= rank < world:
        raise ConfigError(f"RANK={rank} is not in [0, WORLD_SIZE={world})")
    local = rank if local is None else local
    backend = "nccl" if device.type == "cuda" else "gloo"
    if dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), local, dist.get_backend())
    dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    log.info("joined process group: rank %d of %d (local %d, %s)", rank, world, local, backend)
    return DistInfo(rank, world, local, backend)


def shutdown_distributed(info: DistInfo) -> None:
    """Leave the process group (no-op for a single process)."""
    if info.distributed and dist.is_initialized():
        dist.destroy_process_group()


def shard_indices(
    num_items: int,
    info: DistInfo,
    *,
    epoch: int,
    seed: int,
    shuffle: bool = True,
) -> list[int]:
    """This rank's item indices for one epoch.

    The order is a permutation seeded by ``(seed, epoch)`` (identical on every rank), padded
    by repeating its first items to a multiple of ``world_size``; rank r takes items
    ``r, r + world_size, ...``. The shards of different ranks are disjoint whenever
    ``num_items >= world_size`` (padding aside), and every rank gets the same count.

    Args:
        num_items: number of training sequences (>= 1).
        info: the process' :class:`DistInfo`.
        epoch: epoch number (0-based); changes the permutation.
        seed: the run's seed.
        shuffle: False keeps the natural order.

    Returns:
        ``ceil(num_items / world_size)`` indices into the item list.
    """
    if num_items < 1:
        raise ValueError("shard_indices needs at least one item")
    if shuffle:
        order = np.random.default_rng([int(seed), int(epoch)]).permutation(num_items)
    else:
        order = np.arange(num_items)
    per_rank = -(-num_items // info.world_size)
    total = per_rank * info.world_size
    if total > num_items:
        order = np.concatenate([order, order[: total - num_items]])
    return [int(i) for i in order[info.rank : total : info.world_size]]


def wrap_model(module: torch.nn.Module, info: DistInfo, device: torch.device, *, find_unused_parameters: bool) -> torch.nn.Module:
    """``DistributedDataParallel(module)`` when distributed, else the module itself.

    DDP broadcasts rank 0's parameters and buffers at construction, so every rank starts
    from identical weights, and averages the gradients over ranks in ``backward``.
    """
    if not info.distributed:
        return module
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [device.index if device.index is not None else info.local_rank] if device.type == "cuda" else None
    return DistributedDataParallel(module, device_ids=device_ids, find_unused_parameters=find_unused_parameters)


def unwrap_model(module: torch.nn.Module) -> torch.nn.Module:
    """The module inside a DDP wrapper (or the module itself)."""
    return module.module if hasattr(module, "module") and isinstance(module, torch.nn.parallel.DistributedDataParallel) else module


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op for a single process)."""
    if info.distributed:
        dist.barrier()


def all_reduce_mean(values: dict[str, float], info: DistInfo, device: torch.device) -> dict[str, float]:
    """Average a dict of floats over the ranks (the same keys on every rank, sorted)."""
    if not info.distributed or not values:
        return dict(values)
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    t /= info.world_size
    return {k: float(v) for k, v in zip(keys, t.tolist())}
