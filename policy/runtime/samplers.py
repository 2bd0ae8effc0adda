"""The sampler updates of an exported policy in numpy, from the step coefficients of ``scheduler.json``.

The same formulas as :mod:`tactilab.policy.model.schedulers` (DDPM, DDIM) and :mod:`tactilab.policy.model.flow`
(Euler steps), written against a ``denoise(x, t)`` callable so that one loop serves the policy's own
denoiser session and the sessions of parallel draws (:mod:`.parallel_draws`).
"""

from __future__ import annotations

import math
from typing import Callable, Mapping

import numpy as np


def sample_chunk(
    denoise: Callable[[np.ndarray, int], np.ndarray],
    table: Mapping,
    x: np.ndarray,
    clip_sample: bool,
    step_noise: Callable[[int], np.ndarray],
) -> np.ndarray:
    """Normalised chunk from the initial ``x`` (B, T_p, 7): one ``denoise(x, t)`` per step of ``table``
    (an exported sampler: ``kind`` "ddpm", "ddim" or "flow" and its ``coefficients``);
    ``step_noise(i)`` gives the noise of stochastic step i (called only where σ > 0, in step order)."""
    coefficients = table["coefficients"]
    if table["kind"] == "flow":  # Euler steps: x += dt · v, clipped after the last
        for c in coefficients:
            x = (x + c["dt"] * denoise(x, c["t"])).astype(np.float32, copy=False)
        return np.clip(x, -1.0, 1.0) if clip_sample else x
    ddpm = table["kind"] == "ddpm"
    for i, c in enumerate(coefficients):
        eps = denoise(x, c["t"])
        x0 = (x - c["sqrt_one_minus_ab_t"] * eps) / c["sqrt_ab_t"]
        if clip_sample:
            np.clip(x0, -1.0, 1.0, out=x0)
        x = c["c_x0"] * x0 + (c["c_xt"] * x if ddpm else c["c_eps"] * eps)
        if c["sigma"] > 0.0:
            x = x + c["sigma"] * step_noise(i)
        x = x.astype(np.float32, copy=False)
    return x


def step_coefficient_row(t: int, prev_t: int, coeffs: Mapping[str, float]) -> dict:
    """A scheduler.json row (used by the exporter): the step's scalars plus, for a diffusion
    sampler, √ᾱ_t and √(1−ᾱ_t) (a flow step has ``dt`` and ``last`` only)."""
    row = {"t": int(t), "prev_t": int(prev_t)}
    if "ab_t" in coeffs:
        ab = float(coeffs["ab_t"])
        row.update(sqrt_ab_t=math.sqrt(ab), sqrt_one_minus_ab_t=math.sqrt(1.0 - ab))
    row.update({k: float(v) for k, v in coeffs.items()})
    return row
