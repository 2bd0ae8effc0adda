"""Temporal ensembling of overlapping action chunks (Zhao et al.'s ACT execution scheme).

With one inference per f_ds step and chunks of T_a steps, every future step is
predicted by up to T_a chunks. "Latest chunk wins" (thesis Fig. 4.5) follows
only the newest; a diffusion policy that samples a different mode of its
action distribution at the next step then jumps the target by centimetres.
Ensembling follows the weighted mean of every chunk's prediction for the step,
weight ``exp(-decay · k)`` with ``k`` = 0 for the oldest chunk still covering
the step (ACT weights the oldest most), so a new chunk must be confirmed by
its successors before it moves the arm far.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ChunkEnsemble:
    """Blend the chunks of the inferences that still cover the coming steps (one inference per f_ds step).

    ``add(step, actions)`` with ``actions`` (T_a, 7) starting at ``step``, then
    ``blend(step)`` → (T_a, 7): for steps ``step … step+T_a-1`` the weighted mean
    position and the weighted, sign-aligned, normalised mean quaternion of every
    chunk that covers it (the newest chunk alone covers its last step).
    ``decay`` ≥ 0 (per step of chunk age; 0: plain mean).
    """

    def __init__(self, decay: float):
        if decay < 0:
            raise ValueError(f"decay must be >= 0, got {decay}")
        self.decay = float(decay)
        self._chunks: deque[tuple[int, np.ndarray]] = deque()

    def add(self, step: int, actions: np.ndarray) -> None:
        actions = np.asarray(actions, dtype=np.float64)
        self._chunks.append((int(step), actions))
        while self._chunks and self._chunks[0][0] + len(self._chunks[0][1]) <= step:
            self._chunks.popleft()

    def follow(self, step: int, actions: np.ndarray) -> np.ndarray:
        """Add the chunk inferred at ``step`` and return the blend to follow from it."""
        self.add(step, actions)
        return self.blend(step)

    def blend(self, step: int) -> np.ndarray:
        newest_step, newest = self._chunks[-1]
        out = newest[step - newest_step :].copy()
        for j in range(len(out)):
            s = step + j
            covering = [(c_step, c) for c_step, c in self._chunks if c_step <= s < c_step + len(c)]
            w = np.exp(-self.decay * np.arange(len(covering)))  # oldest first
            poses = np.stack([c[s - c_step] for c_step, c in covering])
            q = poses[:, 3:7] * np.where(poses[:, 3:7] @ poses[-1, 3:7] < 0, -1.0, 1.0)[:, None]
            out[j, :3] = w @ poses[:, :3] / w.sum()
            mean_q = w @ q
            out[j, 3:7] = mean_q / max(np.linalg.norm(mean_q), 1e-12)
        return out
