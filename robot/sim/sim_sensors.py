"""Simulated sensors behind the :class:`~tactilab.robot.interfaces.Sensor` interface,
rendered from the cell state at their own recording rates."""

from __future__ import annotations

import time
from typing import Callable, Protocol

import numpy as np

from tactilab.robot.interfaces import Sensor, SensorFrame
from tactilab.robot.sim.sensor_scene import GraspGeometry, PlateGeometry, SensorScene
from tactilab.robot.sim.sensors import EvetacConfig, GelSightConfig, RealSenseConfig, SimEvetac, SimGelSight, SimRealSense

Publish = Callable[[str, float, object], None]
"""``publish(stream, t_s, payload)``: hands a frame (or Evetac's raw events) to the cell's subscribers."""


class SensorRigSettings(Protocol):
    """The sensor models and the geometry they render (the cell's frozen config satisfies it)."""

    @property
    def gelsight(self) -> GelSightConfig: ...
    @property
    def evetac(self) -> EvetacConfig: ...
    @property
    def realsense(self) -> RealSenseConfig: ...
    @property
    def grasp(self) -> GraspGeometry: ...
    @property
    def plate(self) -> PlateGeometry: ...


class SensedCell(Protocol):
    """What the sensor rig reads from its cell: the clock, the scene and the TCP motion Evetac feels."""

    ee_rotation: np.ndarray
    """TCP orientation, 3×3 rotation matrix base ← TCP."""

    @property
    def ee_linear_velocity(self) -> np.ndarray:
        """TCP linear velocity (3,) in the base frame, m/s."""
        ...

    def time_s(self) -> float:
        """The cell's clock, s."""
        ...

    def sensor_scene(self) -> SensorScene:
        """What the sensors see now."""
        ...


class SimSensor(Sensor):
    """One rendered stream; holds only the latest frame (recording subscribes to the cell)."""

    def __init__(self, name: str, rate_hz: float, frame_shape: tuple[int, ...], frame_dtype=np.uint8):
        self.name = name
        self.rate_hz = rate_hz
        self.frame_shape = frame_shape
        self.frame_dtype = np.dtype(frame_dtype)
        self._latest: SensorFrame | None = None
        self.frames = 0

    def latest(self) -> SensorFrame | None:
        return self._latest

    def store(self, t_s: float, data: np.ndarray) -> SensorFrame:
        self._latest = SensorFrame(t_s=t_s, index=self.frames, data=data)
        self.frames += 1
        return self._latest


class SimSensorRig:
    """Renders GelSight, Evetac and RealSense when each is due and publishes the frames."""

    def __init__(
        self,
        cell: SensedCell,
        cfg: SensorRigSettings,
        seeds: list[np.random.SeedSequence],
        publish: Publish,
    ):
        """One generator per sensor from ``seeds`` (GelSight, Evetac, RealSense), so that
        rendering one stream never changes another's noise."""
        self._cell = cell
        self._publish_to_cell = publish
        gs_rng, et_rng, rs_rng = (np.random.default_rng(s) for s in seeds)
        self.gelsight = SimGelSight(cfg.gelsight, cfg.grasp, gs_rng)
        self.evetac = SimEvetac(cfg.evetac, cfg.grasp, et_rng)
        self.realsense = SimRealSense(cfg.realsense, cfg.grasp, cfg.plate, rs_rng)
        self.sensors: dict[str, SimSensor] = {
            "gelsight": SimSensor("gelsight", cfg.gelsight.rate_hz, (cfg.gelsight.height_px, cfg.gelsight.width_px, 3)),
            "evetac": SimSensor("evetac", cfg.evetac.rate_hz, (cfg.evetac.height_px, cfg.evetac.width_px)),
            "realsense": SimSensor("realsense", cfg.realsense.rate_hz, (cfg.realsense.height_px, cfg.realsense.width_px, 3)),
        }
        self._period_s = {name: 1.0 / s.rate_hz for name, s in self.sensors.items()}
        # The first frame of every stream is taken at t = 0; Evetac's window then
        # covers the 10 ms before each frame time.
        self._next_due_s = {name: 0.0 for name in self.sensors}
        self._earliest_due_s = 0.0
        self._last_evetac_velocity = np.zeros(3)
        self.ms_spent = {name: 0.0 for name in self.sensors}
        # The t = 0 frames are rendered now (so latest() works on a fresh cell) but
        # published on the first tick, once the caller has had a chance to subscribe.
        self._held: list[tuple[str, float, object]] | None = []
        self.after_tick(cell.time_s())

    def after_tick(self, t_s: float) -> None:
        """Render every stream whose next frame time has been reached."""
        if self._held and t_s > 0.0:
            held, self._held = self._held, None
            for stream, when, payload in held:
                self._publish_to_cell(stream, when, payload)
        elif self._held is not None and t_s > 0.0:
            self._held = None
        if t_s + 1e-9 < self._earliest_due_s:
            return
        due = [name for name, when in self._next_due_s.items() if t_s + 1e-9 >= when]
        cell = self._cell
        scene = cell.sensor_scene()

        for name in due:
            self._next_due_s[name] += self._period_s[name]
            started = time.perf_counter()
            if name == "gelsight":
                frame = self.gelsight.render(scene)
            elif name == "realsense":
                frame = self.realsense.render(scene)
            else:
                velocity = cell.ee_linear_velocity.copy()
                accel_world = (velocity - self._last_evetac_velocity) / self._period_s["evetac"]
                self._last_evetac_velocity = velocity
                scene.ee_accel_m_per_s2 = cell.ee_rotation.T @ accel_world
                frame, events = self.evetac.render(scene)
                self._publish("evetac_events", t_s, events)
            self.ms_spent[name] += (time.perf_counter() - started) * 1e3
            self._publish(name, t_s, self.sensors[name].store(t_s, frame))
        self._earliest_due_s = min(self._next_due_s.values())

    def _publish(self, stream: str, t_s: float, payload: object) -> None:
        if self._held is not None:
            self._held.append((stream, t_s, payload))
        else:
            self._publish_to_cell(stream, t_s, payload)
