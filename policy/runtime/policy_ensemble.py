"""Several exported policies followed as one: the mean of their chunks.

One training run is one draw of the recipe: the same recipe and demonstrations light 55–78 % of the
same trials depending on the seed (docs/results.md). A :class:`PolicyEnsemble` of M independently
trained exports gives every member the same observations, asks each for its chunk (each with its own
``chunk_samples`` draws) and follows their mean, so one run's systematic error — a seed that presses
short — is diluted by the others. The mean is taken on the raw EE poses (every member has its own
min-max normalisation, fitted on its own split): positions averaged, quaternions sign-aligned to the
first member's, averaged and renormalised. It costs M inferences per step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from tactilab.policy.runtime.onnx_policy import InferenceResult, OnnxPolicy

MAX_MEMBERS = 8
"""Most exports one ensemble holds (each is a full inference per step)."""

_SAME = (
    "sensors",
    "f_ds_hz",
    "frame_windows",
    "obs_horizon",
    "action_horizon",
    "chunk_samples",
    "noise_scale",
    "precision",
    "draw_threads",
)


class PolicyEnsemble:
    """``members``: 2 to :data:`MAX_MEMBERS` :class:`OnnxPolicy` with the same sensors, rates, horizons
    and draw options (ValueError otherwise). Quacks like an :class:`OnnxPolicy` for the trial loops
    (``sensors``, ``f_ds_hz``, ``reset``, ``observe``, ``infer``); not thread-safe."""

    def __init__(self, members: Sequence[OnnxPolicy]):
        members = _checked_count(list(members))
        first = members[0]
        for i, m in enumerate(members[1:], start=1):
            for name in _SAME:
                if getattr(m, name) != getattr(first, name):
                    raise ValueError(
                        f"ensemble member {i} ({m.export_dir}) has {name} {getattr(m, name)!r}, "
                        f"member 0 ({first.export_dir}) {getattr(first, name)!r}: members must match"
                    )
        self.members = members
        for name in _SAME:  # what the trial loops read off a policy, shared by every member
            setattr(self, name, getattr(first, name))
        self.export_dirs = [m.export_dir for m in members]

    @classmethod
    def from_exports(cls, export_dirs: Sequence[str | Path], **policy_options) -> "PolicyEnsemble":
        """An ensemble of the exports in ``export_dirs``, each an :class:`OnnxPolicy` built with ``policy_options``."""
        return cls([OnnxPolicy(d, **policy_options) for d in _checked_count(list(export_dirs))])

    def reset(self) -> None:
        """Forget every member's observation history."""
        for m in self.members:
            m.reset()

    def observe(self, obs: Mapping) -> None:
        """Push one observation to every member (see :meth:`OnnxPolicy.observe`)."""
        for m in self.members:
            m.observe(obs)

    def infer(self, rng: np.random.Generator | int | None = None, sampler: str | None = None) -> InferenceResult:
        """Every member's chunk from the same observations, their mean as one chunk (T_a, 7).

        ``rng``: one generator all members draw from in turn (a seed or None makes one);
        ``sampler``: an exported sampler key every member has. The result's ``latents`` and
        ``actions_normalized`` are member 0's; ``extra["member_actions"]`` (M, T_a, 7) every
        member's chunk; ``timing_ms`` sums the members' (they run one after another).
        """
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        results = [m.infer(rng=gen, sampler=sampler) for m in self.members]
        chunks = np.stack([r.actions for r in results])
        first = results[0]
        timing = {k: float(sum(r.timing_ms[k] for r in results)) for k in first.timing_ms}
        return InferenceResult(
            actions=mean_pose_chunk(chunks),
            actions_normalized=first.actions_normalized,
            latents=first.latents,
            timing_ms=timing,
            sampler=first.sampler,
            steps=first.steps,
            encoded_frames=sum(r.encoded_frames for r in results),
            extra={"member_actions": chunks},
        )


def _checked_count(items: list) -> list:
    if not 2 <= len(items) <= MAX_MEMBERS:
        raise ValueError(f"an ensemble holds 2 to {MAX_MEMBERS} policies, got {len(items)}")
    return items


def mean_pose_chunk(chunks: np.ndarray) -> np.ndarray:
    """(M, T, 7) EE pose chunks [x, y, z, qx, qy, qz, qw] → (T, 7): mean position (m); quaternions
    flipped onto the first chunk's hemisphere, averaged and renormalised."""
    chunks = np.asarray(chunks, dtype=np.float64)
    q = chunks[..., 3:7]
    sign = np.where(np.sum(q * q[:1], axis=-1, keepdims=True) < 0.0, -1.0, 1.0)
    q_mean = (q * sign).mean(axis=0)
    q_mean /= np.maximum(np.linalg.norm(q_mean, axis=-1, keepdims=True), 1e-12)
    return np.concatenate([chunks[..., :3].mean(axis=0), q_mean], axis=-1)
