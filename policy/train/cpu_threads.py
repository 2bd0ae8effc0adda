"""How many CPU threads torch trains on, and the oneDNN setting that goes with that count."""

from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Iterator

import torch


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@contextmanager
def cpu_threads(num_threads: int) -> Iterator[int]:
    """Run the block with ``num_threads`` torch intra-op threads; restore the old setting after.

    On one thread oneDNN is turned off for the block: torch 2.13's oneDNN backward corrupts the
    heap on one thread on this lab's AMD EPYC hosts ("corrupted size vs. prev_size", measured in
    ``loss.backward()``), while torch's native kernels are fine and, for small presets, faster.
    """
    threads = max(1, int(num_threads))
    old_threads, old_mkldnn = torch.get_num_threads(), torch.backends.mkldnn.enabled
    torch.set_num_threads(threads)
    if threads == 1:
        torch.backends.mkldnn.enabled = False
    try:
        yield threads
    finally:
        torch.set_num_threads(old_threads)
        torch.backends.mkldnn.enabled = old_mkldnn
