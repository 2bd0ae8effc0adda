"""The diffusion policy: per-modality ResNet18 encoders + noise-prediction transformer + sampler.

Batches are those of :class:`tactilab.policy.data.sequence_dataset.SequenceDataset`:
``obs.<sensor>`` (B, T_o, C, H, W) normalised images, ``obs.ee_pose`` (B, T_o, 7) and
``action`` (B, T_p, 7), both min-max normalised to [-1, 1]. A policy reads only the keys
of the sensors it was built for.

Per observation step the condition is ``[m_realsense | m_gelsight | m_evetac | ee_pose]``
(the selected modalities' 128-d latents in this fixed order, then the 7-d pose: thesis
eq. 4.7, N_m·128 + 7), for T_o steps. Training minimises the ε-MSE of eq. 3.29 at a
uniformly drawn train step; :meth:`DiffusionPolicy.sample` runs the preset's sampler
(or the one asked for) from N(0, I), encoding the observation once per call
(:meth:`~.denoiser.NoisePredictionTransformer.encode_condition`: the observation tokens'
cross-attention keys / values of every layer), the time tokens of all its steps in one
batched call (:meth:`~.denoiser.NoisePredictionTransformer.time_kv`), and per denoising
step only the action tokens through the decoder.
"""

from __future__ import annotations

from typing import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from tactilab.policy.data.sequence_dataset import SENSORS, validate_sensors
from tactilab.policy.model.denoiser import NoisePredictionTransformer
from tactilab.policy.model.presets import PolicyPreset, get_preset
from tactilab.policy.model.resnet import ResNet18
from tactilab.policy.model.schedulers import DDIMScheduler, DDPMScheduler, make_scheduler, training_scheduler
from tactilab.policy.model.stems import LightStem, StemSpec, stem_spec

"""Image modalities, in the order their latents are concatenated."""
SENSOR_CHANNELS = {"realsense": 3, "gelsight": 3, "evetac": 1}
ACTION_DIM = 7
LOWDIM_KEY = "obs.ee_pose"
ACTION_KEY = "action"


def canonical_sensors(sensors) -> tuple[str, ...]:
    """Validate a sensor combination; return it in the fixed order of :data:`SENSORS`."""
    s = validate_sensors(sensors)
    return tuple(x for x in SENSORS if x in s)


class ImageEncoder(nn.Module):
    """(N, C, H, W) normalised image → (N, latent_dim): resize by ``image_scale``, then ResNet18
    (``stem`` None) or the light stem of that sensor (:mod:`.stems`).

    Resize: ``image_scale = 1/k`` for an integer k ≥ 2 is k×k average pooling (for k = 2 this
    is exactly bilinear interpolation at 0.5, at less than half its cost); any other scale
    ≠ 1 is bilinear interpolation (``align_corners=False``).
    """

    def __init__(self, in_channels: int, latent_dim: int, width: int, image_scale: float = 1.0, stem: StemSpec | None = None):
        super().__init__()
        self.image_scale = float(image_scale)
        inv = 1.0 / self.image_scale
        self.pool = int(round(inv)) if self.image_scale < 1.0 and abs(inv - round(inv)) < 1e-9 else 0
        # ``resnet``: the module's name in checkpoints, kept for the light stems too.
        self.resnet = ResNet18(in_channels, latent_dim, width) if stem is None else LightStem(in_channels, latent_dim, stem)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.pool:
            x = F.avg_pool2d(x, self.pool)
        elif self.image_scale != 1.0:
            x = F.interpolate(x, scale_factor=self.image_scale, mode="bilinear", align_corners=False)
        return self.resnet(x)


class DiffusionPolicy(nn.Module):
    """A transformer Diffusion Policy for one preset and one sensor combination.

    ``sensors``: non-empty subset of ("realsense", "gelsight", "evetac") — stored in that
    order (:data:`SENSORS`), which is also the latent concatenation order.
    """

    def __init__(self, preset: PolicyPreset | str, sensors: tuple[str, ...]):
        super().__init__()
        self.preset = p = get_preset(preset)
        self.sensors = canonical_sensors(sensors)
        self.encoders = nn.ModuleDict(
            {
                s: ImageEncoder(SENSOR_CHANNELS[s], p.latent_dim, p.encoder_width, p.image_scale, stem_spec(p.encoder, s))
                for s in self.sensors
            }
        )
        self.cond_dim = len(self.sensors) * p.latent_dim + ACTION_DIM
        self.denoiser = NoisePredictionTransformer(
            cond_dim=self.cond_dim,
            action_dim=ACTION_DIM,
            obs_horizon=p.obs_horizon,
            pred_horizon=p.pred_horizon,
            d_model=p.d_model,
            n_layers=p.n_layers,
            n_heads=p.n_heads,
            ffn_mult=p.ffn_mult,
            dropout=p.dropout,
            causal_attn=p.causal_attn,
        )
        self.noise_scheduler = training_scheduler(p)

    # --- properties ---------------------------------------------------------------
    @property
    def obs_horizon(self) -> int:
        return self.preset.obs_horizon

    @property
    def pred_horizon(self) -> int:
        return self.preset.pred_horizon

    @property
    def action_horizon(self) -> int:
        return self.preset.action_horizon

    @property
    def action_dim(self) -> int:
        return ACTION_DIM

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def num_parameters(self, part: str | None = None) -> int:
        """Parameter count of the whole policy, or of ``"encoders"`` / ``"denoiser"``."""
        mod = self if part is None else getattr(self, part)
        return sum(q.numel() for q in mod.parameters())

    def required_keys(self) -> tuple[str, ...]:
        """Batch keys :meth:`condition` reads (plus ``action`` for :meth:`compute_loss`)."""
        return (*(f"obs.{s}" for s in self.sensors), LOWDIM_KEY)

    # --- observation → condition ----------------------------------------------------
    def _get(self, batch: Mapping[str, torch.Tensor], key: str) -> torch.Tensor:
        try:
            x = batch[key]
        except KeyError:
            raise KeyError(f"batch has no {key!r} (policy sensors {self.sensors}; has {sorted(batch)})") from None
        return x.to(self.device, torch.float32) if x.device != self.device or x.dtype != torch.float32 else x

    def modality_latents(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``{sensor: (B, T_o, latent_dim)}`` for the policy's sensors (reads only their keys)."""
        out = {}
        for s in self.sensors:
            x = self._get(batch, f"obs.{s}")
            if x.dim() != 5 or x.shape[1] != self.obs_horizon or x.shape[2] != SENSOR_CHANNELS[s]:
                raise ValueError(f"obs.{s}: expected (B, {self.obs_horizon}, {SENSOR_CHANNELS[s]}, H, W), got {tuple(x.shape)}")
            B, T = x.shape[:2]
            if self.preset.older_obs_no_grad and T > 1 and torch.is_grad_enabled():
                with torch.no_grad():  # the same latents; the backward skips the older steps' images
                    older = self.encoders[s](x[:, :-1].flatten(0, 1)).reshape(B, T - 1, -1)
                out[s] = torch.cat([older, self.encoders[s](x[:, -1]).unsqueeze(1)], dim=1)
            else:
                out[s] = self.encoders[s](x.flatten(0, 1)).reshape(B, T, -1)
        return out

    def condition(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(B, T_o, N_m·latent_dim + 7): latents in :data:`SENSORS` order, then ``obs.ee_pose``."""
        lat = self.modality_latents(batch)
        pose = self._get(batch, LOWDIM_KEY)
        if pose.dim() != 3 or pose.shape[1:] != (self.obs_horizon, ACTION_DIM):
            raise ValueError(f"{LOWDIM_KEY}: expected (B, {self.obs_horizon}, {ACTION_DIM}), got {tuple(pose.shape)}")
        return torch.cat([*(lat[s] for s in self.sensors), pose], dim=-1)

    # --- training -----------------------------------------------------------------
    def _randn(self, shape, generator: torch.Generator | None) -> torch.Tensor:
        dev = generator.device if generator is not None else self.device
        return torch.randn(shape, generator=generator, device=dev).to(self.device)

    def compute_loss(self, batch: Mapping[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """The head's regression MSE on ``batch["action"]`` at t ~ U{0 … T-1}, ε ~ N(0, I): ε-prediction
        (eq. 3.29) for the diffusion head, the velocity a − ε for the flow head (:mod:`.flow`); averaged
        over the preset's ``noise_draws`` noisings of each sample."""
        x0 = self._get(batch, ACTION_KEY)
        if x0.dim() != 3 or x0.shape[1:] != (self.pred_horizon, ACTION_DIM):
            raise ValueError(f"action: expected (B, {self.pred_horizon}, {ACTION_DIM}), got {tuple(x0.shape)}")
        cond = self.condition(batch)
        draws = self.preset.noise_draws
        if draws > 1:  # the encoders (about half of a step) run once; the head sees more noisings of each chunk
            cond, x0 = cond.repeat_interleave(draws, 0), x0.repeat_interleave(draws, 0)
        B = x0.shape[0]
        noise = self._randn(x0.shape, generator)
        dev = generator.device if generator is not None else self.device
        t = torch.randint(0, self.preset.train_timesteps, (B,), generator=generator, device=dev).to(self.device)
        x_t = self.noise_scheduler.add_noise(x0, noise, t)
        return F.mse_loss(self.denoiser(x_t, t, cond), self.noise_scheduler.training_target(x0, noise))

    def forward(self, batch: Mapping[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """Same as :meth:`compute_loss` (so the policy can be wrapped by DDP / called directly)."""
        return self.compute_loss(batch, generator)

    # --- inference ----------------------------------------------------------------
    def make_sampler(self, sampler: str | None = None, steps: int | None = None) -> DDPMScheduler | DDIMScheduler:
        """Scheduler for sampling: the preset's ``inference_sampler`` / ``inference_steps`` by default."""
        return make_scheduler(sampler or self.preset.inference_sampler, self.preset, steps or self.preset.inference_steps)

    @torch.no_grad()
    def sample(
        self,
        batch: Mapping[str, torch.Tensor],
        generator: torch.Generator | None = None,
        sampler: str | None = None,
        steps: int | None = None,
        initial_noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Normalised action chunk (B, T_p, 7) for the observations in ``batch``.

        ``sampler``: "ddpm" / "ddim" / "flow" (default: the preset's); ``steps``: reverse (Euler) steps
        (default: the preset's ``inference_steps``); ``initial_noise``: x_{T-1} (B, T_p, 7)
        (default: drawn from ``generator``). DDPM also draws its per-step noise from
        ``generator``. Runs in whatever train/eval mode the module is in — call ``eval()``.
        """
        return self.sample_from_condition(self.condition(batch), generator, sampler, steps, initial_noise)

    @torch.no_grad()
    def sample_from_condition(
        self,
        cond: torch.Tensor,
        generator: torch.Generator | None = None,
        sampler: str | None = None,
        steps: int | None = None,
        initial_noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:meth:`sample` from a computed :meth:`condition` (B, T_o, cond_dim): the encoders skipped."""
        sched = self.make_sampler(sampler, steps)
        memory = self.denoiser.encode_condition(cond)
        B = memory.shape[0]
        shape = (B, self.pred_horizon, ACTION_DIM)
        if initial_noise is not None:
            if tuple(initial_noise.shape) != shape:
                raise ValueError(f"initial_noise: expected {shape}, got {tuple(initial_noise.shape)}")
            x = initial_noise.to(self.device, torch.float32)
        else:
            x = self._randn(shape, generator)
        steps_t = torch.tensor(sched.timesteps, dtype=torch.long, device=self.device)
        time_kv = self.denoiser.time_kv(steps_t)  # (K, L, 2, H, 1, d_head): the step-only part, batched once
        for i, t in enumerate(sched.timesteps):
            eps = self.denoiser.denoise_step(x, steps_t[i].expand(B), memory, time_kv=time_kv[i : i + 1])
            x = sched.step(eps, t, x, generator=generator)
        return x

    # --- checkpoints ----------------------------------------------------------------
    def config_dict(self) -> dict:
        """JSON-able ``{"preset": {...}, "sensors": [...]}`` that rebuilds this architecture."""
        return {"preset": self.preset.to_dict(), "sensors": list(self.sensors)}

    @classmethod
    def from_config_dict(cls, config: Mapping) -> "DiffusionPolicy":
        """A freshly initialised policy from :meth:`config_dict` output (load the state dict after)."""
        try:
            preset, sensors = config["preset"], config["sensors"]
        except (KeyError, TypeError):
            raise ValueError("policy config must have 'preset' (dict or preset name) and 'sensors'") from None
        preset = get_preset(preset) if isinstance(preset, (str, PolicyPreset)) else PolicyPreset.from_dict(dict(preset))
        return cls(preset, tuple(sensors))
