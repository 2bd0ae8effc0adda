"""The topic map of a ROS bag import: which bag topic feeds which of our streams, and each demo's labels.

A topic map is a TOML file::

    [topics]                      # bag topic per stream; franka_state is required
    franka_state = "/franka_state_controller/franka_states"
    impedance_target = "/cartesian_impedance_example_controller/equilibrium_pose"   # optional
    gelsight = "/gelsight/image_raw"
    evetac = "/dv/events"
    realsense = "/camera/color/image_raw"

    [gelsight]                    # optional: how raw GelSight frames become recorded ones
    border_crop_fraction = 0.142857
    width_px = 160
    height_px = 120

    [evetac]                      # optional: binning of the event camera into frames
    width_px = 160
    height_px = 120
    window_ms = 10.0

    labels_csv = "labels.csv"     # optional: columns bag, coverage_mm, angle_deg, outcome[, note]

    [[demo]]                      # or one table per bag
    bag = "demo_001.bag"          # file or folder name, matched against each BAG argument's name
    coverage_mm = 14
    angle_deg = 10
    outcome = "lit"
    note = "first try"

Every stream named under ``[topics]`` must be in every bag; a stream that is not named is not
imported. Paths in the map are relative to the map's folder.
"""

from __future__ import annotations

import csv
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from tactilab.backend.demos.catalog import UnknownPoseLabel, validate_pose_label
from tactilab.robot.sim.outcome import Outcome

STREAM_TOPICS = ("franka_state", "impedance_target", "gelsight", "evetac", "realsense")
"""Keys of ``[topics]``: the Franka state (joints, EE pose, wrench), the impedance target, and the sensors."""
REQUIRED_TOPICS = ("franka_state",)
UNLABELLED = "unlabelled"
DEMO_OUTCOMES = (*(o.value for o in Outcome), UNLABELLED)
"""Outcomes a demo may carry: the simulator's classes, or unlabelled."""
MAX_NOTE_CHARS = 500


class TopicMapError(ValueError):
    """The topic map or the labels are unusable; the message names the key and the file."""


@dataclass(frozen=True)
class DemoLabel:
    """The label of one bag: pose class (mm, degrees), outcome and the operator's note."""

    bag: str
    coverage_mm: float
    angle_deg: float
    outcome: str = UNLABELLED
    note: str = ""


@dataclass(frozen=True)
class GelSightImport:
    """Raw GelSight frame → recorded frame: border crop fraction per side, output size (px)."""

    border_crop_fraction: float = 1.0 / 7.0
    width_px: int = 160
    height_px: int = 120


@dataclass(frozen=True)
class EvetacImport:
    """Events → frames: output size (px; the sensor is binned to it) and accumulation window (ms)."""

    width_px: int = 160
    height_px: int = 120
    window_ms: float = 10.0


@dataclass(frozen=True)
class TopicMap:
    """A parsed topic map: topics per stream, sensor settings and the labels by bag name."""

    topics: dict[str, str]
    gelsight: GelSightImport = field(default_factory=GelSightImport)
    evetac: EvetacImport = field(default_factory=EvetacImport)
    labels: dict[str, DemoLabel] = field(default_factory=dict)
    source: str = ""

    def label_for(self, bag: Path) -> DemoLabel:
        """The label of ``bag`` (matched by file or folder name); TopicMapError when it has none."""
        name = Path(bag).name
        for key in (name, Path(name).stem):
            if key in self.labels:
                return self.labels[key]
        known = ", ".join(sorted(self.labels)) or "none"
        raise TopicMapError(f"{bag}: no label in {self.source} (a [[demo]] with bag = {name!r}; labelled: {known})")


def load_topic_map(path: Path) -> TopicMap:
    """Read and check a topic map TOML (and the CSV it names); TopicMapError naming the bad key."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise TopicMapError(f"topic map {path} does not exist") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise TopicMapError(f"topic map {path}: {exc}") from None
    unknown = sorted(set(raw) - {"topics", "gelsight", "evetac", "labels_csv", "demo"})
    if unknown:
        raise TopicMapError(f"{path}: unknown key {unknown[0]!r} (known: topics, gelsight, evetac, labels_csv, demo)")
    topics = _topics(raw.get("topics"), path)
    gelsight = _section(raw, "gelsight", GelSightImport, path)
    evetac = _section(raw, "evetac", EvetacImport, path)
    _check_sensor_settings(gelsight, evetac, path)
    labels = {}
    if "labels_csv" in raw:
        labels.update(_csv_labels(path.parent / str(raw["labels_csv"]), path))
    for i, entry in enumerate(raw.get("demo", [])):
        label = _label(entry, f"{path}: demo[{i}]")
        labels[label.bag] = label
    return TopicMap(topics, gelsight, evetac, labels, str(path))


def _topics(section, path: Path) -> dict[str, str]:
    if not isinstance(section, dict):
        raise TopicMapError(f'{path}: a [topics] table is required (at least franka_state = "/…")')
    unknown = sorted(set(section) - set(STREAM_TOPICS))
    if unknown:
        raise TopicMapError(f"{path}: topics.{unknown[0]} is not a stream (known: {', '.join(STREAM_TOPICS)})")
    for key in REQUIRED_TOPICS:
        if key not in section:
            raise TopicMapError(f"{path}: topics.{key} is required")
    for key, topic in section.items():
        if not isinstance(topic, str) or not topic.startswith("/") or len(topic) > 256:
            raise TopicMapError(f"{path}: topics.{key} must be a ROS topic name starting with '/', got {topic!r}")
    seen: dict[str, str] = {}
    for key, topic in section.items():
        if topic in seen:
            raise TopicMapError(f"{path}: topics.{key} and topics.{seen[topic]} name the same topic {topic}")
        seen[topic] = key
    return dict(section)


def _section(raw: dict, key: str, cls, path: Path):
    values = raw.get(key, {})
    if not isinstance(values, dict):
        raise TopicMapError(f"{path}: [{key}] must be a table")
    known = cls.__dataclass_fields__
    for name, value in values.items():
        if name not in known:
            raise TopicMapError(f"{path}: {key}.{name} is not a setting (known: {', '.join(known)})")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TopicMapError(f"{path}: {key}.{name} must be a number, got {value!r}")
    return cls(**values)


def _check_sensor_settings(gelsight: GelSightImport, evetac: EvetacImport, path: Path) -> None:
    if not 0.0 <= gelsight.border_crop_fraction < 0.5:
        raise TopicMapError(f"{path}: gelsight.border_crop_fraction must be in [0, 0.5)")
    for key, value in (
        ("gelsight.width_px", gelsight.width_px),
        ("gelsight.height_px", gelsight.height_px),
        ("evetac.width_px", evetac.width_px),
        ("evetac.height_px", evetac.height_px),
    ):
        if not (isinstance(value, int) and 8 <= value <= 4096):
            raise TopicMapError(f"{path}: {key} must be a whole number of pixels in [8, 4096], got {value!r}")
    if not 1.0 <= evetac.window_ms <= 1000.0:
        raise TopicMapError(f"{path}: evetac.window_ms must be in [1, 1000] ms, got {evetac.window_ms!r}")


def _label(entry, where: str) -> DemoLabel:
    if not isinstance(entry, dict):
        raise TopicMapError(f"{where} must be a table")
    for key in ("bag", "coverage_mm", "angle_deg"):
        if entry.get(key) in (None, ""):
            raise TopicMapError(f"{where}: {key} is required")
    unknown = sorted(set(entry) - {"bag", "coverage_mm", "angle_deg", "outcome", "note"})
    if unknown:
        raise TopicMapError(f"{where}: unknown key {unknown[0]!r}")
    try:
        coverage, angle = float(entry["coverage_mm"]), float(entry["angle_deg"])
    except (TypeError, ValueError):
        raise TopicMapError(f"{where}: coverage_mm and angle_deg must be numbers") from None
    try:
        validate_pose_label(coverage, angle)
    except UnknownPoseLabel as exc:
        raise TopicMapError(f"{where}: {exc}") from None
    outcome = str(entry.get("outcome") or UNLABELLED)
    if outcome not in DEMO_OUTCOMES:
        raise TopicMapError(f"{where}: outcome {outcome!r} is not one of {', '.join(DEMO_OUTCOMES)}")
    note = str(entry.get("note") or "")
    if len(note) > MAX_NOTE_CHARS:
        raise TopicMapError(f"{where}: note is longer than {MAX_NOTE_CHARS} characters")
    return DemoLabel(str(entry["bag"]), coverage, angle, outcome, note)


def _csv_labels(csv_path: Path, map_path: Path) -> dict[str, DemoLabel]:
    try:
        with open(csv_path, newline="") as handle:
            rows = list(csv.DictReader(handle))
    except OSError as exc:
        raise TopicMapError(f"{map_path}: labels_csv {csv_path}: {exc.strerror or exc}") from None
    labels = {}
    for line, row in enumerate(rows, start=2):
        label = _label({k: v for k, v in row.items() if k}, f"{csv_path}: line {line}")
        labels[label.bag] = label
    return labels
