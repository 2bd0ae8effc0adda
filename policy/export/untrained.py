"""Tiny untrained policies and exports for tests, examples and smoke checks (needs torch).

:data:`TINY` is the ``cpu`` preset shrunk to seconds of export time (encoder width 4, one
decoder layer, embedding 32) with the same horizons, diffusion schedule and samplers;
:func:`sim_normalizers` centres the pose normalisers on the simulated cell's start pose,
so that the random actions of an untrained policy stay within millimetres of it;
:func:`cached_export` exports once per process and parameter set (tests share it).
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np

from tactilab.policy.model.presets import get_preset

SENSORS = ("realsense", "gelsight", "evetac")
TINY = get_preset("cpu").replace(name="tiny", encoder_width=4, n_layers=1, d_model=32, n_heads=2, ffn_mult=2)
"""A seconds-to-export stand-in for the ``cpu`` preset (same T_o/T_p/T_a, DDIM-10 default)."""

_CACHE: dict[tuple, tuple[Path, dict]] = {}


@contextlib.contextmanager
def torch_threads(n: int):
    """torch intra-op threads for the block (OpenMP with 2 threads crawls on busy cores)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def tiny_policy(sensors=SENSORS, seed: int = 0, preset=TINY):
    """A randomly initialised ``DiffusionPolicy`` of ``preset`` (default :data:`TINY`), eval mode."""
    import torch

    from tactilab.policy.model.policy import DiffusionPolicy

    torch.manual_seed(seed)
    return DiffusionPolicy(preset, tuple(sensors)).eval()


def sim_home_pose() -> np.ndarray:
    """The EE start pose (7,) of a default :class:`tactilab.robot.sim.cell.SimWorkCell`."""
    from tactilab.robot.rotations import rotation_to_quaternion_xyzw
    from tactilab.robot.sim.cell import SimCellConfig, hand_rotation

    cfg = SimCellConfig()
    quat = rotation_to_quaternion_xyzw(hand_rotation(math.radians(cfg.home_pitch_deg)))
    return np.concatenate([np.asarray(cfg.home_position_m, dtype=float), np.asarray(quat, dtype=float)])


def sim_normalizers(sensors=SENSORS, position_half_range_m: float = 0.005, quat_half_range: float = 0.01):
    """Normalisers whose pose / action ranges surround :func:`sim_home_pose`."""
    from tactilab.policy.data.normalize import ImageNormalizer, LowDimNormalizer, Normalizers

    c = sim_home_pose()
    h = np.array([position_half_range_m] * 3 + [quat_half_range] * 4)
    channels = {"realsense": 3, "gelsight": 3, "evetac": 1}
    stats = {"realsense": (0.45, 0.25), "gelsight": (0.5, 0.2), "evetac": (0.5, 0.1)}
    return Normalizers(
        lowdim={"obs.ee_pose": LowDimNormalizer(c - h, c + h), "action": LowDimNormalizer(c - h, c + h)},
        images={s: ImageNormalizer([stats[s][0]] * channels[s], [stats[s][1]] * channels[s]) for s in sensors},
        quat_reference=(c[3:7] / np.linalg.norm(c[3:7])).tolist(),
    )


def cached_export(
    root: Path,
    sensors=SENSORS,
    exporter: str = "dynamo",
    fp16: bool = False,
    int8: bool = False,
    seed: int = 0,
    threads: int | None = None,
    head: str = "ddpm",
) -> tuple[Path, dict]:
    """``(export_dir, manifest)`` of a tiny policy with action ``head`` ("ddpm" or "flow"), exported
    under ``root`` on the first call with these parameters in this process and reused afterwards;
    ``threads``: torch threads of the export (None: as set)."""
    from tactilab.policy.export.onnx_export import export_policy

    key = (tuple(sensors), exporter, bool(fp16), bool(int8), int(seed), head)
    hit = _CACHE.get(key)
    if hit is not None and (hit[0] / "manifest.json").exists():
        return hit
    out = Path(root) / (
        "tiny-"
        + "-".join(sensors)
        + f"-{exporter}-{seed}"
        + ("" if head == "ddpm" else f"-{head}")
        + ("-fp16" if fp16 else "")
        + ("-int8" if int8 else "")
    )
    preset = TINY if head == "ddpm" else TINY.replace(head=head)
    with torch_threads(threads) if threads else contextlib.nullcontext():
        manifest = export_policy(
            tiny_policy(sensors, seed, preset), sim_normalizers(sensors), out, fp16=fp16, int8=int8, exporter=exporter
        )
    _CACHE[key] = (out, manifest)
    return out, manifest
