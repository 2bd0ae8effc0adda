"""The on-disk layer of the episode store: format constants, zarr v3 documents replaced
atomically, and :class:`ChunkWriter`, which writes chunk files directly.

See :mod:`.episode_store` for the layout of an episode and why every file is replaced atomically.
"""

from __future__ import annotations

import json
import os
import sys
import uuid
from pathlib import Path

import numcodecs
import numpy as np
import zarr
from zarr.codecs import BytesCodec, ZstdCodec
from zarr.storage import LocalStore

try:  # only to recognise the layout ChunkWriter writes; without them zarr's own write path is used
    from zarr.core.chunk_grids import RegularChunkGrid
    from zarr.core.chunk_key_encodings import DefaultChunkKeyEncoding
except ImportError:  # pragma: no cover - a zarr 3 that moved them
    RegularChunkGrid = DefaultChunkKeyEncoding = None

from tactilab.policy.episodes.format import FieldSpec, StreamSpec

FORMAT_NAME = "tactilab-episode"
FORMAT_VERSION = 1

STATUS_RECORDING = "recording"
STATUS_COMPLETE = "complete"
STATUS_INCOMPLETE = "incomplete"
STATUS_DISCARDED = "discarded"
STATUSES = (STATUS_RECORDING, STATUS_COMPLETE, STATUS_INCOMPLETE, STATUS_DISCARDED)

RESERVED_ATTRS = (
    "format",
    "format_version",
    "status",
    "streams",
    "frame_counts",
    "rates_hz",
    "t_last",
    "writer",
    "recovered",
)
"""Root attribute names owned by the store; user attrs may not use them."""

ZSTD_LEVEL = 1
"""Fastest standard zstd level. The simulated RealSense frames are noisy and compress about
1.5x at any level, and level 3 costs twice the CPU for 15 % fewer bytes."""


class EpisodeError(Exception):
    """A missing, corrupt or unusable episode, or a failed recording (the message names the path)."""


class EpisodeWriteError(EpisodeError):
    """The background writer failed; raised by the next append / flush / close."""


def fill_value(dtype: np.dtype):
    return float("nan") if dtype.kind == "f" else 0


def spec_to_json(spec: StreamSpec) -> dict:
    return {
        "rate_hz": spec.rate_hz,
        "chunk_samples": spec.chunk_samples,
        "fields": {name: {"shape": list(f.shape), "dtype": f.dtype} for name, f in spec.fields.items()},
    }


def spec_from_json(name: str, data: dict) -> StreamSpec:
    fields = {k: FieldSpec(tuple(v["shape"]), v["dtype"]) for k, v in data["fields"].items()}
    return StreamSpec(name, float(data["rate_hz"]), int(data["chunk_samples"]), fields)


def open_root(path: Path, mode: str):
    store = LocalStore(path, read_only=(mode == "r"))
    return zarr.open_group(store=store, mode=mode, zarr_format=3)


def valid_prefix(t: np.ndarray) -> int:
    """Length of the longest prefix of ``t`` that is finite and non-decreasing."""
    bad = ~np.isfinite(t)
    bad[1:] |= t[1:] < t[:-1]
    hits = np.flatnonzero(bad)
    return int(hits[0]) if hits.size else int(t.size)


def dir_bytes(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            try:
                total += os.stat(os.path.join(root, name)).st_size
            except FileNotFoundError:
                pass  # replaced or deleted meanwhile
    return total


def atomic_write_bytes(path: Path, data) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace`` (never torn)."""
    tmp = path.with_name(f"{path.name}.{uuid.uuid4().hex[:12]}.partial")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def set_array_rows(array_dir: Path, rows: int) -> None:
    """Replace shape[0] in a zarr v3 array's ``zarr.json`` (atomically)."""
    meta_path = array_dir / "zarr.json"
    doc = json.loads(meta_path.read_bytes())
    doc["shape"] = [rows, *doc["shape"][1:]]
    atomic_write_bytes(meta_path, json.dumps(doc, indent=2).encode())


def write_group_attrs(group_dir: Path, attributes: dict) -> None:
    """Replace a zarr v3 group's ``zarr.json`` (the whole document: a group has nothing else)."""
    doc = {"attributes": attributes, "zarr_format": 3, "node_type": "group"}
    atomic_write_bytes(group_dir / "zarr.json", json.dumps(doc, allow_nan=False).encode())


class ChunkWriter:
    """Writes one zarr v3 array's chunk files directly: encode + atomic file replace.

    zarr's own write path costs several times the compression in Python (event
    loop, futures, threads) and that time holds the GIL the simulation needs.
    This does what the array's metadata prescribes (regular grid along time,
    default ``c/i/0/..`` chunk keys, little-endian ``bytes`` + ``zstd``), checked by
    :meth:`supports`; edge chunks are stored full size, padded with the fill
    value, as zarr does. The current partial chunk is kept in memory, so a
    flush never reads a chunk back.
    """

    def __init__(self, array, array_dir: Path, chunk: int, row_shape: tuple[int, ...], dtype: np.dtype):
        self._metadata = array.metadata
        self._dir = array_dir
        self._chunk = chunk
        self._row_shape = row_shape
        self._dtype = dtype
        self._fill = fill_value(dtype)
        self._codec = numcodecs.Zstd(level=ZSTD_LEVEL, checksum=True)
        self._zeros = (0,) * len(row_shape)
        self._made_dirs: set[Path] = set()
        self._tail: np.ndarray | None = None
        self._tail_index = -1

    @staticmethod
    def supports(array, chunk: int, row_shape: tuple[int, ...], dtype: np.dtype) -> bool:
        m = array.metadata
        if RegularChunkGrid is None or DefaultChunkKeyEncoding is None:
            return False
        try:
            codecs = m.codecs
            return (
                sys.byteorder == "little"
                and dtype.byteorder in ("=", "<", "|")
                and m.zarr_format == 3
                and isinstance(m.chunk_grid, RegularChunkGrid)
                and tuple(m.chunk_grid.chunk_shape) == (chunk, *row_shape)
                and isinstance(m.chunk_key_encoding, DefaultChunkKeyEncoding)
                and m.chunk_key_encoding.separator == "/"
                and len(codecs) == 2
                and isinstance(codecs[0], BytesCodec)
                and (codecs[0].endian is None or codecs[0].endian.value == "little")
                and isinstance(codecs[1], ZstdCodec)
                and codecs[1].level == ZSTD_LEVEL
                and codecs[1].checksum is True
                and not m.storage_transformers
                and np.dtype(m.data_type.to_native_dtype()) == dtype
            )
        except Exception:  # noqa: BLE001 - unknown layout: use zarr's own write path
            return False

    def write(self, start: int, values: np.ndarray) -> None:
        chunk = self._chunk
        n = len(values)
        pos, index = 0, start
        while pos < n:
            ci, offset = divmod(index, chunk)
            take = min(chunk - offset, n - pos)
            if offset == 0 and take == chunk:
                self._put(ci, values[pos : pos + take])  # a whole chunk, straight from the buffer
                self._tail, self._tail_index = None, -1
            else:
                if self._tail_index != ci:
                    if offset != 0:
                        raise RuntimeError(f"chunk {ci} of {self._dir} continued without its start")
                    self._tail = np.full((chunk, *self._row_shape), self._fill, self._dtype)
                    self._tail_index = ci
                self._tail[offset : offset + take] = values[pos : pos + take]
                self._put(ci, self._tail)
                if offset + take == chunk:
                    self._tail, self._tail_index = None, -1
            pos += take
            index += take

    def _put(self, ci: int, block: np.ndarray) -> None:
        encoded = self._codec.encode(np.ascontiguousarray(block))
        path = self._dir / self._metadata.encode_chunk_key((ci, *self._zeros))
        parent = path.parent
        if parent not in self._made_dirs:
            parent.mkdir(parents=True, exist_ok=True)
            self._made_dirs.add(parent)
        atomic_write_bytes(path, encoded)
