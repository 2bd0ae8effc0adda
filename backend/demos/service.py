"""Recording demonstrations from the dashboard: the recorder under the cell supervisor's activity slot."""

from __future__ import annotations

import shutil
import threading
from pathlib import Path

from sqlalchemy.orm import sessionmaker

from tactilab.backend.cell.supervisor import CellSupervisor
from tactilab.backend.demos.catalog import DemoSummary, list_demos, validate_dataset_name, validate_pose_label
from tactilab.backend.demos.recorder import DemoRequest, NoRecording, Recorder
from tactilab.backend.errors import Conflict, NotFound
from tactilab.backend.storage.models import DemoRow, DemoStatus


class UnknownDemo(NotFound):
    """No demo with that id (HTTP 404)."""


class DemoService:
    """Start a recording (it ends by itself when the expert is done, or on stop / e-stop)."""

    def __init__(self, supervisor: CellSupervisor, sessions: sessionmaker, data_dir: Path, realtime: bool = True):
        self.supervisor = supervisor
        self.sessions = sessions
        self.data_dir = Path(data_dir)
        self.recorder = Recorder(
            self.data_dir,
            sessions,
            supervisor.sim_config,
            realtime=realtime,
            on_cell=supervisor.show_cell,
            hardware=supervisor.hardware,
        )
        self._done = threading.Event()
        self._done.set()
        self.last: DemoSummary | None = None

    def start(self, request: DemoRequest) -> int:
        validate_dataset_name(request.dataset)
        validate_pose_label(request.coverage_mm, request.angle_deg)
        activity = self.supervisor.claim("recording", "demo (starting)", stop=self._stop_quietly)
        try:
            demo_id = self.recorder.start(request)
        except BaseException:
            self.supervisor.release(activity)
            raise
        activity.ref = f"demo {demo_id}"
        self._done.clear()

        def watch() -> None:
            try:
                while not self.recorder.finished(0.2):
                    active = self.recorder.active
                    if active is not None:
                        activity.progress.update(demo_id=demo_id, t_s=active["elapsed_s"])
                self.last = self.recorder.wait()
            except (NoRecording, RuntimeError):
                pass  # stopped / discarded by a request, or failed (the row says incomplete)
            finally:
                self._done.set()
                self.supervisor.release(activity)

        threading.Thread(target=watch, name=f"demo-watch-{demo_id}", daemon=True).start()
        return demo_id

    def _stop_quietly(self) -> None:
        try:
            self.recorder.stop()
        except NoRecording:
            pass

    def stop(self, outcome: str | None = None) -> DemoSummary:
        """End the running recording; ``outcome`` labels a kinesthetic one (hardware)."""
        summary = self.recorder.stop(outcome)
        self._done.wait(10.0)
        return summary

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._done.wait(timeout_s)

    @property
    def active(self) -> dict | None:
        return self.recorder.active

    def discard(self, demo_id: int) -> DemoSummary:
        """Discard demo ``demo_id``: the running recording, or a finished one (episode deleted, row kept)."""
        active = self.recorder.active
        if active is not None and active["demo_id"] == demo_id:
            summary = self.recorder.discard()
            self._done.wait(10.0)
            return summary
        with self.sessions() as session, session.begin():
            row = session.get(DemoRow, demo_id)
            if row is None:
                raise UnknownDemo(f"no demo {demo_id}")
            if row.status == DemoStatus.RECORDING.value:
                raise Conflict(f"demo {demo_id} is still being recorded by another process")
            shutil.rmtree(self.data_dir / row.episode_path, ignore_errors=True)
            row.status = DemoStatus.DISCARDED.value
            session.flush()
            return DemoSummary.of(row)

    def get(self, demo_id: int) -> DemoSummary:
        with self.sessions() as session:
            row = session.get(DemoRow, demo_id)
            if row is None:
                raise UnknownDemo(f"no demo {demo_id}")
            return DemoSummary.of(row)

    def list(self, dataset: str | None = None) -> list[DemoSummary]:
        return list_demos(self.sessions, dataset)

    def episode_path(self, demo_id: int) -> Path:
        with self.sessions() as session:
            row = session.get(DemoRow, demo_id)
            if row is None:
                raise UnknownDemo(f"no demo {demo_id}")
            return self.data_dir / row.episode_path
