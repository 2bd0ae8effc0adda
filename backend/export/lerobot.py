"""Export a recorded dataset in LeRobot's dataset v3.0 layout (``codebase_version`` ``"v3.0"``).

What is written under ``OUT``::

    meta/info.json                               schema (features), fps, totals, path templates, splits
    meta/stats.json                              per feature: min, max, mean, std, count, q01 … q99
    meta/tasks.parquet                           the one task, ``task`` (pandas index) → ``task_index``
    meta/episodes/chunk-000/file-000.parquet     one row per episode: length, frame range, data and video
                                                 files, tasks, per-episode stats, and our labels (see below)
    meta/tactilab_export.json                    provenance: source dataset, demo ids, definitions
    data/chunk-CCC/file-FFF.parquet              one row per frame at ``fps``, episodes back to back
                                                 (one row group per episode; a new file once one
                                                 passes ``data_files_size_in_mb``)
    videos/<key>/chunk-CCC/file-FFF.mp4          camera features stored as video, episodes back to back

Frames
------
Frame ``j`` of an episode is tick ``j`` of a grid at ``fps`` anchored at the first proprio sample
(:func:`tactilab.policy.data.downsample.align_episode` on proprio, GelSight, Evetac and RealSense);
every stream contributes its latest sample at or before the tick, so a stream slower than ``fps``
(GelSight, 18 Hz, under the default 30) repeats its frame.

Features (``meta/info.json``)
-----------------------------
- ``observation.state`` float32 (7): the TCP pose ``[x, y, z, qx, qy, qz, qw]`` (m, unit quaternion).
- ``action`` float32 (7): **the TCP pose of the next frame** (for the last frame the latest proprio
  sample at or before one period later, a pose the arm did reach); ``action="target_pose"``
  exports the impedance target tracked at the frame instead.
- Quaternions of state and action follow the policy's own rule: each is flipped into the
  hemisphere of one reference (``q · ref ≥ 0``), the first exported frame's orientation, written to
  ``meta/tactilab_export.json`` as ``quat_reference``. State and action then never lie in opposite
  hemispheres and stay continuous within an episode (orientations here stay far within 180°).
- ``observation.wrench`` float32 (6): estimated external wrench ``[fx, fy, fz, tx, ty, tz]`` (N, N·m).
- ``observation.joint_positions`` / ``observation.joint_velocities`` float32 (7): q (rad), dq (rad/s).
- ``observation.images.gelsight`` / ``.evetac`` / ``.realsense``, shape ``[height, width, 3]`` RGB:
  ``"video"`` features (AV1 through SVT-AV1 by default, LeRobot's own choice; ``vcodec="h264"``
  for x264) or ``"image"`` features (PNG bytes embedded in the parquet, the Hugging Face ``Image``
  storage LeRobot reads), as ``cameras`` chooses (:data:`CAMERA_MODES`). Each frame is stored once.
  Evetac frames are grayscale, written as RGB with three equal channels (LeRobot's image tooling
  expects three).
- ``timestamp`` float32 (``frame_index / fps``), ``frame_index``, ``episode_index``, ``index``,
  ``task_index``: LeRobot's default features.

Statistics follow LeRobot: images and videos per channel in [0, 1] units with shape (3, 1, 1)
(exact, from per-channel histograms of the source frames), everything else per dimension; the
standard deviation is the population one; ``count`` is the number of frames.

Episodes parquet extras: ``demo_id``, ``status``, ``coverage_class_mm``, ``angle_class_deg``,
``true_coverage_mm``, ``true_angle_deg``, ``outcome``, ``seed``, ``duration_s``, ``plan_key``,
``operator_note``, ``t_first_frame_s`` (cell clock time of frame 0) — LeRobot ignores columns it
does not know.

Safety: the export is built in a hidden sibling folder and renamed to ``OUT`` at the end, so ``OUT``
either receives a complete export or is left as it was; an ``OUT`` that exists and is not empty is
refused before anything is read.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from tactilab.backend.demos.catalog import DemoSummary, list_demos
from tactilab.backend.export.lerobot_data_files import DataFiles
from tactilab.backend.export.lerobot_layout import (
    ACTIONS,
    ALIGN_STREAMS,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_IN_MB,
    DEFAULT_FEATURES,
    IMAGE_FEATURES,
    IMAGE_STRUCT,
    LOWDIM_FEATURES,
    TASK,
    VIDEO_FILES_SIZE_IN_MB,
    ExportError,
    as_rgb,
    check_out_dir,
    checked_fps,
    encode_png,
    fixed_list,
    image_shape,
    parquet_features,
)
from tactilab.backend.export.lerobot_meta import write_meta
from tactilab.backend.export.lerobot_options import CAMERA_MODES, VIDEO_CODECS
from tactilab.backend.export.lerobot_stats import array_stats, channel_histograms, histogram_stats
from tactilab.backend.export.lerobot_video import VideoTrack, video_info
from tactilab.backend.storage.models import DatasetRow, DemoStatus
from tactilab.policy.data.downsample import TICK_TOLERANCE_S, Alignment, align_episode
from tactilab.policy.episodes.writer import EpisodeError, EpisodeReader
from tactilab.policy.runtime.normalize import canonicalize_quaternion

__all__ = ["export_lerobot", "ExportError", "ALIGN_STREAMS", "CAMERA_MODES", "IMAGE_FEATURES", "TASK", "VIDEO_CODECS"]

DEFAULT_FPS = 30
"""The wrist camera's rate: LeRobot datasets run at their cameras' rate."""


@dataclass
class _Planned:
    """An episode to export: its demo row, open reader and alignment at ``fps``."""

    demo: DemoSummary
    reader: EpisodeReader
    alignment: Alignment


@dataclass(frozen=True)
class LeRobotExportConfig:
    """How to export: frame rate (Hz), action, camera storage, video codec, file sizes (MB), PNG threads."""

    fps: int = DEFAULT_FPS
    action: str = "next_ee_pose"
    cameras: str = "video"
    vcodec: str = "av1"
    data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB
    video_files_size_in_mb: float = VIDEO_FILES_SIZE_IN_MB
    workers: int = 1

    @property
    def camera_storage(self) -> dict[str, str]:
        return CAMERA_MODES[self.cameras]


@dataclass
class _Accumulated:
    """What the metadata needs, gathered episode by episode."""

    episodes: list[dict] = field(default_factory=list)
    lowdim: dict[str, list[np.ndarray]] = field(default_factory=dict)
    histograms: dict[str, np.ndarray] = field(default_factory=dict)
    data_files: list[str] = field(default_factory=list)
    video_files: list[str] = field(default_factory=list)
    total_frames: int = 0
    stats: dict = field(default_factory=dict)


# ------------------------------------------------------------------ planning
def _select_demos(sessions: sessionmaker, dataset: str, include_incomplete: bool) -> list[DemoSummary]:
    with sessions() as session:
        if session.scalar(select(DatasetRow.id).where(DatasetRow.name == dataset)) is None:
            known = sorted(session.scalars(select(DatasetRow.name)))
            hint = f"; known: {', '.join(known)}" if known else "; the database holds no datasets"
            raise ExportError(f"no dataset named {dataset!r}{hint}")
    demos = list_demos(sessions, dataset)
    wanted = {DemoStatus.COMPLETE.value} | ({DemoStatus.INCOMPLETE.value} if include_incomplete else set())
    chosen = [d for d in demos if d.status in wanted]
    if not chosen:
        counts: dict[str, int] = {}
        for d in demos:
            counts[d.status] = counts.get(d.status, 0) + 1
        held = ", ".join(f"{n} {s}" for s, n in sorted(counts.items())) or "no demos"
        what = "complete or incomplete" if include_incomplete else "complete"
        hint = (
            ""
            if include_incomplete or not counts.get(DemoStatus.INCOMPLETE.value)
            else "; --include-incomplete exports the incomplete ones"
        )
        raise ExportError(f"dataset {dataset!r} has no {what} demos to export ({held}){hint}")
    return chosen


def _plan(data_dir: Path, demos: list[DemoSummary], fps: int) -> tuple[list[_Planned], list[dict]]:
    """Open and align every chosen episode before anything is written.

    A complete demo that cannot be exported is an error; an incomplete one is skipped (listed).
    """
    planned, skipped = [], []
    for demo in demos:
        try:
            reader = EpisodeReader(Path(data_dir) / demo.episode_path)
            missing = [s for s in ALIGN_STREAMS if s not in reader.streams()]
            if missing:
                raise ValueError(f"stream {missing[0]!r} missing (has {sorted(reader.streams())})")
            alignment = align_episode(reader, ALIGN_STREAMS, float(fps), repeat_slower_streams=True)
            if len(alignment) == 0:
                raise ValueError(f"no tick at {fps} Hz where every stream has a sample")
        except (EpisodeError, ValueError, KeyError) as exc:
            reason = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
            if demo.status == DemoStatus.COMPLETE.value:
                raise ExportError(f"demo {demo.id} ({demo.episode_path}) cannot be exported: {reason}") from exc
            skipped.append({"demo_id": demo.id, "status": demo.status, "reason": reason})
            continue
        planned.append(_Planned(demo, reader, alignment))
    return planned, skipped


def _camera_shapes(planned: list[_Planned]) -> dict[str, list[int]]:
    shapes = {key: image_shape(planned[0].reader, stream) for key, stream in IMAGE_FEATURES.items()}
    for p in planned[1:]:
        for key, stream in IMAGE_FEATURES.items():
            other = image_shape(p.reader, stream)
            if other != shapes[key]:
                raise ExportError(
                    f"demo {p.demo.id}: {stream} frames are {other[:2]}, demo {planned[0].demo.id}'s {shapes[key][:2]}; "
                    "one LeRobot dataset needs one shape per camera"
                )
    return shapes


def _features(planned: list[_Planned], config: LeRobotExportConfig) -> dict:
    shapes = _camera_shapes(planned)
    features = {
        key: {"dtype": "float32", "shape": [len(names)], "names": list(names)} for key, (_, names) in LOWDIM_FEATURES.items()
    }
    for key, storage in config.camera_storage.items():
        features[key] = {"dtype": storage, "shape": shapes[key], "names": ["height", "width", "channels"]}
        if storage == "video":
            features[key]["info"] = video_info(shapes[key][0], shapes[key][1], config.fps, VIDEO_CODECS[config.vcodec])
    features.update({k: dict(v) for k, v in DEFAULT_FEATURES.items()})
    return features


def _checked_config(fps, action, cameras, vcodec, data_files_size_in_mb, workers) -> LeRobotExportConfig:
    fps_int = checked_fps(fps)
    if action not in ACTIONS:
        raise ExportError(f"action must be one of {', '.join(ACTIONS)}, got {action!r}")
    if cameras not in CAMERA_MODES:
        raise ExportError(f"cameras must be one of {', '.join(CAMERA_MODES)}, got {cameras!r}")
    if vcodec not in VIDEO_CODECS:
        raise ExportError(f"vcodec must be one of {', '.join(VIDEO_CODECS)}, got {vcodec!r}")
    if not data_files_size_in_mb > 0:
        raise ExportError(f"data_files_size_in_mb must be > 0, got {data_files_size_in_mb!r}")
    n_workers = max(1, int(workers) if workers else min(8, os.cpu_count() or 1))
    return LeRobotExportConfig(fps_int, action, cameras, vcodec, data_files_size_in_mb, VIDEO_FILES_SIZE_IN_MB, n_workers)


# ------------------------------------------------------------------ export
def export_lerobot(
    data_dir: Path,
    sessions: sessionmaker,
    dataset: str,
    out_dir: Path,
    fps: float = DEFAULT_FPS,
    include_incomplete: bool = False,
    progress: Callable[[int, int, dict | None], None] | None = None,
    *,
    action: str = "next_ee_pose",
    cameras: str = "video",
    vcodec: str = "av1",
    data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
    workers: int | None = None,
) -> dict:
    """Write ``dataset`` to ``out_dir`` in LeRobot's v3.0 layout (see the module docstring).

    Exports the ``complete`` demos (and the ``incomplete`` ones with ``include_incomplete``;
    an incomplete demo without a single aligned frame is skipped and listed), ordered by demo
    id, at ``fps`` frames per second (a whole number, 1 … 100; default 30).
    ``action``: ``"next_ee_pose"`` (default) or ``"target_pose"``. ``cameras``: ``"video"``
    (GelSight and RealSense as video, Evetac as PNG; default), ``"all-video"`` or ``"image"``.
    ``vcodec``: ``"av1"`` (SVT-AV1, default) or ``"h264"`` (x264).
    ``progress(done, total, info)`` is called once before the first episode
    (``info`` None) and after each episode (``info``: episode_index, demo_id, frames).
    ``data_files_size_in_mb``: size after which a new data parquet file is started.
    ``workers``: threads encoding PNGs (default: up to 8).

    Returns a summary (JSON-serialisable). Raises :class:`ExportError` for an unknown or
    empty dataset, an output folder that exists and is not empty, a bad argument, or a
    complete demo that cannot be read; nothing is written to ``out_dir`` then.
    """
    started = time.perf_counter()
    config = _checked_config(fps, action, cameras, vcodec, data_files_size_in_mb, workers)
    out = Path(out_dir).expanduser().absolute()
    check_out_dir(out)
    demos = _select_demos(sessions, dataset, include_incomplete)
    planned, skipped = _plan(Path(data_dir), demos, config.fps)
    if not planned:
        raise ExportError(
            f"dataset {dataset!r}: none of its {len(demos)} chosen demos has an exportable frame ({skipped[0]['reason']})"
        )
    features = _features(planned, config)
    quat_reference = _quat_reference(planned[0])

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.exporting-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        result = _write_export(tmp, planned, features, config, quat_reference, progress)
        write_meta(tmp, dataset, planned, skipped, features, config, quat_reference, result)
        check_out_dir(out)  # still free? (someone may have written there meanwhile)
        os.rename(tmp, out)  # onto a missing or empty folder: atomic on POSIX
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return _summary(dataset, out, planned, skipped, config, result, started)


def _summary(dataset, out: Path, planned, skipped, config: LeRobotExportConfig, result: _Accumulated, started: float) -> dict:
    total_bytes = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    storage = config.camera_storage
    return {
        "dataset": dataset,
        "out_dir": str(out),
        "codebase_version": CODEBASE_VERSION,
        "fps": config.fps,
        "action": config.action,
        "cameras": config.cameras,
        "episodes": len(planned),
        "frames": result.total_frames,
        "demo_ids": [p.demo.id for p in planned],
        "skipped": skipped,
        "data_files": len(result.data_files),
        "video_files": len(result.video_files),
        "images": result.total_frames * sum(1 for s in storage.values() if s == "image"),
        "video_frames": result.total_frames * sum(1 for s in storage.values() if s == "video"),
        "mb": round(total_bytes / 1e6, 2),
        "wall_s": round(time.perf_counter() - started, 2),
    }


def _quat_reference(first: _Planned) -> list[float]:
    """The hemisphere reference: the first exported frame's orientation, normalised."""
    q0 = first.reader.read("proprio", "ee_pose", first.alignment.indices["proprio"][:1])[0, 3:7]
    return (q0 / max(float(np.linalg.norm(q0)), 1e-12)).tolist()


def _video_tracks(root: Path, features: dict, config: LeRobotExportConfig) -> dict[str, VideoTrack]:
    codec = VIDEO_CODECS[config.vcodec]
    return {
        key: VideoTrack(
            root, key, config.fps, codec, (ft["shape"][1], ft["shape"][0]), CHUNKS_SIZE, config.video_files_size_in_mb
        )
        for key, ft in features.items()
        if ft["dtype"] == "video"
    }


def _write_export(
    root: Path, planned: list[_Planned], features: dict, config: LeRobotExportConfig, quat_reference: list[float], progress
) -> _Accumulated:
    """Data parquet files and videos, episode by episode; returns what the metadata needs."""
    acc = _Accumulated(
        lowdim={k: [] for k, ft in features.items() if ft["dtype"] not in ("image", "video")},
        histograms={key: np.zeros((3, 256), np.int64) for key in IMAGE_FEATURES},
    )
    data_files = DataFiles(root, features, config.data_files_size_in_mb)
    tracks = _video_tracks(root, features, config)
    if progress:
        progress(0, len(planned), None)
    try:
        with ThreadPoolExecutor(max_workers=config.workers, thread_name_prefix="lerobot-png") as pool:
            for ep_index, p in enumerate(planned):
                row = _export_episode(ep_index, p, features, config, quat_reference, acc, data_files, tracks, pool)
                acc.episodes.append(row)
                if progress:
                    progress(
                        ep_index + 1, len(planned), {"episode_index": ep_index, "demo_id": p.demo.id, "frames": row["length"]}
                    )
    finally:
        data_files.close()
        for track in tracks.values():
            track.close()
    acc.data_files = data_files.files
    acc.video_files = [f for track in tracks.values() for f in track.files]
    stats = {key: array_stats(np.concatenate(v)) for key, v in acc.lowdim.items()}
    for key in IMAGE_FEATURES:
        stats[key] = histogram_stats(acc.histograms[key], acc.total_frames)
    acc.stats = {k: stats[k] for k in features}
    return acc


def _export_episode(
    ep_index: int,
    p: _Planned,
    features: dict,
    config: LeRobotExportConfig,
    quat_reference,
    acc: _Accumulated,
    data_files: DataFiles,
    tracks: dict[str, VideoTrack],
    pool,
) -> dict:
    """One episode: its parquet rows, its video frames, its statistics; returns its episodes-index row."""
    lowdim = _lowdim_values(p, ep_index, acc.total_frames, config, quat_reference)
    columns = {key: fixed_list(v) if v.ndim == 2 else pa.array(v) for key, v in lowdim.items()}
    ep_stats = {key: array_stats(v) for key, v in lowdim.items()}
    video_columns: dict = {}
    for key, stream in IMAGE_FEATURES.items():
        frames = as_rgb(p.reader.read(stream, "frames", p.alignment.indices[stream]), stream)
        if key in tracks:
            video_columns.update(tracks[key].add_episode(frames))
        else:
            pngs = list(pool.map(encode_png, frames))
            columns[key] = pa.StructArray.from_arrays(
                [pa.array(pngs, pa.binary()), pa.nulls(len(pngs), pa.string())], fields=list(IMAGE_STRUCT)
            )
        hist = channel_histograms(frames)
        acc.histograms[key] += hist
        ep_stats[key] = histogram_stats(hist, len(frames))
    table = pa.Table.from_arrays([columns[k] for k in parquet_features(features)], schema=data_files.schema)
    chunk_index, file_index = data_files.write(table)
    for key in acc.lowdim:
        acc.lowdim[key].append(lowdim[key])
    length = table.num_rows
    row = {
        "episode_index": ep_index,
        "length": length,
        "dataset_from_index": acc.total_frames,
        "dataset_to_index": acc.total_frames + length,
        "data/chunk_index": chunk_index,
        "data/file_index": file_index,
        **video_columns,
        "stats": {k: ep_stats[k] for k in features},
        "t_first_frame_s": float(p.alignment.tick_times_s[0]),
    }
    acc.total_frames += length
    return row


def _lowdim_values(
    p: _Planned, ep_index: int, global_from: int, config: LeRobotExportConfig, quat_reference
) -> dict[str, np.ndarray]:
    """Vector and index features of one episode (float32 vectors; quaternions in the reference's hemisphere)."""
    reader, al = p.reader, p.alignment
    length = len(al)
    ip = al.indices["proprio"]
    if config.action == "next_ee_pose":
        t_proprio = reader.timestamps("proprio")
        t_next = al.tick_times_s[-1] + 1.0 / config.fps
        last = int(np.searchsorted(t_proprio, t_next + TICK_TOLERANCE_S, side="right")) - 1
        action = reader.read("proprio", "ee_pose", np.append(ip[1:], max(last, int(ip[-1]))))
    else:
        action = reader.read("proprio", "target_pose", ip)
    values = {}
    for key, (source, _) in LOWDIM_FEATURES.items():
        vector = action if key == "action" else reader.read("proprio", source, ip)
        if key in ("observation.state", "action"):
            vector = canonicalize_quaternion(vector, quat_reference)
        values[key] = vector.astype(np.float32)
    frame_index = np.arange(length, dtype=np.int64)
    values.update(
        {
            "timestamp": (frame_index / float(config.fps)).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(length, ep_index, np.int64),
            "index": global_from + frame_index,
            "task_index": np.zeros(length, np.int64),
        }
    )
    return values
