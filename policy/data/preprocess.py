"""Image preprocessing to the policy input shapes (thesis Tables 5.3 / 5.5).

Recorded frames (H, W[, C]) uint8 become (C, H, W) uint8:

- gelsight:  recorded (120, 160, 3) → (3, 108, 144): resize (cv2.INTER_AREA)
- evetac:    recorded (120, 160)    → (1, 108, 144): resize (cv2.INTER_AREA)
- realsense: recorded (240, 320, 3) → (3, 120, 120): centre crop to the ROI
  (180 × 180 px), then resize (cv2.INTER_AREA)

Images stay uint8 here; conversion to float and normalisation (eq. 4.6) happen per
batch in :mod:`.augment` / :mod:`.normalize`, so a dataset keeps 1 byte per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tactilab.robot.evetac_frames import MAX_WINDOW_FRAMES


MERGEABLE_MODALITIES = ("evetac",)
"""Modalities whose frames can be merged into one (events; an RGB image has no "no change" value)."""


@dataclass(frozen=True)
class ImageSpec:
    """How one modality's frames become policy input.

    ``out_hw``: output (height, width) px. ``channels``: 3 (RGB) or 1 (gray).
    ``roi_hw``: (height, width) px of a crop of the recorded frame taken before the
    resize, centred on the frame centre shifted by ``roi_offset`` (dy, dx) px; None: whole
    frame. ``interpolation``: OpenCV flag of the resize (INTER_AREA: area averaging, the
    right one for downscaling). ``window_frames``: consecutive recorded frames merged into one
    observation before the resize (Evetac only: :func:`~tactilab.robot.evetac_frames.merge_frames`,
    newest event per pixel; 1: the latest frame alone, as before this field existed).
    """

    modality: str
    channels: int
    out_hw: tuple[int, int]
    roi_hw: tuple[int, int] | None = None
    roi_offset: tuple[int, int] = (0, 0)
    interpolation: int = cv2.INTER_AREA
    window_frames: int = 1

    def __post_init__(self):
        if isinstance(self.window_frames, bool) or int(self.window_frames) != self.window_frames:
            raise ValueError(f"window_frames must be an integer, got {self.window_frames!r}")
        if not 1 <= self.window_frames <= MAX_WINDOW_FRAMES:
            raise ValueError(f"window_frames must be 1..{MAX_WINDOW_FRAMES}, got {self.window_frames}")
        if self.window_frames > 1 and self.modality not in MERGEABLE_MODALITIES:
            raise ValueError(f"window_frames > 1 is defined for {MERGEABLE_MODALITIES} only, not {self.modality!r}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """Policy shape (C, H, W)."""
        return (self.channels, self.out_hw[0], self.out_hw[1])

    def to_dict(self) -> dict:
        """JSON-ready form (checkpoints, export manifests); read back by ``image_spec_from_dict``."""
        return {
            "channels": int(self.channels),
            "out_hw": [int(v) for v in self.out_hw],
            "roi_hw": None if self.roi_hw is None else [int(v) for v in self.roi_hw],
            "roi_offset": [int(v) for v in self.roi_offset],
            "interpolation": int(self.interpolation),
            "window_frames": int(self.window_frames),
            "shape": list(self.shape),
        }

    def roi_box(self, frame_hw: tuple[int, int]) -> tuple[int, int, int, int]:
        """(y0, x0, h, w) px of the ROI inside a frame of (H, W) px; ValueError if it does not fit."""
        H, W = int(frame_hw[0]), int(frame_hw[1])
        if self.roi_hw is None:
            return 0, 0, H, W
        h, w = int(self.roi_hw[0]), int(self.roi_hw[1])
        y0 = (H - h) // 2 + int(self.roi_offset[0])
        x0 = (W - w) // 2 + int(self.roi_offset[1])
        if h <= 0 or w <= 0 or y0 < 0 or x0 < 0 or y0 + h > H or x0 + w > W:
            raise ValueError(
                f"roi_hw={self.roi_hw} with roi_offset={self.roi_offset} does not fit a {H}x{W} "
                f"{self.modality} frame"
            )
        return y0, x0, h, w


GELSIGHT_SPEC = ImageSpec("gelsight", 3, (108, 144))
EVETAC_SPEC = ImageSpec("evetac", 1, (108, 144))
REALSENSE_SPEC = ImageSpec("realsense", 3, (120, 120), roi_hw=(180, 180))
"""ROI default: centre square of 180 px of the 240 × 320 wrist frame (fingers and match);
an assumption, the thesis gives no numbers. Override per set-up with ``roi_hw``/``roi_offset``."""

DEFAULT_IMAGE_SPECS: dict[str, ImageSpec] = {
    "gelsight": GELSIGHT_SPEC,
    "evetac": EVETAC_SPEC,
    "realsense": REALSENSE_SPEC,
}


def preprocess_frames(frames: np.ndarray, spec: ImageSpec) -> np.ndarray:
    """(N, H, W[, C]) uint8 recorded frames → (N, C, h, w) uint8 policy frames (``spec.shape``).

    A single frame (H, W[, C]) is not accepted: pass ``frames[None]``.
    """
    frames = np.asarray(frames)
    if frames.dtype != np.uint8:
        raise ValueError(f"frames: {spec.modality} frames must be uint8, got {frames.dtype}")
    if frames.ndim == 3 and spec.channels == 1:
        frames = frames[..., None]
    if frames.ndim != 4 or frames.shape[-1] != spec.channels:
        raise ValueError(
            f"frames: {spec.modality} expects (N, H, W{', ' + str(spec.channels) if spec.channels > 1 else ''}) "
            f"frames, got shape {frames.shape}"
        )
    n = frames.shape[0]
    y0, x0, h, w = spec.roi_box(frames.shape[1:3])
    oh, ow = spec.out_hw
    out = np.empty((n, oh, ow, spec.channels), dtype=np.uint8)
    for i in range(n):  # cv2 resizes one image per call; ~20 µs each at these sizes
        roi = frames[i, y0 : y0 + h, x0 : x0 + w]
        if (h, w) == (oh, ow):
            out[i] = roi
        else:
            out[i] = cv2.resize(roi, (ow, oh), interpolation=spec.interpolation).reshape(oh, ow, spec.channels)
    return np.ascontiguousarray(out.transpose(0, 3, 1, 2))
