"""Policy presets: every hyperparameter of a diffusion policy in one frozen dataclass.

A preset plus a sensor combination fully define a policy (:class:`~.policy.DiffusionPolicy`).
Two presets ship:

- ``thesis`` — Tables 5.2, 5.5 and 5.6 of the thesis exactly (ResNet18 width 64 on the full
  image sizes, 128-d latents, 8 decoder layers, 4 heads, embedding 512, DDPM 100 train
  steps with a cosine schedule, β in [1e-4, 0.2], 30 DDPM steps at inference, 2000 epochs
  of batch 128 at lr 1e-4 with 500 warm-up steps). Values the thesis does not state
  (dropout, weight decay, EMA, gradient clipping) are marked as assumptions. A GPU model:
  ~70 M parameters with all three sensors.
- ``cpu`` — a small policy that trains on a 2-core CPU (16 epochs ≈ 13 min on the 84-demo
  train split, ~7000 samples at 10 Hz) and runs ≥ 25 Hz through onnxruntime; see :data:`CPU`
  for the measured step cost behind its numbers. Its 16 epochs give a low open-loop error but
  no closed-loop success; the study trains it for 80 epochs on jostled demonstrations
  (:mod:`tactilab.backend.study.plan`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from tactilab.robot.evetac_frames import MAX_WINDOW_FRAMES

SAMPLERS = ("ddpm", "ddim", "flow")
ENCODERS = ("resnet18", "light", "light-keypoints")
HEAD_SAMPLERS = {"ddpm": ("ddpm", "ddim"), "flow": ("flow",)}
"""Action head → the samplers that can draw from it: the ε-prediction diffusion head samples with DDPM
or DDIM, the flow-matching head (:mod:`.flow`) with Euler steps."""
MAX_NOISE_DRAWS = 64
"""Most (t, ε) draws per sample (``noise_draws``): the denoiser's training batch is the batch times this."""
HEAD_DEFAULTS = {
    "ddpm": {"inference_sampler": "ddim", "inference_steps": 10},
    "flow": {"inference_sampler": "flow", "inference_steps": 4},
}
"""The sampler a run gets when it changes the head and names no sampler."""


@dataclass(frozen=True)
class PolicyPreset:
    """Hyperparameters of one diffusion policy (units: steps are downsampled policy steps).

    Encoder: ``encoder`` "resnet18" (one ResNet18 per image modality, :mod:`.resnet`, thesis) or
      "light" (a small stem sized for each sensor's cue, :mod:`.stems`; ``encoder_width`` unused) or
      "light-keypoints" (the same with keypoint pooling on GelSight and RealSense);
      ``encoder_width`` base channels of the ResNet (stages ×1, ×2, ×4, ×8; thesis 64);
      ``image_scale`` resize factor applied inside the model before the encoder (bilinear;
      0.5 on the policy shapes = exact 2×2 average pooling; thesis 1.0);
      ``latent_dim`` output length per modality and step (thesis 128).
    Noise-prediction transformer (:mod:`.denoiser`):
      ``n_layers`` decoder layers, ``n_heads`` attention heads, ``d_model`` embedding length,
      ``ffn_mult`` feed-forward width as a multiple of ``d_model``, ``dropout`` (attention,
      feed-forward and embeddings), ``causal_attn`` causal self-attention mask on the action
      tokens.
    Horizons (Table 5.2): ``obs_horizon`` T_o, ``pred_horizon`` T_p, ``action_horizon`` T_a.
    Observation: ``evetac_window_frames`` Evetac frames (10 ms each) merged into one observation
      step, newest event per pixel (1: the latest frame alone; 10 at f_ds 10 Hz: every event since
      the previous step, the accumulation of thesis Fig. 3.3).
    Action head: ``head`` "ddpm" (ε-prediction diffusion, thesis) or "flow" (flow matching,
      :mod:`.flow`: velocity prediction on the same T-step time grid, Euler sampling).
    Diffusion (:mod:`.schedulers`): ``train_timesteps`` T; ``beta_start``/``beta_end`` the
      clip range of the cosine-schedule betas (the thesis' β range, 1e-4 … 0.2); ``clip_sample`` clip the predicted
      x0 to the normalised action range [-1, 1] in each reverse step; ``inference_sampler``
      "ddpm" (thesis) or "ddim" ("flow" for the flow head); ``inference_steps`` reverse (Euler) steps at inference (evenly spaced
      subset of the T train steps); ``ddim_eta`` DDIM stochasticity (0 = deterministic).
    Training (read by the training loop): ``epochs``, ``batch_size``, ``lr`` (AdamW peak),
      ``warmup_steps`` (linear warm-up, then cosine annealing), ``weight_decay``,
      ``ema_decay`` (max decay of the EMA weights), ``grad_clip_norm`` (max global L2 norm),
      ``noise_draws`` (t, ε) draws per sample in each step: the encoders run once per sample and the
      head's loss is averaged over this many noisings of its chunk (1: the thesis' one draw);
      ``older_obs_no_grad`` encode the observation steps before the latest one without gradient in
      training (their latents still condition the head, the encoders learn from the latest step only:
      at T_o = 2 the encoders' backward runs on half the images; False: the thesis).
    """

    name: str = "custom"
    # encoder
    encoder: str = "resnet18"
    encoder_width: int = 64
    image_scale: float = 1.0
    latent_dim: int = 128
    # transformer
    n_layers: int = 8
    n_heads: int = 4
    d_model: int = 512
    ffn_mult: int = 4
    dropout: float = 0.1
    causal_attn: bool = True
    # horizons
    obs_horizon: int = 2
    pred_horizon: int = 10
    action_horizon: int = 8
    # observation
    evetac_window_frames: int = 1
    # action head
    head: str = "ddpm"
    # diffusion
    train_timesteps: int = 100
    beta_start: float = 1e-4
    beta_end: float = 0.2
    clip_sample: bool = True
    inference_sampler: str = "ddpm"
    inference_steps: int = 30
    ddim_eta: float = 0.0
    # training
    epochs: int = 2000
    batch_size: int = 128
    lr: float = 1e-4
    warmup_steps: int = 500
    weight_decay: float = 1e-3
    ema_decay: float = 0.9999
    grad_clip_norm: float = 1.0
    noise_draws: int = 1
    older_obs_no_grad: bool = False

    def __post_init__(self):
        def pos_int(name):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")

        for n in (
            "encoder_width",
            "latent_dim",
            "n_layers",
            "n_heads",
            "d_model",
            "ffn_mult",
            "obs_horizon",
            "pred_horizon",
            "action_horizon",
            "train_timesteps",
            "inference_steps",
            "epochs",
            "batch_size",
            "noise_draws",
            "evetac_window_frames",
        ):
            pos_int(n)
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in (bool, "bool") and not isinstance(value, bool):
                raise ValueError(f"{f.name} must be a bool (true / false), got {value!r}")
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{f.name} must be finite, got {value!r}")
        if self.noise_draws > MAX_NOISE_DRAWS:
            raise ValueError(f"noise_draws must be <= {MAX_NOISE_DRAWS} (the head's batch grows by it), got {self.noise_draws}")
        if self.evetac_window_frames > MAX_WINDOW_FRAMES:
            raise ValueError(f"evetac_window_frames must be <= {MAX_WINDOW_FRAMES}, got {self.evetac_window_frames}")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if self.d_model % 2:
            raise ValueError(f"d_model must be even (sinusoidal step embedding), got {self.d_model}")
        if not 0.0 < self.image_scale <= 4.0:
            raise ValueError(f"image_scale must be in (0, 4], got {self.image_scale!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if self.pred_horizon < self.obs_horizon:
            raise ValueError(f"pred_horizon ({self.pred_horizon}) must be >= obs_horizon ({self.obs_horizon})")
        if self.action_horizon > self.pred_horizon - self.obs_horizon + 1:
            raise ValueError(
                f"action_horizon ({self.action_horizon}) must be <= pred_horizon - obs_horizon + 1 "
                f"({self.pred_horizon - self.obs_horizon + 1}): the chunk executes from the current step"
            )
        if not 0.0 < self.beta_start < self.beta_end < 1.0:
            raise ValueError(f"need 0 < beta_start < beta_end < 1, got [{self.beta_start}, {self.beta_end}]")
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.head not in HEAD_SAMPLERS:
            raise ValueError(f"head must be one of {tuple(HEAD_SAMPLERS)}, got {self.head!r}")
        if self.inference_sampler not in HEAD_SAMPLERS[self.head]:
            raise ValueError(
                f"inference_sampler must be one of {HEAD_SAMPLERS[self.head]} for head {self.head!r}, "
                f"got {self.inference_sampler!r}"
            )
        if self.head == "flow" and self.train_timesteps % self.inference_steps:
            raise ValueError(
                f"inference_steps ({self.inference_steps}) must divide train_timesteps ({self.train_timesteps}) for the flow head"
            )
        if self.inference_steps > self.train_timesteps:
            raise ValueError(f"inference_steps ({self.inference_steps}) must be <= train_timesteps ({self.train_timesteps})")
        if self.ddim_eta < 0:
            raise ValueError(f"ddim_eta must be >= 0, got {self.ddim_eta!r}")
        if self.lr <= 0 or self.weight_decay < 0 or self.warmup_steps < 0 or self.grad_clip_norm <= 0:
            raise ValueError("lr and grad_clip_norm must be > 0, weight_decay and warmup_steps >= 0")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")

    def to_dict(self) -> dict:
        """Plain-JSON form (checkpoints, manifests)."""
        return asdict(self)

    @classmethod
    def refuse_unknown_fields(cls, names) -> None:
        """ValueError naming every entry of ``names`` that is not a preset field (and the known ones)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(names) - known)
        if unknown:
            raise ValueError(f"unknown preset field(s) {unknown}; known: {sorted(known)}")

    @classmethod
    def from_dict(cls, data: dict) -> "PolicyPreset":
        """Inverse of :meth:`to_dict`; unknown keys are an error (ValueError naming them)."""
        cls.refuse_unknown_fields(data)
        return cls(**data)

    def replace(self, **changes) -> "PolicyPreset":
        """A copy with some fields changed (validated again; unknown fields are a ValueError). Changing
        ``head`` without naming a sampler also switches to that head's default sampler (:data:`HEAD_DEFAULTS`)."""
        self.refuse_unknown_fields(changes)
        head = changes.get("head", self.head)
        if head != self.head and head in HEAD_DEFAULTS and "inference_sampler" not in changes:
            changes = {**HEAD_DEFAULTS[head], **changes}
        return replace(self, **changes)


THESIS = PolicyPreset(
    name="thesis",
    encoder_width=64,
    image_scale=1.0,
    latent_dim=128,
    n_layers=8,
    n_heads=4,
    d_model=512,
    ffn_mult=4,  # assumption: Chi et al.'s transformer (4 × d_model)
    dropout=0.1,  # assumption: not in the thesis
    causal_attn=True,
    obs_horizon=2,
    pred_horizon=10,
    action_horizon=8,
    train_timesteps=100,
    beta_start=1e-4,
    beta_end=0.2,
    clip_sample=True,
    inference_sampler="ddpm",
    inference_steps=30,
    epochs=2000,
    batch_size=128,
    lr=1e-4,
    warmup_steps=500,
    weight_decay=1e-3,  # assumption: Chi et al.'s transformer setting
    ema_decay=0.9999,  # assumption: Chi et al.'s EMA maximum
    grad_clip_norm=1.0,  # assumption
)
"""Thesis Tables 5.2 / 5.5 / 5.6 (a GPU model, ~70 M parameters with all three sensors)."""


CPU = PolicyPreset(
    name="cpu",
    encoder_width=16,
    image_scale=0.5,
    latent_dim=128,
    n_layers=4,
    n_heads=4,
    d_model=256,
    ffn_mult=4,
    dropout=0.0,
    causal_attn=True,
    obs_horizon=2,
    pred_horizon=10,
    action_horizon=8,
    train_timesteps=100,
    beta_start=1e-4,
    beta_end=0.2,
    clip_sample=True,
    inference_sampler="ddim",
    inference_steps=10,
    epochs=16,
    batch_size=64,
    lr=5e-4,
    warmup_steps=100,
    weight_decay=1e-3,
    ema_decay=0.995,
    grad_clip_norm=1.0,
)
"""The 2-core CPU preset: trainable in ≤ 20 min on the 84-demo train split (16 epochs).

Closed loop in the simulated cell that budget is not enough (0 % success, see the study plan's
docstring); the thesis study trains this preset for 80 epochs.

Size (7.1 M parameters with all three sensors, as the 7 M variant of NOTES "Policy cost"
that ran DDIM-10 at ~77 Hz through onnxruntime): ResNet18 at width 16 (¼ of the thesis
width, ~1/16 of the conv FLOPs) on half-size images (``image_scale`` 0.5: GelSight / Evetac
54×72, RealSense 60×60 — another ¼ of the FLOPs; the match imprint, contact events and
scene layout stay readable at that size), still 128-d latents so the condition layout
(N_m·128 + 7) and the analyses that read latents are the thesis' ones; a 4-layer, 4-head
decoder of width 256. DDIM with 10 deterministic steps at inference (the thesis' DDPM-30
costs 3× the denoising; stays selectable per call).

Measured here (2 cores, torch 2.13 CPU, ``torch.set_num_threads(2)``, all three sensors,
batch 64, AdamW step included, quiet machine): **≈ 355 ms per training step** (~2/3 of it
the three encoders' forward + backward); the augmenting loader adds ≈ 22 ms per batch
(``tactilab.policy.data.loader_bench``: ~2960 samples/s). One sample() at batch 1 (DDIM-10,
torch eager): ≈ 36 ms.

Budget: ~7000 samples / 64 = ~109 steps per epoch ≈ 41 s; 16 epochs = ~1750 optimizer
steps ≈ 11 min of training. Evaluation per epoch (test loss ≈ 160 ms + DDIM-10 sampled
actions ≈ 460 ms per batch of 64, measured alike) costs ≈ 5 s on the trainer's default
512 test samples (≈ 20 s on all ~2000 of the 24 test demos); building the datasets ≈ 40 s.
Total ≈ 13 min (≈ 17 min evaluating the whole test split every epoch): a margin under
20 min for a busier or slower machine. With ~1/100 of the thesis' optimizer steps (2000 epochs × 84 demos) the peak lr
is 5e-4 (the small model is stable there with clipping at norm 1), the warm-up 100 steps
(~1 epoch), and the EMA decay 0.995 (an averaging horizon of ~200 steps ≈ 2 epochs instead
of 0.9999's 10 000). No dropout: this budget underfits rather than overfits, and the image
augmentation regularises.
"""


CPU_FLOW = CPU.replace(name="cpu-flow", head="flow")
"""The cpu preset with the flow-matching head, sampled with 4 Euler steps by default."""

CPU_LIGHT_FLOW = CPU_FLOW.replace(name="cpu-light-flow", encoder="light")
"""``cpu-flow`` with the light modality-specific stems instead of three ResNet18s."""

CPU_FAST = CPU_FLOW.replace(name="cpu-fast", batch_size=32, epochs=20)
"""The fastest recipe measured to a working policy on 2 cores: ``cpu-flow`` (the ResNet18 stems, the
flow head, 4 Euler steps) at batch 32 for 20 epochs (≈ 2,900 optimiser steps, ≈ 11 min on the
thesis split). Halving the batch doubles the optimiser steps per epoch for ≈ 1.3× the epoch time;
at equal wall time this learned far more than the light stems or one observation step
(measurements in docs/results.md, "Fast recipes")."""

PRESETS: dict[str, PolicyPreset] = {
    "thesis": THESIS,
    "cpu": CPU,
    "cpu-flow": CPU_FLOW,
    "cpu-light-flow": CPU_LIGHT_FLOW,
    "cpu-fast": CPU_FAST,
}


def get_preset(name: str | PolicyPreset) -> PolicyPreset:
    """The preset called ``name`` (a :class:`PolicyPreset` passes through).

    Raises ValueError naming the known presets for an unknown name.
    """
    if isinstance(name, PolicyPreset):
        return name
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(sorted(PRESETS))}") from None
