"""The e-stop latch on disk: a latched e-stop outlives the process until an operator resets it.

The file holds one fixed-size JSON record (padded with spaces to :data:`RECORD_BYTES`), rewritten
in place at offset 0 by one ``pwrite`` on a descriptor opened when the supervisor is built:
writing it is one system call into the page cache, which survives the process being killed,
and a reader sees the old record or the new one (a write this small is never torn by a kill).
Renaming a fresh file over the old one cost 0.8 ms median and up to 6 ms on a loaded 2-core
machine (a new inode and a journalled directory change per e-stop), and each of its four system
calls handed the GIL to the busy event loop; the in-place write is ~10 µs. It happens only
after the in-memory latch has flipped (the robot already holds). :meth:`LatchFile.sync`
(called off the stop path) makes it durable against a power cut as well.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

LATCH_FILE = "estop_latch.json"
RECORD_BYTES = 512
"""Size of the record: within one disk sector, and room for a reason of a few hundred characters."""


class LatchFile:
    """``<data_dir>/estop_latch.json``: ``{"latched": true, "reason": ..., "latched_at": unix_s}``, or
    ``{"latched": false}`` (or no file) when released. The server owns it: it keeps it open."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._fd: int | None = None
        self._lock = threading.Lock()  # two e-stops at once (stop channel, API port) each write a whole record

    @classmethod
    def in_data_dir(cls, data_dir: Path) -> "LatchFile":
        return cls(Path(data_dir) / LATCH_FILE)

    def read(self) -> dict | None:
        """The persisted latch, or None when released (a missing or unreadable file counts as latched
        only when it says so: an unreadable one is reported as latched, the safe reading)."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        try:
            data = json.loads(text)
        except ValueError:
            return {"latched": True, "reason": "e-stop latch file unreadable", "latched_at": None}
        return data if isinstance(data, dict) and data.get("latched") else None

    def prepare(self) -> None:
        """Open (create: released) the file now, so that an e-stop costs one write; errors are left to the e-stop."""
        try:
            self._descriptor()
        except OSError:
            pass

    def write_latched(self, reason: str) -> None:
        """Persist a latched e-stop (one in-place write; no fsync here, see :meth:`sync`)."""
        self._write({"latched": True, "reason": reason, "latched_at": time.time()})

    def clear(self) -> None:
        """The operator reset the e-stop."""
        self._write({"latched": False})
        self.sync()

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None

    def _write(self, record: dict) -> None:
        data = _encode(record)
        with self._lock:
            os.pwrite(self._descriptor(), data, 0)

    def _descriptor(self) -> int:
        """The open file (created released when absent; an existing record, latched or not, is kept)."""
        if self._fd is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            if os.fstat(fd).st_size == 0:
                os.pwrite(fd, _encode({"latched": False}), 0)
            self._fd = fd
        return self._fd

    def sync(self) -> None:
        """Flush the latch record and its folder entry to disk (slow: never on the stop path)."""
        try:
            with self._lock:
                fd = self._descriptor()
            os.fsync(fd)  # outside the lock: an e-stop never waits for a flush
            dir_fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except OSError:  # the folder went away (a test's temporary data): nothing left to make durable
            pass


def _encode(record: dict) -> bytes:
    """``record`` as JSON padded to exactly :data:`RECORD_BYTES` (a long reason is shortened to fit)."""
    data = json.dumps(record).encode()
    while len(data) > RECORD_BYTES and record.get("reason"):
        record = record | {"reason": record["reason"][: len(record["reason"]) // 2] + "…"}
        data = json.dumps(record).encode()
    return data.ljust(RECORD_BYTES)
