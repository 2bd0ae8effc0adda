"""The e-stop latch on disk: a latched e-stop outlives the process until an operator resets it.

The file is written only after the in-memory latch has flipped (the robot already holds), by
writing a temporary file and renaming it over the old one, so a reader sees the old latch or
the new one, never half of either. The rename reaches the page cache at once, which survives
the process being killed; :meth:`LatchFile.sync` (called off the stop path) makes it durable
against a power cut as well.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

LATCH_FILE = "estop_latch.json"


class LatchFile:
    """``<data_dir>/estop_latch.json``: ``{"latched": true, "reason": ..., "latched_at": unix_s}`` or absent."""

    def __init__(self, path: Path):
        self.path = Path(path)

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

    def write_latched(self, reason: str) -> None:
        """Persist a latched e-stop (atomic rename; no fsync here, see :meth:`sync`)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps({"latched": True, "reason": reason, "latched_at": time.time()}))
        os.replace(tmp, self.path)

    def clear(self) -> None:
        """The operator reset the e-stop."""
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        self.sync()

    def sync(self) -> None:
        """Flush the latch file and its folder entry to disk (slow: never on the stop path)."""
        try:
            if self.path.exists():
                fd = os.open(self.path, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
            dir_fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except OSError:  # the folder went away (a test's temporary data): nothing left to make durable
            pass
