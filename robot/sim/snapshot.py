"""Sensor snapshots of a simulated demonstration: the frames at first contact and mid-strike."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from tactilab.robot.interfaces import SensorFrame
from tactilab.robot.sim.cell import SimWorkCell
from tactilab.robot.sim.demonstrator import Demonstrator, Phase

SENSORS = ("gelsight", "evetac", "realsense")
MOMENTS = ("first_contact", "mid_strike")


class SnapshotRecorder:
    """Keeps, per sensor, the first frame at/after first contact and after the stroke's midpoint."""

    def __init__(self, out_dir: Path):
        self.out_dir = Path(out_dir)
        self.frames: dict[str, dict[str, SensorFrame]] = {m: {} for m in MOMENTS}
        self._cell: SimWorkCell | None = None
        self._demo: Demonstrator | None = None

    def attach(self, cell: SimWorkCell, demo: Demonstrator) -> None:
        self._cell, self._demo = cell, demo
        cell.subscribe(self._on_sample)

    def _on_sample(self, stream: str, t_s: float, payload: object) -> None:
        if stream not in SENSORS:
            return
        cell, demo = self._cell, self._demo
        contact = cell.match.events.first_contact_t_s
        if contact is not None and stream not in self.frames["first_contact"]:
            self.frames["first_contact"][stream] = payload
        if demo.phase is Phase.STROKE and t_s >= demo.phase_start + 0.5 * demo.stroke_time:
            self.frames["mid_strike"].setdefault(stream, payload)

    def write(self, cell: SimWorkCell, demo: Demonstrator) -> list[str]:
        """Write ``<moment>_<sensor>.png`` and a side-by-side ``<moment>_all.png``; returns the paths."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        written = []
        for moment, frames in self.frames.items():
            if not frames:
                continue
            tiles = []
            for name in SENSORS:
                if name not in frames:
                    continue
                image = frames[name].data
                path = self.out_dir / f"{moment}_{name}.png"
                cv2.imwrite(str(path), _to_bgr(image))
                written.append(str(path))
                tiles.append(_tile(image, height_px=240))
            strip = np.concatenate([np.pad(t, ((0, 0), (0, 8), (0, 0)), constant_values=255) for t in tiles], axis=1)
            path = self.out_dir / f"{moment}_all.png"
            cv2.imwrite(str(path), _to_bgr(strip))
            written.append(str(path))
        return written


def _to_bgr(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)


def _tile(image: np.ndarray, height_px: int) -> np.ndarray:
    rgb = image if image.ndim == 3 else np.repeat(image[:, :, None], 3, axis=2)
    scale = height_px / rgb.shape[0]
    return cv2.resize(rgb, (int(round(rgb.shape[1] * scale)), height_px), interpolation=cv2.INTER_NEAREST)
