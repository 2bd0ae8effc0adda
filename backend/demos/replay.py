"""Reading a recorded demo back for the dashboard: its timeline, single frames, the joint path.

A discarded demo, or one whose episode files were deleted, is :class:`Gone`; one still being
recorded is a :class:`Conflict`; an episode that cannot be read any more is gone as well (the
client can do nothing about it but record again).
"""

from __future__ import annotations

import numpy as np

from tactilab.backend.demos.service import DemoService
from tactilab.backend.errors import Conflict, Gone, NotFound
from tactilab.backend.storage.models import DemoStatus
from tactilab.backend.views.live_sources import encode_jpeg
from tactilab.policy.episodes.reader import EpisodeReader
from tactilab.policy.episodes.zarr_layout import EpisodeError

IMAGE_STREAMS = ("realsense", "gelsight", "evetac")
REPLAY_RATE_HZ = 30.0
"""Rate of the joint path handed to the 3D replay."""


class DemoReplay:
    """Timeline, frames and joint path of recorded demos (through :class:`DemoService`)."""

    def __init__(self, demos: DemoService):
        self.demos = demos

    def open(self, demo_id: int) -> EpisodeReader:
        """The demo's episode; NotFound / Gone / Conflict as the module says."""
        demo = self.demos.get(demo_id)
        if demo.status == DemoStatus.DISCARDED.value:
            raise Gone(f"demo {demo_id} was discarded; its frames are deleted")
        if demo.status == DemoStatus.RECORDING.value:
            raise Conflict(f"demo {demo_id} is still being recorded; replay it once it ends")
        path = self.demos.episode_path(demo_id)
        if not path.exists():
            raise Gone(f"demo {demo_id}: its episode files were deleted")
        try:
            return EpisodeReader(path)
        except EpisodeError as exc:
            raise Gone(f"demo {demo_id}: its episode can no longer be read ({exc})") from exc

    def timeline(self, demo_id: int) -> dict:
        """Frame times (s) per image stream and the joint path at :data:`REPLAY_RATE_HZ`."""
        reader = self.open(demo_id)
        out = {"demo": self.demos.get(demo_id).as_dict(), "streams": {}}
        try:
            for s in IMAGE_STREAMS:
                if s in reader.streams():
                    out["streams"][s] = [round(float(t), 4) for t in reader.timestamps(s)]
            t = reader.timestamps("proprio") if "proprio" in reader.streams() else np.zeros(0)
            if len(t):
                grid = np.arange(t[0], t[-1], 1.0 / REPLAY_RATE_HZ)
                idx = np.clip(np.searchsorted(t, grid), 0, len(t) - 1)
                q = reader.read("proprio", "q", idx)
                out["joint_path"] = {"t_s": grid.round(4).tolist(), "q_rad": q.round(5).tolist()}
        except (EpisodeError, OSError) as exc:
            raise Gone(f"demo {demo_id}: its episode can no longer be read ({exc})") from exc
        return out

    def frame_jpeg(self, demo_id: int, sensor: str, index: int) -> bytes:
        """Frame ``index`` of ``sensor`` as JPEG bytes; NotFound outside the recorded range."""
        reader = self.open(demo_id)
        if sensor not in IMAGE_STREAMS or sensor not in reader.streams():
            raise NotFound(f"demo {demo_id} has no {sensor!r} stream")
        n = reader.frame_counts.get(sensor, 0)
        if not 0 <= index < n:
            raise NotFound(f"frame {index} outside 0..{n - 1}")
        try:
            frame = reader.read(sensor, "frames", np.array([index]))[0]
        except (EpisodeError, OSError) as exc:
            raise Gone(f"demo {demo_id}: its episode can no longer be read ({exc})") from exc
        return encode_jpeg(frame)
