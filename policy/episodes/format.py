"""The on-disk shape of one recorded episode (one demonstration): streams and fields.

Every stream keeps its native rate and its own time stamps; nothing is
resampled at record time (the training sampler does that). The writer
(:mod:`.episode_store`) and every reader agree on the names below.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class FieldSpec:
    """One array of a stream: per-sample shape and dtype."""

    shape: tuple[int, ...]
    dtype: str


@dataclass(frozen=True)
class StreamSpec:
    """A stream: nominal rate, samples per storage chunk (~1 s) and its fields.

    Every stream also has a float64 ``t`` field (s on the cell clock).
    ``rate_hz`` is nominal (events have none: 0).
    """

    name: str
    rate_hz: float
    chunk_samples: int
    fields: dict[str, FieldSpec]


PROPRIO_FIELDS = {
    "q": FieldSpec((7,), "float64"),
    "dq": FieldSpec((7,), "float64"),
    "ee_pose": FieldSpec((7,), "float64"),
    "wrench": FieldSpec((6,), "float64"),
    "target_pose": FieldSpec((7,), "float64"),
}
"""Proprioception: joints (rad, rad/s), TCP pose [x,y,z,qx,qy,qz,qw], estimated
external wrench (N, N·m), and the impedance target being tracked."""

EVENT_FIELDS = {
    "x": FieldSpec((), "uint16"),
    "y": FieldSpec((), "uint16"),
    "p": FieldSpec((), "int8"),
}
"""Raw Evetac events; their ``t`` is the event time itself."""

IMAGE_STREAMS = ("gelsight", "evetac", "realsense")
LOWDIM_STREAMS = ("proprio",)
EVENT_STREAM = "evetac_events"


def default_stream_specs(
    gelsight_shape: tuple[int, ...] = (120, 160, 3),
    evetac_shape: tuple[int, ...] = (120, 160),
    realsense_shape: tuple[int, ...] = (240, 320, 3),
    proprio_rate_hz: float = 600.0,
) -> dict[str, StreamSpec]:
    """Streams of a demonstration at the thesis' recording rates (Table 4.1)."""
    return {
        "proprio": StreamSpec("proprio", proprio_rate_hz, int(proprio_rate_hz), PROPRIO_FIELDS),
        "gelsight": StreamSpec("gelsight", 18.0, 18, {"frames": FieldSpec(gelsight_shape, "uint8")}),
        "evetac": StreamSpec("evetac", 100.0, 100, {"frames": FieldSpec(evetac_shape, "uint8")}),
        "realsense": StreamSpec("realsense", 30.0, 30, {"frames": FieldSpec(realsense_shape, "uint8")}),
        EVENT_STREAM: StreamSpec(EVENT_STREAM, 0.0, 65536, EVENT_FIELDS),
    }


class EpisodeSource(Protocol):
    """What the training pipeline needs from one episode (the store's reader implements it)."""

    def streams(self) -> list[str]:
        """Names of the streams present."""

    def timestamps(self, stream: str) -> np.ndarray:
        """(N,) float64 time stamps of ``stream``, increasing."""

    def read(self, stream: str, field: str, indices: np.ndarray | slice | None = None) -> np.ndarray:
        """Samples of ``field`` of ``stream`` (all, a slice, or the given sorted indices)."""

    @property
    def attrs(self) -> dict:
        """Episode metadata: pose label, true pose, seed, outcome, rates, …"""
