"""The flow-matching action head (rectified flow / conditional flow matching), beside DDPM.

Same transformer, same condition, same time-token table as the diffusion head; only what
the network learns and how a chunk is sampled differ.

Conventions. Flow time is discrete on the T train steps: index ``k ∈ {0, …, T-1}`` stands for
``τ = k / T`` (τ = 0 pure noise, τ → 1 the action), so the denoiser's integer time token and
the exported time table serve both heads unchanged. With ``a`` the normalised action chunk
and ``ε ~ N(0, I)`` of its shape::

    x_τ   = (1 − τ) ε + τ a               (straight path from noise to data)
    v     = a − ε                         (its constant velocity: the regression target)
    loss  = ‖ v_θ(x_τ, k, cond) − v ‖²    k ~ U{0 … T-1}

Sampling with K Euler steps (K must divide T, so every step's time lies on the grid:
K ∈ {1, 2, 4, 5, 10, 20, 25, 50, 100} for T = 100)::

    x ← ε;   for i = 0 … K-1:   k_i = i · T / K,   x ← x + (1 / K) · v_θ(x, k_i, cond)

and, with ``clip_sample``, the result is clipped to the action range [-1, 1]. The update is
deterministic: no per-step noise. One step (K = 1) is a single network call from pure noise.
"""

from __future__ import annotations

import torch


def flow_timesteps(num_train_timesteps: int, num_steps: int) -> list[int]:
    """The K grid indices ``i · T / K`` (i = 0 … K-1) the Euler steps evaluate the velocity at."""
    T, K = int(num_train_timesteps), int(num_steps)
    if not 1 <= K <= T or T % K:
        raise ValueError(f"flow steps must divide the {T} train steps (1 ≤ K ≤ {T}), got {num_steps!r}")
    return [i * T // K for i in range(K)]


class FlowMatchingScheduler:
    """Training target and Euler sampler of the flow head (see the module docstring)."""

    def __init__(self, num_train_timesteps: int = 100, clip_sample: bool = True, num_inference_steps: int | None = None):
        self.num_train_timesteps = int(num_train_timesteps)
        self.clip_sample = bool(clip_sample)
        self.set_timesteps(num_inference_steps or 1)

    @classmethod
    def from_preset(cls, preset, num_inference_steps: int | None = None) -> "FlowMatchingScheduler":
        """Scheduler of a :class:`~.presets.PolicyPreset` (default steps: its ``inference_steps``)."""
        return cls(preset.train_timesteps, preset.clip_sample, num_inference_steps or preset.inference_steps)

    def set_timesteps(self, num_inference_steps: int) -> "FlowMatchingScheduler":
        """Use K Euler steps (:func:`flow_timesteps`) for :meth:`step`."""
        self.timesteps: list[int] = flow_timesteps(self.num_train_timesteps, num_inference_steps)
        self.num_inference_steps = len(self.timesteps)
        self._next = {
            t: (self.timesteps[i + 1] if i + 1 < len(self.timesteps) else self.num_train_timesteps)
            for i, t in enumerate(self.timesteps)
        }
        return self

    def prev_timestep(self, t: int) -> int:
        """The grid index the step from ``t`` arrives at (T after the last step: τ = 1)."""
        try:
            return self._next[int(t)]
        except KeyError:
            raise ValueError(f"timestep {t} is not in the flow schedule {self.timesteps}") from None

    def tau(self, t) -> torch.Tensor | float:
        """Flow time τ = k / T of grid index ``k`` (tensor in, tensor out)."""
        return t / float(self.num_train_timesteps)

    # --- training ---------------------------------------------------------------------
    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_τ = (1 − τ) ε + τ a for ``x0`` = a (B, ...) at grid indices ``t`` (B,)."""
        tau = self.tau(torch.as_tensor(t, device=x0.device).to(x0.dtype).reshape(-1, *([1] * (x0.dim() - 1))))
        return (1.0 - tau) * noise + tau * x0

    @staticmethod
    def training_target(x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """The velocity v = a − ε the network regresses."""
        return x0 - noise

    # --- sampling ---------------------------------------------------------------------
    def step_coefficients(self, t: int, prev_t: int | None = None) -> dict[str, float]:
        """Scalars of one Euler step from grid index ``t``: ``dt`` (τ advanced), ``last`` (1.0 on the final step)."""
        nxt = self.prev_timestep(t) if prev_t is None else int(prev_t)
        return {"dt": (nxt - int(t)) / float(self.num_train_timesteps), "last": float(nxt >= self.num_train_timesteps)}

    def step(self, model_output: torch.Tensor, t, x_t: torch.Tensor, generator=None, noise=None, prev_t: int | None = None):
        """x ← x + dt · v (clipped to [-1, 1] after the last step when ``clip_sample``); ``generator`` /
        ``noise`` are accepted for the samplers' common signature and unused (the step is deterministic)."""
        t = int(t.reshape(-1)[0].item()) if isinstance(t, torch.Tensor) else int(t)
        c = self.step_coefficients(t, prev_t)
        out = x_t + c["dt"] * model_output
        return out.clamp(-1.0, 1.0) if self.clip_sample and c["last"] else out
