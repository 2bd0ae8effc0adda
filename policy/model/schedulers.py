"""DDPM and DDIM noise schedulers for ε-prediction, in plain torch (no diffusers).

Conventions. Train timesteps are ``t ∈ {0, …, T-1}``; ``x_t`` has noise level
``ᾱ_t = alphas_cumprod[t]`` and the clean sample is ``x_{-1} = x_0`` with ``ᾱ_{-1} = 1``.

Cosine schedule (Nichol & Dhariwal 2021, "improved DDPM", s = 0.008)::

    f(u)  = cos²( (u + s) / (1 + s) · π/2 )
    β_t   = clip( 1 − f((t+1)/T) / f(t/T),  beta_start, beta_end )      t = 0 … T-1
    α_t   = 1 − β_t,     ᾱ_t = ∏_{i≤t} α_i

While no β is clipped, ᾱ_t = f((t+1)/T) / f(0) exactly (the product telescopes). The
thesis' β range [1e-4, 0.2] is applied as this clip range: with T = 100 the
cosine betas start at 6.3e-4 (the lower bound never binds) and pass 0.2 in the last 9
steps (t ≥ 91), which caps them there: ᾱ_{T-1} ≈ 2.6e-3 instead of 0, i.e. x_{T-1} keeps
a signal amplitude √ᾱ ≈ 0.05 — close enough to the N(0, I) that sampling starts from.

Forward process (thesis eq. 3.1): ``x_t = √ᾱ_t x_0 + √(1−ᾱ_t) ε`` (:meth:`add_noise`).

Inference uses K of the T steps, evenly spaced from T-1 down to 0
(``τ_i = round((T-1)(K-1-i)/(K-1))``, i = 0 … K-1; K = T gives every step, thesis: 30
of 100). A reverse step goes from ``t = τ_i`` to ``p = τ_{i+1}`` (p = -1 after the last),
with ``ᾱ_p`` taken from the table (1 for p = -1). Both samplers first predict
``x̂_0 = (x_t − √(1−ᾱ_t) ε_θ) / √ᾱ_t`` (eq. 3.19), clipped to [-1, 1] when
``clip_sample`` (actions are min-max normalised to that range).

DDPM (Ho et al.; thesis eq. 3.17/3.18 with the effective ``α = ᾱ_t/ᾱ_p``, ``β = 1 − α``)::

    μ     = √ᾱ_p β / (1−ᾱ_t) · x̂_0 + √α (1−ᾱ_p) / (1−ᾱ_t) · x_t
    σ²    = (1−ᾱ_p) / (1−ᾱ_t) · β                    ("fixed small" variance)
    x_p   = μ + σ z,   z ~ N(0, I)   (σ = 0 on the last step)

which without clipping equals eq. 3.27, ``μ = (x_t − β/√(1−ᾱ_t) ε_θ) / √α``.

DDIM (Song et al. 2021)::

    σ     = η √((1−ᾱ_p)/(1−ᾱ_t)) √(1 − ᾱ_t/ᾱ_p)
    x_p   = √ᾱ_p x̂_0 + √(1−ᾱ_p−σ²) ε_θ + σ z

deterministic for η = 0 (the default): then a perfect ε (the true noise of x_t) maps
x_t onto the same forward trajectory, and the last step returns x_0 itself.

Both schedulers expose ``betas``, ``alphas``, ``alphas_cumprod`` (float64, length T) and the
current inference ``timesteps``; :meth:`step_coefficients` gives the scalars of one step
(e.g. for a numpy runtime).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

from tactilab.policy.model.flow import FlowMatchingScheduler

COSINE_S = 0.008


def cosine_f(u: float, s: float = COSINE_S) -> float:
    """f(u) = cos²((u + s)/(1 + s) · π/2) of the cosine schedule."""
    return math.cos((u + s) / (1.0 + s) * math.pi / 2.0) ** 2


def cosine_betas(num_train_timesteps: int, beta_start: float = 1e-4, beta_end: float = 0.2) -> torch.Tensor:
    """β_t = clip(1 − f((t+1)/T)/f(t/T), beta_start, beta_end), t = 0 … T-1 (float64)."""
    T = int(num_train_timesteps)
    raw = [1.0 - cosine_f((t + 1) / T) / cosine_f(t / T) for t in range(T)]
    return torch.tensor(raw, dtype=torch.float64).clamp(beta_start, beta_end)


def evenly_spaced_timesteps(num_train_timesteps: int, num_steps: int) -> list[int]:
    """K = ``num_steps`` distinct train steps from T-1 down to 0, evenly spaced (rounded half up)."""
    T, K = int(num_train_timesteps), int(num_steps)
    if not 1 <= K <= T:
        raise ValueError(f"inference steps must be in [1, {T}], got {num_steps!r}")
    if K == 1:
        return [T - 1]
    return [int(math.floor((T - 1) * (K - 1 - i) / (K - 1) + 0.5)) for i in range(K)]


def _scalar_t(t) -> int:
    if isinstance(t, torch.Tensor):
        if t.numel() != 1:
            t = t.reshape(-1)
            if not bool((t == t[0]).all()):
                raise ValueError("step(): all batch entries must share one timestep")
            t = t[0]
        return int(t.item())
    return int(t)


class _CosineScheduler:
    """Shared schedule, forward process and inference-timestep bookkeeping."""

    def __init__(
        self,
        num_train_timesteps: int = 100,
        beta_start: float = 1e-4,
        beta_end: float = 0.2,
        clip_sample: bool = True,
        num_inference_steps: int | None = None,
    ):
        self.num_train_timesteps = int(num_train_timesteps)
        self.beta_start, self.beta_end = float(beta_start), float(beta_end)
        self.clip_sample = bool(clip_sample)
        self.betas = cosine_betas(self.num_train_timesteps, beta_start, beta_end)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)
        self.set_timesteps(num_inference_steps or self.num_train_timesteps)

    @classmethod
    def from_preset(cls, preset, num_inference_steps: int | None = None, **kw):
        """Scheduler of a :class:`~.presets.PolicyPreset` (default steps: its ``inference_steps``)."""
        return cls(
            num_train_timesteps=preset.train_timesteps,
            beta_start=preset.beta_start,
            beta_end=preset.beta_end,
            clip_sample=preset.clip_sample,
            num_inference_steps=num_inference_steps or preset.inference_steps,
            **kw,
        )

    # --- bookkeeping --------------------------------------------------------------
    def set_timesteps(self, num_inference_steps: int) -> "_CosineScheduler":
        """Use K evenly spaced steps (:func:`evenly_spaced_timesteps`) for :meth:`step`."""
        self.timesteps: list[int] = evenly_spaced_timesteps(self.num_train_timesteps, num_inference_steps)
        self.num_inference_steps = len(self.timesteps)
        self._prev = {t: (self.timesteps[i + 1] if i + 1 < len(self.timesteps) else -1) for i, t in enumerate(self.timesteps)}
        return self

    def prev_timestep(self, t: int) -> int:
        """The step after ``t`` in the current inference schedule (-1 after the last)."""
        try:
            return self._prev[int(t)]
        except KeyError:
            raise ValueError(f"timestep {t} is not in the inference schedule {self.timesteps}") from None

    def alpha_bar(self, t: int) -> float:
        """ᾱ_t, with ᾱ_{-1} = 1."""
        return 1.0 if t < 0 else float(self.alphas_cumprod[t])

    # --- forward process ----------------------------------------------------------
    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t = √ᾱ_t x0 + √(1−ᾱ_t) ε; ``t``: (B,) integer steps (or a scalar) for x0 (B, ...)."""
        t = torch.as_tensor(t, device=x0.device).long().reshape(-1)
        ab = self._alphas_cumprod_on(x0.device, x0.dtype)[t]
        ab = ab.reshape(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise

    def _alphas_cumprod_on(self, device, dtype) -> torch.Tensor:
        """ᾱ table cast to ``dtype`` on ``device`` (cached: no host transfer per training step)."""
        key = (torch.device(device), dtype)
        cache = self.__dict__.setdefault("_ab_cache", {})
        if key not in cache:
            cache[key] = self.alphas_cumprod.to(device=device, dtype=dtype)
        return cache[key]

    @staticmethod
    def training_target(x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """What the ε-prediction network regresses: the noise itself (eq. 3.29)."""
        return noise

    def predict_x0(self, model_output: torch.Tensor, t: int, x_t: torch.Tensor) -> torch.Tensor:
        """x̂_0 = (x_t − √(1−ᾱ_t) ε) / √ᾱ_t, clipped to [-1, 1] when ``clip_sample``."""
        ab = self.alpha_bar(t)
        x0 = (x_t - math.sqrt(1.0 - ab) * model_output) / math.sqrt(ab)
        return x0.clamp(-1.0, 1.0) if self.clip_sample else x0

    @staticmethod
    def _noise_like(x: torch.Tensor, generator: torch.Generator | None, noise: torch.Tensor | None):
        if noise is not None:
            return noise.to(device=x.device, dtype=x.dtype)
        dev = generator.device if generator is not None else x.device
        return torch.randn(x.shape, generator=generator, device=dev, dtype=x.dtype).to(x.device)


class DDPMScheduler(_CosineScheduler):
    """DDPM ancestral sampler (ε-prediction, fixed-small variance) on K of T steps; see module doc."""

    def step_coefficients(self, t: int, prev_t: int | None = None) -> dict[str, float]:
        """Scalars of one step t → p: ``ab_t, ab_prev, c_x0, c_xt, sigma`` with
        ``x_p = c_x0 · x̂_0 + c_xt · x_t + sigma · z``."""
        t = int(t)
        p = self.prev_timestep(t) if prev_t is None else int(prev_t)
        ab_t, ab_p = self.alpha_bar(t), self.alpha_bar(p)
        alpha = ab_t / ab_p
        beta = 1.0 - alpha
        c_x0 = math.sqrt(ab_p) * beta / (1.0 - ab_t)
        c_xt = math.sqrt(alpha) * (1.0 - ab_p) / (1.0 - ab_t)
        var = (1.0 - ab_p) / (1.0 - ab_t) * beta if p >= 0 else 0.0
        return {"ab_t": ab_t, "ab_prev": ab_p, "c_x0": c_x0, "c_xt": c_xt, "sigma": math.sqrt(max(var, 0.0))}

    def step(
        self,
        model_output: torch.Tensor,
        t,
        x_t: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        prev_t: int | None = None,
    ) -> torch.Tensor:
        """x_p from x_t and the predicted noise ``model_output`` (posterior mean + σ·z).

        ``noise``: the z to use (else drawn from ``generator``); ``prev_t``: override the next
        step of the schedule (-1 = to x_0).
        """
        t = _scalar_t(t)
        c = self.step_coefficients(t, prev_t)
        x0 = self.predict_x0(model_output, t, x_t)
        out = c["c_x0"] * x0 + c["c_xt"] * x_t
        if c["sigma"] > 0.0:
            out = out + c["sigma"] * self._noise_like(x_t, generator, noise)
        return out


class DDIMScheduler(_CosineScheduler):
    """DDIM sampler (ε-prediction) on K of T steps; ``eta`` = 0 (default) is deterministic."""

    def __init__(self, *args, eta: float = 0.0, **kw):
        super().__init__(*args, **kw)
        if eta < 0:
            raise ValueError(f"eta must be >= 0, got {eta!r}")
        self.eta = float(eta)

    def step_coefficients(self, t: int, prev_t: int | None = None, eta: float | None = None) -> dict[str, float]:
        """Scalars of one step t → p: ``x_p = c_x0 · x̂_0 + c_eps · ε + sigma · z``."""
        t = int(t)
        p = self.prev_timestep(t) if prev_t is None else int(prev_t)
        eta = self.eta if eta is None else float(eta)
        ab_t, ab_p = self.alpha_bar(t), self.alpha_bar(p)
        sigma = eta * math.sqrt((1.0 - ab_p) / (1.0 - ab_t)) * math.sqrt(max(1.0 - ab_t / ab_p, 0.0))
        return {
            "ab_t": ab_t,
            "ab_prev": ab_p,
            "c_x0": math.sqrt(ab_p),
            "c_eps": math.sqrt(max(1.0 - ab_p - sigma**2, 0.0)),
            "sigma": sigma,
        }

    def step(
        self,
        model_output: torch.Tensor,
        t,
        x_t: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        prev_t: int | None = None,
        eta: float | None = None,
    ) -> torch.Tensor:
        """x_p = √ᾱ_p x̂_0 + √(1−ᾱ_p−σ²) ε_θ + σ z (z only drawn when σ > 0)."""
        t = _scalar_t(t)
        c = self.step_coefficients(t, prev_t, eta)
        x0 = self.predict_x0(model_output, t, x_t)
        out = c["c_x0"] * x0 + c["c_eps"] * model_output
        if c["sigma"] > 0.0:
            out = out + c["sigma"] * self._noise_like(x_t, generator, noise)
        return out


SCHEDULERS = {"ddpm": DDPMScheduler, "ddim": DDIMScheduler, "flow": FlowMatchingScheduler}
"""Sampler name → scheduler class (``flow``: Euler steps of the flow head, :mod:`.flow`)."""
TRAINING_SCHEDULERS = {"ddpm": DDPMScheduler, "flow": FlowMatchingScheduler}
"""Action head → the scheduler whose ``add_noise`` / ``training_target`` define its loss."""


def make_scheduler(kind: str, preset, num_inference_steps: int | None = None):
    """``"ddpm"``, ``"ddim"`` or ``"flow"`` scheduler for a preset (DDIM gets the preset's ``ddim_eta``)."""
    if kind not in SCHEDULERS:
        raise ValueError(f"unknown sampler {kind!r}; choose from {tuple(SCHEDULERS)}")
    kw = {"eta": preset.ddim_eta} if kind == "ddim" else {}
    return SCHEDULERS[kind].from_preset(preset, num_inference_steps, **kw)


def training_scheduler(preset):
    """The scheduler of the preset's ``head`` for training (noising and the regression target)."""
    return TRAINING_SCHEDULERS[preset.head].from_preset(preset)


__all__: Sequence[str] = (
    "DDPMScheduler",
    "DDIMScheduler",
    "FlowMatchingScheduler",
    "make_scheduler",
    "training_scheduler",
    "cosine_betas",
    "cosine_f",
    "evenly_spaced_timesteps",
)
