"""Import ROS 1 / ROS 2 bags (``.bag``, rosbag2 SQLite or MCAP) as ordinary recorded demos.

Each bag is one demonstration. Its topics feed our streams as a topic map says
(:mod:`.rosbag_topics`), at their native rates and with their header time stamps, made
relative to the bag's first Franka state (the episode's time 0; samples before it belong to no
demonstration, as when recording). Every bag is checked completely before the first episode is
written, so a bad bag (missing topic, wrong message type, no messages, a time stamp that goes
back, an image size that changes) costs one line naming bag, topic and problem, and leaves no
row and no file. Episodes are written by the ordinary :class:`EpisodeWriter` with the ordinary
database rows (``recording`` while written, found and marked ``incomplete`` after a crash).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore
from sqlalchemy.orm import sessionmaker

from tactilab.backend.demos.catalog import DemoSummary, validate_dataset_name
from tactilab.backend.demos.recorder import DemoRequest, create_demo_row, finish_demo_row
from tactilab.backend.demos.rosbag_events import EventBinner
from tactilab.backend.demos.rosbag_messages import CONVERTERS, MessageError, stamp_s
from tactilab.backend.demos.rosbag_topics import DemoLabel, TopicMap, TopicMapError
from tactilab.backend.demos.sim_demonstration import DemoOutcome
from tactilab.backend.storage.models import DemoStatus
from tactilab.policy.episodes.format import EVENT_STREAM, default_stream_specs
from tactilab.policy.episodes.writer import EpisodeWriter
from tactilab.robot.drivers.gelsight_mini import GelSightMiniConfig, to_recording_frame

ROBOT_BACKEND = "real"
"""Bags come from the real cell: their datasets are marked like kinesthetic recordings."""
MAX_BAGS = 1000


class BagError(ValueError):
    """A bag cannot be imported; the message is one line naming the bag, the topic and the problem."""


@dataclass
class _StreamScan:
    """What the check of one mapped topic found: type, count, stamps, frame shape, sensor size."""

    topic: str
    msgtype: str
    count: int = 0
    first_s: float = float("nan")
    last_s: float = float("nan")
    frame_key: tuple | None = None
    sensor_size: tuple[int, int] | None = None
    last_event_s: float = float("-inf")
    samples: list = field(default_factory=list)  # kept only for the small impedance-target stream


@dataclass
class BagScan:
    """A bag that passed every check, with its label: ready to be written."""

    path: Path
    label: DemoLabel
    streams: dict[str, _StreamScan]

    @property
    def t0_s(self) -> float:
        """The episode's time 0: the first Franka state's stamp (s, ROS clock)."""
        return self.streams["franka_state"].first_s


def _typestore():
    # Types the bag does not define (rosbag2 SQLite keeps no definitions) come from here;
    # ROS 1 and MCAP bags carry their own definitions, custom ones included.
    return get_typestore(Stores.LATEST)


def scan_bag(path: Path, topic_map: TopicMap) -> BagScan:
    """Check one bag against the topic map without writing anything; BagError with one line otherwise."""
    path = Path(path)
    label = topic_map.label_for(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    try:
        with AnyReader([path], default_typestore=_typestore()) as reader:
            streams = _match_topics(path, reader, topic_map)
            _scan_messages(path, reader, streams)
    except (AnyReaderError, OSError) as exc:
        raise BagError(
            f"{path}: not a readable ROS bag ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
        ) from None
    for stream, scan in streams.items():
        if scan.count == 0:
            raise BagError(f"{path}: topic {scan.topic} ({stream}) has no messages")
    return BagScan(path, label, streams)


def _match_topics(path: Path, reader, topic_map: TopicMap) -> dict[str, _StreamScan]:
    present = {c.topic: c.msgtype for c in reader.connections}
    streams = {}
    for stream, topic in topic_map.topics.items():
        if topic not in present:
            raise BagError(
                f"{path}: topic {topic} ({stream}) is not in the bag (it has {', '.join(sorted(present)) or 'no topics'})"
            )
        accepted = CONVERTERS[stream]
        if present[topic] not in accepted:
            raise BagError(f"{path}: topic {topic} ({stream}) is {present[topic]}, expected {' or '.join(accepted)}")
        streams[stream] = _StreamScan(topic, present[topic])
    return streams


def _scan_messages(path: Path, reader, streams: dict[str, _StreamScan]) -> None:
    by_topic = {scan.topic: (stream, scan) for stream, scan in streams.items()}
    connections = [c for c in reader.connections if c.topic in by_topic]
    for connection, _, raw in reader.messages(connections=connections):
        stream, scan = by_topic[connection.topic]
        where = f"{path}: topic {scan.topic} ({stream}) message {scan.count}"
        try:
            msg = reader.deserialize(raw, connection.msgtype)
            _check_message(stream, scan, msg, where)
        except BagError:
            raise
        except MessageError as exc:
            raise BagError(f"{where}: {exc}") from None
        except (AttributeError, TypeError, ValueError) as exc:
            raise BagError(f"{where}: does not decode as {connection.msgtype} ({exc})") from None


def _check_message(stream: str, scan: _StreamScan, msg, where: str) -> None:
    t_s = stamp_s(msg.header)
    if not np.isfinite(t_s) or (scan.count and t_s < scan.last_s):
        raise BagError(f"{where}: time stamp {t_s:.6f} s goes back (previous {scan.last_s:.6f} s); stamps must not decrease")
    if scan.count == 0:
        scan.first_s = t_s
    scan.last_s = t_s
    scan.count += 1
    if stream in ("gelsight", "realsense"):
        key = (msg.height, msg.width, msg.encoding) if hasattr(msg, "encoding") else ("compressed", msg.format)
        if scan.frame_key is None:
            scan.frame_key = key
            scan.samples = [CONVERTERS[stream][scan.msgtype](msg)[1].shape]
        elif key != scan.frame_key:
            raise BagError(f"{where}: image {key} differs from the first one {scan.frame_key}; one episode needs one size")
    elif stream == "evetac":
        _check_events(scan, msg, where)
    elif stream == "impedance_target":
        scan.samples.append(CONVERTERS[stream][scan.msgtype](msg))


def _check_events(scan: _StreamScan, msg, where: str) -> None:
    size = (int(msg.width), int(msg.height))
    if scan.sensor_size is None:
        scan.sensor_size = size
    elif size != scan.sensor_size:
        raise BagError(f"{where}: sensor size {size} differs from the first message's {scan.sensor_size}")
    events = CONVERTERS["evetac"][scan.msgtype](msg)[1]["events"]
    if len(events):
        if np.any(np.diff(events["t"]) < 0) or events["t"][0] < scan.last_event_s:
            raise BagError(f"{where}: event time stamps go back")
        if int(events["x"].max()) >= size[0] or int(events["y"].max()) >= size[1]:
            raise BagError(f"{where}: an event lies outside the {size[0]} x {size[1]} sensor")
        scan.last_event_s = float(events["t"][-1])


def scan_bags(paths: list[Path], topic_map: TopicMap, dataset: str) -> list[BagScan]:
    """Check the dataset name, every label and every bag before anything is written (BagError / TopicMapError)."""
    try:
        validate_dataset_name(dataset)
    except ValueError as exc:
        raise BagError(f"dataset: {exc}") from None
    if not 1 <= len(paths) <= MAX_BAGS:
        raise BagError(f"bags: give 1 to {MAX_BAGS} bags, got {len(paths)}")
    names = [Path(p).name for p in paths]
    duplicate = next((n for n in names if names.count(n) > 1), None)
    if duplicate is not None:
        raise BagError(f"bags: {duplicate} is given twice")
    for path in paths:  # every label first: a missing one is found before any bag is read
        topic_map.label_for(Path(path))
    scans = [scan_bag(Path(p), topic_map) for p in paths]
    for scan in scans:
        _check_sensor_binning(scan, topic_map)
    return scans


def _check_sensor_binning(scan: BagScan, topic_map: TopicMap) -> None:
    evetac = scan.streams.get("evetac")
    if evetac is None:
        return
    width, height = evetac.sensor_size
    out = topic_map.evetac
    if width % out.width_px or height % out.height_px:
        raise BagError(
            f"{scan.path}: topic {evetac.topic} (evetac): the {width} x {height} sensor does not bin by a whole "
            f"factor to {out.width_px} x {out.height_px} (set [evetac] width_px / height_px)"
        )


def _rate_hz(scan: _StreamScan, default_hz: float) -> float:
    span = scan.last_s - scan.first_s
    return (scan.count - 1) / span if scan.count > 1 and span > 0 else default_hz


def _episode_specs(scan: BagScan, topic_map: TopicMap) -> dict:
    """Stream specs of the episode: the recorder's, at the bag's measured rates and frame sizes."""
    streams = scan.streams
    realsense = streams.get("realsense")
    defaults = default_stream_specs(
        gelsight_shape=(topic_map.gelsight.height_px, topic_map.gelsight.width_px, 3),
        evetac_shape=(topic_map.evetac.height_px, topic_map.evetac.width_px),
        realsense_shape=tuple(realsense.samples[0]) if realsense else (480, 640, 3),
        proprio_rate_hz=round(_rate_hz(streams["franka_state"], 1000.0), 3),
    )
    wanted = {"proprio"} | {s for s in ("gelsight", "realsense", "evetac") if s in streams}
    if "evetac" in streams:
        wanted.add(EVENT_STREAM)
        defaults["evetac"] = dataclasses.replace(defaults["evetac"], rate_hz=1000.0 / topic_map.evetac.window_ms)
    specs = {}
    for name in wanted:
        spec = defaults[name]
        if name in ("gelsight", "realsense"):
            rate = round(_rate_hz(streams[name], spec.rate_hz), 3)
            spec = dataclasses.replace(spec, rate_hz=rate, chunk_samples=max(1, int(round(rate))))
        specs[name] = spec
    return specs


class _EpisodeFeed:
    """Turns the bag's messages into writer samples (relative times, our fields and frame sizes)."""

    def __init__(self, scan: BagScan, topic_map: TopicMap, writer: EpisodeWriter):
        self.scan, self.writer, self.t0 = scan, writer, scan.t0_s
        target = scan.streams.get("impedance_target")
        self.target_t = np.array([t for t, _ in target.samples]) if target else None
        self.target_pose = np.array([p for _, p in target.samples]) if target else None
        g = topic_map.gelsight
        self.gelsight = GelSightMiniConfig(
            border_crop_fraction=g.border_crop_fraction, width_px=g.width_px, height_px=g.height_px
        )
        evetac = scan.streams.get("evetac")
        self.binner = None
        if evetac is not None:
            e = topic_map.evetac
            self.binner = EventBinner(e.window_ms * 1e-3, evetac.sensor_size, (e.width_px, e.height_px), self.t0)

    def add(self, stream: str, t_abs_s: float, sample) -> None:
        t_s = t_abs_s - self.t0
        if stream == "evetac":
            for t_end, frame, events in self.binner.add(sample["events"]):
                self._events(t_end, frame, events)
            return
        if t_s < 0 or stream == "impedance_target":
            return
        if stream == "franka_state":
            self.writer.append("proprio", t_s, {**sample, "target_pose": self._target(t_abs_s, sample["ee_pose"])})
        elif stream == "gelsight":
            self.writer.append("gelsight", t_s, {"frames": to_recording_frame(sample[..., ::-1], self.gelsight)})
        else:
            self.writer.append(stream, t_s, {"frames": sample})

    def finish(self) -> None:
        if self.binner is not None:
            for t_end, frame, events in self.binner.finish():
                self._events(t_end, frame, events)

    def _events(self, t_end_s: float, frame: np.ndarray, events: np.ndarray) -> None:
        self.writer.append(EVENT_STREAM, t_end_s, events)
        self.writer.append("evetac", t_end_s, {"frames": frame})

    def _target(self, t_abs_s: float, ee_pose: np.ndarray) -> np.ndarray:
        """The impedance target at the state's time (the latest one before it); the measured pose without a target topic."""
        if self.target_t is None:
            return ee_pose
        i = max(int(np.searchsorted(self.target_t, t_abs_s, side="right")) - 1, 0)
        return self.target_pose[i]


def write_bag(scan: BagScan, topic_map: TopicMap, sessions: sessionmaker, data_dir: Path, dataset: str) -> DemoSummary:
    """Write one checked bag as a demo of ``dataset`` (row + episode); returns its summary."""
    started = time.perf_counter()
    label = scan.label
    request = DemoRequest(dataset, label.coverage_mm, label.angle_deg, note=label.note)
    demo_id, relpath, _ = create_demo_row(sessions, request, robot_backend=ROBOT_BACKEND)
    specs = _episode_specs(scan, topic_map)
    attrs = {
        "robot_backend": ROBOT_BACKEND,
        "coverage_class_mm": label.coverage_mm,
        "angle_class_deg": label.angle_deg,
        "seed": None,
        "proprio_rate_hz": specs["proprio"].rate_hz,
        "source": {
            "rosbag": scan.path.name,
            "topics": {s: v.topic for s, v in scan.streams.items()},
            "target_pose": "impedance_target" if "impedance_target" in scan.streams else "measured ee_pose",
        },
    }
    writer = EpisodeWriter(Path(data_dir) / relpath, specs, attrs)
    try:
        _feed(scan, topic_map, writer)
        writer.close("complete")
    except BaseException:
        writer.close("incomplete")
        finish_demo_row(sessions, demo_id, None, DemoStatus.INCOMPLETE)
        raise
    franka = scan.streams["franka_state"]
    outcome = DemoOutcome(
        outcome=label.outcome,
        true_coverage_mm=label.coverage_mm,
        true_angle_deg=label.angle_deg,
        duration_s=round(franka.last_s - franka.first_s, 6),
        events={},
        frame_counts=dict(writer.frame_counts),
        status="complete",
        wall_s=time.perf_counter() - started,
        bytes_on_disk=writer.bytes_on_disk(),
    )
    return finish_demo_row(sessions, demo_id, outcome, DemoStatus.COMPLETE)


def _feed(scan: BagScan, topic_map: TopicMap, writer: EpisodeWriter) -> None:
    feed = _EpisodeFeed(scan, topic_map, writer)
    by_topic = {s.topic: (stream, s) for stream, s in scan.streams.items()}
    with AnyReader([scan.path], default_typestore=_typestore()) as reader:
        connections = [c for c in reader.connections if c.topic in by_topic]
        for connection, _, raw in reader.messages(connections=connections):
            stream, stream_scan = by_topic[connection.topic]
            msg = reader.deserialize(raw, connection.msgtype)
            t_abs, sample = CONVERTERS[stream][stream_scan.msgtype](msg)
            feed.add(stream, t_abs, sample)
    feed.finish()


def import_rosbags(
    paths: list[Path], topic_map: TopicMap, sessions: sessionmaker, data_dir: Path, dataset: str
) -> list[DemoSummary]:
    """Check every bag, then write each as a demo of ``dataset``; BagError / TopicMapError before anything is written."""
    scans = scan_bags([Path(p) for p in paths], topic_map, dataset)
    return [write_bag(scan, topic_map, sessions, data_dir, dataset) for scan in scans]


__all__ = ["BagError", "BagScan", "TopicMapError", "import_rosbags", "scan_bag", "scan_bags", "write_bag"]
