"""Where this process sits in a distributed run (:class:`DistContext`), the per-epoch
sharded shuffle, and the few collectives the trainer needs; all of them are no-ops in a
single-process run (see :mod:`.ddp` for how a ``torchrun`` run is started)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator

import torch
from torch.utils.data import Sampler


@dataclass(frozen=True)
class DistContext:
    """Where this process sits in a distributed run (single process: the defaults)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


class EpochShardSampler(Sampler[int]):
    """Seeded shuffle per epoch, sharded across ranks (like ``DistributedSampler``).

    Epoch e's order is ``randperm(n)`` of a generator seeded with ``(seed, e)`` — the same on
    every rank and independent of what ran before, so a resumed run draws the same order.
    The order is padded by repetition to a multiple of ``world_size``; rank r takes every
    ``world_size``-th index from r.
    """

    def __init__(self, n: int, seed: int, rank: int = 0, world_size: int = 1, shuffle: bool = True):
        self.n, self.seed, self.rank, self.world_size, self.shuffle = int(n), int(seed), int(rank), int(world_size), shuffle
        self.epoch = 0
        self.per_rank = math.ceil(self.n / self.world_size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def indices(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(derive_seed(self.seed, "shuffle", self.epoch))
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        total = self.per_rank * self.world_size
        order = (order * math.ceil(total / max(len(order), 1)))[:total]
        return order[self.rank : total : self.world_size]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices())

    def __len__(self) -> int:
        return self.per_rank


def derive_seed(seed: int, *parts) -> int:
    """A 63-bit seed from ``seed`` and labels (stable across processes and runs)."""
    import hashlib

    h = hashlib.blake2b(repr((int(seed), *parts)).encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") & (2**63 - 1)


def all_reduce_sums(values: dict[str, float], dist: DistContext, device: torch.device) -> dict[str, float]:
    if not dist.distributed:
        return values
    import torch.distributed as tdist

    keys = list(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=device)
    tdist.all_reduce(t)
    return dict(zip(keys, t.tolist()))


def gather(obj, dist: DistContext) -> list:
    if not dist.distributed:
        return [obj]
    import torch.distributed as tdist

    out = [None] * dist.world_size
    tdist.all_gather_object(out, obj)
    return out


def barrier(dist: DistContext) -> None:
    if dist.distributed:
        import torch.distributed as tdist

        tdist.barrier()


def broadcast_flag(flag: bool, dist: DistContext, device: torch.device) -> bool:
    """True on every rank if any rank says True (a cancel seen by one rank stops all)."""
    if not dist.distributed:
        return flag
    import torch.distributed as tdist

    t = torch.tensor([1.0 if flag else 0.0], device=device)
    tdist.all_reduce(t, op=tdist.ReduceOp.MAX)
    return bool(t.item() > 0)
