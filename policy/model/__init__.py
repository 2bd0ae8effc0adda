"""tactilab.policy.model: the transformer Diffusion Policy (thesis §3.1, §4.3).

Modules:

- :mod:`.presets` — ``PolicyPreset`` (all hyperparameters), ``PRESETS`` {thesis, cpu}, ``get_preset``.
- :mod:`.resnet` — ResNet18 with GroupNorm (one per image modality).
- :mod:`.schedulers` — cosine-schedule ``DDPMScheduler`` / ``DDIMScheduler`` (ε-prediction, pure torch).
- :mod:`.denoiser` — ``NoisePredictionTransformer`` (time-series transformer, cached inference path).
- :mod:`.policy` — ``DiffusionPolicy`` (encoders + denoiser + loss + sampling + checkpoint config).

Only the torch-free presets are imported here; import the others from their modules.
"""

from tactilab.policy.model.presets import PRESETS, PolicyPreset, get_preset

__all__ = ["PRESETS", "PolicyPreset", "get_preset"]
