"""Read an episode: only committed samples, cut where ``t`` stops being valid (see :mod:`.episode_store`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from tactilab.policy.episodes.format import StreamSpec
from tactilab.policy.episodes.zarr_layout import (
    FORMAT_NAME,
    FORMAT_VERSION,
    STATUS_COMPLETE,
    STATUS_RECORDING,
    EpisodeError,
    open_root,
    spec_from_json,
    valid_prefix,
)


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
            root = open_root(path, "r")
            attrs = root.attrs.asdict()
        except Exception as exc:  # noqa: BLE001
            raise EpisodeError(f"corrupt episode {path}: {type(exc).__name__}: {exc}") from exc
        if attrs.get("format") != FORMAT_NAME:
            raise EpisodeError(f"not a tactilab episode: {path} (format {attrs.get('format')!r})")
        if attrs.get("format_version", 0) > FORMAT_VERSION:
            raise EpisodeError(f"episode {path} has format version {attrs['format_version']}, newer than this reader")
        try:
            self.specs = {name: spec_from_json(name, s) for name, s in attrs["streams"].items()}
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
                n = valid_prefix(t)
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
            raise EpisodeError(f"episode {self.path}: cannot read {stream}/{field}: {type(exc).__name__}: {exc}") from exc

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
