"""Policy inference asynchronous from the 1 kHz control (thesis §4.4, Fig. 4.5) — no torch.

:class:`AsyncPolicyRunner` runs a background thread that, every ``1/f_ds`` seconds on its
clock, takes the latest observation (the newest frame of each of the policy's sensors and
the robot's EE pose), pushes it into the policy's FIFO, infers a chunk, interpolates it to
the control rate from the target the robot is tracking now
(:func:`tactilab.robot.control.interpolation.interpolate_chunk`) and hands the points to
``robot.command_trajectory(points, replace=True)`` — the latest chunk wins. The control
loop only ever pops points from the (thread-safe) trajectory buffer, so it never waits on
inference; onnxruntime releases the GIL while a graph runs.

Clock: wall time by default (``time.monotonic``); pass ``clock=cell.time_s`` to run on a
simulated cell's clock (the cell is stepped by someone else, at whatever speed). Ticks the
runner could not serve because an inference was still running are counted as ``dropped``
(it then resumes at the next tick, never bunches). With ``latency_compensation`` the
points whose time has already passed while the policy inferred (clock time from the
observation to the command) are skipped, so the chunk is aligned to when it arrives.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Callable, Mapping

import numpy as np

from tactilab.robot.control.interpolation import interpolate_chunk


class AsyncPolicyRunner:
    """Background inference at ``f_ds_hz`` feeding ``robot.command_trajectory``.

    ``policy``: an :class:`~.onnx_policy.OnnxPolicy` (used from the runner thread only while
    running). ``robot``: a :class:`tactilab.robot.interfaces.Robot` (``state()``,
    ``command_trajectory``). ``f_ds_hz``: inference rate (default: the policy's f_ds).
    ``sources``: where observations come from — a mapping ``sensor → Sensor`` (anything with
    ``latest()`` returning a frame with ``.data``, e.g. ``SimWorkCell.sensors``, or for a policy
    with an Evetac window ``observation_sources(cell, policy.frame_windows)``; the EE pose
    comes from ``robot.state()``), or a callable returning the observation dict itself
    (``None`` while not ready). ``clock``: seconds (default ``time.monotonic``).
    ``control_rate_hz``: rate of the trajectory points. ``rng``: numpy Generator / seed of
    the sampler noise. ``on_result(result, points)``: called after each command (runner
    thread).
    """

    def __init__(
        self,
        policy,
        robot,
        f_ds_hz: float | None = None,
        sources: Mapping[str, Any] | Callable[[], Mapping | None] | None = None,
        clock: Callable[[], float] | None = None,
        control_rate_hz: float = 1000.0,
        latency_compensation: bool = True,
        rng: np.random.Generator | int | None = None,
        on_result: Callable[[Any, np.ndarray], None] | None = None,
        poll_s: float = 0.0005,
    ):
        self.policy = policy
        self.robot = robot
        self.f_ds_hz = float(f_ds_hz if f_ds_hz is not None else getattr(policy, "f_ds_hz", 10.0))
        if not self.f_ds_hz > 0:
            raise ValueError(f"f_ds_hz must be > 0, got {f_ds_hz!r}")
        self.period_s = 1.0 / self.f_ds_hz
        if sources is None:
            raise ValueError("sources: pass the sensors (name → Sensor with latest()) or a callable returning observations")
        self.sources = sources
        self.clock = clock or time.monotonic
        self._wall_clock = clock is None
        self.control_rate_hz = float(control_rate_hz)
        self.latency_compensation = bool(latency_compensation)
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.on_result = on_result
        self.poll_s = float(poll_s)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.last_result = None
        self.last_error: str | None = None
        self._lat: list[float] = []
        self._reset_stats()

    # --- stats ------------------------------------------------------------------------------
    def _reset_stats(self) -> None:
        self._stats = {
            "inferences": 0,
            "chunks_sent": 0,
            "points_sent": 0,
            "dropped": 0,  # f_ds ticks missed because the previous inference was still running
            "skipped_no_observation": 0,
            "errors": 0,
            "latency_ms_sum": 0.0,
            "latency_ms_max": 0.0,
            "clock_advance_s_max": 0.0,  # clock time that passed during one inference (control kept running)
            "clock_advance_s_sum": 0.0,
            "points_skipped_latency": 0,
        }

    @property
    def stats(self) -> dict:
        """``inferences``, ``chunks_sent``, ``points_sent``, ``dropped``, ``skipped_no_observation``,
        ``errors``, ``mean_latency_ms`` / ``max_latency_ms`` (observation → command, wall time),
        ``mean_clock_advance_s`` / ``max_clock_advance_s`` (runner clock during an inference),
        ``points_skipped_latency``, ``running``."""
        with self._lock:
            s = dict(self._stats)
        n = max(s["inferences"], 1)
        return {
            "inferences": s["inferences"],
            "chunks_sent": s["chunks_sent"],
            "points_sent": s["points_sent"],
            "dropped": s["dropped"],
            "skipped_no_observation": s["skipped_no_observation"],
            "errors": s["errors"],
            "mean_latency_ms": s["latency_ms_sum"] / n if s["inferences"] else None,
            "max_latency_ms": s["latency_ms_max"] if s["inferences"] else None,
            "mean_clock_advance_s": s["clock_advance_s_sum"] / n if s["inferences"] else None,
            "max_clock_advance_s": s["clock_advance_s_max"] if s["inferences"] else None,
            "points_skipped_latency": s["points_skipped_latency"],
            "f_ds_hz": self.f_ds_hz,
            "running": self.running,
            "last_error": self.last_error,
        }

    # --- lifecycle -------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, reset_policy: bool = True) -> "AsyncPolicyRunner":
        """Start the thread (the policy FIFO is reset first, so it pads from the first observation)."""
        if self.running:
            raise RuntimeError("runner already started")
        if reset_policy:
            self.policy.reset()
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="policy-runner", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float | None = 5.0) -> dict:
        """Stop after the inference in progress; returns :attr:`stats`."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        return self.stats

    def __enter__(self) -> "AsyncPolicyRunner":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- the loop ----------------------------------------------------------------------------
    def observation(self) -> dict | None:
        """The latest observation of the policy's sensors + the robot's EE pose (None if a frame is missing)."""
        if callable(self.sources) and not isinstance(self.sources, Mapping):
            return self.sources()
        obs: dict[str, Any] = {}
        for s in self.policy.sensors:
            src = self.sources.get(s)
            frame = None if src is None else src.latest()
            if frame is None:
                return None
            obs[s] = getattr(frame, "data", frame)
        obs["ee_pose"] = np.asarray(self.robot.state().ee_pose, dtype=float)
        return obs

    def _wait_until(self, t_s: float) -> bool:
        """Wait until the clock reaches ``t_s``; False when stopped meanwhile."""
        while not self._stop.is_set():
            remaining = t_s - self.clock()
            if remaining <= 0:
                return True
            # wall clock: sleep the remaining time; a simulated clock may run at any speed: poll
            self._stop.wait(min(remaining, 0.05) if self._wall_clock else self.poll_s)
        return False

    def step_once(self) -> bool:
        """Observe, infer and command once (what the thread does each tick). False: no observation."""
        obs = self.observation()
        if obs is None:
            with self._lock:
                self._stats["skipped_no_observation"] += 1
            return False
        c0, w0 = self.clock(), time.perf_counter()
        self.policy.observe(obs)
        result = self.policy.infer(rng=self.rng)
        start = np.asarray(self.robot.state().target_pose, dtype=float)
        points = interpolate_chunk(result.actions, self.f_ds_hz, self.control_rate_hz, start_pose=start)
        skip = 0
        if self.latency_compensation:
            skip = min(int(math.floor((self.clock() - c0) * self.control_rate_hz)), len(points) - 1)
            skip = max(skip, 0)
            points = points[skip:]
        self.robot.command_trajectory(points, replace=True)
        latency_ms = (time.perf_counter() - w0) * 1e3
        advance = self.clock() - c0
        with self._lock:
            st = self._stats
            st["inferences"] += 1
            st["chunks_sent"] += 1
            st["points_sent"] += len(points)
            st["points_skipped_latency"] += skip
            st["latency_ms_sum"] += latency_ms
            st["latency_ms_max"] = max(st["latency_ms_max"], latency_ms)
            st["clock_advance_s_sum"] += advance
            st["clock_advance_s_max"] = max(st["clock_advance_s_max"], advance)
        self.last_result = result
        if self.on_result is not None:
            self.on_result(result, points)
        return True

    def _loop(self) -> None:
        next_t = self.clock()
        while not self._stop.is_set():
            if not self._wait_until(next_t):
                break
            now = self.clock()
            behind = int(math.floor((now - next_t) / self.period_s + 1e-9))
            if behind > 0:  # ticks that passed while we were busy: drop them, serve the latest
                with self._lock:
                    self._stats["dropped"] += behind
                next_t += behind * self.period_s
            try:
                self.step_once()
            except Exception as exc:  # keep the loop alive; the control holds the last target
                with self._lock:
                    self._stats["errors"] += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            next_t += self.period_s
