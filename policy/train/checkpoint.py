"""Checkpoint files of a training run: atomic writes, RNG states, loading a policy back.

``latest.pt`` (every epoch) holds everything a resume needs::

    format, kind="latest", epoch (epochs finished), global_step, total_steps,
    model (state_dict of the policy), ema ({"module", "updates", "decay"}),
    optimizer, scheduler, rng (one dict per rank: torch, cuda, numpy, python,
    loader_generator, noise_generator), best ({"score", "epoch"}), last_row (its metrics row),
    train_config, preset, sensors, model_config, normalizers, world_size

``best.pt`` (when the test action error improves) is the EMA policy alone::

    format, kind="best", policy_state (EMA weights), model_config, preset, sensors,
    normalizers, epoch, global_step, metrics (the row it was chosen by), train_config, dataset

Both are written to a temporary file in the run folder, fsynced and moved into place with
``os.replace``, so a kill at any moment leaves the previous file or the new one, never a
torn one. :func:`load_policy` turns either into a ready :class:`DiffusionPolicy` (EMA
weights) with its :class:`Normalizers` — what the exporter and the runtime start from.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tactilab.policy.train.runlog import atomic_write

FORMAT = "tactilab.policy.checkpoint/1"


def atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` through :func:`~.runlog.atomic_write` (temporary file, fsync, ``os.replace``)."""
    atomic_write(path, lambda f: torch.save(obj, f))


def load_checkpoint(path: Path, map_location="cpu") -> dict:
    """A checkpoint dict (``weights_only=False``: it holds numpy/python RNG states; load only your own runs)."""
    ckpt = torch.load(Path(path), map_location=map_location, weights_only=False)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path}: not a tactilab policy checkpoint")
    return ckpt


# --- RNG states --------------------------------------------------------------------
def capture_rng(device: torch.device, loader_generator: torch.Generator | None, noise_generator: torch.Generator | None) -> dict:
    """Every RNG state of this process the training touches."""
    state = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "loader_generator": None if loader_generator is None else loader_generator.get_state(),
        "noise_generator": None if noise_generator is None else noise_generator.get_state(),
        "cuda": None,
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def restore_rng(
    state: dict, device: torch.device, loader_generator: torch.Generator | None, noise_generator: torch.Generator | None
) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if loader_generator is not None and state.get("loader_generator") is not None:
        loader_generator.set_state(state["loader_generator"])
    if noise_generator is not None and state.get("noise_generator") is not None:
        noise_generator.set_state(state["noise_generator"])
    if device.type == "cuda" and state.get("cuda") is not None:
        torch.cuda.set_rng_state(state["cuda"], device)


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and every CUDA device)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# --- loading a trained policy --------------------------------------------------------
def policy_state(ckpt: dict) -> dict:
    """The EMA weights of a ``best.pt`` or ``latest.pt`` checkpoint."""
    if "policy_state" in ckpt:
        return ckpt["policy_state"]
    if "ema" in ckpt:
        return ckpt["ema"]["module"]
    raise ValueError("checkpoint holds no policy weights")


def load_policy(path: Path, device: str | torch.device = "cpu"):
    """``(policy, normalizers, checkpoint)`` from a run's ``best.pt`` / ``latest.pt`` (or a run folder: its ``best.pt``).

    ``policy``: :class:`tactilab.policy.model.policy.DiffusionPolicy` with the EMA weights,
    in eval mode on ``device``; ``normalizers``: :class:`Normalizers` of its train split.
    """
    from tactilab.policy.data.normalize import Normalizers
    from tactilab.policy.model.policy import DiffusionPolicy

    path = Path(path)
    if path.is_dir():
        path = path / "best.pt"
    ckpt = load_checkpoint(path)
    policy = DiffusionPolicy.from_config_dict(ckpt["model_config"])
    policy.load_state_dict(policy_state(ckpt))
    policy.to(device).eval()
    return policy, Normalizers.from_dict(ckpt["normalizers"]), ckpt
