"""Turn an episode whose recording process died into an ``incomplete`` one (crash safety, step 5
of :mod:`.episode_store`), never while its writer may still be alive."""

from __future__ import annotations

import os
import socket
import threading
from pathlib import Path

from tactilab.policy.episodes.reader import EpisodeReader
from tactilab.policy.episodes.zarr_layout import STATUS_INCOMPLETE, STATUS_RECORDING, EpisodeError, open_root
from tactilab.robot.processes import pid_alive

LIVE_WRITERS: set[str] = set()
"""Episodes this process is recording now (their writer thread runs)."""
LIVE_LOCK = threading.Lock()


def live_key(path: Path) -> str:
    return os.path.realpath(path)


def writer_alive(path: Path, attrs: dict) -> bool:
    """Whether the process that records the episode may still be running (never recover those)."""
    with LIVE_LOCK:
        if live_key(path) in LIVE_WRITERS:
            return True
    writer = attrs.get("writer") or {}
    pid, host = writer.get("pid"), writer.get("host")
    if not isinstance(pid, int) or host != socket.gethostname() or pid == os.getpid():
        return False  # this process has no writer for it (or we cannot tell: another host)
    return pid_alive(pid)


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
    if not force and writer_alive(path, reader._root_attrs):
        writer = reader._root_attrs.get("writer")
        raise EpisodeError(f"episode {path} is still being recorded (writer {writer}); not recovering it")
    try:
        root = open_root(path, "r+")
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
        root.update_attributes({"frame_counts": counts, "t_last": t_last, "status": STATUS_INCOMPLETE, "recovered": True})
    except EpisodeError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise EpisodeError(f"cannot recover episode {path}: {type(exc).__name__}: {exc}") from exc
    return counts
