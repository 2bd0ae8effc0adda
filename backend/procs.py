"""Helpers for worker processes."""

from __future__ import annotations

import os
import threading
import time


def exit_with_parent(parent_pid: int) -> None:
    """Call in a worker: end it when the process that started it dies (even by SIGKILL),
    instead of idling forever as an orphan on a queue nobody feeds."""

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
