"""Temporal responsiveness λ of the observation encoders (thesis §5.4.3, eq. 5.2, Fig. 6.4).

For one modality the encoder maps each frame to a latent ξ_t. Over the observation
history of T_o steps the policy sees, the responsiveness is the mean step length of the
latent trajectory::

    λ_t = (1/T_o) · Σ_{k=1..T_o} ‖ξ_{t−k+1} − ξ_{t−k}‖₂          (eq. 5.2)

evaluated at every sample of a trial (a sliding window), so λ(t) shows how strongly and
how quickly each modality's embedding reacts to contact, strike and flame.

Input: the per-inference latest-step latents of a trial (``TrialRecording.latents`` of
:mod:`tactilab.backend.trials.rollout`: one (N, D) array per sensor with the inference
times ``t_s``). Consecutive rows are one policy step apart when the policy infers every
step (``replan_steps = 1``, 1/f_ds s); with ``replan_steps = k`` they are k steps apart and
λ measures the change over k steps instead. Latents are in encoder output units (no
normalisation), so λ of different modalities is compared in shape and timing, not in
absolute level, unless the encoders' output scales happen to match.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

EDGES = ("pad", "valid")


def step_norms(latents) -> np.ndarray:
    """‖ξ_i − ξ_{i−1}‖₂ for i = 1..N−1 of (N, D) latents → (N−1,) in latent units."""
    x = _as_latents(latents)
    if len(x) < 2:
        return np.zeros(0)
    return np.linalg.norm(np.diff(x, axis=0), axis=1)


def temporal_responsiveness(
    latents,
    t_s=None,
    obs_horizon: int = 2,
    edge: str = "pad",
) -> tuple[np.ndarray, np.ndarray]:
    """λ (eq. 5.2) of one modality over a trial.

    ``latents``: (N, D) latest-step latents, one row per inference, oldest first;
    ``t_s``: (N,) their times in s (default 0, 1, …, N−1: sample indices);
    ``obs_horizon``: T_o ≥ 1, the window length in samples (the thesis' T_o = 2).

    Edge handling for the first T_o samples, which lack a full history:

    * ``"pad"`` (default): the history before the first sample is that sample repeated —
      exactly how the runtime's observation FIFO is padded on a trial's first observation
      (:meth:`tactilab.policy.runtime.OnnxPolicy.observe`) — so the missing steps count as
      zero and the sum is still divided by T_o: λ_0 = 0, λ_i = (1/T_o) Σ_{j=1..i} d_j for
      i < T_o. The output has all N samples.
    * ``"valid"``: only samples with a full window, i ≥ T_o; N − T_o samples (none when
      N ≤ T_o).

    Returns ``(t_s, λ)``, float arrays of equal length; λ in latent units per step.
    """
    x = _as_latents(latents)
    n = len(x)
    t = np.arange(n, dtype=float) if t_s is None else np.asarray(t_s, dtype=float).reshape(-1)
    if len(t) != n:
        raise ValueError(f"t_s: expected {n} times (one per latent row), got {len(t)}")
    T = int(obs_horizon)
    if T < 1:
        raise ValueError(f"obs_horizon must be >= 1, got {obs_horizon!r}")
    if edge not in EDGES:
        raise ValueError(f"edge must be one of {EDGES}, got {edge!r}")
    if n == 0:
        return t, np.zeros(0)
    # d[i] = ‖ξ_i − ξ_{i−1}‖, d[0] = 0 (the padded history repeats ξ_0).
    d = np.zeros(n)
    d[1:] = step_norms(x)
    c = np.concatenate([[0.0], np.cumsum(d)])
    idx = np.arange(n)
    lam = (c[idx + 1] - c[np.maximum(idx + 1 - T, 0)]) / T
    if edge == "valid":
        return t[T:], lam[T:]
    return t, lam


def responsiveness_by_modality(
    latents: Mapping[str, np.ndarray],
    t_s=None,
    obs_horizon: int = 2,
    edge: str = "pad",
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """λ of every modality of one trial: ``{sensor: (N, D)}`` (all with the same N, the
    same ``t_s`` (N,) in s) → ``(t_s, {sensor: λ})``. See :func:`temporal_responsiveness`
    for ``obs_horizon`` and ``edge``."""
    if not latents:
        raise ValueError("latents: no modality given")
    lengths = {s: len(_as_latents(v, s)) for s, v in latents.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"latents: modalities have different numbers of rows {lengths}")
    out: dict[str, np.ndarray] = {}
    times = None
    for s, v in latents.items():
        times, out[s] = temporal_responsiveness(v, t_s, obs_horizon, edge)
    return times, out


def latest_step_latents(fifo_latents: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack the latest FIFO step of each inference: a list of ``InferenceResult.latents``
    (``{sensor: (T_o, D)}``) → ``{sensor: (N, D)}``, the input of :func:`responsiveness_by_modality`."""
    if not fifo_latents:
        return {}
    sensors = list(fifo_latents[0])
    return {s: np.stack([np.asarray(r[s])[-1] for r in fifo_latents]) for s in sensors}


def _as_latents(latents, name: str = "latents") -> np.ndarray:
    x = np.asarray(latents, dtype=float)
    if x.ndim == 1 and x.size == 0:
        return x.reshape(0, 0)
    if x.ndim != 2:
        raise ValueError(f"{name}: expected (N, D) latents, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: latents contain NaN or inf")
    return x
