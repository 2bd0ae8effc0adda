"""The ``meta/`` folder of a LeRobot v3.0 export: episodes index, tasks, statistics, info, provenance."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from tactilab.backend.export.lerobot_layout import (
    ALIGN_STREAMS,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_PATH,
    EPISODES_PATH,
    PROVENANCE_PATH,
    ROBOT_TYPE,
    TASK,
    TASKS_PATH,
    tasks_table,
)
from tactilab.backend.export.lerobot_stats import jsonable
from tactilab.backend.export.lerobot_video import VIDEO_PATH

_LABEL_COLUMNS = {
    "demo_id": ("id", pa.int64()),
    "status": ("status", pa.string()),
    "coverage_class_mm": ("coverage_class_mm", pa.float64()),
    "angle_class_deg": ("angle_class_deg", pa.float64()),
    "true_coverage_mm": ("true_coverage_mm", pa.float64()),
    "true_angle_deg": ("true_angle_deg", pa.float64()),
    "outcome": ("outcome", pa.string()),
    "seed": ("seed", pa.int64()),
    "duration_s": ("duration_s", pa.float64()),
    "plan_key": ("plan_key", pa.string()),
    "operator_note": ("operator_note", pa.string()),
}
"""Our labels in the episodes index: column → (demo attribute, type). LeRobot ignores them."""


def write_meta(
    root: Path, dataset: str, planned: list, skipped: list[dict], features: dict, config, quat_reference: list[float], result
) -> None:
    """Write every ``meta/`` file of the export built under ``root``."""
    meta = root / "meta"
    meta.mkdir(exist_ok=True)
    _write_episodes_index(root, planned, features, result.episodes)
    pq.write_table(tasks_table(), root / TASKS_PATH)
    (meta / "stats.json").write_text(json.dumps(jsonable(result.stats), indent=2))
    (meta / "info.json").write_text(json.dumps(_info(len(planned), features, config, result), indent=4))
    provenance = _provenance(dataset, planned, skipped, config, quat_reference)
    (meta / PROVENANCE_PATH.split("/", 1)[1]).write_text(json.dumps(provenance, indent=2))


def _write_episodes_index(root: Path, planned: list, features: dict, rows: list[dict]) -> None:
    n = len(rows)
    cols: dict[str, pa.Array] = {
        "episode_index": pa.array([r["episode_index"] for r in rows], pa.int64()),
        "tasks": pa.array([[TASK] for _ in rows], pa.list_(pa.string())),
        "length": pa.array([r["length"] for r in rows], pa.int64()),
    }
    for key in ("data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index"):
        cols[key] = pa.array([r[key] for r in rows], pa.int64())
    for key in sorted(k for k in rows[0] if k.startswith("videos/")):
        kind = pa.float64() if key.endswith("_timestamp") else pa.int64()
        cols[key] = pa.array([r[key] for r in rows], kind)
    cols["meta/episodes/chunk_index"] = pa.array([0] * n, pa.int64())
    cols["meta/episodes/file_index"] = pa.array([0] * n, pa.int64())
    demos = [p.demo for p in planned]
    for column, (attribute, kind) in _LABEL_COLUMNS.items():
        cols[column] = pa.array([getattr(d, attribute) for d in demos], kind)
    cols["t_first_frame_s"] = pa.array([r["t_first_frame_s"] for r in rows], pa.float64())
    for key in features:
        for stat in rows[0]["stats"][key]:
            cols[f"stats/{key}/{stat}"] = pa.array([r["stats"][key][stat].tolist() for r in rows])
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(cols), path, compression="snappy")


def _info(n_episodes: int, features: dict, config, result) -> dict:
    """``meta/info.json``: LeRobot's keys only."""
    size = config.data_files_size_in_mb
    has_video = any(ft["dtype"] == "video" for ft in features.values())
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": n_episodes,
        "total_frames": result.total_frames,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": int(size) if float(size).is_integer() else size,
        "video_files_size_in_mb": config.video_files_size_in_mb,
        "fps": config.fps,
        "splits": {"train": f"0:{n_episodes}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if has_video else None,
        "features": features,
    }


def _provenance(dataset: str, planned: list, skipped: list[dict], config, quat_reference: list[float]) -> dict:
    action = (
        "TCP pose of the next frame (last frame: latest proprio sample at or before one period later)"
        if config.action == "next_ee_pose"
        else "impedance target pose [x, y, z, qx, qy, qz, qw] tracked at the frame"
    )
    return {
        "exporter": "tactilab.backend.export.lerobot",
        "exported_at": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "source_dataset": dataset,
        "fps": config.fps,
        "cameras": dict(config.camera_storage),
        "vcodec": config.vcodec,
        "aligned_streams": list(ALIGN_STREAMS),
        "alignment": "frame j = tick j of a grid at fps anchored at the first proprio sample; each stream's latest "
        "sample at or before the tick (a slower stream repeats its frame)",
        "observation.state": "TCP pose [x, y, z (m), qx, qy, qz, qw] at the frame",
        "action": action,
        "quat_reference": quat_reference,
        "quaternions": "state and action quaternions flipped to q . quat_reference >= 0 (the policy's hemisphere rule)",
        "observation.images.evetac": "grayscale sensor; written as RGB with three equal channels",
        "episodes": [
            {"episode_index": i, "demo_id": p.demo.id, "episode_path": p.demo.episode_path} for i, p in enumerate(planned)
        ],
        "skipped": skipped,
    }
