"""Live 3D view of the work cell in the browser (viser), following a :class:`SimWorkCell`.

The view owns a viser server and one update thread. The cell is stepped by
another thread; the view only reads it (``q`` is rebound every tick, so one
read gives a consistent array) and runs its own forward kinematics, so the
drawn arm, match and force arrow always belong to the same ``q``. All viser
calls happen on the update thread (or in :meth:`LiveView.start`), so the API
methods below only hand data over under a short lock.

Usage::

    view = LiveView(host="127.0.0.1", port=8080).start()
    view.attach(cell)            # follow a running SimWorkCell
    view.set_predicted(chunk)    # (N, 3) TCP positions of the policy's chunk
    print(view.port, view.stats)
    view.stop()
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time

import numpy as np
import pinocchio as pin
import viser

from tactilab.backend.views import viser_scene as scene
from tactilab.robot.sim.arm import load_panda, solve_ik
from tactilab.robot.sim.cell import HOME_SEED_Q, SimCellConfig, hand_rotation
from tactilab.robot.sim.sensor_scene import GraspGeometry, PlateGeometry

log = logging.getLogger(__name__)

TRACE_MIN_STEP_M = 0.001
"""The executed trace gets a new point only after the TCP moved this far."""
TRACE_MAX_POINTS = 2000
TRACE_PUSH_PERIOD_S = 0.1
"""The growing trace is resent at most this often: it is the only large per-update message."""
CATCH_UP_S = 0.25
"""Longest stall of the update thread that is made up for with extra updates."""
NOMINAL_COVERAGE_M = 0.014
"""Match drawn when no cell is attached: the Middle coverage class at 0°."""


class _Kinematics:
    """Own pinocchio data for one model: never shares ``pin.Data`` with the stepping thread."""

    def __init__(self, model: pin.Model, visual: pin.GeometryModel, tcp_frame: int):
        self.model, self.visual, self.tcp_frame = model, visual, tcp_frame
        self.data = model.createData()
        self.gdata = pin.GeometryData(visual)

    def update(self, q: np.ndarray) -> None:
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateGeometryPlacements(self.model, self.data, self.visual, self.gdata)
        pin.updateFramePlacement(self.model, self.data, self.tcp_frame)

    @property
    def tcp(self) -> pin.SE3:
        return self.data.oMf[self.tcp_frame]


class _Playback:
    def __init__(self, t_s: np.ndarray, q: np.ndarray, speed: float):
        self.t_s, self.q, self.speed = t_s - t_s[0], q, speed
        self.start = time.monotonic()

    def elapsed_s(self, now: float) -> float:
        return (now - self.start) * self.speed

    def q_at(self, now: float) -> np.ndarray:
        s = self.elapsed_s(now)
        i = int(np.searchsorted(self.t_s, s, side="right"))
        if i <= 0:
            return self.q[0]
        if i >= len(self.t_s):
            return self.q[-1]
        t0, t1 = self.t_s[i - 1], self.t_s[i]
        a = (s - t0) / (t1 - t0) if t1 > t0 else 1.0
        return self.q[i - 1] + a * (self.q[i] - self.q[i - 1])


class LiveView:
    """Browser 3D view of the work cell: Panda, plate, strip, match, force, flame and paths.

    ``rate_hz`` is the minimum update rate: the loop is scheduled 5 % faster
    so that timer jitter on a loaded machine never pulls it below.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate_hz: float = 30.0,
        plate: PlateGeometry | None = None,
        grasp: GraspGeometry | None = None,
    ):
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        self.host = host
        self.requested_port = port
        self.rate_hz = rate_hz
        config = SimCellConfig()
        self._plate = plate or config.plate
        self._grasp = grasp or config.grasp
        self._home_config = config
        self._server: viser.ViserServer | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._cell = None
        self._cell_kin: _Kinematics | None = None
        self._trace_cell = True
        self._playback: _Playback | None = None
        self._pending_predicted: np.ndarray | None = None
        self._trace: collections.deque = collections.deque(maxlen=TRACE_MAX_POINTS)
        self._trace_dirty = False
        self._last_trace_push = 0.0
        self._last_q: np.ndarray | None = None
        self._updates = 0
        self._errors = 0
        self._last_error = ""
        self._stamps: collections.deque = collections.deque(maxlen=max(8, int(4 * rate_hz)))
        self._wall_ms: collections.deque = collections.deque(maxlen=max(8, int(2 * rate_hz)))
        self._cpu_ms: collections.deque = collections.deque(maxlen=max(8, int(2 * rate_hz)))

    # --- lifecycle ----------------------------------------------------------
    def start(self) -> "LiveView":
        """Start the viser server bound to ``host`` and the update thread; returns ``self``.

        viser silently moves to the next free port when ``port`` is taken: read :attr:`port`.
        """
        if self._server is not None:
            raise RuntimeError("LiveView already started")
        model, visual, tcp = load_panda(self._home_config.arm)
        self._home_kin = _Kinematics(model, visual, tcp)
        c = self._home_config
        self._home_q = solve_ik(
            model, tcp, np.array(c.home_position_m), hand_rotation(math.radians(c.home_pitch_deg)), HOME_SEED_Q
        )
        server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=False)
        try:
            if server.get_port() != self.requested_port and self.requested_port != 0:
                log.warning("viser port %d was taken; serving on %d", self.requested_port, server.get_port())
            scene.add_cell(server, self._plate)
            self._links = scene.add_robot(server, visual)
            # The base mesh never moves: skipping it saves two of viser's (costly) pose checks.
            self._link_moves = [g.parentJoint != 0 for g in visual.geometryObjects]
            self._match = scene.add_match(server, self._grasp)
            self._predicted = scene.add_polyline(server, "/paths/predicted", scene.PREDICTED_COLOR)
            self._executed = scene.add_polyline(server, "/paths/executed", scene.EXECUTED_COLOR)
        except BaseException:
            server.stop()
            raise
        self._server = server
        self._last_q = None
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="tactilab-liveview", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the update thread and the viser server (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> "LiveView":
        return self.start() if self._server is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def port(self) -> int:
        """The port actually served (may differ from the requested one); the requested one before start."""
        return self._server.get_port() if self._server is not None else self.requested_port

    @property
    def bound_host(self) -> str | None:
        """The address the running server is bound to, None when stopped."""
        return self._server.get_host() if self._server is not None else None

    @property
    def url(self) -> str:
        """Address of the page, e.g. for an iframe: ``http://host:port/``."""
        return f"http://{self.host}:{self.port}/"

    # --- what is shown ------------------------------------------------------
    def attach(self, cell, trace_executed: bool = True) -> None:
        """Follow a :class:`SimWorkCell` (read only). ``trace_executed`` draws its TCP path as the executed line."""
        kin = _Kinematics(cell.model, cell.visual_model, cell.tcp_frame)
        with self._lock:
            self._cell, self._cell_kin, self._trace_cell = cell, kin, trace_executed
            self._trace.clear()
            self._trace_dirty = True

    def follow_robot(self, robot, trace_executed: bool = True) -> None:
        """Follow a real robot (the :class:`~tactilab.robot.interfaces.Robot` interface): its measured
        joints drive the drawn arm; the match, which hardware cannot see, is drawn at its nominal pose."""
        kin = _Kinematics(*load_panda(self._home_config.arm))
        with self._lock:
            self._cell, self._cell_kin, self._trace_cell = _RobotJoints(robot), kin, trace_executed
            self._trace.clear()
            self._trace_dirty = True

    def detach(self) -> None:
        """Stop following the cell; the robot goes back to the home configuration."""
        with self._lock:
            self._cell = self._cell_kin = None

    def set_predicted(self, points_xyz: np.ndarray) -> None:
        """Show the predicted action chunk: (N, 3) TCP positions in the world (m). N < 2 hides it."""
        points = scene.as_points(points_xyz)
        with self._lock:
            self._pending_predicted = points

    def set_executed(self, points_xyz: np.ndarray) -> None:
        """Replace the executed path: (N, 3) positions in the world (m), at most the last 2000 kept."""
        points = scene.as_points(points_xyz)
        with self._lock:
            self._trace.clear()
            self._trace.extend(points)
            self._trace_dirty = True

    def append_executed(self, point_xyz: np.ndarray) -> None:
        """Append one (3,) position (m) to the executed path."""
        point = scene.as_points(np.reshape(point_xyz, (1, 3)))[0]
        with self._lock:
            self._trace.append(point)
            self._trace_dirty = True

    def clear_paths(self) -> None:
        """Hide the predicted and the executed path."""
        self.set_predicted(np.zeros((0, 3)))
        self.set_executed(np.zeros((0, 3)))

    def play_joint_trajectory(self, t_s: np.ndarray, q: np.ndarray, speed: float = 1.0, show_path: bool = True) -> None:
        """Replay a recorded joint path: ``t_s`` (N,) in s (increasing), ``q`` (N, 7) in rad.

        Plays in real time times ``speed`` and takes precedence over an attached
        cell while it runs; afterwards the view follows the cell again, or holds
        the last pose when none is attached. ``show_path`` draws the TCP path
        of the whole replay as the executed line.
        """
        t = np.asarray(t_s, dtype=float).reshape(-1)
        qs = np.asarray(q, dtype=float)
        nq = load_panda(self._home_config.arm)[0].nq
        if qs.ndim != 2 or qs.shape != (len(t), nq) or len(t) == 0:
            raise ValueError(f"q must be (N, {nq}) matching t_s (N,), got {qs.shape} and {t.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(qs))) or np.any(np.diff(t) < 0):
            raise ValueError("t_s must be finite and non-decreasing, q finite")
        if speed <= 0:
            raise ValueError("speed must be positive")
        # Playback first: from then on the attached cell's TCP no longer extends the trace.
        with self._lock:
            self._playback = _Playback(t, qs, speed)
        if show_path:
            kin = _Kinematics(*load_panda(self._home_config.arm))
            path = []
            for qi in qs[:: max(1, len(qs) // TRACE_MAX_POINTS)]:
                kin.update(qi)
                path.append(kin.tcp.translation.copy())
            self.set_executed(np.array(path))

    def stop_playback(self) -> None:
        """End a replay now; the view follows the cell (or shows home) again."""
        with self._lock:
            self._playback = None

    @property
    def playing(self) -> bool:
        """True while a replay is running (not once it holds its last pose)."""
        playback = self._playback
        return playback is not None and playback.elapsed_s(time.monotonic()) < playback.t_s[-1]

    @property
    def stats(self) -> dict:
        """Update counters: ``updates``, ``rate_hz`` (measured over the last ~1 s),
        ``ms_per_update`` (mean wall time, ms), ``ms_per_update_max``, ``cpu_ms_per_update``
        (update thread CPU time, ms: excludes waiting for the GIL), ``errors``, ``last_error``."""
        with self._lock:
            stamps, wall, cpu = list(self._stamps), list(self._wall_ms), list(self._cpu_ms)
        now = time.monotonic()
        recent = [s for s in stamps if now - s <= 1.0]
        if len(recent) >= 2 and recent[-1] > recent[0]:
            rate = (len(recent) - 1) / (recent[-1] - recent[0])
        else:
            rate = 0.0
        return {
            "running": self._thread is not None and self._thread.is_alive(),
            "port": self.port,
            "updates": self._updates,
            "rate_hz": rate,
            "ms_per_update": float(np.mean(wall)) if wall else 0.0,
            "ms_per_update_max": float(np.max(wall)) if wall else 0.0,
            "cpu_ms_per_update": float(np.mean(cpu)) if cpu else 0.0,
            "errors": self._errors,
            "last_error": self._last_error,
        }

    def snapshot(self) -> dict:
        """What was last sent to the browser: ``links`` (name → (position (3,) m, wxyz (4,))),
        ``predicted_segments`` / ``executed_segments`` (0 when hidden), ``match_length_m``,
        ``head_visible``, ``flame_visible``, ``force_arrow`` ((2, 3) m or None)."""
        if self._server is None:
            return {}
        m = self._match

        def segments(h: viser.LineSegmentsHandle) -> int:
            return len(h.points) if h.visible else 0

        return {
            "links": {h.name: (h.position.copy(), h.wxyz.copy()) for h in self._links},
            "predicted_segments": segments(self._predicted),
            "executed_segments": segments(self._executed),
            "match_length_m": float(m.stick.dimensions[2]),
            "head_visible": m.head.visible,
            "flame_visible": m.flame.visible,
            "force_arrow": np.array(m.force.points[0]) if m.force.visible else None,
        }

    # --- the update thread --------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / (1.05 * self.rate_hz)
        next_t = time.monotonic()
        while not self._stop.is_set():
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                self._update_once()
            except Exception as exc:  # the view must outlive any bad frame
                self._errors += 1
                self._last_error = f"{type(exc).__name__}: {exc}"
                if self._errors <= 3 or self._errors % 100 == 0:
                    log.exception("LiveView update failed (%d errors so far)", self._errors)
            now = time.monotonic()
            with self._lock:
                self._wall_ms.append(1e3 * (time.perf_counter() - t0))
                self._cpu_ms.append(1e3 * (time.thread_time() - c0))
                self._stamps.append(now)
            self._updates += 1
            next_t += period
            # A short stall (CPU taken by other processes) is caught up with a few
            # back-to-back updates, so the rate over any second stays >= rate_hz;
            # after a long one the schedule restarts instead of bursting.
            if next_t < now - CATCH_UP_S:
                next_t = now
            self._stop.wait(max(0.0, next_t - now))

    def _update_once(self) -> None:
        with self._lock:
            cell, cell_kin, playback = self._cell, self._cell_kin, self._playback
            predicted, self._pending_predicted = self._pending_predicted, None
        now = time.monotonic()
        kin = self._home_kin
        match = None
        if playback is not None and cell is not None and playback.elapsed_s(now) >= playback.t_s[-1]:
            with self._lock:
                if self._playback is playback:
                    # Back to the live cell: its trace must not continue the replay's path.
                    self._playback = None
                    self._trace.clear()
                    self._trace_dirty = True
            playback = None
        if playback is not None:
            q = playback.q_at(now)
        elif cell is not None:
            kin = cell_kin
            q = np.array(cell.q, dtype=float)
            match = None if isinstance(cell, _RobotJoints) else scene.MatchState.of_cell(cell)
        else:
            q = self._home_q
        if match is None:
            match = scene.MatchState.nominal(self._grasp, NOMINAL_COVERAGE_M)

        server = self._server
        with server.atomic():
            if self._last_q is None or not np.array_equal(q, self._last_q):
                kin.update(q)
                first = self._last_q is None
                for handle, placement, moves in zip(self._links, kin.gdata.oMg, self._link_moves):
                    if not (moves or first):
                        continue
                    handle.position = placement.translation
                    handle.wxyz = scene.wxyz_from_rotation(placement.rotation)
                self._last_q = q
                tcp = kin.tcp
                self._tcp_position, self._tcp_rotation = tcp.translation.copy(), tcp.rotation.copy()
                self._match.tcp.position = self._tcp_position
                self._match.tcp.wxyz = scene.wxyz_from_rotation(self._tcp_rotation)
                if cell is not None and playback is None and self._trace_cell:
                    self._trace_tcp(self._tcp_position)
            self._match.show(match, self._tcp_position, self._tcp_rotation)
            if predicted is not None:
                scene.show_polyline(self._predicted, predicted)
            if self._trace_dirty and now - self._last_trace_push >= TRACE_PUSH_PERIOD_S:
                with self._lock:
                    trace = np.array(self._trace) if self._trace else np.zeros((0, 3))
                    self._trace_dirty = False
                scene.show_polyline(self._executed, trace)
                self._last_trace_push = now

    def _trace_tcp(self, position: np.ndarray) -> None:
        with self._lock:
            if not self._trace or np.linalg.norm(position - self._trace[-1]) >= TRACE_MIN_STEP_M:
                self._trace.append(position.astype(np.float32))
                self._trace_dirty = True


class _RobotJoints:
    """A real robot seen the way the view reads a simulated cell: ``q`` (rad) from its latest state."""

    def __init__(self, robot):
        self.robot = robot

    @property
    def q(self) -> np.ndarray:
        return self.robot.state().q_rad
