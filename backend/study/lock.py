"""One process at a time works on a study: an exclusive ``flock`` on ``<study>/study.lock``.

Two runs of one study would run the same stage twice and write the same trials twice. The
kernel drops the lock when its process dies, SIGKILL included, so a killed study is never
left looking busy and resumes at once.
"""

from __future__ import annotations

import fcntl
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from tactilab.backend.errors import Conflict

LOCK_NAME = "study.lock"


class StudyRunning(Conflict):
    """That study is already running in another process (HTTP 409; the CLI exits 3)."""


def _holder(handle) -> str:
    handle.seek(0)
    pid = handle.read().strip()
    return f"pid {pid}" if pid else "another process"


@contextmanager
def study_lock(folder: Path, name: str) -> Iterator[None]:
    """Hold the study's lock for the block; StudyRunning (naming the holder's pid) if it is held."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / LOCK_NAME, "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StudyRunning(f"study {name!r} is already running ({_holder(handle)})") from None
        try:
            handle.truncate(0)
            handle.write(str(os.getpid()))
            handle.flush()
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def running_holder(folder: Path) -> str | None:
    """Who holds the study's lock (``"pid 123"``), or None when no process works on it."""
    path = Path(folder) / LOCK_NAME
    if not path.exists():
        return None
    with open(path, "r") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _holder(handle)
        fcntl.flock(handle, fcntl.LOCK_UN)
        return None
