"""The registry of exported policies the trial runner can load."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from tactilab.backend.errors import Conflict, Gone, Invalid, NotFound
from tactilab.backend.storage.models import PolicyRow, iso_utc

SENSOR_ABBREVIATIONS = {"realsense": "RS", "gelsight": "GS", "evetac": "ET"}
SENSOR_ORDER = tuple(SENSOR_ABBREVIATIONS)


class UnknownPolicy(NotFound):
    """No policy with that id / name (HTTP 404)."""


def combo_label(sensors) -> str:
    """``("gelsight", "realsense")`` → ``"RS+GS"`` (always in the order RS, GS, ET)."""
    chosen = set(sensors)
    return "+".join(SENSOR_ABBREVIATIONS[s] for s in SENSOR_ORDER if s in chosen)


@dataclass(frozen=True)
class PolicyInfo:
    id: int
    name: str
    sensors: list
    combo: str
    preset: str
    dataset: str | None
    run_dir: str | None
    export_dir: str
    metrics: dict
    created_at: str

    @classmethod
    def of(cls, row: PolicyRow) -> "PolicyInfo":
        return cls(
            row.id,
            row.name,
            list(row.sensors),
            combo_label(row.sensors),
            row.preset,
            row.dataset,
            row.run_dir,
            row.export_dir,
            dict(row.metrics or {}),
            iso_utc(row.created_at),
        )

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def register_policy(
    sessions: sessionmaker,
    export_dir: str | Path,
    name: str | None = None,
    run_dir: str | Path | None = None,
    dataset: str | None = None,
    metrics: dict | None = None,
) -> PolicyInfo:
    """Add (or update, by name) the export in ``export_dir``; its manifest gives sensors and preset.

    Invalid if the folder holds no valid export; Conflict if another policy owns the folder
    (each policy owns its export folder, so re-exporting one never changes another's files).
    """
    from tactilab.policy.runtime.onnx_policy import load_manifest

    export_dir = Path(export_dir).resolve()
    try:
        manifest = load_manifest(export_dir)
    except (OSError, ValueError, KeyError) as exc:
        raise Invalid(f"{export_dir}: not a policy export ({exc})", field="export_dir") from exc
    sensors = list(manifest["sensors"])
    preset = manifest["preset"]["name"]
    name = name or f"{preset}-{combo_label(sensors)}-{export_dir.parent.name}"
    with sessions() as session, session.begin():
        owner = session.scalars(select(PolicyRow).where(PolicyRow.export_dir == str(export_dir), PolicyRow.name != name)).first()
        if owner is not None:
            raise Conflict(
                f"export folder {export_dir} belongs to policy {owner.id} ({owner.name!r}); "
                "register it under that name or export again to a new folder"
            )
        row = session.scalars(select(PolicyRow).where(PolicyRow.name == name)).first()
        if row is None:
            row = PolicyRow(name=name, sensors=sensors, preset=preset, export_dir=str(export_dir))
            session.add(row)
        row.sensors, row.preset, row.export_dir = sensors, preset, str(export_dir)
        row.run_dir = str(run_dir) if run_dir is not None else row.run_dir
        row.dataset = dataset if dataset is not None else row.dataset
        row.metrics = metrics if metrics is not None else (row.metrics or {})
        session.flush()
        return PolicyInfo.of(row)


def list_policies(sessions: sessionmaker) -> list[PolicyInfo]:
    with sessions() as session:
        return [PolicyInfo.of(r) for r in session.scalars(select(PolicyRow).order_by(PolicyRow.id))]


def get_policy(sessions: sessionmaker, policy_id: int) -> PolicyInfo:
    with sessions() as session:
        row = session.get(PolicyRow, policy_id)
        if row is None:
            raise UnknownPolicy(f"no policy {policy_id}")
        return PolicyInfo.of(row)


def require_export(info: PolicyInfo) -> PolicyInfo:
    """``info`` if its export folder still holds a manifest; Gone if the folder was deleted or emptied."""
    if not (Path(info.export_dir) / "manifest.json").is_file():
        raise Gone(f"policy {info.id} ({info.name!r}): its export folder {info.export_dir} was deleted")
    return info


def policy_owning(sessions: sessionmaker, export_dir: str | Path) -> PolicyInfo | None:
    """The policy registered with ``export_dir``, if any."""
    with sessions() as session:
        row = session.scalars(select(PolicyRow).where(PolicyRow.export_dir == str(Path(export_dir).resolve()))).first()
        return PolicyInfo.of(row) if row is not None else None


class PolicyRegistry:
    """The exported policies in ``sessions``: list, one by id, register an export folder."""

    def __init__(self, sessions: sessionmaker):
        self.sessions = sessions

    def list(self) -> list[PolicyInfo]:
        return list_policies(self.sessions)

    def get(self, policy_id: int) -> PolicyInfo:
        return get_policy(self.sessions, policy_id)

    def register(self, export_dir: str | Path, name: str | None = None) -> PolicyInfo:
        return register_policy(self.sessions, export_dir, name=name)


class PolicyCache:
    """Loaded :class:`~tactilab.policy.runtime.OnnxPolicy` objects by export folder (loading costs ~0.3 s)."""

    def __init__(self, threads: int = 2):
        self.threads = threads
        self._lock = threading.Lock()
        self._loaded: dict[str, object] = {}

    def get(self, export_dir: str):
        from tactilab.policy.runtime.onnx_policy import OnnxPolicy

        with self._lock:
            policy = self._loaded.get(export_dir)
            if policy is None:
                try:
                    policy = OnnxPolicy(export_dir, threads=self.threads)
                except (OSError, ValueError) as exc:  # deleted or overwritten since it was registered
                    raise Gone(f"the policy export {export_dir} can no longer be loaded ({exc})") from exc
                self._loaded[export_dir] = policy
            return policy
