"""Training and export jobs the dashboard starts, watches, cancels and resumes.

Training runs as a detached process (:mod:`tactilab.backend.training.worker`); its live state
is the run folder's ``status.json`` / ``metrics.jsonl``, so a job outlives a server
restart and is still listed afterwards. Export runs ``tactilab export RUN --json`` as a
child process (torch stays out of the server) and registers the result as a policy.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from tactilab.backend.training.policies import combo_label, register_policy
from tactilab.backend.storage.models import JobRow, iso_utc


class UnknownJob(KeyError):
    """No job with that id (HTTP 404)."""


class JobService:
    def __init__(self, sessions: sessionmaker, data_dir: Path, database_url: str | None = None):
        self.sessions = sessions
        self.data_dir = Path(data_dir)
        self.database_url = database_url
        self._exports: dict[int, dict] = {}
        self._lock = threading.Lock()

    def start_training(self, dataset: str, sensors: list[str], preset: str = "cpu", epochs: int | None = None,
                       max_steps: int | None = None, seed: int = 0, preset_overrides: dict | None = None) -> dict:
        """Validate and start a training job; ValueError / KeyError (no dataset) before anything runs."""
        from tactilab.backend.training.worker import start_job
        from tactilab.policy.train.config import TrainConfig

        config = TrainConfig(dataset=dataset, sensors=tuple(sensors), preset=preset, epochs=epochs, max_steps=max_steps,
                             seed=seed, preset_overrides=dict(preset_overrides or {}), data_dir=str(self.data_dir),
                             database_url=self.database_url)
        import dataclasses

        from tactilab.policy.model.presets import get_preset

        try:  # unknown preset / field → ValueError now, not in the child
            dataclasses.replace(get_preset(preset), **config.preset_overrides)
        except TypeError as exc:
            raise ValueError(f"preset_overrides: {exc}") from None
        job = start_job(config)
        with self.sessions() as session, session.begin():
            row = JobRow(kind="train", run_dir=str(job.run_dir), config=config.to_dict())
            session.add(row)
            session.flush()
            return self._job_dict(row)

    def resume(self, job_id: int) -> dict:
        from tactilab.backend.training.worker import start_job
        from tactilab.policy.train.config import resume_config

        row = self._row(job_id)
        status = self.status(row.run_dir)
        if status and status.get("state") == "running":
            raise ValueError(f"job {job_id} is running")
        start_job(resume_config(row.run_dir), resume=True)
        return self.get(job_id)

    def cancel(self, job_id: int) -> dict:
        from tactilab.policy.train.runlog import request_cancel

        row = self._row(job_id)
        request_cancel(Path(row.run_dir))
        return self.get(job_id)

    @staticmethod
    def status(run_dir: str) -> dict | None:
        from tactilab.policy.train.runlog import read_status

        return read_status(Path(run_dir))

    def metrics(self, job_id: int) -> list[dict]:
        from tactilab.policy.train.runlog import read_metrics

        return read_metrics(Path(self._row(job_id).run_dir))

    def list(self) -> list[dict]:
        with self.sessions() as session:
            return [self._job_dict(r) for r in session.scalars(select(JobRow).order_by(JobRow.id.desc()))]

    def get(self, job_id: int) -> dict:
        return self._job_dict(self._row(job_id))

    def _row(self, job_id: int) -> JobRow:
        with self.sessions() as session:
            row = session.get(JobRow, job_id)
            if row is None:
                raise UnknownJob(f"no job {job_id}")
            return row

    def _job_dict(self, row: JobRow) -> dict:
        cfg = row.config or {}
        with self._lock:
            export = dict(self._exports.get(row.id, {}))
        return {
            "id": row.id, "kind": row.kind, "run_dir": row.run_dir, "dataset": cfg.get("dataset"),
            "sensors": cfg.get("sensors"), "combo": combo_label(cfg.get("sensors") or []), "preset": cfg.get("preset"),
            "status": self.status(row.run_dir) or {"state": "starting", "progress": 0.0},
            "policy_id": row.policy_id, "export": export or None, "created_at": iso_utc(row.created_at),
        }

    # --- export -------------------------------------------------------------------------------
    def export(self, job_id: int, name: str | None = None, wait: bool = False) -> dict:
        """Export the run's best checkpoint to ONNX and register it as a policy (in the background)."""
        row = self._row(job_id)
        run_dir = Path(row.run_dir)
        if not (run_dir / "best.pt").exists():
            raise ValueError(f"job {job_id} has no checkpoint yet")
        with self._lock:
            if self._exports.get(job_id, {}).get("state") == "running":
                raise ValueError(f"job {job_id} is already being exported")
            state = self._exports[job_id] = {"state": "running", "message": "exporting"}

        def run() -> None:
            cmd = [sys.executable, "-m", "tactilab.app.cli", "export", str(run_dir), "--json"]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                state.update(state="failed", message=(proc.stderr.strip().splitlines() or ["export failed"])[-1])
                return
            summary = json.loads(proc.stdout.strip().splitlines()[-1])
            cfg = row.config or {}
            metrics = {}
            try:
                from tactilab.policy.train.runlog import read_metrics

                best = [m for m in read_metrics(run_dir) if m.get("best")]
                metrics = {k: best[-1].get(k) for k in ("epoch", "test_action_err_mm", "test_action_err_deg")} if best else {}
            except Exception:  # metrics are informative only
                pass
            info = register_policy(self.sessions, summary["out_dir"], name=name or f"{cfg.get('preset')}-{combo_label(summary['sensors'])}-job{job_id}",
                                   run_dir=run_dir, dataset=cfg.get("dataset"), metrics=metrics)
            with self.sessions() as session, session.begin():
                session.get(JobRow, job_id).policy_id = info.id
            state.update(state="finished", message=f"policy {info.id} ({info.name})", policy_id=info.id)

        thread = threading.Thread(target=run, name=f"export-{job_id}", daemon=True)
        thread.start()
        if wait:
            thread.join()
        return self.get(job_id)
