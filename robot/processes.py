"""Helpers for processes: is one alive, end a worker with its parent."""

from __future__ import annotations

import os
import threading
import time


def pid_alive(pid) -> bool:
    """Whether process ``pid`` (on this host) still runs; a zombie (exited, not yet reaped) does not."""
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def exit_with_parent(parent_pid: int) -> None:
    """Call in a worker: end it when the process that started it dies (even by SIGKILL),
    instead of idling forever as an orphan on a queue nobody feeds."""

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
