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

from tactilab.backend.errors import Conflict, Gone, Invalid, NotFound
from tactilab.backend.naming import checked_name
from tactilab.backend.storage.models import JobRow, PolicyRow, iso_utc
from tactilab.backend.training.policies import combo_label, register_policy


class UnknownJob(NotFound):
    """No job with that id (HTTP 404)."""


class JobService:
    def __init__(self, sessions: sessionmaker, data_dir: Path, database_url: str | None = None):
        self.sessions = sessions
        self.data_dir = Path(data_dir)
        self.database_url = database_url
        self._exports: dict[int, dict] = {}
        self._lock = threading.Lock()

    def start_training(
        self,
        dataset: str,
        sensors: list[str],
        preset: str = "cpu",
        epochs: int | None = None,
        max_steps: int | None = None,
        seed: int = 0,
        preset_overrides: dict | None = None,
    ) -> dict:
        """Validate and start a training job; Invalid / NotFound (no dataset) before anything runs.

        The dataset name is checked as a folder name: the run folder is named after it.
        """
        from tactilab.backend.training.worker import start_job
        from tactilab.policy.train.config import TrainConfig

        checked_name(dataset, "dataset")
        try:
            config = TrainConfig(
                dataset=dataset,
                sensors=tuple(sensors),
                preset=preset,
                epochs=epochs,
                max_steps=max_steps,
                seed=seed,
                preset_overrides=dict(preset_overrides or {}),
                data_dir=str(self.data_dir),
                database_url=self.database_url,
            )
        except TypeError as exc:  # e.g. a text where the preset has a number
            raise Invalid(f"preset_overrides: a value of the wrong type ({exc})", field="preset_overrides") from None
        except ValueError as exc:  # the training config's own checks, before any process starts
            raise Invalid(str(exc)) from None
        import dataclasses

        from tactilab.policy.model.presets import get_preset

        try:  # unknown preset / field → ValueError now, not in the child
            dataclasses.replace(get_preset(preset), **config.preset_overrides)
        except TypeError as exc:
            raise Invalid(f"preset_overrides: {exc}", field="preset_overrides") from None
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
        run_dir = self._run_folder(row)
        status = self.status(row.run_dir)
        if status and status.get("state") == "running":
            raise Conflict(f"job {job_id} is running")
        try:
            config = resume_config(run_dir)
        except ValueError as exc:  # no config.json: the run never started or its files were removed
            raise Gone(f"job {job_id}: {exc}") from None
        start_job(config, resume=True)
        return self.get(job_id)

    def cancel(self, job_id: int) -> dict:
        from tactilab.policy.train.runlog import request_cancel

        row = self._row(job_id)
        request_cancel(self._run_folder(row))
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

    @staticmethod
    def _run_folder(row: JobRow) -> Path:
        """The job's run folder; Gone if it was deleted."""
        run_dir = Path(row.run_dir)
        if not run_dir.is_dir():
            raise Gone(f"job {row.id}: its run folder {run_dir} was deleted")
        return run_dir

    def _job_dict(self, row: JobRow) -> dict:
        cfg = row.config or {}
        with self._lock:
            export = dict(self._exports.get(row.id, {}))
        return {
            "id": row.id,
            "kind": row.kind,
            "run_dir": row.run_dir,
            "dataset": cfg.get("dataset"),
            "sensors": cfg.get("sensors"),
            "combo": combo_label(cfg.get("sensors") or []),
            "preset": cfg.get("preset"),
            "status": self.status(row.run_dir) or {"state": "starting", "progress": 0.0},
            "policy_id": row.policy_id,
            "export": export or None,
            "created_at": iso_utc(row.created_at),
        }

    # --- export -------------------------------------------------------------------------------
    def export(self, job_id: int, name: str | None = None, wait: bool = False) -> dict:
        """Export the run's best checkpoint to ONNX and register it as a policy (in the background).

        The policy ``name`` (default ``<preset>-<sensors>-job<id>``, numbered if taken) is also its
        folder, ``<run>/exports/<name>``: each policy owns its folder, and an explicit name that a
        policy or folder already has is refused (Conflict) instead of overwriting files in use.
        """
        row = self._row(job_id)
        run_dir = self._run_folder(row)
        if name is not None:
            checked_name(name, "name")
        if not (run_dir / "best.pt").exists():
            raise Conflict(f"job {job_id} has no checkpoint yet")
        name, out_dir = self._export_target(row, name)
        with self._lock:
            if self._exports.get(job_id, {}).get("state") == "running":
                raise Conflict(f"job {job_id} is already being exported")
            state = self._exports[job_id] = {"state": "running", "message": "exporting"}

        def run() -> None:
            cmd = [sys.executable, "-m", "tactilab.app.cli", "export", str(run_dir), "--out", str(out_dir), "--json"]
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
            info = register_policy(
                self.sessions, summary["out_dir"], name=name, run_dir=run_dir, dataset=cfg.get("dataset"), metrics=metrics
            )
            with self.sessions() as session, session.begin():
                session.get(JobRow, job_id).policy_id = info.id
            state.update(state="finished", message=f"policy {info.id} ({info.name})", policy_id=info.id)

        thread = threading.Thread(target=run, name=f"export-{job_id}", daemon=True)
        thread.start()
        if wait:
            thread.join()
        return self.get(job_id)

    def _export_target(self, row: JobRow, name: str | None) -> tuple[str, Path]:
        """The policy name and export folder of a new export of ``row``; Conflict if an explicit name is taken."""
        cfg = row.config or {}
        exports = Path(row.run_dir) / "exports"
        if name is not None:
            if self._name_taken(name) or (exports / name).exists():
                raise Conflict(f"a policy or export folder named {name!r} exists; its files may be in use, choose another name")
            return name, exports / name
        base = f"{cfg.get('preset')}-{combo_label(cfg.get('sensors') or [])}-job{row.id}"
        for n in range(1, 10_000):
            candidate = base if n == 1 else f"{base}-v{n}"
            if not self._name_taken(candidate) and not (exports / candidate).exists():
                return candidate, exports / candidate
        raise Conflict(f"job {row.id} has too many exports; pass a name")

    def _name_taken(self, name: str) -> bool:
        with self.sessions() as session:
            return session.scalars(select(PolicyRow.id).where(PolicyRow.name == name)).first() is not None
