"""The real work cell: a Franka Panda with GelSight Mini, Evetac and RealSense, behind :class:`WorkCell`.

Registered as robot backend ``real`` (``tactilab serve --robot-backend real``). Each device
is configured by its own dataclass; a sensor set to None is not fitted. The clock is the
host's monotonic clock, counted from when the cell connected; every driver stamps its
samples with it at capture, so streams from different devices align by time stamp as the
simulator's do.

A hardware description file (TOML) fills the configs, one table per device::

    [panda]
    robot_ip = "172.16.0.2"
    [gelsight]
    device_name = "GelSight Mini"
    [evetac]
    noise_filter = true
    [realsense]
    serial = "123456789"
    # [evetac] enabled = false   → no Evetac fitted
"""

from __future__ import annotations

import dataclasses
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from tactilab.robot.drivers.errors import DeviceUnavailable
from tactilab.robot.drivers.evetac import Evetac, EvetacConfig
from tactilab.robot.drivers.gelsight_mini import GelSightMini, GelSightMiniConfig
from tactilab.robot.drivers.panda import PandaConfig, PandaRobot
from tactilab.robot.drivers.realsense import RealSenseCamera, RealSenseConfig
from tactilab.robot.interfaces import SampleCallback, Sensor, WorkCell

SENSOR_DRIVERS: dict[str, tuple[type, type]] = {
    "gelsight": (GelSightMiniConfig, GelSightMini),
    "evetac": (EvetacConfig, Evetac),
    "realsense": (RealSenseConfig, RealSenseCamera),
}
"""Sensor name → (config class, driver class); the names are the simulator's stream names."""


@dataclass(frozen=True)
class RealCellConfig:
    """The devices of a real cell; a sensor config of None means that sensor is not fitted."""

    panda: PandaConfig = field(default_factory=PandaConfig)
    gelsight: GelSightMiniConfig | None = field(default_factory=GelSightMiniConfig)
    evetac: EvetacConfig | None = field(default_factory=EvetacConfig)
    realsense: RealSenseConfig | None = field(default_factory=RealSenseConfig)

    @property
    def proprio_rate_hz(self) -> float:
        """Rate the robot publishes proprioception at (Hz)."""
        return float(self.panda.state_rate_hz)


class RealWorkCell(WorkCell):
    """Connects every configured device (robot first), publishes all their samples to subscribers."""

    def __init__(self, config: RealCellConfig | None = None, connect_sensors: bool = True):
        self.config = config or RealCellConfig()
        self._t0 = time.monotonic()
        self._subscribers: list[SampleCallback] = []
        self._lock = threading.Lock()
        self.sensors: dict[str, Sensor] = {}
        self.robot = PandaRobot(self.config.panda, clock=self.time_s, publish=self.publish)
        try:
            for name, (_, driver) in SENSOR_DRIVERS.items():
                sensor_config = getattr(self.config, name)
                if sensor_config is None:
                    continue
                sensor = driver(sensor_config, clock=self.time_s)
                sensor.set_sink(self.publish)
                if connect_sensors:
                    sensor.start()
                self.sensors[name] = sensor
        except BaseException:
            self.close()
            raise

    def time_s(self) -> float:
        return time.monotonic() - self._t0

    def subscribe(self, callback: SampleCallback) -> Callable[[], None]:
        with self._lock:
            self._subscribers.append(callback)

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._subscribers:
                    self._subscribers.remove(callback)

        return unsubscribe

    def publish(self, stream: str, t_s: float, payload: object) -> None:
        """Hand one sample to every subscriber (called from the drivers' threads)."""
        with self._lock:
            subscribers = list(self._subscribers)
        for callback in subscribers:
            callback(stream, t_s, payload)

    def close(self) -> None:
        for sensor in list(self.sensors.values()):
            sensor.stop()
        robot = getattr(self, "robot", None)
        if robot is not None:
            robot.close()
        with self._lock:
            self._subscribers.clear()


# --- hardware description file -------------------------------------------------------------


def load_real_cell_config(path: str | Path | None) -> RealCellConfig:
    """Read a hardware description (TOML); None or a missing default file gives the defaults.

    Unknown tables or keys raise ValueError naming them (a typo must not silently fall back
    to a default IP or camera).
    """
    if path is None:
        return RealCellConfig()
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"hardware description {path} does not exist")
    with path.open("rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: {exc}") from None
    return real_cell_config_from_dict(data, where=str(path))


def real_cell_config_from_dict(data: dict, where: str = "hardware description") -> RealCellConfig:
    """:class:`RealCellConfig` from ``{"panda": {...}, "gelsight": {...}, ...}``; ``enabled = false`` drops a sensor."""
    known = {f.name: f for f in dataclasses.fields(RealCellConfig)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"{where}: unknown table(s) {', '.join(unknown)}; known: {', '.join(known)}")
    values: dict[str, Any] = {}
    for name, table in data.items():
        if not isinstance(table, dict):
            raise ValueError(f"{where}: [{name}] must be a table")
        table = dict(table)
        if name != "panda" and not table.pop("enabled", True):
            values[name] = None
            continue
        config_type = PandaConfig if name == "panda" else SENSOR_DRIVERS[name][0]
        values[name] = _dataclass_from_dict(config_type, table, f"{where} [{name}]")
    return RealCellConfig(**values)


def _dataclass_from_dict(config_type: type, table: dict, where: str):
    fields = {f.name: f for f in dataclasses.fields(config_type)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    defaults = config_type()
    kwargs = {}
    for key, value in table.items():
        current = getattr(defaults, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            value = _dataclass_from_dict(type(current), value, f"{where}.{key}")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    try:
        return dataclasses.replace(defaults, **kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None


__all__ = [
    "RealCellConfig",
    "RealWorkCell",
    "SENSOR_DRIVERS",
    "load_real_cell_config",
    "real_cell_config_from_dict",
    "DeviceUnavailable",
]
