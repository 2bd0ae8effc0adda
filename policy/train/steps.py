"""The pieces a training run is built from: the loss module DDP wraps, one optimiser step,
the device, the policy and the train / test datasets of a :class:`~.config.TrainConfig`."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from tactilab.policy.data.recorded import RecordedDemo
from tactilab.policy.train.config import TrainConfig
from tactilab.policy.train.distributed import DistContext


class TrainingCancelled(Exception):
    """Raised inside :func:`train` when ``<run_dir>/CANCEL`` appears or ``should_stop()`` is true."""


class LossModule(nn.Module):
    """``forward(batch, generator) = policy.compute_loss(...)``, so DDP sees a forward."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, batch, generator=None):
        return self.policy.compute_loss(batch, generator=generator)


def train_step(loss_module, batch, noise_gen, optimizer, scheduler, ema, policy, params, clip_norm, bf16: bool) -> torch.Tensor:
    """One optimiser step: loss (bf16 autocast on CUDA), backward, clip, AdamW, LR step, EMA update."""
    with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=bf16):
        loss = loss_module(batch, noise_gen)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if clip_norm:
        torch.nn.utils.clip_grad_norm_(params, clip_norm)
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    if ema is not None:
        ema.update(policy)
    return loss.detach()


def resolve_device(name: str, dist: DistContext) -> torch.device:
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' asked for but no CUDA device is available")
        index = dist.local_rank % max(torch.cuda.device_count(), 1)
        torch.cuda.set_device(index)
        return torch.device("cuda", index)
    return torch.device("cpu")


def build_policy(preset, sensors: Sequence[str]) -> nn.Module:
    """``DiffusionPolicy(preset, sensors)`` (a module-level hook so tests can substitute)."""
    from tactilab.policy.model.policy import DiffusionPolicy

    return DiffusionPolicy(preset, tuple(sensors))


def image_specs_for(config: TrainConfig) -> dict:
    """The preprocessing of every modality for this run: the defaults with the run's RealSense ROI."""
    import dataclasses

    from tactilab.policy.data.preprocess import DEFAULT_IMAGE_SPECS

    specs = dict(DEFAULT_IMAGE_SPECS)
    roi = config.realsense_roi
    if roi is not None:
        values = tuple(int(v) for v in roi)
        if len(values) not in (2, 4) or values[0] <= 0 or values[1] <= 0:
            raise ValueError(f"realsense_roi must be (height, width) or (height, width, dy, dx) px, got {roi!r}")
        offset = values[2:] if len(values) == 4 else (0, 0)
        specs["realsense"] = dataclasses.replace(specs["realsense"], roi_hw=values[:2], roi_offset=offset)
    window = config.resolved_preset().evetac_window_frames
    specs["evetac"] = dataclasses.replace(specs["evetac"], window_frames=window)
    return specs


def open_datasets(config: TrainConfig, preset, demos: Sequence[RecordedDemo]):
    """``(RecordedDatasets, split_used, notes)`` of the run over ``demos`` (KeyError: none)."""
    from tactilab.policy.data.recorded import build_datasets
    from tactilab.policy.data.sequence_dataset import SequenceConfig

    seq = SequenceConfig(
        sensors=tuple(config.sensors),
        obs_horizon=preset.obs_horizon,
        pred_horizon=preset.pred_horizon,
        action_field=config.action_field,
        relative_position=bool(config.relative_actions),
        trim_after_contact_s=config.trim_after_contact_s,
        image_specs=image_specs_for(config),
        ee_pose_noise_m=float(config.ee_pose_noise_m),
    )
    notes: list[str] = []
    split = config.split
    if split == "auto":
        try:
            datasets = build_datasets(demos, seq, split="thesis", seed=config.seed)
            return datasets, "thesis", notes
        except ValueError as exc:
            notes.append(f"no thesis split ({exc}); every demo trains, evaluation on the train demos without augmentation")
            split = "none"
    datasets = build_datasets(demos, seq, split=split, seed=config.seed)
    if datasets.test is None and not notes:
        notes.append("no test split; evaluation on the train demos without augmentation")
    return datasets, split, notes
