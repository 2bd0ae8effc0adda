"""Evetac frames from raw events: the one definition shared by the simulator's format and the real driver.

An Evetac frame is one accumulation window (10 ms by default) as a uint8 image:
``NO_EVENT`` (127) where the pixel had no event, ``POSITIVE`` (255) / ``NEGATIVE`` (0)
where its latest event of the window was positive / negative.
"""

from __future__ import annotations

import numpy as np

EVENT_DTYPE = np.dtype([("t", "<f8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])
"""Raw Evetac events: time (s, cell clock), pixel column, pixel row, polarity ±1 (as the simulator's)."""

NO_EVENT, POSITIVE, NEGATIVE = 127, 255, 0

MAX_WINDOW_FRAMES = 50
"""Most frames merged into one observation (0.5 s at 100 Hz): longer would blur a contact onset into the press."""


def accumulate_window(events: np.ndarray, height_px: int, width_px: int) -> np.ndarray:
    """The frame (uint8 ``height_px`` x ``width_px``) of one window's ``events`` (fields x, y, p).

    ``events`` must be in time order, as both the simulator and dv-processing deliver them;
    per pixel the last event in the array wins, so among equal time stamps the array order
    decides. Coordinates must lie inside the frame.
    """
    frame = np.full(height_px * width_px, NO_EVENT, np.uint8)
    if len(events) == 0:
        return frame.reshape(height_px, width_px)
    pixel = events["y"].astype(np.int64) * width_px + events["x"].astype(np.int64)
    # NumPy leaves the winner of repeated fancy-index writes unspecified, so pick each pixel's
    # last event explicitly: the first occurrence in the reversed array.
    reversed_pixel = pixel[::-1]
    unique_pixel, first = np.unique(reversed_pixel, return_index=True)
    latest = len(pixel) - 1 - first
    frame[unique_pixel] = np.where(events["p"][latest] > 0, POSITIVE, NEGATIVE)
    return frame.reshape(height_px, width_px)


def merge_frames(frames: np.ndarray) -> np.ndarray:
    """One frame (H, W) uint8 from consecutive frames (N, H, W), oldest first: per pixel the newest
    frame that has an event there wins, as if the N windows had been accumulated as one.

    Why: the policy observes at f_ds (10 Hz) while the Evetac delivers 100 frames/s; the latest
    10 ms frame alone shows a tenth of what the sensor saw since the last observation, and a contact
    onset that falls between two observations is lost.
    """
    frames = np.asarray(frames)
    if frames.ndim != 3 or frames.dtype != np.uint8 or frames.shape[0] < 1:
        raise ValueError(f"frames: expected (N >= 1, H, W) uint8 Evetac frames, got {frames.shape} {frames.dtype}")
    merged = frames[0].copy()
    for frame in frames[1:]:
        np.copyto(merged, frame, where=frame != NO_EVENT)
    return merged
