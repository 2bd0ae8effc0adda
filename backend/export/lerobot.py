"""Export a recorded dataset in LeRobot's dataset v3.0 layout (``codebase_version`` ``"v3.0"``).

What is written under ``OUT``::

    meta/info.json                               schema (features), fps, totals, path templates, splits
    meta/stats.json                              per feature: min, max, mean, std, count, q01 … q99
    meta/tasks.parquet                           the one task, ``task`` (pandas index) → ``task_index``
    meta/episodes/chunk-000/file-000.parquet     one row per episode: length, frame range, data file,
                                                 tasks, per-episode stats, and our labels (see below)
    meta/tactilab_export.json                    provenance: source dataset, demo ids, definitions
    data/chunk-CCC/file-FFF.parquet              one row per frame at f_ds, episodes back to back
                                                 (one row group per episode; a new file once one
                                                 passes ``data_files_size_in_mb``)
    images/<key>/episode-EEEEEE/frame-FFFFFF.png every image frame as a PNG file (unless
                                                 ``image_files=False``: the parquet holds them too)

Frames
------
Each episode is aligned exactly as the training sampler aligns it with the full sensor set
(:func:`tactilab.policy.data.downsample.align_episode` on proprio, GelSight, Evetac and
RealSense at ``fps`` = f_ds): frame ``j`` is tick ``j`` of that grid and every stream
contributes its latest sample at or before the tick.

Features (``meta/info.json``)
-----------------------------
- ``observation.state`` float32 (7): the TCP pose ``[x, y, z, qx, qy, qz, qw]`` (m, unit
  quaternion as recorded; no sign canonicalisation — the training pipeline does that itself).
- ``action`` float32 (7): **the TCP pose of the next frame** (the pose at the tick one period
  later; for the last frame the latest proprio sample at or before that time, so a pose the
  arm did reach). LeRobot reads ``action[t]`` as the command issued at frame ``t``; with the
  next pose, a LeRobot Diffusion Policy (actions from the first observation step on) learns
  the pose trajectory of thesis eq. 4.4. ``action="target_pose"`` exports the impedance
  target tracked at the frame instead.
- ``observation.wrench`` float32 (6): estimated external wrench ``[fx, fy, fz, tx, ty, tz]``
  (N, N·m).
- ``observation.images.gelsight`` / ``.evetac`` / ``.realsense``: ``"image"`` features,
  shape ``[height, width, 3]`` uint8 RGB. Evetac frames are grayscale; they are written as
  RGB with three equal channels, because LeRobot's image tooling (statistics of shape
  (3, 1, 1), RGB loading) expects three channels. In the data parquet each image column holds
  the PNG bytes embedded (``struct<bytes, path>``, the Hugging Face ``Image`` storage that
  LeRobot reads), and the same PNG is written under ``images/``.
- ``timestamp`` float32 (s since the episode's first frame, ``frame_index / fps``),
  ``frame_index`` (restarts at 0 per episode), ``episode_index``, ``index`` (global frame
  index), ``task_index``: LeRobot's default features.

Statistics follow LeRobot: images per channel in [0, 1] units with shape (3, 1, 1) (exact,
from per-channel histograms of every exported frame), everything else per dimension; the
standard deviation is the population one; ``count`` is the number of frames.

Episodes parquet extras: ``demo_id``, ``status``, ``coverage_class_mm``,
``angle_class_deg``, ``true_coverage_mm``, ``true_angle_deg``, ``outcome``, ``seed``,
``duration_s``, ``plan_key``, ``operator_note``, ``t_first_frame_s`` (cell clock time of
frame 0) — LeRobot ignores columns it does not know.

Safety: the export is built in a hidden sibling folder and renamed to ``OUT`` at the end, so
``OUT`` either receives a complete export or is left as it was; an ``OUT`` that exists and is
not empty is refused before anything is read.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from tactilab.policy.data.downsample import TICK_TOLERANCE_S, Alignment, align_episode
from tactilab.backend.demos.catalog import DemoSummary, list_demos
from tactilab.policy.episodes.writer import EpisodeError, EpisodeReader
from tactilab.backend.storage.models import DatasetRow, DemoStatus
from tactilab.backend.export.lerobot_layout import ACTIONS, ALIGN_STREAMS, CHUNKS_SIZE, CODEBASE_VERSION, DATA_FILES_SIZE_IN_MB, DATA_PATH, DEFAULT_FEATURES, EPISODES_PATH, IMAGE_FEATURES, IMAGE_PATH, IMAGE_STRUCT, POSE_NAMES, PROVENANCE_PATH, ROBOT_TYPE, TASK, TASKS_PATH, VIDEO_FILES_SIZE_IN_MB, WRENCH_NAMES, ExportError, as_rgb, check_out_dir, data_schema, encode_png, fixed_list, checked_fps, image_shape, tasks_table
from tactilab.backend.export.lerobot_stats import array_stats, channel_histograms, histogram_stats, jsonable

__all__ = ["export_lerobot", "ExportError", "ALIGN_STREAMS", "IMAGE_FEATURES", "TASK"]


@dataclass
class _Planned:
    """An episode to export: its demo row, open reader and f_ds alignment."""

    demo: DemoSummary
    reader: EpisodeReader
    alignment: Alignment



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
        hint = "" if include_incomplete or not counts.get(DemoStatus.INCOMPLETE.value) else "; --include-incomplete exports the incomplete ones"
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
            alignment = align_episode(reader, ALIGN_STREAMS, float(fps))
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


def _features(planned: list[_Planned]) -> dict:
    shapes = {key: image_shape(planned[0].reader, stream) for key, stream in IMAGE_FEATURES.items()}
    for p in planned[1:]:
        for key, stream in IMAGE_FEATURES.items():
            other = image_shape(p.reader, stream)
            if other != shapes[key]:
                raise ExportError(
                    f"demo {p.demo.id}: {stream} frames are {other[:2]}, demo {planned[0].demo.id}'s {shapes[key][:2]}; "
                    "one LeRobot dataset needs one shape per camera"
                )
    features = {
        "observation.state": {"dtype": "float32", "shape": [7], "names": list(POSE_NAMES)},
        "action": {"dtype": "float32", "shape": [7], "names": list(POSE_NAMES)},
        "observation.wrench": {"dtype": "float32", "shape": [6], "names": list(WRENCH_NAMES)},
    }
    for key in IMAGE_FEATURES:
        features[key] = {"dtype": "image", "shape": shapes[key], "names": ["height", "width", "channels"]}
    features.update({k: dict(v) for k, v in DEFAULT_FEATURES.items()})
    return features


# ------------------------------------------------------------------ export
def export_lerobot(
    data_dir: Path,
    sessions: sessionmaker,
    dataset: str,
    out_dir: Path,
    fps: float = 10.0,
    include_incomplete: bool = False,
    progress: Callable[[int, int, dict | None], None] | None = None,
    *,
    action: str = "next_ee_pose",
    data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
    image_files: bool = True,
    workers: int | None = None,
) -> dict:
    """Write ``dataset`` to ``out_dir`` in LeRobot's v3.0 layout (see the module docstring).

    Exports the ``complete`` demos (and the ``incomplete`` ones with ``include_incomplete``;
    an incomplete demo without a single aligned frame is skipped and listed), ordered by demo
    id, at ``fps`` frames per second (f_ds; a whole number below the slowest sensor's rate).
    ``action``: ``"next_ee_pose"`` (default) or ``"target_pose"``.
    ``progress(done, total, info)`` is called once before the first episode
    (``info`` None) and after each episode (``info``: episode_index, demo_id, frames).
    ``data_files_size_in_mb``: size after which a new data parquet file is started.
    ``image_files``: also write every PNG under ``images/`` (the parquet embeds them anyway).
    ``workers``: threads encoding PNGs (default: up to 8).

    Returns a summary (JSON-serialisable). Raises :class:`ExportError` for an unknown or
    empty dataset, an output folder that exists and is not empty, a bad ``fps`` or
    ``action``, or a complete demo that cannot be read; nothing is written to ``out_dir`` then.
    """
    started = time.perf_counter()
    fps_int = checked_fps(fps)
    if action not in ACTIONS:
        raise ExportError(f"action must be one of {', '.join(ACTIONS)}, got {action!r}")
    if not data_files_size_in_mb > 0:
        raise ExportError(f"data_files_size_in_mb must be > 0, got {data_files_size_in_mb!r}")
    out = Path(out_dir).expanduser().absolute()
    check_out_dir(out)
    demos = _select_demos(sessions, dataset, include_incomplete)
    planned, skipped = _plan(Path(data_dir), demos, fps_int)
    if not planned:
        raise ExportError(f"dataset {dataset!r}: none of its {len(demos)} chosen demos has an exportable frame ({skipped[0]['reason']})")
    features = _features(planned)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.exporting-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    n_workers = max(1, int(workers) if workers else min(8, os.cpu_count() or 1))
    try:
        with ThreadPoolExecutor(max_workers=n_workers, thread_name_prefix="lerobot-png") as pool:
            result = _write_export(tmp, planned, features, fps_int, action, data_files_size_in_mb, image_files, pool, progress)
        _write_meta(tmp, dataset, planned, skipped, features, fps_int, action, data_files_size_in_mb, image_files, result)
        check_out_dir(out)  # still free? (someone may have written there meanwhile)
        os.rename(tmp, out)  # onto a missing or empty folder: atomic on POSIX
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    total_bytes = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    return {
        "dataset": dataset,
        "out_dir": str(out),
        "codebase_version": CODEBASE_VERSION,
        "fps": fps_int,
        "action": action,
        "episodes": len(planned),
        "frames": result["total_frames"],
        "demo_ids": [p.demo.id for p in planned],
        "skipped": skipped,
        "data_files": len(result["data_files"]),
        "images": result["total_frames"] * len(IMAGE_FEATURES),
        "mb": round(total_bytes / 1e6, 2),
        "wall_s": round(time.perf_counter() - started, 2),
    }


def _write_export(
    root: Path,
    planned: list[_Planned],
    features: dict,
    fps: int,
    action: str,
    data_files_size_in_mb: float,
    image_files: bool,
    pool: ThreadPoolExecutor,
    progress: Callable[[int, int, dict | None], None] | None,
) -> dict:
    """Data parquet files and PNGs, episode by episode; returns what the metadata needs."""
    schema = data_schema(features)
    limit_bytes = float(data_files_size_in_mb) * 1024 * 1024
    chunk_index = file_index = 0
    writer: pq.ParquetWriter | None = None
    file_bytes = 0
    data_files: list[str] = []
    episodes: list[dict] = []
    lowdim_all: dict[str, list[np.ndarray]] = {k: [] for k, ft in features.items() if ft["dtype"] != "image"}
    hist_all = {key: np.zeros((3, 256), np.int64) for key in IMAGE_FEATURES}
    total = len(planned)
    if progress:
        progress(0, total, None)
    global_index = 0
    try:
        for ep_index, p in enumerate(planned):
            columns, ep_stats, raw = _episode_columns(root, ep_index, global_index, p, fps, action, image_files, pool)
            table = pa.Table.from_arrays([columns[k] for k in features], schema=schema)
            if writer is not None and file_bytes + table.nbytes > limit_bytes:
                writer.close()
                writer = None
                file_index += 1
                if file_index == CHUNKS_SIZE:
                    chunk_index, file_index = chunk_index + 1, 0
            if writer is None:
                rel = DATA_PATH.format(chunk_index=chunk_index, file_index=file_index)
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(root / rel, schema, compression="snappy")
                data_files.append(rel)
                file_bytes = 0
            writer.write_table(table, row_group_size=max(1, table.num_rows))
            file_bytes += table.nbytes
            length = table.num_rows
            for key in lowdim_all:
                lowdim_all[key].append(raw["lowdim"][key])
            for key in IMAGE_FEATURES:
                hist_all[key] += raw["hist"][key]
            episodes.append(
                {
                    "episode_index": ep_index,
                    "length": length,
                    "dataset_from_index": global_index,
                    "dataset_to_index": global_index + length,
                    "data/chunk_index": chunk_index,
                    "data/file_index": file_index,
                    "stats": ep_stats,
                    "t_first_frame_s": float(p.alignment.tick_times_s[0]),
                }
            )
            global_index += length
            if progress:
                progress(ep_index + 1, total, {"episode_index": ep_index, "demo_id": p.demo.id, "frames": length})
    finally:
        if writer is not None:
            writer.close()
    stats = {key: array_stats(np.concatenate(v)) for key, v in lowdim_all.items()}
    for key in IMAGE_FEATURES:
        stats[key] = histogram_stats(hist_all[key], global_index)
    return {"episodes": episodes, "stats": {k: stats[k] for k in features}, "total_frames": global_index, "data_files": data_files}


def _episode_columns(
    root: Path,
    ep_index: int,
    global_from: int,
    p: _Planned,
    fps: int,
    action: str,
    image_files: bool,
    pool: ThreadPoolExecutor,
) -> tuple[dict[str, pa.Array], dict, dict]:
    """Arrow columns of one episode, its statistics, and the raw values for the dataset statistics."""
    reader, al = p.reader, p.alignment
    length = len(al)
    ip = al.indices["proprio"]
    state = reader.read("proprio", "ee_pose", ip)
    wrench = reader.read("proprio", "wrench", ip)
    if action == "next_ee_pose":
        t_proprio = reader.timestamps("proprio")
        t_next = al.tick_times_s[-1] + 1.0 / fps
        last = int(np.searchsorted(t_proprio, t_next + TICK_TOLERANCE_S, side="right")) - 1
        act_idx = np.append(ip[1:], max(last, int(ip[-1])))
        act = reader.read("proprio", "ee_pose", act_idx)
    else:
        act = reader.read("proprio", "target_pose", ip)
    frame_index = np.arange(length, dtype=np.int64)
    lowdim = {
        "observation.state": state.astype(np.float32),
        "action": act.astype(np.float32),
        "observation.wrench": wrench.astype(np.float32),
        "timestamp": (frame_index / float(fps)).astype(np.float32),
        "frame_index": frame_index,
        "episode_index": np.full(length, ep_index, np.int64),
        "index": global_from + frame_index,
        "task_index": np.zeros(length, np.int64),
    }
    columns: dict[str, pa.Array] = {}
    for key in ("observation.state", "action", "observation.wrench"):
        columns[key] = fixed_list(lowdim[key])
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        columns[key] = pa.array(lowdim[key])
    ep_stats = {key: array_stats(v) for key, v in lowdim.items()}
    hists = {}
    for key, stream in IMAGE_FEATURES.items():
        frames = as_rgb(reader.read(stream, "frames", al.indices[stream]), stream)
        rels = [IMAGE_PATH.format(image_key=key, episode_index=ep_index, frame_index=j) for j in range(length)]
        if image_files:
            (root / rels[0]).parent.mkdir(parents=True, exist_ok=True)
        pngs = list(pool.map(encode_png, frames, [root / r if image_files else None for r in rels]))
        columns[key] = pa.StructArray.from_arrays(
            [pa.array(pngs, pa.binary()), pa.array(rels, pa.string())], fields=list(IMAGE_STRUCT)
        )
        hists[key] = channel_histograms(frames)
        ep_stats[key] = histogram_stats(hists[key], length)
    return columns, ep_stats, {"lowdim": lowdim, "hist": hists}


def _write_meta(
    root: Path,
    dataset: str,
    planned: list[_Planned],
    skipped: list[dict],
    features: dict,
    fps: int,
    action: str,
    data_files_size_in_mb: float,
    image_files: bool,
    result: dict,
) -> None:
    meta = root / "meta"
    meta.mkdir(exist_ok=True)
    n = len(planned)

    # episodes index
    rows = result["episodes"]
    cols: dict[str, pa.Array] = {
        "episode_index": pa.array([r["episode_index"] for r in rows], pa.int64()),
        "tasks": pa.array([[TASK] for _ in rows], pa.list_(pa.string())),
        "length": pa.array([r["length"] for r in rows], pa.int64()),
        "data/chunk_index": pa.array([r["data/chunk_index"] for r in rows], pa.int64()),
        "data/file_index": pa.array([r["data/file_index"] for r in rows], pa.int64()),
        "dataset_from_index": pa.array([r["dataset_from_index"] for r in rows], pa.int64()),
        "dataset_to_index": pa.array([r["dataset_to_index"] for r in rows], pa.int64()),
        "meta/episodes/chunk_index": pa.array([0] * n, pa.int64()),
        "meta/episodes/file_index": pa.array([0] * n, pa.int64()),
    }
    demos = [p.demo for p in planned]
    cols.update(
        {
            "demo_id": pa.array([d.id for d in demos], pa.int64()),
            "status": pa.array([d.status for d in demos], pa.string()),
            "coverage_class_mm": pa.array([d.coverage_class_mm for d in demos], pa.float64()),
            "angle_class_deg": pa.array([d.angle_class_deg for d in demos], pa.float64()),
            "true_coverage_mm": pa.array([d.true_coverage_mm for d in demos], pa.float64()),
            "true_angle_deg": pa.array([d.true_angle_deg for d in demos], pa.float64()),
            "outcome": pa.array([d.outcome for d in demos], pa.string()),
            "seed": pa.array([d.seed for d in demos], pa.int64()),
            "duration_s": pa.array([d.duration_s for d in demos], pa.float64()),
            "plan_key": pa.array([d.plan_key for d in demos], pa.string()),
            "operator_note": pa.array([d.operator_note for d in demos], pa.string()),
            "t_first_frame_s": pa.array([r["t_first_frame_s"] for r in rows], pa.float64()),
        }
    )
    for key in features:
        for stat in rows[0]["stats"][key]:
            cols[f"stats/{key}/{stat}"] = pa.array([r["stats"][key][stat].tolist() for r in rows])
    episodes_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(cols), episodes_path, compression="snappy")

    pq.write_table(tasks_table(), root / TASKS_PATH)
    (meta / "stats.json").write_text(json.dumps(jsonable(result["stats"]), indent=2))

    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": n,
        "total_frames": result["total_frames"],
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": int(data_files_size_in_mb) if float(data_files_size_in_mb).is_integer() else data_files_size_in_mb,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": fps,
        "splits": {"train": f"0:{n}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "image_path": IMAGE_PATH if image_files else None,
        "features": features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))

    provenance = {
        "exporter": "tactilab.backend.export.lerobot",
        "exported_at": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "source_dataset": dataset,
        "fps": fps,
        "aligned_streams": list(ALIGN_STREAMS),
        "alignment": "frame j = tick j of a grid at fps anchored at the first proprio sample; each stream's latest sample at or before the tick",
        "observation.state": "TCP pose [x, y, z (m), qx, qy, qz, qw] at the frame",
        "action": (
            "TCP pose of the next frame (last frame: latest proprio sample at or before one period later)"
            if action == "next_ee_pose"
            else "impedance target pose [x, y, z, qx, qy, qz, qw] tracked at the frame"
        ),
        "observation.images.evetac": "grayscale sensor; written as RGB with three equal channels",
        "episodes": [{"episode_index": i, "demo_id": p.demo.id, "episode_path": p.demo.episode_path} for i, p in enumerate(planned)],
        "skipped": skipped,
    }
    (meta / PROVENANCE_PATH.split("/", 1)[1]).write_text(json.dumps(provenance, indent=2))
