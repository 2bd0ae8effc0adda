"""LeRobot's feature statistics (``meta/stats.json`` and per episode): per dimension for
vectors, per channel in [0, 1] units from exact histograms for images."""

from __future__ import annotations

import cv2
import numpy as np

from tactilab.backend.export.lerobot_layout import QUANTILES


def array_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot statistics of (N,) or (N, D) values, per dimension (float64)."""
    x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([x.shape[0]], dtype=np.int64),
    }
    for key, q in QUANTILES.items():
        stats[key] = np.quantile(x, q, axis=0)
    return stats


def channel_histograms(frames: np.ndarray) -> np.ndarray:
    """(C, 256) pixel counts per channel of (N, H, W, C) uint8 frames (exact int64 counts)."""
    hist = np.zeros((frames.shape[-1], 256), np.int64)
    for frame in frames:  # per frame: OpenCV's float32 bins stay exact (< 2**24 pixels)
        for c in range(frames.shape[-1]):
            hist[c] += cv2.calcHist([frame], [c], None, [256], [0, 256]).reshape(-1).astype(np.int64)
    return hist


def histogram_stats(hist: np.ndarray, n_frames: int) -> dict[str, np.ndarray]:
    """LeRobot image statistics (shape (C, 1, 1), [0, 1] units) from per-channel histograms."""
    hist = hist.astype(np.float64)
    levels = np.arange(hist.shape[1], dtype=np.float64) / 255.0
    n = hist.sum(axis=1)
    mean = (hist * levels).sum(axis=1) / n
    var = (hist * (levels[None, :] - mean[:, None]) ** 2).sum(axis=1) / n
    seen = hist > 0
    cdf = np.cumsum(hist, axis=1) / n[:, None]
    stats = {
        "min": levels[np.argmax(seen, axis=1)],
        "max": levels[hist.shape[1] - 1 - np.argmax(seen[:, ::-1], axis=1)],
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
    }
    for key, q in QUANTILES.items():
        stats[key] = levels[np.argmax(cdf >= q - 1e-12, axis=1)]
    out = {k: v.reshape(-1, 1, 1) for k, v in stats.items()}
    out["count"] = np.array([n_frames], dtype=np.int64)
    return out


def jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {key: {k: v.tolist() for k, v in s.items()} for key, s in stats.items()}
