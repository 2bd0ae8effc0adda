"""Studies started from the dashboard: ``tactilab study`` as a detached child process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tactilab.backend.errors import Gone, Invalid, NotFound
from tactilab.backend.naming import checked_name, is_safe_name
from tactilab.backend.study.lock import StudyRunning, running_holder
from tactilab.backend.study.plan import STUDY_PLANS
from tactilab.backend.study.stages import stage_keys

__all__ = ["StudyRunning", "StudyService"]


class StudyService:
    def __init__(self, data_dir: Path, database_url: str | None = None, sessions=None):
        self.data_dir = Path(data_dir)
        self.database_url = database_url
        self.sessions = sessions
        """The server's database sessions, for reports (the study process opens its own)."""
        self._procs: dict[str, subprocess.Popen] = {}

    def folder(self, name: str) -> Path:
        """The study's folder; Invalid unless ``name`` is a safe folder name."""
        return self.data_dir / "studies" / checked_name(name, "name")

    def start(self, plan: str, name: str | None = None, workers: int | None = None) -> dict:
        """Start (or resume) a study; ValueError for an unknown plan, StudyRunning if it runs."""
        if plan not in STUDY_PLANS:
            raise Invalid(f"plan must be one of {', '.join(STUDY_PLANS)}, got {plan!r}", field="plan")
        name = name or plan
        proc = self._procs.get(name)
        if proc is not None and proc.poll() is None:
            raise StudyRunning(f"study {name!r} is already running (pid {proc.pid})")
        folder = self.folder(name)
        holder = running_holder(folder)
        if holder is not None:  # e.g. started by `tactilab study` in a terminal
            raise StudyRunning(f"study {name!r} is already running ({holder})")
        folder.mkdir(parents=True, exist_ok=True)
        cmd = [
            sys.executable,
            "-m",
            "tactilab.app.cli",
            "study",
            "--plan",
            plan,
            "--name",
            name,
            "--data-dir",
            str(self.data_dir),
        ]
        if self.database_url:
            cmd += ["--database-url", self.database_url]
        if workers:
            cmd += ["--workers", str(workers)]
        with open(folder / "study.log", "ab") as log:
            self._procs[name] = subprocess.Popen(
                cmd,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
                env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"},
            )
        return self.get(name)

    def get(self, name: str) -> dict:
        folder = self.folder(name)
        state_path = folder / "study.json"
        if not folder.is_dir():
            raise NotFound(f"no study {name!r}")
        state = json.loads(state_path.read_text()) if state_path.exists() else {"stages": {}, "plan": {}}
        proc = self._procs.get(name)
        plan = _plan_as_run(state.get("plan", {}))
        order = {k: i for i, k in enumerate(stage_keys(plan))} if plan else {}
        stages = dict(sorted(state["stages"].items(), key=lambda kv: order.get(kv[0], len(order))))
        pending = [k for k, v in stages.items() if not v.get("done")]
        begun = sorted((k for k in pending if "started_at" in stages[k]), key=lambda k: stages[k]["started_at"])
        holder = running_holder(folder)
        return {
            "name": name,
            "plan": state.get("plan", {}).get("name"),
            "running": (proc is not None and proc.poll() is None) or holder is not None,
            "running_in": holder,
            "exit_code": None if proc is None else proc.poll(),
            "stages": {k: {"done": v.get("done", False), "minutes": v.get("minutes")} for k, v in stages.items()},
            "current": begun[-1] if begun else (pending[0] if pending else None),
        }

    def report(self, name: str) -> dict:
        """Fig 6.1–6.5 and Table 6.1 from the study's trials, beside the thesis numbers; NotFound for no such study."""
        from tactilab.backend.study.report import build_report

        info = self.get(name)
        plan = STUDY_PLANS.get(info["plan"] or "thesis", STUDY_PLANS["thesis"])
        try:
            return build_report(self.data_dir, self.sessions, plan, name)
        except FileNotFoundError as exc:  # a trial's arrays the report reads were deleted
            raise Gone(f"study {name!r}: a file its report needs was deleted ({exc.filename})") from exc

    def list(self) -> list[dict]:
        root = self.data_dir / "studies"
        return [self.get(p.name) for p in sorted(root.iterdir()) if p.is_dir() and is_safe_name(p.name)] if root.is_dir() else []


def _plan_as_run(recorded: dict):
    """The named plan with the seeds, epochs and seed screen the study recorded (a run from the command
    line may have changed them), so the page orders every stage it ran; None for an unknown plan."""
    import dataclasses

    plan = STUDY_PLANS.get(recorded.get("name"))
    if plan is None:
        return None
    changes = {k: recorded[k] for k in ("seeds", "train_epochs", "screen_candidates", "screen_epochs") if k in recorded}
    try:
        return dataclasses.replace(plan, **changes)
    except (TypeError, ValueError):
        return plan
