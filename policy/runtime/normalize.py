"""The training preprocessing, in numpy, for :class:`~.onnx_policy.OnnxPolicy`: image and pose
normalisation (eqs. 4.5, 4.6, 4.8), the quaternion hemisphere, the image specs of a manifest."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from tactilab.policy.runtime.manifest_format import interpolation_flag


def canonicalize_quaternion(pose: np.ndarray, reference) -> np.ndarray:
    """(…, 7) poses with each quaternion flipped into the hemisphere of ``reference``
    (``q · ref ≥ 0``) — numpy twin of ``sequence_dataset.canonicalize_quaternions``."""
    pose = np.array(pose, dtype=np.float64, copy=True)
    ref = np.asarray(reference, dtype=np.float64).reshape(4)
    q = pose[..., 3:7]
    pose[..., 3:7] = np.where((q @ ref)[..., None] < 0, -q, q)
    return pose


class ImageNorm:
    """uint8 (…, C, H, W) → float32 ``u8 · scale + bias`` per channel (eq. 4.6)."""

    def __init__(self, d: Mapping):
        mean = np.asarray(d["mean"], dtype=np.float64)
        std = np.asarray(d["std"], dtype=np.float64)
        std = np.where(std < float(d.get("eps", 1e-3)), 1.0, std)  # as ImageNormalizer does
        self.channels = int(mean.shape[0])
        self.scale = (1.0 / (255.0 * std)).astype(np.float32).reshape(-1, 1, 1)
        self.bias = (-mean / std).astype(np.float32).reshape(-1, 1, 1)

    def __call__(self, u8: np.ndarray) -> np.ndarray:
        return u8.astype(np.float32) * self.scale + self.bias


class LowDimNorm:
    """Min-max to [-1, 1] per dimension (eq. 4.5) and back (eq. 4.8)."""

    def __init__(self, d: Mapping):
        lo = np.asarray(d["min"], dtype=np.float64)
        hi = np.asarray(d["max"], dtype=np.float64)
        self.center = (hi + lo) / 2.0
        half = (hi - lo) / 2.0
        self.half_range = np.where(half * 2.0 < float(d.get("eps", 1e-6)), 1.0, half)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=np.float64) - self.center) / self.half_range

    def unnormalize(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64) * self.half_range + self.center


def image_spec_from_dict(modality: str, d: Mapping):
    """The training :class:`ImageSpec` from its manifest entry."""
    from tactilab.policy.data.preprocess import ImageSpec

    return ImageSpec(
        modality=modality,
        channels=int(d["channels"]),
        out_hw=tuple(int(v) for v in d["out_hw"]),
        roi_hw=None if d.get("roi_hw") is None else tuple(int(v) for v in d["roi_hw"]),
        roi_offset=tuple(int(v) for v in d.get("roi_offset", (0, 0))),
        interpolation=interpolation_flag(d["interpolation"]),
        window_frames=int(d.get("window_frames", 1)),  # exports before the field: the latest frame
    )
