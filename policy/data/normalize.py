"""Normalisation of the training data (thesis eq. 4.5, 4.6, 4.8).

- :class:`LowDimNormalizer`: min-max to [-1, 1] per dimension (eq. 4.5) and its inverse
  (eq. 4.8, used to denormalise predicted actions). Written as
  ``x̂ = (x - c) / r`` with centre ``c = (max + min) / 2`` and half range
  ``r = (max - min) / 2``, which is eq. 4.5 exactly; a dimension whose range is below
  ``eps`` (constant in the train data, e.g. a quaternion component) gets ``r = 1`` so it
  maps to ``x - c`` (0 on the train data) instead of dividing by zero.
- :class:`ImageNormalizer`: mean/std per channel (eq. 4.6) on images scaled to [0, 1]
  (uint8 / 255); mean and std are in those units.

Both are fitted on the **train split only** and serialise to JSON-friendly dicts
(``to_dict``/``from_dict``) so they are saved with the policy. Both accept numpy arrays and
torch tensors and return the same kind.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np
import torch


def _like(values: np.ndarray, x):
    """``values`` as an array/tensor matching ``x``'s kind, float dtype and device."""
    if isinstance(x, torch.Tensor):
        dtype = x.dtype if x.is_floating_point() else torch.float32
        return torch.as_tensor(values, dtype=dtype, device=x.device)
    dtype = x.dtype if np.issubdtype(np.asarray(x).dtype, np.floating) else np.float64
    return np.asarray(values, dtype=dtype)


def _as_float(x):
    if isinstance(x, torch.Tensor):
        return x if x.is_floating_point() else x.to(torch.float32)
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


class LowDimNormalizer:
    """Per-dimension min-max normaliser to [-1, 1] (last axis = dimension, e.g. 7 for a pose)."""

    def __init__(self, x_min, x_max, eps: float = 1e-6):
        self.x_min = np.asarray(x_min, dtype=np.float64).reshape(-1)
        self.x_max = np.asarray(x_max, dtype=np.float64).reshape(-1)
        if self.x_min.shape != self.x_max.shape:
            raise ValueError("x_min and x_max must have the same length")
        if np.any(self.x_max < self.x_min):
            raise ValueError("x_max must be >= x_min in every dimension")
        self.eps = float(eps)
        self.center = (self.x_max + self.x_min) / 2.0
        half = (self.x_max - self.x_min) / 2.0
        self.half_range = np.where(half * 2.0 < self.eps, 1.0, half)

    @classmethod
    def fit(cls, data, eps: float = 1e-6) -> "LowDimNormalizer":
        """Min and max over every axis but the last of ``data`` (array, tensor, or a list of them)."""
        parts = data if isinstance(data, (list, tuple)) else [data]
        arrs = [np.asarray(p.detach().cpu() if isinstance(p, torch.Tensor) else p, dtype=np.float64) for p in parts]
        arrs = [a.reshape(-1, a.shape[-1]) for a in arrs if a.size]
        if not arrs:
            raise ValueError("data: nothing to fit a LowDimNormalizer on")
        stacked = np.concatenate(arrs, axis=0)
        return cls(stacked.min(axis=0), stacked.max(axis=0), eps)

    @property
    def dim(self) -> int:
        return int(self.x_min.shape[0])

    def normalize(self, x):
        """Eq. 4.5: ``2 (x - min) / (max - min) - 1`` (numpy or torch, same kind back)."""
        x = _as_float(x)
        return (x - _like(self.center, x)) / _like(self.half_range, x)

    def unnormalize(self, x_hat):
        """Eq. 4.8: the inverse of :meth:`normalize`."""
        x_hat = _as_float(x_hat)
        return x_hat * _like(self.half_range, x_hat) + _like(self.center, x_hat)

    inverse = unnormalize

    def to_dict(self) -> dict:
        return {"kind": "minmax", "min": self.x_min.tolist(), "max": self.x_max.tolist(), "eps": self.eps}

    @classmethod
    def from_dict(cls, d: dict) -> "LowDimNormalizer":
        if d.get("kind", "minmax") != "minmax":
            raise ValueError(f"not a min-max normaliser: kind={d.get('kind')!r}")
        return cls(d["min"], d["max"], d.get("eps", 1e-6))


class ImageNormalizer:
    """Per-channel mean/std normaliser (eq. 4.6) of images in [0, 1]; channel axis is -3 ((…, C, H, W)).

    ``normalize`` takes uint8 (0..255) or float images already in [0, 1].
    A channel with std below ``eps`` (constant images) gets std 1.
    """

    def __init__(self, mean, std, eps: float = 1e-3):
        self.mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        std = np.asarray(std, dtype=np.float64).reshape(-1)
        if self.mean.shape != std.shape:
            raise ValueError("mean and std must have one value per channel")
        self.eps = float(eps)
        self.std = np.where(std < self.eps, 1.0, std)

    @property
    def channels(self) -> int:
        return int(self.mean.shape[0])

    @classmethod
    def fit(cls, frames, eps: float = 1e-3, chunk: int = 256) -> "ImageNormalizer":
        """Exact per-channel mean/std of uint8 (N, C, H, W) frames (array, tensor or iterable of them).

        uint8 frames are counted with a 256-bin histogram per channel (exact, no float
        accumulation error); float frames (in [0, 1]) are summed in float64.
        """
        parts: Iterable = frames if isinstance(frames, (list, tuple)) else [frames]
        hist = None
        s = ss = None
        count = 0
        for part in parts:
            t = part if isinstance(part, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(part))
            if t.ndim < 3 or t.shape[0] == 0:
                continue
            t = t.reshape(-1, *t.shape[-3:])
            C = t.shape[1]
            for i in range(0, t.shape[0], chunk):
                c = t[i : i + chunk].transpose(0, 1).reshape(C, -1)
                if t.dtype == torch.uint8:
                    h = torch.stack([torch.bincount(c[k], minlength=256) for k in range(C)])
                    hist = h if hist is None else hist + h
                else:
                    c = c.to(torch.float64)
                    s = c.sum(1) if s is None else s + c.sum(1)
                    ss = (c * c).sum(1) if ss is None else ss + (c * c).sum(1)
                    count += c.shape[1]
        if hist is not None:
            v = torch.arange(256, dtype=torch.float64) / 255.0
            n = hist.sum(1).to(torch.float64)
            hs = (hist.to(torch.float64) * v).sum(1)
            hss = (hist.to(torch.float64) * v * v).sum(1)
            s = hs if s is None else s + hs
            ss = hss if ss is None else ss + hss
            count_t = n + count
        elif s is not None:
            count_t = torch.full_like(s, float(count))
        else:
            raise ValueError("frames: nothing to fit an ImageNormalizer on")
        mean = s / count_t
        var = torch.clamp(ss / count_t - mean * mean, min=0.0)
        return cls(mean.numpy(), var.sqrt().numpy(), eps)

    def scale_bias(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-channel (scale, bias) such that ``normalize(u8) = u8 * scale + bias`` (float64, (C,))."""
        return 1.0 / (255.0 * self.std), -self.mean / self.std

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalised values of 0 and 1 (black and full scale) per channel."""
        return -self.mean / self.std, (1.0 - self.mean) / self.std

    def _bc(self, values: np.ndarray, x):
        v = _like(values, x)
        return v.reshape(-1, 1, 1)

    def normalize(self, x):
        """Eq. 4.6 on (…, C, H, W) images: uint8 → /255 first; floats are taken as [0, 1]."""
        is_u8 = (x.dtype == torch.uint8) if isinstance(x, torch.Tensor) else (np.asarray(x).dtype == np.uint8)
        if isinstance(x, torch.Tensor):
            xf = x.to(torch.float32) if is_u8 else x
        else:
            xf = np.asarray(x, dtype=np.float32) if is_u8 else np.asarray(x)
        if is_u8:
            scale, bias = self.scale_bias()
            return xf * self._bc(scale, xf) + self._bc(bias, xf)
        return (xf - self._bc(self.mean, xf)) / self._bc(self.std, xf)

    def unnormalize(self, x_hat):
        """Inverse of :meth:`normalize`, to float images in [0, 1]."""
        return x_hat * self._bc(self.std, x_hat) + self._bc(self.mean, x_hat)

    inverse = unnormalize

    def to_dict(self) -> dict:
        return {"kind": "meanstd", "mean": self.mean.tolist(), "std": self.std.tolist(), "eps": self.eps}

    @classmethod
    def from_dict(cls, d: dict) -> "ImageNormalizer":
        if d.get("kind", "meanstd") != "meanstd":
            raise ValueError(f"not a mean/std normaliser: kind={d.get('kind')!r}")
        return cls(d["mean"], d["std"], d.get("eps", 1e-3))


@dataclass
class Normalizers:
    """Every normaliser of one policy's data, saved with the policy.

    ``lowdim``: key (``"obs.ee_pose"``, ``"action"``) → :class:`LowDimNormalizer`;
    ``images``: modality (``"gelsight"``, …) → :class:`ImageNormalizer`;
    ``quat_reference``: [qx, qy, qz, qw] whose hemisphere every pose quaternion is put in
    before normalising (``sequence_dataset.canonicalize_quaternions``), or None.
    """

    lowdim: dict[str, LowDimNormalizer] = field(default_factory=dict)
    images: dict[str, ImageNormalizer] = field(default_factory=dict)
    quat_reference: list[float] | None = None

    def to_dict(self) -> dict:
        return {
            "lowdim": {k: v.to_dict() for k, v in self.lowdim.items()},
            "images": {k: v.to_dict() for k, v in self.images.items()},
            "quat_reference": None if self.quat_reference is None else [float(v) for v in self.quat_reference],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizers":
        return cls(
            {k: LowDimNormalizer.from_dict(v) for k, v in d.get("lowdim", {}).items()},
            {k: ImageNormalizer.from_dict(v) for k, v in d.get("images", {}).items()},
            d.get("quat_reference"),
        )
