"""Light, modality-specific convolutional stems: an alternative to one ResNet18 per sensor.

The three image streams carry different cues (what each sensor sees decides which failure a
policy can avoid), so each gets a stem sized for its cue instead of the same ResNet18:

- **GelSight** (3 × 54 × 72 at the cpu preset's half scale): the imprint of the match — a blob
  whose position, angle and depth give the in-hand pose and the load. Mid-size receptive field,
  moderate width: 5×5/2 then three 3×3/2 convs (receptive field ≈ 45 px, most of the frame).
- **Evetac** (1 × 54 × 72): an event frame — sparse dots that flicker where the head slides.
  Which dots fire matters, not texture: 3×3 kernels, few channels, max pooling (keeps a single
  event's response instead of averaging it away), and a global max beside the mean.
- **RealSense** wrist camera (3 × 60 × 60): the scene layout — fingers, match, plate, strip,
  flame. Wide receptive field early: 7×7/2, then three 3×3/2 convs.

Each stage is conv → GroupNorm → ReLU; the stem ends in global average (and, for Evetac, max)
pooling and a linear layer to ``latent_dim``, so the condition layout is the ResNet's.

Average pooling keeps *what* a channel saw but not *where*; the imprint's position and the
tip-to-plate gap are positions. The ``light-keypoints`` encoder (:data:`KEYPOINT_STEM_SPECS`) adds
a spatial softmax to the GelSight and RealSense stems (each channel's expected image
coordinates, as robomimic's and Diffusion Policy's keypoint pooling), beside the mean.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

from tactilab.policy.model.resnet import group_norm


@dataclass(frozen=True)
class StemSpec:
    """One modality's stem: ``channels`` per stage, ``kernels`` per stage (all stride 2),
    ``max_pool`` a 2×2 max-pool after the first stage, ``global_max`` pool max beside mean,
    ``keypoints`` each channel's softmax-weighted (x, y) in [-1, 1] beside the mean."""

    channels: tuple[int, ...]
    kernels: tuple[int, ...]
    max_pool: bool = False
    global_max: bool = False
    keypoints: bool = False


STEM_SPECS: dict[str, StemSpec] = {
    "gelsight": StemSpec(channels=(16, 32, 48, 64), kernels=(5, 3, 3, 3)),
    "evetac": StemSpec(channels=(8, 16, 32), kernels=(3, 3, 3), max_pool=True, global_max=True),
    "realsense": StemSpec(channels=(16, 32, 48, 64), kernels=(7, 3, 3, 3)),
}
"""Sensor → its stem (see the module docstring for why each is shaped so)."""

KEYPOINT_STEM_SPECS: dict[str, StemSpec] = {
    name: replace(spec, keypoints=name in ("gelsight", "realsense")) for name, spec in STEM_SPECS.items()
}
"""The ``light-keypoints`` encoder: the same stems, with keypoint pooling where position is the cue."""


class LightStem(nn.Module):
    """(N, in_channels, H, W) → (N, latent_dim) through the stages of ``spec``."""

    def __init__(self, in_channels: int, latent_dim: int, spec: StemSpec):
        super().__init__()
        layers: list[nn.Module] = []
        ch = in_channels
        for i, (out, k) in enumerate(zip(spec.channels, spec.kernels)):
            layers += [nn.Conv2d(ch, out, k, 2, k // 2, bias=False), group_norm(out), nn.ReLU(inplace=True)]
            if i == 0 and spec.max_pool:
                layers.append(nn.MaxPool2d(2))
            ch = out
        self.features = nn.Sequential(*layers)
        self.global_max = spec.global_max
        self.keypoints = SpatialSoftmax() if spec.keypoints else None
        self.fc = nn.Linear(ch * (1 + int(spec.global_max) + 2 * int(spec.keypoints)), latent_dim)
        self.channels_last = True
        """NHWC layout for the convolutions (as :class:`~.resnet.ResNet18`; faster with oneDNN on CPU)."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.features(x)
        pooled = x.mean(dim=(2, 3))
        if self.global_max:
            pooled = torch.cat([pooled, x.amax(dim=(2, 3))], dim=1)
        if self.keypoints is not None:
            pooled = torch.cat([pooled, self.keypoints(x)], dim=1)
        return self.fc(pooled)


class SpatialSoftmax(nn.Module):
    """(N, C, H, W) → (N, 2C): per channel the expected (x, y) under softmax(features / temperature)
    over the H × W positions, coordinates in [-1, 1]; the temperature is learned (starts at 1)."""

    def __init__(self):
        super().__init__()
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        grid = torch.stack([xs.repeat(h), ys.repeat_interleave(w)], dim=1)  # (H·W, 2): x varies fastest
        weights = torch.softmax(x.reshape(n, c, h * w) / self.log_temperature.exp(), dim=-1)
        return (weights @ grid).reshape(n, 2 * c)


def stem_spec(encoder: str, sensor: str) -> StemSpec | None:
    """The stem of ``sensor`` for a preset's ``encoder`` (None: ``"resnet18"``, no light stem)."""
    if encoder == "light":
        return STEM_SPECS[sensor]
    if encoder == "light-keypoints":
        return KEYPOINT_STEM_SPECS[sensor]
    return None
