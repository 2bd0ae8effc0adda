"""What a training run writes for others to read while it runs: ``metrics.jsonl`` and ``status.json``.

Run folder layout (see :mod:`.trainer`)::

    config.json        the TrainConfig, the resolved preset, split, world size (written at start)
    normalizers.json   Normalizers.to_dict() of the train split
    metrics.jsonl      one JSON object per finished epoch, appended as the epoch ends
    status.json        {"state", "progress", "pid", "message", ...}, replaced atomically
    latest.pt          everything needed to resume, every epoch
    best.pt            EMA policy with the lowest test action error so far

``metrics.jsonl`` rows: ``epoch`` (1-based, epochs finished), ``step`` (optimiser steps
so far), ``train_loss``, ``test_loss``, ``test_action_mse_mm`` (mean squared position
error, mm²), ``test_action_err_mm`` (mean Euclidean position error, mm),
``test_action_err_deg`` (mean rotation angle between predicted and demonstrated
orientation, degrees), ``test_action_score`` (err_mm + err_deg, what ``best.pt`` is chosen
by), ``lr``, ``epoch_s``, ``samples_per_s``, ``eval_s``, ``best``, ``time``. Test fields are
null in epochs without evaluation.

Only standard library here: a dashboard process reads these files without torch.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any, BinaryIO, Callable

from tactilab.robot.processes import pid_alive


def counted(n: int, noun: str) -> str:
    """``"1 epoch"``, ``"3 epochs"``: a count with its noun in the right number (status messages)."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


STATES = ("starting", "running", "paused", "finished", "failed", "cancelled")
"""``paused``: stopped at the epoch the caller asked for (``train(until_epoch=…)``), resumable with the same schedule."""
METRICS_FILE = "metrics.jsonl"
STATUS_FILE = "status.json"
CANCEL_FILE = "CANCEL"
"""Creating ``<run_dir>/CANCEL`` asks a running job to stop after the current step (state ``cancelled``)."""


def atomic_write(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """Write ``path`` through ``write(file)`` on a temporary file in the same folder, fsync,
    ``os.replace`` and sync the folder: a kill at any moment leaves the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        try:  # the rename itself is durable once the folder is synced
            dfd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """:func:`atomic_write` of ``data``."""
    atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path: Path, payload: Any) -> None:
    atomic_write_bytes(path, (json.dumps(payload, indent=2, default=_json_default) + "\n").encode())


def _json_default(o):
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "item"):
        return o.item()
    if isinstance(o, (set, tuple)):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_json(path: Path, default: Any = None) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return default


# --- metrics.jsonl -----------------------------------------------------------------
def append_metrics(run_dir: Path, row: dict) -> None:
    """Append one epoch row (a single ``write`` of one line, then fsync)."""
    line = json.dumps(row, default=_json_default) + "\n"
    with open(Path(run_dir) / METRICS_FILE, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def read_metrics(run_dir: Path) -> list[dict]:
    """Rows of ``metrics.jsonl``; a torn last line (a writer killed mid-write) is skipped."""
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return []
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def truncate_metrics(run_dir: Path, last_epoch: int, last_row: dict | None = None) -> list[dict]:
    """Keep the rows of epochs ``<= last_epoch`` (one per epoch), rewritten atomically.

    Used on resume: epochs after the checkpoint are trained again, so their rows go; the
    checkpoint's own row (``last_row``) is put back if a kill landed between the checkpoint
    and the append.
    """
    by_epoch: dict[int, dict] = {}
    for row in read_metrics(run_dir):
        e = int(row.get("epoch", 0))
        if 1 <= e <= last_epoch:
            by_epoch[e] = row
    if last_row is not None and last_epoch >= 1 and last_epoch not in by_epoch:
        by_epoch[last_epoch] = last_row
    rows = [by_epoch[e] for e in sorted(by_epoch)]
    data = "".join(json.dumps(r, default=_json_default) + "\n" for r in rows).encode()
    atomic_write_bytes(Path(run_dir) / METRICS_FILE, data)
    return rows


# --- status.json -------------------------------------------------------------------
def write_status(run_dir: Path, state: str, progress: float, message: str = "", **extra) -> dict:
    if state not in STATES:
        raise ValueError(f"state must be one of {STATES}, got {state!r}")
    payload = {
        "state": state,
        "progress": round(min(max(float(progress), 0.0), 1.0), 6),
        "pid": os.getpid(),
        "message": message,
        "updated_at": time.time(),
        **extra,
    }
    atomic_write_json(Path(run_dir) / STATUS_FILE, payload)
    return payload


def read_status(run_dir: Path) -> dict | None:
    """``status.json``; a ``running`` job whose pid is gone is reported as ``state: "failed"``
    with ``message`` saying so (``stale: true``) — e.g. after a SIGKILL."""
    status = read_json(Path(run_dir) / STATUS_FILE)
    if status is None:
        return None
    if status.get("state") in ("starting", "running") and not pid_alive(status.get("pid")):
        status = {
            **status,
            "state": "failed",
            "stale": True,
            "message": f"process {status.get('pid')} is gone (killed?); resume with --resume",
        }
    return status


def request_cancel(run_dir: Path) -> None:
    """Ask the job of ``run_dir`` to stop (it checks for the file after every step)."""
    (Path(run_dir) / CANCEL_FILE).touch()
