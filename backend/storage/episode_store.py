"""Crash-safe, chunked, compressed episode store (zarr v3 in a local directory).

Layout of one episode (one demonstration)::

    <demo_id>.zarr/                 root group; attrs: user attrs + format, format_version,
                                    status, streams (specs), rates_hz; on close also
                                    frame_counts and t_last
        proprio/                    one group per stream; attrs: committed_length, t_last
            t                       (N,) float64, fill NaN
            q, dq, ee_pose, ...     (N, *field.shape); fill NaN for floats, 0 otherwise
        gelsight/{t,frames}
        evetac/{t,frames}
        realsense/{t,frames}
        evetac_events/{t,x,y,p}

Every array is chunked along time only (``spec.chunk_samples`` rows per chunk,
about 1 s) and compressed with zstd level 1 (with its content checksum). Any
zarr 3 reader can open an episode. :class:`EpisodeReader` also applies the
committed lengths.

Writing
-------
:meth:`EpisodeWriter.append` is meant to be the cell's subscribe callback. It
is cheap: it checks the sample and keeps a reference to its payload in the
stream's pending list (no copy, no disk). It hands the list to a background
writer thread when the stream completes its current chunk, or when its pending
samples span ``flush_every_s`` of stream time. So flushes normally write whole
chunks. The writer thread stacks the payloads into arrays, compresses them
(zstd releases the GIL, so this overlaps with the simulation on the other
core), and writes the chunk files directly, in the layout the array's zarr
metadata prescribes. It falls back to zarr's own, much slower, write path if
the layout is not the expected one. An exception on the writer thread is kept,
and the next ``append`` / ``flush`` / ``close`` raises it again, naming the
stream. After a failure, ``close`` recovers the episode as ``incomplete``.

Crash safety (SIGKILL at any instant)
-------------------------------------
1. **Creation is atomic.** The whole hierarchy (groups, arrays, root attrs with
   ``status="recording"``) is built in a hidden sibling folder, which is then
   renamed to ``path``. An episode at ``path`` therefore always has every group
   and array.
2. **Every file is replaced atomically.** Chunk files and ``zarr.json``
   documents are written to a ``*.partial`` temporary file in the same folder,
   which is then moved into place with ``os.replace``. zarr's ``LocalStore``
   does the same. A file is always either the old or the new version, never
   torn. A stray ``*.partial`` file can remain after a kill;
   :func:`recover_episode` removes it, and nothing reads it.
3. **Data first, then the length.** The writer thread handles one flush of one
   stream at a time:
   (a) if needed, it grows the arrays' shape. They are sized ahead of the data:
       30 s at the start, then 8 more chunks at a time, and trimmed on close.
   (b) it writes the new chunks of every field, ``t`` last.
   (c) it publishes the new length: ``committed_length`` and ``t_last`` in the
       stream group's ``zarr.json``, written atomically.
   After a kill, arrays may be longer than the committed length. Their rows
   past it are unwritten (fill: NaN for ``t``) or belong to a flush that was
   never committed, and readers ignore them. A flush that ends inside a chunk
   writes that chunk padded with the fill value. The next flush rewrites the
   whole chunk from the copy the writer keeps in memory, so the committed rows
   of a replaced chunk never change.
4. **Readers trust only committed data.** The readable length of a stream is
   ``min(committed_length, shape[0] of every field)``. For an episode not
   closed as ``complete``, it is cut further where ``t`` stops being finite
   and non-decreasing. The zstd checksum turns a corrupt chunk into an error,
   not garbage.
5. **Recovery.** :func:`recover_episode` turns a ``recording`` episode (its
   process died) into ``incomplete``. It truncates every array to its readable
   length, rewrites the committed lengths and removes ``*.partial`` files.
   Only then does it write ``status`` and the corrected ``frame_counts``. It
   can therefore be re-run after a crash of its own, and it is idempotent. It
   refuses an episode whose writer may still be alive: a writer in this
   process, or the pid recorded in the attrs still running on this host.

A SIGKILL therefore loses only what had not reached the disk. That is under
``flush_every_s`` (1 s) of each stream that was still buffered, plus the
flush the writer thread was busy with (milliseconds of wall time). In the
SIGKILL test (simulation at 2x real time) about 1.0 s is lost. Nothing here
calls fsync: the data survives a killed process, not necessarily a power cut.
"""

from __future__ import annotations

import json
import math
import os
import queue
import shutil
import socket
import sys
import threading
import uuid
from collections.abc import Mapping
from pathlib import Path

import numcodecs
import numpy as np
import zarr
from zarr.codecs import BytesCodec, ZstdCodec
from zarr.storage import LocalStore

try:  # only to recognise the layout _ChunkWriter writes; without them zarr's own write path is used
    from zarr.core.chunk_grids import RegularChunkGrid
    from zarr.core.chunk_key_encodings import DefaultChunkKeyEncoding
except ImportError:  # pragma: no cover - a zarr 3 that moved them
    RegularChunkGrid = DefaultChunkKeyEncoding = None

from ...robot.interfaces import RobotState, SensorFrame
from ..procs import pid_alive
from .episode_format import FieldSpec, StreamSpec

FORMAT_NAME = "tactilab-episode"
FORMAT_VERSION = 1

STATUS_RECORDING = "recording"
STATUS_COMPLETE = "complete"
STATUS_INCOMPLETE = "incomplete"
STATUS_DISCARDED = "discarded"
STATUSES = (STATUS_RECORDING, STATUS_COMPLETE, STATUS_INCOMPLETE, STATUS_DISCARDED)

RESERVED_ATTRS = (
    "format", "format_version", "status", "streams", "frame_counts", "rates_hz", "t_last", "writer", "recovered",
)
"""Root attribute names owned by the store; user attrs may not use them."""

ZSTD_LEVEL = 1
"""Fastest standard zstd level. The simulated RealSense frames are noisy and compress about
1.5x at any level, and level 3 costs twice the CPU for 15 % fewer bytes."""

PROPRIO_ATTRIBUTES = {
    "q": "q_rad",
    "dq": "dq_rad_per_s",
    "ee_pose": "ee_pose",
    "wrench": "external_wrench",
    "target_pose": "target_pose",
}
"""Which :class:`RobotState` attribute fills each proprio field."""

_INITIAL_CAPACITY_S = 30.0
_GROW_CHUNKS = 8
"""While recording, arrays are sized ahead of the data: 30 s at the stream's rate to
begin with, then grown this many chunks beyond it (readers use the committed
length; resizing rewrites every field's metadata); :meth:`EpisodeWriter.close`
trims them to the exact length."""


class EpisodeError(Exception):
    """A missing, corrupt or unusable episode, or a failed recording (the message names the path)."""


class EpisodeWriteError(EpisodeError):
    """The background writer failed; raised by the next append / flush / close."""


# --------------------------------------------------------------------- helpers
def _fill_value(dtype: np.dtype):
    return float("nan") if dtype.kind == "f" else 0


def _spec_to_json(spec: StreamSpec) -> dict:
    return {
        "rate_hz": spec.rate_hz,
        "chunk_samples": spec.chunk_samples,
        "fields": {name: {"shape": list(f.shape), "dtype": f.dtype} for name, f in spec.fields.items()},
    }


def _spec_from_json(name: str, data: dict) -> StreamSpec:
    fields = {k: FieldSpec(tuple(v["shape"]), v["dtype"]) for k, v in data["fields"].items()}
    return StreamSpec(name, float(data["rate_hz"]), int(data["chunk_samples"]), fields)


def _open_root(path: Path, mode: str):
    store = LocalStore(path, read_only=(mode == "r"))
    return zarr.open_group(store=store, mode=mode, zarr_format=3)


def _valid_prefix(t: np.ndarray) -> int:
    """Length of the longest prefix of ``t`` that is finite and non-decreasing."""
    bad = ~np.isfinite(t)
    bad[1:] |= t[1:] < t[:-1]
    hits = np.flatnonzero(bad)
    return int(hits[0]) if hits.size else int(t.size)


def _dir_bytes(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            try:
                total += os.stat(os.path.join(root, name)).st_size
            except FileNotFoundError:
                pass  # replaced or deleted meanwhile
    return total


_LIVE_WRITERS: set[str] = set()
"""Episodes this process is recording now (their writer thread runs)."""
_LIVE_LOCK = threading.Lock()


def _key(path: Path) -> str:
    return os.path.realpath(path)


def _writer_alive(path: Path, attrs: dict) -> bool:
    """Whether the process that records the episode may still be running (never recover those)."""
    with _LIVE_LOCK:
        if _key(path) in _LIVE_WRITERS:
            return True
    writer = attrs.get("writer") or {}
    pid, host = writer.get("pid"), writer.get("host")
    if not isinstance(pid, int) or host != socket.gethostname() or pid == os.getpid():
        return False  # this process has no writer for it (or we cannot tell: another host)
    return pid_alive(pid)


# --------------------------------------------------------------------- writer
class _StreamBuffer:
    """Samples of one stream not yet handed to the writer thread (caller side).

    Keeps references to the payloads (the caller's thread copies nothing);
    the writer thread stacks them into one array per field.
    """

    def __init__(self, spec: StreamSpec):
        self.spec = spec
        self.fields = tuple(spec.fields)
        self.dtypes = {f: np.dtype(s.dtype) for f, s in spec.fields.items()}
        self.shapes = {f: tuple(s.shape) for f, s in spec.fields.items()}
        self.kind: str | None = None  # "robot", "frame", "mapping" or "batch", fixed by the first payload
        self.items: list = []  # pending RobotStates, frame arrays, mappings or event batches
        self.times: list[float] = []  # time stamps of the pending single samples
        self.k = 0  # pending samples
        self.t_first = math.nan  # time stamp of the first pending sample (or batch)
        self.t_last = -math.inf
        self.n_appended = 0
        self.n_queued = 0
        self.boundary = spec.chunk_samples  # queued + pending samples at which the current chunk is full
        self.single = self.fields[0] if len(self.fields) == 1 else None
        self.batch_dtype: np.dtype | None = None
        self.frame_shape = self.shapes[self.single] if self.single else None
        self.frame_dtype = self.dtypes[self.single] if self.single else None


class EpisodeWriter:
    """Record one episode: ``cell.subscribe(writer.append)``, then :meth:`close`.

    ``specs`` selects and describes the streams: samples of streams not in it
    are ignored. ``attrs`` (JSON-serialisable) go into the episode's root attrs.
    Payloads: :class:`RobotState` (proprio), :class:`SensorFrame` (a stream with
    one field), a structured array with ``t`` and the stream's fields (event
    batches), or a mapping field -> value (one sample of any stream).

    ``path`` must not exist (``overwrite=True`` replaces it). ``copy_payloads``
    copies every payload on append, for drivers that reuse their arrays.
    ``max_queued_flushes`` bounds the writer's backlog: if the disk cannot keep
    up, ``append`` blocks rather than growing memory without limit.
    """

    def __init__(
        self,
        path: Path,
        specs: dict[str, StreamSpec],
        attrs: dict | None = None,
        flush_every_s: float = 1.0,
        *,
        overwrite: bool = False,
        copy_payloads: bool = False,
        max_queued_flushes: int = 64,
    ):
        self.path = path = Path(path)
        attrs = dict(attrs or {})
        clash = sorted(set(attrs) & set(RESERVED_ATTRS))
        if clash:
            raise ValueError(f"episode attrs may not use the reserved names {clash}")
        try:
            json.dumps(attrs)
        except TypeError as exc:
            raise ValueError(f"episode attrs must be JSON-serialisable: {exc}") from None
        if not specs:
            raise ValueError("an episode needs at least one stream")
        if not flush_every_s > 0:
            raise ValueError(f"flush_every_s must be > 0, got {flush_every_s}")
        for name, spec in specs.items():
            if "t" in spec.fields:
                raise ValueError(f"stream {name!r}: 't' is implicit and may not be a field")
            if spec.chunk_samples < 1:
                raise ValueError(f"stream {name!r}: chunk_samples must be >= 1")
        self.specs = dict(specs)
        self.flush_every_s = float(flush_every_s)

        if path.exists():
            if not overwrite:
                raise EpisodeError(f"episode already exists: {path}")
            shutil.rmtree(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._create(path, attrs)

        root = _open_root(path, "r+")
        self._root = root
        # write_empty_chunks is run-time config (not stored): skip zarr's test of every chunk
        # against the fill value, which costs more than compressing it.
        self._arrays = {
            name: {f: root[f"{name}/{f}"].with_config({"write_empty_chunks": True}) for f in ("t", *spec.fields)}
            for name, spec in self.specs.items()
        }
        self._chunk_writers: dict[str, dict[str, _ChunkWriter]] = {}
        for name, spec in self.specs.items():
            writers = {}
            for f, array in self._arrays[name].items():
                fspec = spec.fields.get(f, FieldSpec((), "float64"))
                dtype, shape = np.dtype(fspec.dtype), tuple(fspec.shape)
                if _ChunkWriter.supports(array, spec.chunk_samples, shape, dtype):
                    writers[f] = _ChunkWriter(array, path / name / f, spec.chunk_samples, shape, dtype)
            if len(writers) == len(self._arrays[name]):
                self._chunk_writers[name] = writers
        self._t_last: dict[str, float | None] = {name: None for name in self.specs}
        self._rows = {name: self._arrays[name]["t"].shape[0] for name in self.specs}
        self._buffers = {name: _StreamBuffer(spec) for name, spec in self.specs.items()}
        self._copy = bool(copy_payloads)
        self._committed = {name: 0 for name in self.specs}
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue(maxsize=max_queued_flushes)
        self._error: EpisodeWriteError | None = None
        self._closed = False
        self.status = STATUS_RECORDING
        self._thread = threading.Thread(target=self._run, name=f"episode-writer:{path.name}", daemon=True)
        self._thread.start()
        with _LIVE_LOCK:
            _LIVE_WRITERS.add(_key(path))

    # ------------------------------------------------------------- creation
    def _create(self, path: Path, attrs: dict) -> None:
        tmp = path.with_name(f".{path.name}.creating-{uuid.uuid4().hex[:8]}")
        try:
            root_attrs = {
                **attrs,
                "format": FORMAT_NAME,
                "format_version": FORMAT_VERSION,
                "status": STATUS_RECORDING,
                "streams": {name: _spec_to_json(spec) for name, spec in self.specs.items()},
                "rates_hz": {name: spec.rate_hz for name, spec in self.specs.items()},
                "writer": {"pid": os.getpid(), "host": socket.gethostname()},
            }
            root = zarr.open_group(store=LocalStore(tmp), mode="w", zarr_format=3, attributes=root_attrs)
            for name, spec in self.specs.items():
                group = root.create_group(name, attributes={"committed_length": 0, "t_last": None})
                fields = {"t": FieldSpec((), "float64"), **spec.fields}
                chunk = spec.chunk_samples
                ahead = math.ceil(_INITIAL_CAPACITY_S * spec.rate_hz / chunk) if spec.rate_hz > 0 else _GROW_CHUNKS
                rows = chunk * ahead
                for fname, fspec in fields.items():
                    dtype = np.dtype(fspec.dtype)
                    group.create_array(
                        fname,
                        shape=(rows, *fspec.shape),
                        chunks=(spec.chunk_samples, *fspec.shape),
                        dtype=dtype,
                        fill_value=_fill_value(dtype),
                        compressors=ZstdCodec(level=ZSTD_LEVEL, checksum=True),
                    )
            os.rename(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    # ------------------------------------------------------------- caller side
    @property
    def frame_counts(self) -> dict[str, int]:
        """Samples accepted so far per stream (all on disk after :meth:`flush` / :meth:`close`)."""
        return {name: buf.n_appended for name, buf in self._buffers.items()}

    @property
    def committed_counts(self) -> dict[str, int]:
        """Samples per stream already written and committed on disk."""
        return dict(self._committed)

    def bytes_on_disk(self) -> int:
        """Total size of the episode's files (bytes)."""
        return _dir_bytes(self.path) if self.path.exists() else 0

    def append(self, stream: str, t_s: float, payload: object) -> None:
        """Buffer one sample (or one event batch) of ``stream``; the cell's subscribe callback.

        Cheap and never touches the disk: the payload is kept by reference
        until the writer thread has written it, so its arrays must not be
        modified after publishing. That holds for the simulator; pass
        ``copy_payloads=True`` for drivers that reuse their buffers. Frame shape
        and time order are checked here. RobotState and mapping shapes are
        checked on the writer thread: a mismatch surfaces on the next call.
        """
        if self._error is not None:
            raise self._error
        if self._closed:
            raise EpisodeError(f"episode writer for {self.path} is closed")
        buf = self._buffers.get(stream)
        if buf is None:
            return  # a stream this episode does not record
        with self._lock:
            kind = buf.kind or self._first_payload(buf, stream, payload)
            if kind == "batch":
                self._append_batch(buf, stream, t_s, payload)
            else:
                t_s = float(t_s)
                if not buf.t_last <= t_s < math.inf:
                    raise ValueError(
                        f"stream {stream!r}: time stamp {t_s!r} is not finite or goes back (last {buf.t_last!r})"
                    )
                if kind == "robot":
                    if not isinstance(payload, RobotState):
                        raise TypeError(f"stream {stream!r}: expected a RobotState, got {type(payload).__name__}")
                    item = payload
                elif kind == "frame":
                    if not isinstance(payload, SensorFrame):
                        raise TypeError(f"stream {stream!r}: expected a SensorFrame, got {type(payload).__name__}")
                    item = payload.data
                    if item.shape != buf.frame_shape or item.dtype != buf.frame_dtype:
                        raise ValueError(
                            f"stream {stream!r}: frame of shape {item.shape} {item.dtype}, the episode expects "
                            f"{buf.frame_shape} {buf.frame_dtype}"
                        )
                    if self._copy:
                        item = item.copy()
                else:
                    if not isinstance(payload, Mapping):
                        raise TypeError(f"stream {stream!r}: expected a mapping, got {type(payload).__name__}")
                    missing = [f for f in buf.fields if f not in payload]
                    if missing:
                        raise ValueError(f"stream {stream!r}: sample lacks fields {missing}")
                    item = {f: np.array(payload[f]) for f in buf.fields} if self._copy else payload
                if buf.k == 0:
                    buf.t_first = t_s
                buf.items.append(item)
                buf.times.append(t_s)
                buf.k += 1
                buf.n_appended += 1
                buf.t_last = t_s
            if buf.n_queued + buf.k >= buf.boundary or t_s - buf.t_first >= self.flush_every_s:
                self._hand_over(stream, buf)

    @staticmethod
    def _first_payload(buf: _StreamBuffer, stream: str, payload: object) -> str:
        """Fix the stream's payload kind from its first sample and check it against the spec."""
        if isinstance(payload, np.ndarray) and payload.dtype.names is not None:
            missing = [f for f in ("t", *buf.fields) if f not in payload.dtype.names]
            if missing:
                raise ValueError(f"stream {stream!r}: event batch lacks fields {missing}")
            for name in buf.fields:
                if payload.dtype[name].shape != buf.shapes[name]:
                    raise ValueError(f"stream {stream!r}: field {name!r} has the wrong per-event shape")
            buf.batch_dtype = payload.dtype
            kind = "batch"
        elif isinstance(payload, RobotState):
            unknown = [f for f in buf.fields if f not in PROPRIO_ATTRIBUTES]
            if unknown:
                raise ValueError(f"stream {stream!r}: fields {unknown} have no RobotState attribute")
            kind = "robot"
        elif isinstance(payload, SensorFrame):
            if buf.single is None:
                raise ValueError(f"stream {stream!r}: a SensorFrame fills one field, the spec has {buf.fields}")
            kind = "frame"
        elif isinstance(payload, Mapping):
            kind = "mapping"
        else:
            raise TypeError(f"stream {stream!r}: unsupported payload type {type(payload).__name__}")
        buf.kind = kind
        return kind

    def _append_batch(self, buf: _StreamBuffer, stream: str, t_s: float, events: np.ndarray) -> None:
        if not isinstance(events, np.ndarray) or events.dtype != buf.batch_dtype or events.ndim != 1:
            raise ValueError(f"stream {stream!r}: expected a 1-D event batch of dtype {buf.batch_dtype}")
        if buf.k == 0 and not buf.items:
            buf.t_first = float(t_s)
        if events.size:
            t = events["t"]
            # First and last only (cheap): the writer thread sorts within a flush if needed and
            # refuses times that go back across flushes.
            first, last = float(t[0]), float(t[-1])
            if not buf.t_last <= first <= last < math.inf:
                raise ValueError(f"stream {stream!r}: event times are not finite or go back (last {buf.t_last!r})")
            buf.items.append(events.copy() if self._copy else events)
            buf.k += events.size
            buf.n_appended += events.size
            buf.t_last = last

    def _hand_over(self, stream: str, buf: _StreamBuffer) -> None:
        """Queue the pending samples of ``stream`` for the writer thread (caller holds the lock)."""
        n = buf.k
        buf.t_first = math.nan
        if n == 0:
            buf.items = []
            return
        data = (buf.kind, buf.items, buf.times)
        buf.items, buf.times = [], []
        buf.k = 0
        start = buf.n_queued
        buf.n_queued = start + n
        chunk = buf.spec.chunk_samples
        buf.boundary = (buf.n_queued // chunk + 1) * chunk
        self._queue.put(("write", stream, start, n, data))

    def flush(self) -> None:
        """Write everything buffered so far and wait until it is on disk."""
        self._raise_if_failed()
        if self._closed:
            return
        with self._lock:
            for stream, buf in self._buffers.items():
                self._hand_over(stream, buf)
        done = threading.Event()
        self._queue.put(("barrier", done))
        while not done.wait(0.5):
            if not self._thread.is_alive():
                raise EpisodeWriteError(f"episode writer thread for {self.path} died")
        self._raise_if_failed()

    def close(self, status: str = STATUS_COMPLETE) -> dict[str, int]:
        """Flush, write ``frame_counts`` and ``status`` into the episode, stop the writer.

        Returns the frame counts. If the writer had failed, the episode is
        recovered as ``incomplete`` and the error is raised.
        """
        if status not in (STATUS_COMPLETE, STATUS_INCOMPLETE, STATUS_DISCARDED):
            raise ValueError(f"close status must be complete, incomplete or discarded, got {status!r}")
        if self._closed:
            return self.committed_counts
        try:
            self.flush()
        except EpisodeError:
            self._stop_thread()
            self._closed = True
            try:
                recover_episode(self.path)
                self.status = STATUS_INCOMPLETE
            except Exception:  # noqa: BLE001 - the writer's error is the one to report
                pass
            raise
        self._stop_thread()
        self._closed = True
        counts = self.committed_counts
        for name in self.specs:  # trim the growth margin
            self._set_rows(name, counts[name])
        t_last = dict(self._t_last)
        self._root.update_attributes({"frame_counts": counts, "t_last": t_last, "status": status})
        self.status = status
        return counts

    def discard(self) -> None:
        """Stop recording and delete the episode from disk."""
        try:
            if not self._closed:
                self.close(STATUS_DISCARDED)
        except EpisodeError:
            pass  # deleting it anyway
        finally:
            self._stop_thread()
            self._closed = True
            self.status = STATUS_DISCARDED
            shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> "EpisodeWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._closed:
            self.close(STATUS_COMPLETE if exc_type is None else STATUS_INCOMPLETE)

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise self._error

    def _stop_thread(self) -> None:
        if self._thread.is_alive():
            self._queue.put(("stop",))
            self._thread.join()
        with _LIVE_LOCK:
            _LIVE_WRITERS.discard(_key(self.path))

    # ------------------------------------------------------------- writer thread
    def _run(self) -> None:
        while True:
            job = self._queue.get()
            try:
                if job[0] == "stop":
                    return
                if job[0] == "barrier":
                    job[1].set()
                elif self._error is None:  # after a failure the data is dropped, barriers still answered
                    self._run_write(*job[1:])
            finally:
                self._queue.task_done()

    def _run_write(self, stream: str, start: int, n: int, data: tuple) -> None:
        try:
            self._write(stream, start, n, data)
        except BaseException as exc:  # noqa: BLE001 - surfaced on the caller's next call
            error = EpisodeWriteError(
                f"episode writer failed on stream {stream!r} of {self.path}: {type(exc).__name__}: {exc}"
            )
            error.__cause__ = exc
            self._error = error

    def _set_rows(self, stream: str, rows: int) -> None:
        """Set the length (shape[0]) of every array of ``stream``."""
        if self._rows[stream] == rows:
            return
        if stream in self._chunk_writers:
            # Only the "shape" of each array's zarr.json changes. No chunk exists past the
            # written rows, so zarr's resize (which tries to delete each chunk outside the
            # new shape) is not needed.
            for name in self._arrays[stream]:
                _set_array_rows(self.path / stream / name, rows)
        else:
            for array in self._arrays[stream].values():
                array.resize((rows, *array.shape[1:]))
        self._rows[stream] = rows

    def _write(self, stream: str, start: int, n: int, data: tuple) -> None:
        spec = self.specs[stream]
        try:
            columns = _columns(spec, *data)
        except ValueError as exc:  # e.g. samples of different shapes
            raise ValueError(f"cannot stack the samples: {exc}") from exc
        for name, column in columns.items():
            expected = (n, *(spec.fields[name].shape if name != "t" else ()))
            if column.shape != expected:
                raise ValueError(f"field {name!r}: got samples of shape {column.shape[1:]}, expected {expected[1:]}")
        t = columns["t"]
        last = self._t_last[stream]
        if last is not None and t[0] < last:
            raise ValueError(f"time stamps go back across flushes ({t[0]!r} after {last!r})")
        stop = start + n
        arrays = self._arrays[stream]
        if self._rows[stream] < stop:  # (a) grow, a few chunks ahead (fewer metadata writes)
            chunk = spec.chunk_samples
            self._set_rows(stream, -(-(stop + _GROW_CHUNKS * chunk) // chunk) * chunk)
        chunk_writers = self._chunk_writers.get(stream)
        for name in (*spec.fields, "t"):  # (b) data, t last
            if chunk_writers is not None:
                chunk_writers[name].write(start, columns[name])
            else:
                arrays[name][start:stop] = columns[name]
        t_last = float(columns["t"][-1])
        _write_group_attrs(self.path / stream, {"committed_length": stop, "t_last": t_last})  # (c) publish
        self._committed[stream] = stop
        self._t_last[stream] = t_last


def _columns(spec: StreamSpec, kind: str, items: list, times: list[float]) -> dict[str, np.ndarray]:
    """Stack the pending payloads of one flush into one array per field, ``t`` included (writer thread)."""
    dtypes = {name: np.dtype(f.dtype) for name, f in spec.fields.items()}
    if kind == "batch":
        events = items[0] if len(items) == 1 else np.concatenate(items)
        t = events["t"]
        if t.size > 1 and np.any(t[1:] < t[:-1]):  # the caller checks each batch's ends only
            events = events[np.argsort(t, kind="stable")]
        columns = {"t": np.ascontiguousarray(events["t"], np.float64)}
        for name in spec.fields:
            columns[name] = np.ascontiguousarray(events[name], dtypes[name])
        return columns
    columns = {"t": np.asarray(times, np.float64)}
    if kind == "robot":
        for name in spec.fields:
            attr = PROPRIO_ATTRIBUTES[name]
            columns[name] = np.array([getattr(s, attr) for s in items], dtypes[name])
    elif kind == "frame":
        (name,) = spec.fields
        columns[name] = np.stack(items)
    else:
        for name in spec.fields:
            columns[name] = np.array([m[name] for m in items], dtypes[name])
    return columns


def _atomic_write_bytes(path: Path, data) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace`` (never torn)."""
    tmp = path.with_name(f"{path.name}.{uuid.uuid4().hex[:12]}.partial")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _set_array_rows(array_dir: Path, rows: int) -> None:
    """Replace shape[0] in a zarr v3 array's ``zarr.json`` (atomically)."""
    meta_path = array_dir / "zarr.json"
    doc = json.loads(meta_path.read_bytes())
    doc["shape"] = [rows, *doc["shape"][1:]]
    _atomic_write_bytes(meta_path, json.dumps(doc, indent=2).encode())


def _write_group_attrs(group_dir: Path, attributes: dict) -> None:
    """Replace a zarr v3 group's ``zarr.json`` (the whole document: a group has nothing else)."""
    doc = {"attributes": attributes, "zarr_format": 3, "node_type": "group"}
    _atomic_write_bytes(group_dir / "zarr.json", json.dumps(doc, allow_nan=False).encode())


class _ChunkWriter:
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
        self._fill = _fill_value(dtype)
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
        _atomic_write_bytes(path, encoded)


# --------------------------------------------------------------------- reader
class EpisodeReader:
    """Read one episode (implements :class:`~.episode_format.EpisodeSource`).

    Only committed samples are visible (see the module docstring); an episode
    still ``recording`` (live or crashed) reads up to its last flushed chunk.
    """

    def __init__(self, path: Path):
        self.path = path = Path(path)
        if not (path / "zarr.json").is_file():
            raise EpisodeError(f"no episode at {path}")
        try:
            root = _open_root(path, "r")
            attrs = root.attrs.asdict()
        except Exception as exc:  # noqa: BLE001
            raise EpisodeError(f"corrupt episode {path}: {type(exc).__name__}: {exc}") from exc
        if attrs.get("format") != FORMAT_NAME:
            raise EpisodeError(f"not a tactilab episode: {path} (format {attrs.get('format')!r})")
        if attrs.get("format_version", 0) > FORMAT_VERSION:
            raise EpisodeError(f"episode {path} has format version {attrs['format_version']}, newer than this reader")
        try:
            self.specs = {name: _spec_from_json(name, s) for name, s in attrs["streams"].items()}
        except (KeyError, TypeError, ValueError) as exc:
            raise EpisodeError(f"corrupt episode {path}: bad stream specs ({exc})") from exc
        self._root_attrs = attrs
        self._arrays: dict[str, dict[str, zarr.Array]] = {}
        self._counts: dict[str, int] = {}
        self._t_cache: dict[str, np.ndarray] = {}
        status = attrs.get("status", STATUS_RECORDING)
        stored_counts = attrs.get("frame_counts") or {}
        for name, spec in self.specs.items():
            try:
                group = root[name]
                arrays = {f: root[f"{name}/{f}"] for f in ("t", *spec.fields)}
                committed = int(group.attrs.get("committed_length", 0))
            except Exception as exc:  # noqa: BLE001
                raise EpisodeError(f"corrupt episode {path}: stream {name!r}: {type(exc).__name__}: {exc}") from exc
            n = min([committed, *(a.shape[0] for a in arrays.values())])
            if status == STATUS_COMPLETE and name in stored_counts:
                n = min(n, int(stored_counts[name]))
            self._arrays[name] = arrays
            if status != STATUS_COMPLETE and n:
                t = self._read_array(name, "t", arrays["t"], slice(0, n))
                n = _valid_prefix(t)
                self._t_cache[name] = t[:n]
            self._counts[name] = n
        self.status: str = status

    # ------------------------------------------------------------- EpisodeSource
    def streams(self) -> list[str]:
        return list(self.specs)

    @property
    def frame_counts(self) -> dict[str, int]:
        """Readable samples per stream."""
        return dict(self._counts)

    @property
    def attrs(self) -> dict:
        """User attrs + ``status``, ``frame_counts`` (readable) and ``rates_hz``."""
        out = {k: v for k, v in self._root_attrs.items() if k not in ("format", "format_version", "streams")}
        out["status"] = self.status
        out["frame_counts"] = self.frame_counts
        out["rates_hz"] = {name: spec.rate_hz for name, spec in self.specs.items()}
        return out

    def timestamps(self, stream: str) -> np.ndarray:
        t = self._t_cache.get(stream)
        if t is None:
            t = self.read(stream, "t")
            self._t_cache[stream] = t
        view = t.view()
        view.flags.writeable = False
        return view

    def fields(self, stream: str) -> list[str]:
        """Field names of ``stream`` (without ``t``)."""
        return list(self._spec(stream).fields)

    def read(self, stream: str, field: str, indices: np.ndarray | slice | None = None) -> np.ndarray:
        """Samples ``indices`` (None: all, a slice, or integer indices) of ``field`` (``t`` too)."""
        self._spec(stream)
        arrays = self._arrays[stream]
        if field not in arrays:
            raise KeyError(f"stream {stream!r} has no field {field!r} (fields: {list(arrays)})")
        array = arrays[field]
        n = self._counts[stream]
        if indices is None:
            return self._read_array(stream, field, array, slice(0, n))
        if isinstance(indices, slice):
            start, stop, step = indices.indices(n)
            if step == 1:
                return self._read_array(stream, field, array, slice(start, max(start, stop)))
            indices = np.arange(start, stop, step)
        idx = np.asarray(indices)
        if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
            raise TypeError(f"indices must be None, a slice or a 1-D integer array, got {idx.dtype} {idx.shape}")
        if idx.size == 0:
            return np.empty((0, *array.shape[1:]), array.dtype)
        idx = idx.astype(np.int64, copy=False)
        if idx.min() < 0 or idx.max() >= n:
            raise IndexError(f"stream {stream!r}: indices outside [0, {n})")
        increasing = bool(np.all(idx[1:] > idx[:-1]))
        if increasing:
            return self._read_array(stream, field, array, idx)
        unique, inverse = np.unique(idx, return_inverse=True)
        return self._read_array(stream, field, array, unique)[inverse]

    def _read_array(self, stream: str, field: str, array, selection) -> np.ndarray:
        try:
            if isinstance(selection, slice):
                if selection.stop <= selection.start:
                    return np.empty((0, *array.shape[1:]), array.dtype)
                return array[selection]
            return _read_sorted(array, selection)
        except Exception as exc:  # noqa: BLE001
            raise EpisodeError(
                f"episode {self.path}: cannot read {stream}/{field}: {type(exc).__name__}: {exc}"
            ) from exc

    def _spec(self, stream: str) -> StreamSpec:
        try:
            return self.specs[stream]
        except KeyError:
            raise KeyError(f"episode {self.path} has no stream {stream!r} (streams: {list(self.specs)})") from None


_READ_RUN_BYTES = 64 * 1024 * 1024
"""Most bytes :func:`_read_sorted` decodes in one zarr call."""


def _read_sorted(array, idx: np.ndarray) -> np.ndarray:
    """Rows ``idx`` (sorted, unique) of ``array``, decoding each touched chunk once.

    zarr's orthogonal selection decodes the same chunks but is several times
    slower. Here each run of consecutive touched chunks is one plain slice
    (zarr decodes its chunks concurrently), and the rows are picked in numpy.
    """
    if idx.size and idx[-1] - idx[0] + 1 == idx.size:
        return array[int(idx[0]) : int(idx[-1]) + 1]  # contiguous: one slice
    chunk = array.chunks[0]
    row_bytes = max(1, array.dtype.itemsize * int(np.prod(array.shape[1:], dtype=np.int64)))
    max_chunks = max(1, _READ_RUN_BYTES // (row_bytes * chunk))
    out = np.empty((idx.size, *array.shape[1:]), array.dtype)
    cid = idx // chunk
    # Split where the next touched chunk is not adjacent, or the run grows too long.
    starts = [0]
    first_chunk = cid[0]
    for i in np.flatnonzero(np.diff(cid)) + 1:
        if cid[i] != cid[i - 1] + 1 or cid[i] - first_chunk >= max_chunks:
            starts.append(int(i))
            first_chunk = cid[i]
    starts.append(idx.size)
    for a, b in zip(starts[:-1], starts[1:]):
        lo, hi = int(idx[a]), int(idx[b - 1]) + 1
        out[a:b] = array[lo:hi][idx[a:b] - lo]
    return out


# --------------------------------------------------------------------- recovery
def recover_episode(path: Path, *, force: bool = False) -> dict[str, int]:
    """Mark an episode whose recording died (status ``recording``) as ``incomplete``.

    Truncates every stream to its readable length (committed, with finite,
    non-decreasing ``t``), removes temporary files, and writes the corrected
    ``frame_counts`` and ``status="incomplete"`` last. Returns the frame counts;
    for an episode that is not ``recording`` it changes nothing (idempotent).
    Refuses (``EpisodeError``) while the recording process is still alive (a
    writer of this process, or its pid on this host), unless ``force``.
    """
    path = Path(path)
    reader = EpisodeReader(path)
    counts = reader.frame_counts
    if reader.status != STATUS_RECORDING:
        return counts
    if not force and _writer_alive(path, reader._root_attrs):
        writer = reader._root_attrs.get("writer")
        raise EpisodeError(f"episode {path} is still being recorded (writer {writer}); not recovering it")
    try:
        root = _open_root(path, "r+")
        t_last = {}
        for name, spec in reader.specs.items():
            n = counts[name]
            for f in ("t", *spec.fields):
                array = root[f"{name}/{f}"]
                if array.shape[0] != n:
                    array.resize((n, *array.shape[1:]))
            t = reader.timestamps(name)
            t_last[name] = float(t[-1]) if n else None
            root[name].update_attributes({"committed_length": n, "t_last": t_last[name]})
        for dirpath, _, files in os.walk(path):
            for fname in files:
                if fname.endswith(".partial"):
                    os.unlink(os.path.join(dirpath, fname))
        root.update_attributes(
            {"frame_counts": counts, "t_last": t_last, "status": STATUS_INCOMPLETE, "recovered": True}
        )
    except EpisodeError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise EpisodeError(f"cannot recover episode {path}: {type(exc).__name__}: {exc}") from exc
    return counts
