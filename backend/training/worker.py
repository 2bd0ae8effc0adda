"""Training runs as background jobs (what the dashboard starts, watches and stops).

:func:`start_job` launches ``python -m tactilab.backend.training.worker --config-json …`` as a
detached child process (its own session: it outlives the caller's Ctrl-C) with stdout and
stderr in ``<run_dir>/train.log``; the job is :func:`tactilab.policy.train.trainer.train`.
The returned :class:`TrainJob` (or, from another process, just the run folder) is watched
through the files of :mod:`.runlog`::

    job = start_job(TrainConfig(dataset="thesis", sensors=("gelsight",), run_dir=...))
    job.status()      # {"state": "running", "progress": 0.31, "pid": ..., "message": "epoch 5/16 done, ..."}
    job.metrics()     # rows of metrics.jsonl so far
    job.cancel()      # stops after the current step: state "cancelled", resumable
    start_job(resume_config(job.run_dir), resume=True)   # continue a cancelled / killed job

A job killed hard (SIGKILL, power loss) leaves ``status.json`` saying ``running`` with a
pid that is gone; :func:`~.runlog.read_status` reports that as ``failed`` (``stale``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from tactilab.backend.errors import Conflict
from tactilab.policy.train import runlog


@dataclass
class TrainJob:
    run_dir: Path
    process: subprocess.Popen | None = None

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def status(self) -> dict | None:
        return runlog.read_status(self.run_dir)

    def metrics(self) -> list[dict]:
        return runlog.read_metrics(self.run_dir)

    def cancel(self) -> None:
        runlog.request_cancel(self.run_dir)

    def wait(self, timeout: float | None = None) -> int | None:
        return None if self.process is None else self.process.wait(timeout)

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None


def job_env(extra: dict | None = None) -> dict:
    """Environment of a job: this one, ``OMP_WAIT_POLICY=PASSIVE`` unless set, then ``extra``.

    Passive OpenMP waiting: a job shares the cores with the dashboard (and maybe a
    recording); spinning OpenMP threads that lose their core slow a 2-thread CPU run down
    several times (measured on the 2-core machine: cpu preset 9–20 samples/s spinning vs
    ~77 passive while other processes ran).
    """
    return {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE"), **(extra or {})}


def start_job(config, resume: bool = False, env: dict | None = None) -> TrainJob:
    """Start ``config`` (a :class:`TrainConfig`) in a background process; validates it first.

    A run folder is fixed here (``config.run_dir`` or its default) so the caller knows where
    to look before the child has started.
    """
    from tactilab.backend.training.demo_source import demos_for

    if config.run_dir is None:
        config.run_dir = str(config.default_run_dir())
    if not resume:
        demos_for(config)
        if (Path(config.run_dir) / "latest.pt").exists():
            raise Conflict(f"run folder {config.run_dir!r} already holds a run; resume it instead")
    run_dir = Path(config.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "tactilab.backend.training.worker", "--config-json", json.dumps(config.to_dict())]
    if resume:
        cmd.append("--resume")
    log = open(run_dir / "train.log", "ab")
    try:
        process = subprocess.Popen(
            cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=job_env(env),
        )
    finally:
        log.close()
    return TrainJob(run_dir, process)


def main(argv: list[str] | None = None) -> int:
    from tactilab.backend.training.demo_source import demos_for
    from tactilab.policy.train.trainer import TrainConfig, TrainingCancelled, train

    ap = argparse.ArgumentParser(description="run one training job (see tactilab.backend.training.worker)")
    ap.add_argument("--config-json", required=True)
    ap.add_argument("--resume", action="store_true")
    a = ap.parse_args(argv)
    import signal

    def _stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)
    config = TrainConfig.from_dict(json.loads(a.config_json))

    def progress(event: dict) -> None:
        if event["kind"] in ("start", "epoch"):
            print(json.dumps(event, default=str), flush=True)

    try:
        summary = train(config, progress, demos=demos_for(config), resume=a.resume)
    except (TrainingCancelled, KeyboardInterrupt) as exc:
        print(json.dumps({"state": "cancelled", "message": str(exc) or "interrupted"}), flush=True)
        return 130
    print(json.dumps({"state": "finished", **summary}, default=str), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
