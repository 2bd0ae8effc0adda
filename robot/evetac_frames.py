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
