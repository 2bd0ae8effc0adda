"""How an inference draws its chunk: several draws averaged (``chunk_samples``), the noise scale.

A diffusion / flow sampler turns Gaussian noise into one chunk of the demonstrations' action
distribution. On this task a single draw places the press with the draw's noise (± 3 mm along the
plate normal ≈ ± 2 N; docs/results.md, "Several draws per inference"): what the trials reward is
the centre of that distribution. Two ways to get nearer to it, both checked here:

- ``chunk_samples`` K: draw K chunks from one condition and follow their mean (K× the denoiser work);
- ``noise_scale`` s: start the sampler from s·N(0, I) (and scale a stochastic sampler's step noise
  alike); s = 0 runs the deterministic DDIM / flow ODE from the prior's centre, at one draw's cost.
"""

from __future__ import annotations

import math

import numpy as np

MAX_CHUNK_SAMPLES = 64
"""Most chunks one inference may draw (``chunk_samples``): the denoiser's batch grows by it."""

MAX_NOISE_SCALE = 4.0
"""Largest ``noise_scale``: beyond a few standard deviations the sampler leaves what it was trained on."""


def checked_chunk_samples(k) -> int:
    """``k`` as the chunks one inference draws: an integer in [1, :data:`MAX_CHUNK_SAMPLES`] (ValueError otherwise)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= MAX_CHUNK_SAMPLES:
        raise ValueError(f"chunk_samples must be an integer in [1, {MAX_CHUNK_SAMPLES}], got {k!r}")
    return int(k)


def checked_noise_scale(s) -> float:
    """``s`` as the sampler's noise scale: a finite number in [0, :data:`MAX_NOISE_SCALE`] (ValueError otherwise)."""
    if isinstance(s, bool) or not isinstance(s, (int, float, np.integer, np.floating)):
        raise ValueError(f"noise_scale must be a number in [0, {MAX_NOISE_SCALE}], got {s!r}")
    s = float(s)
    if not math.isfinite(s) or not 0.0 <= s <= MAX_NOISE_SCALE:
        raise ValueError(f"noise_scale must be a number in [0, {MAX_NOISE_SCALE}], got {s!r}")
    return s


def checked_draws(chunk_samples, noise_scale) -> tuple[int, float]:
    """Both options checked together: K > 1 draws at noise scale 0 would be K copies of one chunk."""
    k, s = checked_chunk_samples(chunk_samples), checked_noise_scale(noise_scale)
    if k > 1 and s == 0.0:
        raise ValueError(f"chunk_samples {k} with noise_scale 0 draws the same chunk {k} times: use chunk_samples 1")
    return k, s
