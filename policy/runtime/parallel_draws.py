"""Several draws of one inference on several cores (``OnnxPolicy(draw_threads=N)``).

The K draws of an inference (``chunk_samples``) are independent sampler runs from one condition.
One denoiser session at batch K runs them as one batched product per step; a small model at
batch 1–4 is too small for onnxruntime's intra-op threads to pay (each of a few hundred ops per
step wakes the second thread: the int8 ``cpu`` denoiser at K = 4 took 9.8 ms per inference with two
intra-op threads against 9.2 ms with one). Splitting the draws into N groups, each sampled on its
own session in its own thread, parallelises at the level of a whole sampler run instead: one
hand-off per inference, not per op (the same denoiser, K = 4 in two groups of 2: 5.8 ms; measured
on a 2-core AMD EPYC, docs/results.md "Faster draws: a narrower denoiser, and the draws in parallel").

The noise of every draw is drawn up front in the order the batched sampler draws it (initial x,
then each stochastic step's noise), so both paths see the same random numbers; the chunks agree to
float rounding (the products run at another batch size).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import numpy as np

MAX_DRAW_THREADS = 8
"""Most threads one inference's draws may use (``draw_threads``): beyond the cores they only queue."""


def checked_draw_threads(n) -> int:
    """``n`` as the threads an inference's draws run on: an integer in [1, :data:`MAX_DRAW_THREADS`]."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_DRAW_THREADS:
        raise ValueError(f"draw_threads must be an integer in [1, {MAX_DRAW_THREADS}], got {n!r}")
    return int(n)


def split_draws(draws: int, threads: int) -> list[tuple[int, int]]:
    """Contiguous ``(start, stop)`` row ranges of ``draws`` rows over at most ``threads`` groups,
    sizes differing by at most one, larger groups first (e.g. 3 over 2 → (0, 2), (2, 3))."""
    groups = max(1, min(int(draws), int(threads)))
    base, extra = divmod(int(draws), groups)
    out, start = [], 0
    for g in range(groups):
        stop = start + base + (1 if g < extra else 0)
        out.append((start, stop))
        start = stop
    return out


class DrawGroups:
    """The denoiser sessions and worker threads of parallel draws.

    ``make_session(rows)`` builds one denoiser session for a group of ``rows`` draws (fixed batch);
    the calling thread runs the first group itself, so N groups need N − 1 workers.
    """

    def __init__(self, make_session: Callable[[int], object], draws: int, threads: int):
        self.ranges = split_draws(draws, threads)
        self.sessions = [make_session(stop - start) for start, stop in self.ranges]
        self._pool = (
            ThreadPoolExecutor(len(self.ranges) - 1, thread_name_prefix="tactilab-draws") if len(self.ranges) > 1 else None
        )

    def run(self, run_group: Callable[[object, slice], np.ndarray]) -> np.ndarray:
        """``run_group(session, rows)`` for every group at once; their chunks stacked in row order."""
        slices = [slice(a, b) for a, b in self.ranges]
        later = [self._pool.submit(run_group, s, rows) for s, rows in zip(self.sessions[1:], slices[1:])] if self._pool else []
        first = run_group(self.sessions[0], slices[0])
        return np.concatenate([first, *(f.result() for f in later)], axis=0)

    def close(self) -> None:
        """Stop the worker threads (idle between inferences; a process exit stops them too)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def predraw_step_noise(draw: Callable[[tuple], np.ndarray], shape: tuple, sigmas: Sequence[float]) -> np.ndarray | None:
    """The per-step noise of a sampler run, drawn with ``draw(shape)`` in the batched sampler's order
    (one draw per step whose σ > 0, after the initial x; zeros elsewhere, never read); None for a
    deterministic sampler (DDIM η = 0, flow)."""
    if not any(s > 0.0 for s in sigmas):
        return None
    step_noise = np.zeros((len(sigmas), *shape), np.float32)
    for i, s in enumerate(sigmas):
        if s > 0.0:
            step_noise[i] = draw(shape)
    return step_noise
