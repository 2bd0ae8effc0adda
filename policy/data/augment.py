"""Train-time image augmentation on batched torch tensors (no torchvision).

Thesis §5.3.1: RandomCrop on every image; ColorJitter and RandomAutoContrast on GelSight
and RealSense (illumination / sensor colour drift); Gaussian noise on Evetac (event
noise). The thesis names the transforms but no values (its Table 5.3 lists only the
shapes), so the values below are our assumptions, chosen to follow that intent: mild
geometric and photometric variation that keeps the in-hand pose readable.

Every transform works on (B, C, H, W) or (B, T, C, H, W) batches, draws its parameters
per sample (shared by the T frames of one observation history, so a history stays
consistent) from a ``torch.Generator``, and is vectorised over the batch:

- **RandomCrop** (pad-free, output shape unchanged): a square-aspect crop whose side is a
  fraction ``s ~ U(crop_scale)`` of the frame, at a uniform position, resized back to the
  frame size by nearest-neighbour sampling. The crop + resize is one integer gather on
  the uint8 frames (fused with fetching the frames from the dataset). ``crop_scale``
  reaches 1.0 so that the un-augmented evaluation images lie inside the train
  distribution of scales.
- **ColorJitter**: brightness ``b``, contrast ``c``, saturation ``s`` factors ``~ U(1 ± x)``
  and a hue rotation ``h ~ U(±hue)`` turns (rotation about the grey axis in YIQ space) —
  all linear, so they are composed into one 3 × 3 matrix plus offset per sample (applied
  in the fixed order b, c, s, h, clamped to [0, 1] once at the end, where torchvision
  clamps after each and shuffles the order).
- **RandomAutoContrast**: with probability ``p`` per sample, each channel is stretched so
  its min → 0 and max → 1 (unchanged where max = min); applied before the jitter.
- **GaussianNoise**: additive N(0, ``noise_std``²) per pixel (image in [0, 1]), clamped;
  the normals are windows of a fixed bank at random offsets (see ``ImageAugmenter._noise``).

With ``enabled=False`` (evaluation) everything is the identity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from tactilab.policy.data.normalize import ImageNormalizer

LUMA = (0.299, 0.587, 0.114)
"""ITU-R 601 grey weights (as torchvision's ``rgb_to_grayscale``)."""

_RGB2YIQ = torch.tensor(
    [[0.299, 0.587, 0.114], [0.5959, -0.2746, -0.3213], [0.2115, -0.5227, 0.3112]], dtype=torch.float64
)
_YIQ2RGB = torch.linalg.inv(_RGB2YIQ)


@dataclass(frozen=True)
class AugmentParams:
    """Augmentation of one modality (units: fractions of the frame side / of full scale [0, 1]).

    ``crop_scale``: range of the crop side fraction (1.0 = no crop). ``brightness``,
    ``contrast``, ``saturation``: factor ranges 1 ± value. ``hue``: max rotation (turns, ≤ 0.5).
    ``autocontrast_p``: probability per sample. ``noise_std``: std of additive noise.
    """

    crop_scale: tuple[float, float] = (0.90, 1.0)
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0
    hue: float = 0.0
    autocontrast_p: float = 0.0
    noise_std: float = 0.0

    def __post_init__(self):
        lo, hi = self.crop_scale
        if not (0.0 < lo <= hi <= 1.0):
            raise ValueError(f"crop_scale must satisfy 0 < low <= high <= 1, got {self.crop_scale}")
        for name in ("brightness", "contrast", "saturation", "noise_std"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError("hue must be in [0, 0.5] turns")
        if not 0.0 <= self.autocontrast_p <= 1.0:
            raise ValueError("autocontrast_p must be a probability")

    @property
    def has_color(self) -> bool:
        return any((self.brightness, self.contrast, self.saturation, self.hue, self.autocontrast_p))


RGB_AUGMENT = AugmentParams(
    crop_scale=(0.90, 1.0), brightness=0.2, contrast=0.2, saturation=0.2, hue=0.02, autocontrast_p=0.2
)
"""GelSight and RealSense: crop + ColorJitter + RandomAutoContrast (assumed values, see module doc)."""
EVETAC_AUGMENT = AugmentParams(crop_scale=(0.90, 1.0), noise_std=0.05)
"""Evetac: crop + Gaussian noise, std 0.05 of full scale (≈ 13 grey levels; assumed)."""

DEFAULT_AUGMENT: dict[str, AugmentParams] = {
    "gelsight": RGB_AUGMENT,
    "realsense": RGB_AUGMENT,
    "evetac": EVETAC_AUGMENT,
}


def _uniform(gen, n: int, lo: float, hi: float) -> torch.Tensor:
    return torch.rand(n, generator=gen, dtype=torch.float64) * (hi - lo) + lo


def crop_index_maps(B: int, H: int, W: int, params: AugmentParams, gen) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample nearest-neighbour source rows (B, H) and columns (B, W) of the crop + resize back."""
    s = _uniform(gen, B, *params.crop_scale)
    uy = torch.rand(B, generator=gen, dtype=torch.float64)
    ux = torch.rand(B, generator=gen, dtype=torch.float64)
    hc, wc = s * H, s * W
    y0, x0 = uy * (H - hc), ux * (W - wc)
    rows = (y0[:, None] + (torch.arange(H, dtype=torch.float64)[None] + 0.5) * (hc / H)[:, None]).floor()
    cols = (x0[:, None] + (torch.arange(W, dtype=torch.float64)[None] + 0.5) * (wc / W)[:, None]).floor()
    return rows.clamp_(0, H - 1).long(), cols.clamp_(0, W - 1).long()


def gather_frames(frames: torch.Tensor, index: torch.Tensor, crop: tuple[torch.Tensor, torch.Tensor] | None = None):
    """Fetch ``frames[index]`` for a (B, T) index into (N, C, H, W) frames → (B, T, C, H, W).

    With ``crop`` = (rows (B, H), cols (B, W)) the frames of sample b are resampled at those
    rows/columns in the same pass (crop + nearest resize); rows are copied as contiguous
    blocks (``index_select``), columns gathered with a broadcast (not materialised) index.
    """
    B, T = index.shape
    N, C, H, W = frames.shape
    if crop is None:
        return frames.index_select(0, index.reshape(-1)).view(B, T, C, H, W)
    rows, cols = crop
    ch = torch.arange(C, dtype=torch.long)
    row_idx = (index[:, :, None, None] * C + ch[None, None, :, None]) * H + rows[:, None, None, :]
    picked = frames.reshape(N * C * H, W).index_select(0, row_idx.reshape(-1)).view(B, T, C, H, W)
    return torch.gather(picked, 4, cols[:, None, None, None, :].expand(B, T, C, H, W))


def _hue_matrices(theta: torch.Tensor) -> torch.Tensor:
    """(B,) angles (rad) → (B, 3, 3) RGB hue rotations about the grey axis (YIQ)."""
    c, s = torch.cos(theta), torch.sin(theta)
    R = torch.zeros(theta.shape[0], 3, 3, dtype=torch.float64)
    R[:, 0, 0] = 1.0
    R[:, 1, 1], R[:, 1, 2], R[:, 2, 1], R[:, 2, 2] = c, -s, s, c
    return _YIQ2RGB @ R @ _RGB2YIQ


def color_params(B: int, params: AugmentParams, gen) -> dict[str, torch.Tensor]:
    """Per-sample jitter draws: factors ``b, c, s`` (B,), hue matrix (B, 3, 3), autocontrast mask (B,)."""
    b = _uniform(gen, B, max(0.0, 1 - params.brightness), 1 + params.brightness)
    c = _uniform(gen, B, max(0.0, 1 - params.contrast), 1 + params.contrast)
    s = _uniform(gen, B, max(0.0, 1 - params.saturation), 1 + params.saturation)
    h = _uniform(gen, B, -params.hue, params.hue) * (2.0 * math.pi)
    ac = torch.rand(B, generator=gen, dtype=torch.float64) < params.autocontrast_p
    return {"b": b, "c": c, "s": s, "hue": _hue_matrices(h), "ac": ac}


def _color_affine(u: torch.Tensor, x: torch.Tensor, cp: dict, T: int, full_scale: float):
    """(A (BT, 3, 3), o (BT, 3, 1)) so that ``A @ x + o`` = jitter(autocontrast(x / full_scale)).

    ``u``: (BT, 3, HW) frames as stored (for min/max), ``x``: the same as float32.
    """
    BT = x.shape[0]
    rep = lambda v: v.repeat_interleave(T, dim=0)  # noqa: E731  per sample → per frame
    alpha = torch.full((BT, 3), 1.0 / full_scale, dtype=torch.float64)
    beta = torch.zeros((BT, 3), dtype=torch.float64)
    sel = torch.nonzero(rep(cp["ac"])).reshape(-1)
    if sel.numel():  # min/max only of the frames picked for autocontrast
        lo, hi = (t.to(torch.float64) for t in torch.aminmax(u.index_select(0, sel), dim=2))  # (n, 3)
        stretch = hi > lo
        span = torch.where(stretch, hi - lo, torch.ones_like(hi))
        alpha[sel] = torch.where(stretch, 1.0 / span, alpha[sel])
        beta[sel] = torch.where(stretch, -lo / span, beta[sel])
    w = torch.tensor(LUMA, dtype=torch.float64)
    gray_mean = ((alpha * x.mean(dim=2).to(torch.float64) + beta) * w).sum(1)  # (BT,)
    b, c, s = rep(cp["b"]), rep(cp["c"]), rep(cp["s"])
    eye = torch.eye(3, dtype=torch.float64)
    S = s[:, None, None] * eye + (1 - s)[:, None, None] * torch.ones(3, 1, dtype=torch.float64) * w[None, :]
    M = (c * b)[:, None, None] * (rep(cp["hue"]) @ S)
    offset = (1 - c) * b * gray_mean  # grey offset: hue and saturation keep grey, so it passes through
    A = M * alpha[:, None, :]
    o = (M @ beta[:, :, None]) + offset[:, None, None]
    return A, o


class ImageAugmenter:
    """Augmentation + normalisation of one modality's batches (see module doc).

    ``__call__(x, gen)`` augments a (B, [T,] C, H, W) batch and returns the same shape and
    dtype (uint8 0..255 or float in [0, 1]). :meth:`fetch` is the fused training path:
    gather from stored uint8 frames, augment, normalise (eq. 4.6) to float32 in one go.
    """

    NOISE_BANK_SIZE = 1 << 21
    """Standard-normal values in the noise bank (8 MB float32)."""

    def __init__(self, params: AugmentParams, enabled: bool = True, noise_bank_seed: int = 0):
        self.params = params
        self.enabled = enabled
        self.noise_bank_seed = int(noise_bank_seed)
        self._bank: torch.Tensor | None = None

    def __getstate__(self):
        return {**self.__dict__, "_bank": None}  # rebuilt lazily; keeps pickles small

    def _noise(self, B: int, n: int, gen) -> torch.Tensor:
        """(B, n) standard-normal noise: per sample a window of the bank at a random offset, random sign.

        Drawing 2 M normals per batch costs 5–10 ms on 2 cores; a window copy ~0.3 ms. Each
        pixel's noise is exactly N(0, 1) and independent within a sample; two samples share
        values only where their windows overlap (shifted copies). All randomness per call
        comes from ``gen`` (the bank is fixed by ``noise_bank_seed``), so calls reproduce.
        """
        size = max(self.NOISE_BANK_SIZE, 4 * n)
        if self._bank is None or self._bank.numel() < size:
            g = torch.Generator().manual_seed(self.noise_bank_seed)
            self._bank = torch.randn(size, generator=g, dtype=torch.float32)
        bank = self._bank
        offsets = torch.randint(0, bank.numel() - n + 1, (B,), generator=gen)
        sign = torch.randint(0, 2, (B, 1), generator=gen).to(torch.float32).mul_(2).sub_(1)
        windows = bank.as_strided((bank.numel() - n + 1, n), (1, 1))
        return windows.index_select(0, offsets).mul_(sign)

    def __repr__(self) -> str:
        return f"ImageAugmenter({self.params}, enabled={self.enabled})"

    def _active(self) -> bool:
        p = self.params
        return self.enabled and (p.crop_scale != (1.0, 1.0) or p.has_color or p.noise_std > 0)

    def fetch(self, frames: torch.Tensor, index: torch.Tensor, gen, normalizer: ImageNormalizer | None = None):
        """(N, C, H, W) stored frames, (B, T) index → (B, T, C, H, W) float32, augmented if enabled.

        Normalised by ``normalizer`` (eq. 4.6), or in [0, 1] without one.
        """
        B, T = index.shape
        N, C, H, W = frames.shape
        full_scale = 255.0 if frames.dtype == torch.uint8 else 1.0
        if normalizer is not None:
            mean = torch.as_tensor(normalizer.mean, dtype=torch.float64)
            std = torch.as_tensor(normalizer.std, dtype=torch.float64)
        else:
            mean, std = torch.zeros(C, dtype=torch.float64), torch.ones(C, dtype=torch.float64)
        active = self._active()
        p = self.params
        crop = crop_index_maps(B, H, W, p, gen) if active and p.crop_scale != (1.0, 1.0) else None
        u = gather_frames(frames, index, crop)
        x = u.to(torch.float32).view(B * T, C, H * W)
        if active and p.has_color:
            if C != 3:
                raise ValueError(f"colour augmentation needs 3 channels, got {C}")
            A, o = _color_affine(u.view(B * T, C, H * W), x, color_params(B, p, gen), T, full_scale)
            A = A / std[None, :, None]  # then eq. 4.6 on the [0, 1] result
            o = (o - mean[None, :, None]) / std[None, :, None]
            out = torch.bmm(A.to(torch.float32), x).add_(o.to(torch.float32))  # faster than baddbmm's bias copy
        else:  # uint8 → normalised float in one pass: x * scale + bias
            scale = (1.0 / (full_scale * std)).to(torch.float32)[None, :, None]
            bias = (-mean / std).to(torch.float32)[None, :, None]
            out = x.mul_(scale).add_(bias)
        if not active:
            return out.view(B, T, C, H, W)
        if p.noise_std > 0:
            noise = self._noise(B, T * C * H * W, gen).view(B * T, C, H * W)
            out.add_(noise.mul_((p.noise_std / std).to(torch.float32)[None, :, None]))
        lo, hi = (-mean / std).tolist(), ((1.0 - mean) / std).tolist()
        for c in range(C):  # scalar bounds per channel: ~5x faster than broadcast tensor bounds
            out[:, c].clamp_(lo[c], hi[c])
        return out.view(B, T, C, H, W)

    def __call__(self, x: torch.Tensor, gen=None) -> torch.Tensor:
        """Augment a batch (B, C, H, W) or (B, T, C, H, W); same shape and dtype back."""
        if not self._active():
            return x
        five = x.ndim == 5
        if not five and x.ndim != 4:
            raise ValueError(f"x: expected (B, C, H, W) or (B, T, C, H, W), got shape {tuple(x.shape)}")
        B, T = x.shape[0], (x.shape[1] if five else 1)
        frames = x.reshape(B * T, *x.shape[-3:])
        index = torch.arange(B * T, dtype=torch.long).view(B, T)
        out = self.fetch(frames, index, gen, None)
        if x.dtype == torch.uint8:
            out = out.mul_(255.0).round_().to(torch.uint8)
        else:
            out = out.to(x.dtype)
        return out if five else out[:, 0]
