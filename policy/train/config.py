"""``TrainConfig``: what one training run does, checked when it is made, and saved in
``config.json`` of its run folder (:func:`resume_config` reads it back)."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tactilab.policy.train import runlog

SPLITS = ("auto", "thesis", "none")
DEVICES = ("auto", "cpu", "cuda")


@dataclass
class TrainConfig:
    """What one training run does. Paths may be str or Path; None = default.

    ``preset``: a name of :data:`tactilab.policy.model.presets.PRESETS`;
    ``preset_overrides``: fields of the preset changed for this run (e.g. ``{"lr": 3e-4}``);
    ``epochs`` / ``batch_size``: override the preset's; ``max_steps``: stop after this many
    optimiser steps in total (the LR schedule then spans ``max_steps``).
    ``eval_every_epochs``: evaluate every N epochs (and always after the last);
    ``eval_max_samples``: evaluate on at most this many test samples, spread evenly (None: all).
    ``split``: ``"auto"``, ``"thesis"`` or ``"none"`` (see :mod:`.trainer`).
    ``run_dir``: default ``<data_dir>/runs/<dataset>-<preset>-<sensors>-<YYYYmmdd-HHMMSS>``.
    ``device``: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``.
    ``num_threads``: torch intra-op threads on CPU (None: the usable cores / local ranks).
    ``action_field``: what the policy learns to command — ``"target_pose"`` (default: the
    impedance target the demonstrator commanded) or ``"ee_pose"`` (thesis: the measured EE
    pose). Under impedance control the EE lags the target and the press force on the
    striker comes from the target lying below the surface, so an EE-pose policy replayed
    through the same controller presses too lightly (measured in the simulated cell:
    weak strikes, no ignitions); on the real robot with kinesthetic teaching both coincide.
    """

    dataset: str
    sensors: tuple[str, ...] = ("realsense", "gelsight", "evetac")
    preset: str = "cpu"
    preset_overrides: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    epochs: int | None = None
    max_steps: int | None = None
    batch_size: int | None = None
    eval_every_epochs: int = 1
    eval_max_samples: int | None = 512
    split: str = "auto"
    data_dir: str | Path = "data"
    database_url: str | None = None
    run_dir: str | Path | None = None
    device: str = "auto"
    num_workers: int = 0
    num_threads: int | None = None
    cpu_kernels: str = "default"
    """CPU kernels of the training step: ``"default"`` (torch's) or ``"onednn"`` (fp32 matrix products
    through oneDNN, attention in its plain form; :mod:`~tactilab.policy.train.cpu_kernels`)."""
    action_field: str = "target_pose"
    relative_actions: bool = False
    """Action positions relative to the current EE position (see ``SequenceConfig.relative_position``)."""
    trim_after_contact_s: float | None = None
    """Train only up to this long after each demo's last contact (see ``SequenceConfig``)."""
    ee_pose_noise_m: float = 0.0
    """Noise on the observed EE positions in training, m (see ``SequenceConfig.ee_pose_noise_m``)."""
    realsense_roi: tuple[int, ...] | None = None
    """RealSense crop before the resize: (height, width[, dy, dx]) px of the recorded frame; None: the
    default centre 180 px square of the simulator's 240 × 320 frame. Set it for a real camera mount
    (the 640 × 480 RealSense frame: e.g. (360, 360))."""

    def __post_init__(self):
        from tactilab.policy.data.sequence_dataset import SENSORS

        items = (self.sensors,) if isinstance(self.sensors, str) else tuple(self.sensors)
        sensors = tuple(name.strip() for item in items for name in str(item).split(",") if name.strip())
        if not sensors:
            raise ValueError(f"sensors: the combination is empty; choose a non-empty subset of {', '.join(SENSORS)}")
        for s in sensors:
            if s not in SENSORS:
                raise ValueError(f"unknown sensor {s!r}; choose from {', '.join(SENSORS)}")
        if len(set(sensors)) != len(sensors):
            raise ValueError(f"sensors: duplicate entries in {','.join(sensors)}")
        self.sensors = tuple(s for s in SENSORS if s in sensors)  # the policy's (fixed) order
        if not self.dataset or not isinstance(self.dataset, str):
            raise ValueError("dataset: a dataset name is required")
        for name in ("epochs", "max_steps", "batch_size", "eval_max_samples", "num_threads"):
            v = getattr(self, name)
            if v is not None and (int(v) != v or v < 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if int(self.eval_every_epochs) != self.eval_every_epochs or self.eval_every_epochs < 1:
            raise ValueError(f"eval_every_epochs must be an integer >= 1, got {self.eval_every_epochs!r}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        from tactilab.policy.train.cpu_kernels import check_cpu_kernels

        check_cpu_kernels(self.cpu_kernels)
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        from tactilab.policy.data.sequence_dataset import ACTION_FIELDS

        if self.action_field not in ACTION_FIELDS:
            raise ValueError(f"action_field must be one of {ACTION_FIELDS}, got {self.action_field!r}")
        if self.device not in DEVICES:
            raise ValueError(f"device must be one of {DEVICES}, got {self.device!r}")
        self.preset_overrides = dict(self.preset_overrides or {})
        self.data_dir = str(Path(self.data_dir).expanduser().absolute())
        if self.run_dir is not None:
            self.run_dir = str(Path(self.run_dir).expanduser().absolute())
        self.resolved_preset()  # unknown preset / bad override → ValueError now

    def resolved_preset(self):
        """The preset of this run: ``preset`` with ``preset_overrides``, ``epochs`` and ``batch_size`` applied."""
        from tactilab.policy.model.presets import PolicyPreset, get_preset

        base = get_preset(self.preset)
        changes = dict(self.preset_overrides)
        PolicyPreset.refuse_unknown_fields(changes)
        if self.epochs is not None:
            changes["epochs"] = int(self.epochs)
        if self.batch_size is not None:
            changes["batch_size"] = int(self.batch_size)
        return base.replace(**changes) if changes else base

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["sensors"] = list(self.sensors)
        for k in ("data_dir", "run_dir"):
            d[k] = None if d[k] is None else str(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def default_run_dir(self) -> Path:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        return Path(self.data_dir) / "runs" / f"{self.dataset}-{self.preset}-{'+'.join(self.sensors)}-{stamp}"


def resume_config(run_dir: str | Path, **overrides) -> TrainConfig:
    """The :class:`TrainConfig` saved in ``run_dir/config.json``, with ``overrides`` (e.g. ``epochs``) applied."""
    run_dir = Path(run_dir)
    payload = runlog.read_json(run_dir / "config.json")
    if payload is None:
        raise ValueError(f"{str(run_dir)!r} is not a training run folder (no config.json)")
    d = dict(payload["train_config"])
    d.setdefault("action_field", "ee_pose")  # runs written before the field existed learned EE poses
    d.setdefault("relative_actions", False)
    d.setdefault("trim_after_contact_s", None)
    d.setdefault("realsense_roi", None)
    d.setdefault("ee_pose_noise_m", 0.0)
    saved_preset = payload.get("preset") or {}
    if "evetac_window_frames" not in saved_preset:  # trained before the window: the latest frame alone
        d["preset_overrides"] = {"evetac_window_frames": 1, **(d.get("preset_overrides") or {})}
    d.update({k: v for k, v in overrides.items() if v is not None})
    d["run_dir"] = str(run_dir)
    return TrainConfig.from_dict(d)
