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

Modules: this one holds :class:`EpisodeWriter` and is the import point for the rest;
:mod:`.episode_zarr` the format constants and atomic file writes, :mod:`.episode_reader`
reading, :mod:`.episode_recovery` recovery and the registry of live writers.
"""

from __future__ import annotations

import json
import math
import os
import queue
import shutil
import socket
import threading
import uuid
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import ZstdCodec
from zarr.storage import LocalStore

from tactilab.policy.episodes.format import FieldSpec, StreamSpec
from tactilab.policy.episodes.reader import EpisodeReader
from tactilab.policy.episodes.recovery import LIVE_LOCK, LIVE_WRITERS, live_key, recover_episode
from tactilab.policy.episodes.zarr_layout import (
    FORMAT_NAME,
    FORMAT_VERSION,
    RESERVED_ATTRS,
    STATUS_COMPLETE,
    STATUS_DISCARDED,
    STATUS_INCOMPLETE,
    STATUS_RECORDING,
    ZSTD_LEVEL,
    ChunkWriter,
    EpisodeError,
    EpisodeWriteError,
    dir_bytes,
    fill_value,
    open_root,
    set_array_rows,
    spec_to_json,
    write_group_attrs,
)
from tactilab.robot.interfaces import RobotState, SensorFrame

__all__ = [
    "EpisodeReader",
    "EpisodeWriter",
    "EpisodeError",
    "EpisodeWriteError",
    "recover_episode",
    "STATUS_RECORDING",
    "STATUS_COMPLETE",
    "STATUS_INCOMPLETE",
    "STATUS_DISCARDED",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "RESERVED_ATTRS",
    "ZSTD_LEVEL",
]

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

        root = open_root(path, "r+")
        self._root = root
        # write_empty_chunks is run-time config (not stored): skip zarr's test of every chunk
        # against the fill value, which costs more than compressing it.
        self._arrays = {
            name: {f: root[f"{name}/{f}"].with_config({"write_empty_chunks": True}) for f in ("t", *spec.fields)}
            for name, spec in self.specs.items()
        }
        self._chunk_writers: dict[str, dict[str, ChunkWriter]] = {}
        for name, spec in self.specs.items():
            writers = {}
            for f, array in self._arrays[name].items():
                fspec = spec.fields.get(f, FieldSpec((), "float64"))
                dtype, shape = np.dtype(fspec.dtype), tuple(fspec.shape)
                if ChunkWriter.supports(array, spec.chunk_samples, shape, dtype):
                    writers[f] = ChunkWriter(array, path / name / f, spec.chunk_samples, shape, dtype)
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
        with LIVE_LOCK:
            LIVE_WRITERS.add(live_key(path))

    # ------------------------------------------------------------- creation
    def _create(self, path: Path, attrs: dict) -> None:
        tmp = path.with_name(f".{path.name}.creating-{uuid.uuid4().hex[:8]}")
        try:
            root_attrs = {
                **attrs,
                "format": FORMAT_NAME,
                "format_version": FORMAT_VERSION,
                "status": STATUS_RECORDING,
                "streams": {name: spec_to_json(spec) for name, spec in self.specs.items()},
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
                        fill_value=fill_value(dtype),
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
        return dir_bytes(self.path) if self.path.exists() else 0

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
                    raise ValueError(f"stream {stream!r}: time stamp {t_s!r} is not finite or goes back (last {buf.t_last!r})")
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
        with LIVE_LOCK:
            LIVE_WRITERS.discard(live_key(self.path))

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
            error = EpisodeWriteError(f"episode writer failed on stream {stream!r} of {self.path}: {type(exc).__name__}: {exc}")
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
                set_array_rows(self.path / stream / name, rows)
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
        write_group_attrs(self.path / stream, {"committed_length": stop, "t_last": t_last})  # (c) publish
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
