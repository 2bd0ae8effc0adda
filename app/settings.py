"""Settings of the tactilab server, from command-line flags over environment variables over defaults."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Settings:
    """Where data lives and what the server binds to.

    Environment variables: ``TACTILAB_DATA_DIR``, ``TACTILAB_HOST``,
    ``TACTILAB_PORT``, ``TACTILAB_VISER_PORT``, ``TACTILAB_ROBOT_BACKEND``,
    ``TACTILAB_DATABASE_URL``, ``TACTILAB_OPERATOR_TOKEN``, ``TACTILAB_HARDWARE_CONFIG``,
    ``TACTILAB_MAX_IN_FLIGHT``, ``TACTILAB_MAX_BODY_BYTES``, ``TACTILAB_TRUSTED_ORIGINS`` (comma-separated),
    ``TACTILAB_STOP_PORT``.
    """

    data_dir: Path = Path("data")
    host: str = "127.0.0.1"
    """Loopback by default: the robot is not exposed to the network unless asked."""
    port: int = 8000
    robot_backend: str = "sim"
    """Work cell from the registry: ``sim`` (the simulator) or ``real`` (Panda + sensors)."""
    hardware_config: Path | None = None
    """Hardware description (TOML) of the ``real`` cell; None: ``<data_dir>/hardware.toml`` if it exists."""
    database_url: str | None = None
    """SQLAlchemy URL; None means SQLite at ``<data_dir>/tactilab.db``."""
    viser_port: int = 8080
    """Port of the viser 3D view (0: any free port); it binds ``host`` too."""
    operator_token: str | None = None
    """Bearer token of mutating calls; None: generated once into ``<data_dir>/operator_token``."""
    viser: bool = True
    """Start the viser view (tests that do not need it turn it off)."""
    idle_cell: bool = True
    """Step a simulated cell in real time while idle so the live page shows the sensors."""
    max_in_flight: int = 32
    """Requests served at once; beyond it the API answers 503 + Retry-After (the e-stop is never shed)."""
    max_body_bytes: int = 1024 * 1024
    """Largest request body in bytes; a larger one is answered 413 before it is parsed."""
    trusted_origins: tuple[str, ...] = ()
    """Browser origins (``http://host:port``) besides this server's own that may send mutating requests."""
    stop_port: int | None = None
    """Loopback port of the stop channel (``app/stop_channel.py``); None: ``port + 1``, or any free
    port when that one is taken; 0: any free port. The bound port is printed and in ``/api/health``."""

    @property
    def resolved_database_url(self) -> str:
        from tactilab.backend.storage.db import default_database_url

        return self.database_url or default_database_url(self.data_dir)

    @property
    def resolved_hardware_config(self) -> Path | None:
        if self.hardware_config is not None:
            return Path(self.hardware_config)
        default = Path(self.data_dir) / "hardware.toml"
        return default if default.is_file() else None

    @classmethod
    def from_env(cls, **overrides) -> "Settings":
        env = {
            "data_dir": os.environ.get("TACTILAB_DATA_DIR"),
            "host": os.environ.get("TACTILAB_HOST"),
            "port": os.environ.get("TACTILAB_PORT"),
            "robot_backend": os.environ.get("TACTILAB_ROBOT_BACKEND"),
            "database_url": os.environ.get("TACTILAB_DATABASE_URL"),
            "viser_port": os.environ.get("TACTILAB_VISER_PORT"),
            "operator_token": os.environ.get("TACTILAB_OPERATOR_TOKEN"),
            "hardware_config": os.environ.get("TACTILAB_HARDWARE_CONFIG"),
            "max_in_flight": os.environ.get("TACTILAB_MAX_IN_FLIGHT"),
            "max_body_bytes": os.environ.get("TACTILAB_MAX_BODY_BYTES"),
            "trusted_origins": os.environ.get("TACTILAB_TRUSTED_ORIGINS"),
            "stop_port": os.environ.get("TACTILAB_STOP_PORT"),
        }
        values = {k: v for k, v in env.items() if v is not None}
        values.update({k: v for k, v in overrides.items() if v is not None})
        for key in ("data_dir", "hardware_config"):
            if key in values:
                values[key] = Path(values[key])
        for key in ("port", "viser_port", "max_in_flight", "max_body_bytes", "stop_port"):
            if key in values:
                values[key] = int(values[key])
        if isinstance(values.get("trusted_origins"), str):
            values["trusted_origins"] = tuple(o.strip().rstrip("/") for o in values["trusted_origins"].split(",") if o.strip())
        return cls(**values)
