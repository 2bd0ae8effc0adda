"""ResNet18 image encoder (He et al. 2016), GroupNorm instead of BatchNorm, written here.

Thesis §4.3: one randomly initialised ResNet18 per image modality, batch norm replaced by
group norm (Chi et al.: stable with the small, correlated batches of behaviour cloning and
identical in train / eval mode), output a ``latent_dim`` vector. Layout, as torchvision's
``resnet18``: 7×7/2 conv stem + 3×3/2 max-pool, four stages of two BasicBlocks with
``width``·(1, 2, 4, 8) channels (strides 1, 2, 2, 2), global average pool, linear to
``latent_dim``. ``width=64`` is the standard ResNet18 (11.2 M parameters before the head).
Any input size ≥ 32 px works (global pooling); ``in_channels`` 3 (RGB) or 1 (Evetac).
Activations run in channels-last layout (:attr:`ResNet18.channels_last`).
"""

from __future__ import annotations

import torch
from torch import nn


def group_count(channels: int, max_groups: int = 32, channels_per_group: int = 4) -> int:
    """GroupNorm groups for ``channels``: ``min(32, channels // 4)``, lowered to a divisor."""
    g = max(1, min(max_groups, channels // channels_per_group))
    while channels % g:
        g -= 1
    return g


def group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(group_count(channels), channels)


class BasicBlock(nn.Module):
    """Two 3×3 convs with GroupNorm and an identity (or 1×1-conv projection) shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.norm1 = group_norm(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.norm2 = group_norm(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), group_norm(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """(N, in_channels, H, W) → (N, latent_dim).

    ``width``: base channels (64 = standard). ``in_channels``: 1 or 3. Random init: He
    (fan-out, ReLU) for convs, GroupNorm weight 1 / bias 0, default for the head.
    """

    LAYERS = (2, 2, 2, 2)

    def __init__(self, in_channels: int = 3, latent_dim: int = 128, width: int = 64):
        super().__init__()
        if in_channels not in (1, 3):
            raise ValueError(f"in_channels must be 1 (grayscale) or 3 (RGB), got {in_channels!r}")
        if width < 4:
            raise ValueError(f"width must be >= 4, got {width!r}")
        self.in_channels, self.latent_dim, self.width = in_channels, latent_dim, width
        self.channels_last = True
        """Run the convolutions in NHWC memory layout (same values; ~2× faster fwd+bwd on CPU
        with oneDNN at these sizes). Layout only — exporters may switch it off."""
        self.conv1 = nn.Conv2d(in_channels, width, 7, 2, 3, bias=False)
        self.norm1 = group_norm(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        stages, ch = [], width
        for i, n in enumerate(self.LAYERS):
            out = width * 2**i
            blocks = [BasicBlock(ch, out, 1 if i == 0 else 2)] + [BasicBlock(out, out) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            ch = out
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.fc = nn.Linear(ch, latent_dim)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.GroupNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.maxpool(self.relu(self.norm1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(x.mean(dim=(2, 3)))  # global average pool (a plain mean exports cleanly)
