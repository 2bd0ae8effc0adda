"""The cell supervisor: the one owner of the work cell and of "what is running now".

Exactly one activity at a time — ``recording``, ``trial`` or ``campaign`` (``idle`` when
none). A service claims the robot with :meth:`CellSupervisor.claim`; a second claim raises
:class:`ActivityConflict` (HTTP 409) naming what runs. The supervisor also knows the cell the
live views show (:attr:`CellSupervisor.live`) and carries the e-stop.

E-stop: :meth:`CellSupervisor.estop` puts the robot of the live cell into ``STOPPED`` (it
holds its pose from the next control tick: :meth:`SimRobot.estop`) before anything else,
flips the in-memory latch, persists it (:class:`~.latch.LatchFile`), and only then asks the
running activity to end — on a thread of its own, because ending a recording joins threads
and writes the database, which must never hold up the caller (the server's event loop).
The robot stays stopped until :meth:`reset`, also across a restart: a persisted latch is
restored when the supervisor is built. Because the call only flips memory and rewrites one
small file, it works while inference is stuck or a training job loads the cores.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from tactilab.backend.cell.hardware_link import HardwareLink, HardwareSource
from tactilab.backend.cell.latch import LatchFile
from tactilab.backend.errors import Conflict
from tactilab.backend.views.live_sources import CellSource, LiveSource
from tactilab.robot.interfaces import WorkCell
from tactilab.robot.sim.cell import SimCellConfig, SimWorkCell


class ActivityConflict(Conflict):
    """The robot is busy; ``running`` describes the activity (for the 409 body)."""

    def __init__(self, running: dict):
        ref = running.get("ref") or running["kind"]
        super().__init__(
            f"the robot is busy: {ref}" if ref.startswith(running["kind"]) else f"the robot is busy: {running['kind']} {ref}",
            running=running,
        )
        self.running = running


class EStopped(Conflict):
    """The e-stop is latched; reset it before starting anything."""


@dataclass
class Activity:
    kind: str
    ref: str = ""
    """What it is about, e.g. ``"demo 12"`` or ``"trial 40"``."""
    stop: Callable[[], None] | None = None
    """Asks the activity to end (e-stop, cancel)."""
    started_at: float = field(default_factory=time.time)
    progress: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"kind": self.kind, "ref": self.ref, "started_at": self.started_at, "progress": dict(self.progress)}


class CellSupervisor:
    """Owns the activity slot, the live source and the e-stop. Thread-safe.

    ``idle_cell``: keep a simulated cell at home stepping in real time while idle so the
    live page shows the sensors (off in tests that do not need it).
    ``hardware``: the link to a real cell; when given, activities run on it (no idle cell,
    the live views always show it).
    ``latch_file``: where the e-stop latch is persisted; a latch found there is restored.
    """

    def __init__(
        self,
        sim_config: SimCellConfig | None = None,
        idle_cell: bool = True,
        hardware: HardwareLink | None = None,
        latch_file: LatchFile | None = None,
    ):
        self.sim_config = sim_config or SimCellConfig()
        self.hardware = hardware
        self._lock = threading.Lock()
        self._activity: Activity | None = None
        self.latch_file = latch_file
        restored = latch_file.read() if latch_file is not None else None
        if latch_file is not None:
            latch_file.prepare()  # opened now: an e-stop then costs one write
        self._estop_reason: str | None = (
            None if restored is None else f"{restored.get('reason') or 'e-stop'} (latched before a restart)"
        )
        self.latch_restored = restored is not None
        """True when the latch came from the file written by an earlier process."""
        self._live: LiveSource | None = None
        self._idle_enabled = idle_cell
        self._idle_stop = threading.Event()
        self._idle_thread: threading.Thread | None = None
        self.estop_count = 0
        self.on_show: Callable[[LiveSource | None], None] | None = None
        """Called when the live source changes (the 3D view follows the cell)."""

    # --- activity ---------------------------------------------------------------------------
    @property
    def activity(self) -> dict | None:
        with self._lock:
            return None if self._activity is None else self._activity.as_dict()

    def claim(self, kind: str, ref: str = "", stop: Callable[[], None] | None = None) -> Activity:
        """Take the robot for ``kind``; raises :class:`ActivityConflict` or :class:`EStopped`."""
        with self._lock:
            if self._estop_reason is not None:
                raise EStopped(f"e-stop is latched ({self._estop_reason}); POST /api/robot/reset first")
            if self._activity is not None:
                raise ActivityConflict(self._activity.as_dict())
            self._activity = Activity(kind, ref, stop)
        if self.hardware is not None:
            try:
                self.hardware_cell()
            except BaseException:
                with self._lock:
                    self._activity = None
                raise
        self._stop_idle()
        return self._activity

    @property
    def on_hardware(self) -> bool:
        """True when activities run on a real cell rather than in the simulator."""
        return self.hardware is not None

    def hardware_cell(self) -> WorkCell:
        """The connected real cell (connecting now if needed, and shown live); HardwareUnavailable otherwise."""
        cell = self.hardware.connect()
        live = self._live
        if not (isinstance(live, HardwareSource) and live.cell is cell):
            self.show(HardwareSource(cell))
        return cell

    def release(self, activity: Activity) -> None:
        """Give the robot back (only the holder's release counts)."""
        with self._lock:
            if self._activity is not activity:
                return
            self._activity = None
        self._start_idle()

    # --- live source -----------------------------------------------------------------------
    @property
    def live(self) -> LiveSource | None:
        return self._live

    def show(self, source: LiveSource | None) -> None:
        """Make ``source`` what the live views show (a cell being stepped, a worker's feed)."""
        self._live = source
        if self._estop_reason is not None and source is not None:
            source.estop(self._estop_reason)
        if self.on_show is not None:
            self.on_show(source)

    def show_cell(self, cell: SimWorkCell) -> None:
        self.show(CellSource(cell))

    # --- e-stop ----------------------------------------------------------------------------
    def estop(self, reason: str = "operator e-stop") -> dict:
        """Stop motion now and end the running activity; latched until :meth:`reset`.

        Returns once the robot holds and the latch is set and persisted; the activity ends
        moments later on its own thread (:meth:`latch`, :meth:`end_activity_soon`)."""
        activity = self.latch(reason)
        self.end_activity_soon(activity)
        return self.status()

    def latch(self, reason: str) -> Activity | None:
        """The part of the e-stop nothing may delay: robot to ``STOPPED``, latch set, latch file
        record rewritten in place. Memory and one small write only; returns the activity to end."""
        live = self._live
        driver_error: Exception | None = None
        if live is not None:
            try:
                live.estop(reason)  # first: the robot holds from the next tick
            except Exception as exc:  # a failing driver must not leave the cell unlatched: latch, then report it
                driver_error = exc
        with self._lock:
            self._estop_reason = reason
            self.estop_count += 1
            activity = self._activity
        if self.latch_file is not None:
            try:
                self.latch_file.write_latched(reason)
            except OSError:  # a full or read-only disk must not undo the stop; the latch holds in memory
                pass
        if driver_error is not None:
            self.end_activity_soon(activity)  # the caller gets the error instead of the activity to end
            raise driver_error
        return activity

    def end_activity_soon(self, activity: Activity | None) -> None:
        """Ask ``activity`` to end and make the latch durable, on a short-lived thread of its own."""

        def finish() -> None:
            if activity is not None and activity.stop is not None:
                activity.stop()
            if self.latch_file is not None:
                self.latch_file.sync()

        threading.Thread(target=finish, name="estop-finish", daemon=True).start()

    def reset(self) -> dict:
        """Clear the e-stop (the robot comes back in impedance mode holding its pose)."""
        with self._lock:
            self._estop_reason = None
            self.latch_restored = False
        if self.latch_file is not None:
            self.latch_file.clear()
        live = self._live
        if live is not None:
            live.reset()
        return self.status()

    @property
    def estopped(self) -> bool:
        return self._estop_reason is not None

    def status(self) -> dict:
        live = self._live
        return {
            "activity": self.activity,
            "estop": {
                "latched": self._estop_reason is not None,
                "reason": self._estop_reason,
                "count": self.estop_count,
                "restored": self.latch_restored,
            },
            "robot": live.state() if live is not None else None,
            "hardware": self.hardware.status() if self.hardware is not None else None,
        }

    # --- idle cell -------------------------------------------------------------------------
    def start(self) -> None:
        """Connect the real cell (a failure is kept and shown, not raised) or start the idle cell."""
        if self.hardware is not None:
            if self.hardware.try_connect() is not None:
                self.hardware_cell()
            return
        self._start_idle()

    def close(self) -> None:
        with self._lock:
            activity = self._activity
        if activity is not None and activity.stop is not None:
            activity.stop()
        self._stop_idle()
        if self.hardware is not None:
            self.hardware.close()

    def _start_idle(self) -> None:
        if (
            self.hardware is not None
            or not self._idle_enabled
            or (self._idle_thread is not None and self._idle_thread.is_alive())
        ):
            return
        self._idle_stop.clear()
        self._idle_thread = threading.Thread(target=self._idle_loop, name="idle-cell", daemon=True)
        self._idle_thread.start()

    def _stop_idle(self) -> None:
        self._idle_stop.set()
        thread = self._idle_thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(5.0)
        self._idle_thread = None

    def _idle_loop(self) -> None:
        cell = SimWorkCell(self.sim_config, grasp_error=False)
        self.show_cell(cell)
        started = time.perf_counter()
        while not self._idle_stop.is_set():
            for _ in range(20):
                cell.step()
            ahead = cell.time_s() - (time.perf_counter() - started)
            if ahead > 0:
                self._idle_stop.wait(ahead)
