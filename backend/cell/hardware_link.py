"""The connection to a real work cell (robot backend other than ``sim``) and its live view.

The simulator builds a fresh cell for every demonstration and trial; hardware is one
cell, connected once when the server starts and kept. :class:`HardwareLink` owns that
connection: it remembers why connecting failed (one line from the driver, e.g. "Franka
Panda: cannot connect to 172.16.0.2 — check the Ethernet cable…") and tries again when
an activity needs the robot, so a lab can plug a cable in without restarting the server.
"""

from __future__ import annotations

import threading
from typing import Any

from tactilab.backend.errors import Conflict, Unavailable
from tactilab.backend.views.live_sources import CellSource
from tactilab.robot.drivers.errors import DeviceUnavailable
from tactilab.robot.interfaces import WorkCell
from tactilab.robot.registry import build_workcell


class HardwareUnavailable(Unavailable):
    """The real cell is not connected (HTTP 503); the message is the driver's one line."""


class SimulatorOnly(Conflict):
    """The request needs the simulator (a campaign, a study) but the server drives hardware (HTTP 409)."""


class HardwareLink:
    """Connects the work cell of ``backend`` (registry name) with ``config`` and keeps it."""

    def __init__(self, backend: str, config: Any = None):
        self.backend = backend
        self.config = config
        self.error: str | None = None
        self._cell: WorkCell | None = None
        self._lock = threading.Lock()

    @property
    def connected(self) -> bool:
        return self._cell is not None

    def connect(self) -> WorkCell:
        """The connected cell, connecting now if needed; :class:`HardwareUnavailable` with the reason."""
        with self._lock:
            if self._cell is not None:
                return self._cell
            try:
                self._cell = build_workcell(self.backend, self.config)
            except DeviceUnavailable as exc:
                self.error = str(exc)
                raise HardwareUnavailable(self.error) from None
            self.error = None
            return self._cell

    def try_connect(self) -> WorkCell | None:
        """Like :meth:`connect` but None on failure (the reason stays in :attr:`error`)."""
        try:
            return self.connect()
        except HardwareUnavailable:
            return None

    def close(self) -> None:
        with self._lock:
            cell, self._cell = self._cell, None
        if cell is not None:
            cell.close()

    def status(self) -> dict:
        return {"backend": self.backend, "connected": self.connected, "error": self.error}


def hardware_state(cell: WorkCell) -> dict:
    """JSON-ready state of a real cell, with the keys of the simulator's live state that hardware knows."""
    state = cell.robot.state()
    report = cell.robot.safety_report()
    return {
        "t_s": state.t_s,
        "q_rad": [float(v) for v in state.q_rad],
        "ee_pose": [float(v) for v in state.ee_pose],
        "target_pose": [float(v) for v in state.target_pose],
        "wrench": [float(v) for v in state.external_wrench],
        "tip_position_m": None,
        "mode": state.mode.value,
        "in_contact": None,
        "lit": None,
        "broken": None,
        "stop_reason": report.get("stop_reason"),
        "pose_label": None,
        "sensor_errors": {name: err for name, s in cell.sensors.items() if (err := getattr(s, "error", None))},
    }


class HardwareSource(CellSource):
    """What the live views show on hardware: the robot's state and the sensors' newest frames.

    Frames, e-stop and reset are the cell source's (they use only the Robot / Sensor interfaces);
    the state is the part of the simulator's that hardware knows."""

    def state(self) -> dict:
        return hardware_state(self.cell)
