"""The recorder service: start / stop / discard one demonstration at a time.

In the simulator the scripted expert drives the robot; on hardware the robot
goes into teaching mode and a person guides it (same calls). Metadata goes to
the database, streams into a crash-safe episode under the data folder.
"""

from __future__ import annotations

import os
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.orm import sessionmaker

from tactilab.backend.demos.catalog import DemoSummary, episode_relpath, get_or_create_dataset, validate_pose_label
from tactilab.backend.demos.sim_demonstration import DemoOutcome, record_sim_demonstration
from tactilab.backend.demos.teaching_demonstration import record_teaching_demonstration
from tactilab.backend.errors import Conflict
from tactilab.backend.storage.models import DemoRow, DemoStatus
from tactilab.robot.sim.cell import MatchPose, SimCellConfig, SimWorkCell


class RecordingInProgress(Conflict):
    """A second recording was requested while one is running (HTTP 409)."""


class NoRecording(Conflict):
    """stop/discard without an active recording."""


@dataclass(frozen=True)
class DemoRequest:
    """What to record: dataset, pose label (thesis classes), seed, note, optional plan slot."""

    dataset: str
    coverage_mm: float
    angle_deg: float
    seed: int | None = None
    note: str = ""
    plan_key: str | None = None


def create_demo_row(sessions: sessionmaker, request: DemoRequest, robot_backend: str = "sim") -> tuple[int, str, int]:
    """Validate the request and insert its ``recording`` row; returns (demo id, episode relpath, seed).

    Validation happens before anything is written, so a bad label leaves no trace.
    """
    validate_pose_label(request.coverage_mm, request.angle_deg)
    with sessions() as session, session.begin():
        dataset = get_or_create_dataset(session, request.dataset, robot_backend)
        row = DemoRow(
            dataset_id=dataset.id,
            coverage_class_mm=request.coverage_mm,
            angle_class_deg=request.angle_deg,
            seed=request.seed,
            operator_note=request.note,
            plan_key=request.plan_key,
            recorder_pid=os.getpid(),
            episode_path="",
            status=DemoStatus.RECORDING.value,
        )
        session.add(row)
        session.flush()
        row.episode_path = episode_relpath(request.dataset, row.id)
        if row.seed is None:
            row.seed = row.id
        return row.id, row.episode_path, row.seed


def finish_demo_row(sessions: sessionmaker, demo_id: int, outcome: DemoOutcome | None, status: DemoStatus) -> DemoSummary:
    """Store what the recording produced and its final status."""
    with sessions() as session, session.begin():
        row = session.get(DemoRow, demo_id)
        row.status = status.value
        if outcome is not None:
            row.outcome = outcome.outcome
            row.true_coverage_mm = outcome.true_coverage_mm
            row.true_angle_deg = outcome.true_angle_deg
            row.duration_s = outcome.duration_s
            row.frame_counts = outcome.frame_counts
            row.events = outcome.events
        return DemoSummary.of(row)


class Recorder:
    """Owns the one active recording. Thread-safe; the API and the CLI both use it."""

    def __init__(
        self,
        data_dir: Path,
        sessions: sessionmaker,
        sim_config: SimCellConfig | None = None,
        realtime: bool = True,
        on_cell=None,
        hardware=None,
    ):
        """``on_cell(cell)``: called when a recording's cell exists (the live views follow it).
        ``hardware``: a :class:`~tactilab.backend.cell.hardware_link.HardwareLink`; when given, demonstrations
        are kinesthetic (teaching mode on the real cell) instead of the simulator's expert."""
        self.on_cell = on_cell
        self.hardware = hardware
        self.data_dir = Path(data_dir)
        self.sessions = sessions
        self.sim_config = sim_config or SimCellConfig()
        self.realtime = realtime
        self._lock = threading.Lock()
        self._active: dict | None = None
        self.cell: SimWorkCell | None = None
        """The cell being recorded, for live views (None when idle)."""

    @property
    def active(self) -> dict | None:
        """``{"demo_id", "dataset", "elapsed_s"}`` of the running recording, or None."""
        with self._lock:
            if self._active is None:
                return None
            cell = self.cell
            if self.hardware is not None:
                elapsed = time.monotonic() - self._active["started"]
            else:
                elapsed = cell.time_s() if cell else 0.0
            return {**{k: v for k, v in self._active.items() if k in ("demo_id", "dataset")}, "elapsed_s": elapsed}

    def start(self, request: DemoRequest) -> int:
        """Begin recording; returns the demo id. :class:`RecordingInProgress` if one runs."""
        with self._lock:
            if self._active is not None:
                raise RecordingInProgress(
                    f"demo {self._active['demo_id']} of dataset {self._active['dataset']!r} is being recorded"
                )
            cell = self.hardware.connect() if self.hardware is not None else None
            backend = self.hardware.backend if self.hardware is not None else "sim"
            demo_id, relpath, seed = create_demo_row(self.sessions, request, robot_backend=backend)
            stop = threading.Event()
            state = {
                "demo_id": demo_id,
                "dataset": request.dataset,
                "stop": stop,
                "outcome": None,
                "error": None,
                "discard": False,
                "started": time.monotonic(),
                "cell": cell,
                "label": {},
            }
            thread = threading.Thread(
                target=self._run,
                args=(state, Path(self.data_dir) / relpath, MatchPose(request.coverage_mm, request.angle_deg), seed),
                name=f"recorder-{demo_id}",
                daemon=True,
            )
            state["thread"] = thread
            self._active = state
            thread.start()
            return demo_id

    def _run(self, state: dict, path: Path, pose: MatchPose, seed: int) -> None:
        def expose(cell: SimWorkCell) -> None:
            self.cell = cell
            if self.on_cell is not None:
                self.on_cell(cell)

        try:
            if state["cell"] is not None:
                state["outcome"] = record_teaching_demonstration(
                    path, pose, state["cell"], state["stop"], self.hardware.backend, outcome=state["label"]
                )
                return
            state["outcome"] = record_sim_demonstration(
                path, pose, seed, self.sim_config, stop=state["stop"], realtime=self.realtime, on_cell=expose
            )
        except BaseException as exc:  # surfaced by wait()
            state["error"] = exc

    def finished(self, timeout_s: float = 0.0) -> bool:
        """True once the active recording's thread has ended (or none is active); waits up to ``timeout_s``."""
        with self._lock:
            state = self._active
        if state is None:
            return True
        state["thread"].join(timeout_s)
        return not state["thread"].is_alive()

    def wait(self, timeout_s: float | None = None) -> DemoSummary:
        """Block until the active demonstration ends by itself, then finish it."""
        with self._lock:
            state = self._active
        if state is None:
            raise NoRecording("no recording is running")
        state["thread"].join(timeout_s)
        if state["thread"].is_alive():
            raise TimeoutError(f"demo {state['demo_id']} still recording after {timeout_s} s")
        return self._finish(state)

    def stop(self, outcome: str | None = None) -> DemoSummary:
        """End the recording now; the demo is kept (complete up to this moment).

        ``outcome``: the operator's label of a kinesthetic demonstration (e.g. ``"lit"``);
        the simulator classifies its own demonstrations and ignores it."""
        if outcome is not None:
            with self._lock:
                if self._active is not None:
                    self._active["label"]["outcome"] = outcome
        return self._end(discard=False)

    def discard(self) -> DemoSummary:
        """End the recording and delete its episode; the row stays, marked ``discarded``."""
        return self._end(discard=True)

    def _end(self, discard: bool) -> DemoSummary:
        with self._lock:
            state = self._active
        if state is None:
            raise NoRecording("no recording is running")
        state["stop"].set()
        state["thread"].join()
        state["discard"] = discard
        return self._finish(state)

    def _finish(self, state: dict) -> DemoSummary:
        with self._lock:
            if self._active is not state:  # finished by a concurrent caller
                return state["summary"]
            if state["discard"]:
                with self.sessions() as session:
                    relpath = session.get(DemoRow, state["demo_id"]).episode_path
                shutil.rmtree(self.data_dir / relpath, ignore_errors=True)
                summary = finish_demo_row(self.sessions, state["demo_id"], state["outcome"], DemoStatus.DISCARDED)
            elif state["error"] is not None:
                summary = finish_demo_row(self.sessions, state["demo_id"], None, DemoStatus.INCOMPLETE)
            else:
                summary = finish_demo_row(self.sessions, state["demo_id"], state["outcome"], DemoStatus.COMPLETE)
            state["summary"] = summary
            self._active = None
            self.cell = None
        if state["error"] is not None and not state["discard"]:
            raise RuntimeError(f"recording demo {state['demo_id']} failed: {state['error']}") from state["error"]
        return summary

    def record(self, request: DemoRequest) -> DemoSummary:
        """Record one whole demonstration (blocking)."""
        self.start(request)
        return self.wait()
