"""LeRobot dataset v3.0 on disk: paths, default features, the parquet schemas and the
image encoding our exporter (:mod:`.lerobot`) writes; also its input checks."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from tactilab.policy.episodes.writer import EpisodeReader

CODEBASE_VERSION = "v3.0"
TASK = "light the match on the striker strip"
ROBOT_TYPE = "franka_panda"

CHUNKS_SIZE = 1000
"""Files per chunk folder (LeRobot's default)."""
DATA_FILES_SIZE_IN_MB = 100
"""A data parquet file is closed once the next episode would take it past this size (MB)."""
VIDEO_FILES_SIZE_IN_MB = 500
"""A video file is closed once it passes this size (MB); the next episode starts a new one."""
MAX_FPS = 100
"""Frames per second above this would repeat every camera frame several times over."""

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
PROVENANCE_PATH = "meta/tactilab_export.json"

IMAGE_FEATURES: dict[str, str] = {
    "observation.images.gelsight": "gelsight",
    "observation.images.evetac": "evetac",
    "observation.images.realsense": "realsense",
}
"""Image feature key → recorded stream (field ``frames``)."""
ALIGN_STREAMS = ("proprio", "gelsight", "evetac", "realsense")
"""The streams aligned per episode: the full sensor set, as training with every sensor sees it."""

POSE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]
WRENCH_NAMES = ["fx", "fy", "fz", "tx", "ty", "tz"]
JOINT_NAMES = [f"panda_joint{i}" for i in range(1, 8)]
LOWDIM_FEATURES: dict[str, tuple[str, list[str]]] = {
    "observation.state": ("ee_pose", POSE_NAMES),
    "action": ("", POSE_NAMES),
    "observation.wrench": ("wrench", WRENCH_NAMES),
    "observation.joint_positions": ("q", JOINT_NAMES),
    "observation.joint_velocities": ("dq", JOINT_NAMES),
}
"""Vector feature → the proprio field it comes from (the action is built, see :mod:`.lerobot`) and its names."""
ACTIONS = ("next_ee_pose", "target_pose")
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
"""Quantiles LeRobot keeps in its statistics."""
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


class ExportError(ValueError):
    """The export cannot be made (unknown or empty dataset, occupied output folder, bad fps, …).

    Nothing has been written to the output folder when this is raised.
    """


def fixed_list(values: np.ndarray) -> pa.Array:
    values = np.ascontiguousarray(values, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def hf_feature(feature: dict) -> dict:
    """The Hugging Face ``datasets`` feature (JSON) of a LeRobot feature, for the parquet metadata."""
    if feature["dtype"] == "image":
        return {"_type": "Image"}
    if feature["dtype"] == "video":
        return {"_type": "VideoFrame"}
    value = {"dtype": feature["dtype"], "_type": "Value"}
    if feature["shape"] == [1]:
        return value
    return {"feature": value, "length": feature["shape"][0], "_type": "Sequence"}


def parquet_features(features: dict) -> dict:
    """The features stored in the data parquet: all but the videos (those live in ``videos/``)."""
    return {key: ft for key, ft in features.items() if ft["dtype"] != "video"}


def data_schema(features: dict) -> pa.Schema:
    fields = []
    features = parquet_features(features)
    for key, ft in features.items():
        if ft["dtype"] == "image":
            fields.append(pa.field(key, IMAGE_STRUCT))
        elif ft["shape"] == [1]:
            fields.append(pa.field(key, pa.from_numpy_dtype(np.dtype(ft["dtype"]))))
        else:
            fields.append(pa.field(key, pa.list_(pa.from_numpy_dtype(np.dtype(ft["dtype"])), ft["shape"][0])))
    hf = {"info": {"features": {key: hf_feature(ft) for key, ft in features.items()}}}
    return pa.schema(fields, metadata={"huggingface": json.dumps(hf)})


def tasks_table() -> pa.Table:
    """``meta/tasks.parquet``: what ``pandas.read_parquet`` returns as a frame indexed by ``task``."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())], metadata={"pandas": json.dumps(pandas_meta)})
    return pa.Table.from_arrays([pa.array([0], pa.int64()), pa.array([TASK], pa.string())], schema=schema)


def encode_png(frame: np.ndarray) -> bytes:
    """PNG of an (H, W, 3) RGB frame."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), PNG_PARAMS)
    if not ok:  # pragma: no cover - OpenCV fails only on invalid input
        raise ExportError(f"could not encode a {frame.shape} frame as PNG")
    return buf.tobytes()


def as_rgb(frames: np.ndarray, stream: str) -> np.ndarray:
    """(N, H, W, 3) uint8 from (N, H, W) grayscale or (N, H, W, 3) RGB frames."""
    if frames.dtype != np.uint8:
        raise ExportError(f"stream {stream!r}: frames are {frames.dtype}, expected uint8")
    if frames.ndim == 3:
        return np.repeat(frames[..., None], 3, axis=-1)
    if frames.ndim == 4 and frames.shape[-1] == 3:
        return frames
    raise ExportError(f"stream {stream!r}: frames of shape {frames.shape[1:]} are neither (H, W) nor (H, W, 3)")


def image_shape(reader: EpisodeReader, stream: str) -> list[int]:
    shape = tuple(reader.specs[stream].fields["frames"].shape)
    if len(shape) == 2:
        return [shape[0], shape[1], 3]
    if len(shape) == 3 and shape[2] == 3:
        return list(shape)
    raise ExportError(f"stream {stream!r}: frames of shape {shape} are neither (H, W) nor (H, W, 3)")


def check_out_dir(out: Path) -> None:
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise ExportError(f"output {out} exists and is not a folder; nothing was written")
        if any(out.iterdir()):
            raise ExportError(f"output folder {out} exists and is not empty; refusing to overwrite it (nothing was written)")


def checked_fps(fps: float) -> int:
    """``fps`` as the whole number LeRobot stores (ExportError unless 1 … MAX_FPS).

    Streams slower than ``fps`` (GelSight at 18 Hz under the default 30) repeat their latest
    frame, as a camera recorded at ``fps`` would show it.
    """
    try:
        value = float(fps)
    except (TypeError, ValueError):
        raise ExportError(f"fps must be a number, got {fps!r}") from None
    rounded = int(round(value)) if np.isfinite(value) else 0
    if rounded <= 0 or abs(value - rounded) > 1e-9:
        raise ExportError(
            f"fps must be a positive whole number of frames per second (LeRobot stores an integer fps), got {fps!r}"
        )
    if rounded > MAX_FPS:
        raise ExportError(f"fps must be at most {MAX_FPS}, got {fps!r}")
    return rounded
