"""One closed-loop trial of an exported policy in the simulated cell (thesis §4.4, §5.4).

The policy runs on the cell's clock, as :class:`~tactilab.policy.runtime.AsyncPolicyRunner`
does on hardware: every ``1/f_ds`` s of simulated time it observes (latest frame of each of
its sensors + the EE pose), infers a chunk, interpolates it to 1 kHz from the target being
tracked and replaces the trajectory buffer — the latest chunk wins. Simulated time stands
still while the policy infers unless ``latency_s`` is given (then the chunk reaches the
robot that much simulated time later, its first points skipped as the async runner does;
chunks still in flight queue, each commanded at its own arrival), so results do not depend
on how loaded the machine is.

A trial ends when its outcome is decided — ``settle_after_lit_s`` after ignition, at a
break or a safety stop — or when the tip has left the plate for ``retreat_s`` after having
touched it (the policy's stroke is over), or at ``time_limit_s``. The outcome is then
classified exactly as for demonstrations (:func:`tactilab.robot.sim.outcome.classify`).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from tactilab.policy.runtime.ensemble import ChunkEnsemble
from tactilab.robot.control.interpolation import interpolate_chunk
from tactilab.robot.frame_window import close_sources, observation_sources
from tactilab.robot.interfaces import WorkCell
from tactilab.robot.sim.cell import MatchPose, SimCellConfig, SimWorkCell
from tactilab.robot.sim.outcome import TrialResult
from tactilab.robot.sim.perturbation import Perturbation

UNLABELLED = "unlabelled"
"""Outcome of a hardware trial until the operator logs what happened."""


@dataclass(frozen=True)
class RolloutConfig:
    """How a policy trial is run. Times in seconds of simulated time."""

    time_limit_s: float = 14.0
    """Longest trial; the demonstrations take 7–11 s."""
    settle_after_lit_s: float = 0.3
    retreat_s: float = 1.5
    """Tip away from the plate this long after a contact: the stroke is over."""
    latency_s: float = 0.0
    """Simulated inference latency (0: the cell waits for the policy)."""
    grasp_error: bool = True
    """Random in-hand pose error (±6 mm, ±5°) around the labelled pose, as in the thesis."""
    step_block_s: float = 0.05
    """Simulated time between checks of ``stop`` / ``on_progress``."""
    replan_steps: int = 1
    """Infer every this many f_ds steps (1: every step, latest chunk wins — thesis Fig. 4.5;
    up to T_a − 1: receding horizon, the chunk runs further before the next one)."""
    fixed_noise: bool = False
    """Start every inference of a trial from the same sampler noise (drawn from the trial's seed)
    instead of fresh noise: with a deterministic sampler (DDIM, η = 0) consecutive chunks then
    come from the same mode of the action distribution instead of switching between modes."""
    ensemble_decay: float | None = None
    """Temporal ensembling (:class:`~tactilab.policy.runtime.ensemble.ChunkEnsemble`): follow the
    weighted mean of every chunk's prediction for a step, weight exp(-decay·k) oldest first, instead
    of the latest chunk alone (None, thesis Fig. 4.5)."""
    chunk_samples: int = 1
    """Chunks each inference draws and averages (:class:`~tactilab.policy.runtime.OnnxPolicy`'s
    ``chunk_samples``; the trial workers build the policy with it)."""
    noise_scale: float = 1.0
    """Scale of the sampler's Gaussian noise (``OnnxPolicy``'s ``noise_scale``; 0: the deterministic
    chunk from the prior's centre, see :mod:`tactilab.policy.runtime.draws`)."""
    precision: str = "fp32"
    """Which of the export's models the policy runs (``OnnxPolicy``'s ``precision``): "fp32", or
    "int8" (the dynamically quantised condition and denoiser of ``tactilab export --int8``)."""
    draw_threads: int = 1
    """Threads the ``chunk_samples`` draws of an inference are sampled on in groups (``OnnxPolicy``'s
    ``draw_threads``): a speed option for fp32 (the same chunks); with int8 each group quantises its
    own activations, so the chunks differ from one batched run and the option is part of the policy."""

    def __post_init__(self):
        from tactilab.policy.runtime.draws import checked_draws
        from tactilab.policy.runtime.parallel_draws import checked_draw_threads
        from tactilab.policy.runtime.sessions import PRECISIONS

        _, noise_scale = checked_draws(self.chunk_samples, self.noise_scale)
        object.__setattr__(self, "noise_scale", noise_scale)  # an int scale as the float the policy holds
        checked_draw_threads(self.draw_threads)
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")

    def policy_options(self) -> dict:
        """The options a trial's policy is built with (``OnnxPolicy(**…)``): how each inference
        draws its chunk and which precision of the export runs."""
        return {name: getattr(self, name) for name in POLICY_OPTIONS}


POLICY_OPTIONS = ("chunk_samples", "noise_scale", "precision", "draw_threads")
"""The :class:`RolloutConfig` fields a trial's policy must be built with."""


def check_policy_options(policy, config: RolloutConfig) -> None:
    """ValueError unless ``policy`` was built as ``config`` asks (:data:`POLICY_OPTIONS`)."""
    for name, wants in config.policy_options().items():
        has = getattr(policy, name, getattr(RolloutConfig, name))  # a policy without the option draws as the default
        if has != wants:
            raise ValueError(f"the rollout asks for {name} {wants}, the policy has {has}: build it with {name}={wants}")


def trial_policy(export_dirs: Sequence[str | Path], config: RolloutConfig, threads: int = 1):
    """The policy trial workers run: one export as an :class:`~tactilab.policy.runtime.OnnxPolicy`, several
    as one :class:`~tactilab.policy.runtime.policy_ensemble.PolicyEnsemble`, drawing as ``config`` asks.
    ValueError for a folder that is not an export or members that differ."""
    from tactilab.policy.runtime.onnx_policy import OnnxPolicy
    from tactilab.policy.runtime.policy_ensemble import PolicyEnsemble

    dirs = list(export_dirs)
    if len(dirs) == 1:
        return OnnxPolicy(dirs[0], threads=threads, **config.policy_options())
    return PolicyEnsemble.from_exports(dirs, threads=threads, **config.policy_options())


def inference_rng(seed: int, config: RolloutConfig) -> Callable[[], np.random.Generator]:
    """The generator each inference of a trial draws its sampler noise from (see ``fixed_noise``)."""
    if config.fixed_noise:
        return lambda: np.random.default_rng([seed, 0x7A11])
    rng = np.random.default_rng([seed, 0x7A11])
    return lambda: rng


@dataclass
class TrialRecording:
    """Everything a trial produced. Arrays: one row per inference unless noted.

    ``t_s`` (N,) inference times; ``predicted`` (N, T_a, 7) the chunks the policy sent;
    ``latents[sensor]`` (N, latent) the latest-step latent of each modality (for λ);
    ``timing_ms[key]`` (N,) observe / encode / condition / denoise / total;
    ``executed_t_s`` (M,) + ``executed`` (M, 7) the EE pose at f_ds;
    ``perturbations`` the schedule as applied (dicts); ``result`` the classified outcome.
    """

    result: TrialResult | None
    """None on hardware until the operator logs the outcome."""
    true_coverage_mm: float
    true_angle_deg: float
    t_s: np.ndarray
    predicted: np.ndarray
    latents: dict[str, np.ndarray]
    timing_ms: dict[str, np.ndarray]
    executed_t_s: np.ndarray
    executed: np.ndarray
    commanded_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(K,) when each chunk reached the robot (the inference time + the simulated latency)."""
    perturbations: list[dict] = field(default_factory=list)
    wall_s: float = 0.0
    stopped_early: bool = False
    """True when ``stop`` ended the trial (e-stop / cancel) before its outcome was decided."""

    def summary(self) -> dict:
        """JSON-ready outcome, event times and timing medians (ms)."""
        med = {k: float(np.median(v)) for k, v in self.timing_ms.items() if len(v)}
        outcome = (
            self.result.as_dict()
            if self.result is not None
            else {
                "outcome": UNLABELLED,
                "success": None,
                "first_contact_t_s": None,
                "ignition_t_s": None,
                "break_t_s": None,
                "end_t_s": float(self.executed_t_s[-1]) if len(self.executed_t_s) else 0.0,
                "safety_reason": None,
            }
        )
        return {
            **outcome,
            "true_coverage_mm": self.true_coverage_mm,
            "true_angle_deg": self.true_angle_deg,
            "inferences": int(len(self.t_s)),
            "chunks_commanded": int(len(self.commanded_t_s)),
            "median_timing_ms": med,
            "wall_s": self.wall_s,
            "stopped_early": self.stopped_early,
            "perturbations": self.perturbations,
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat name → array mapping for ``np.savez_compressed``."""
        out = {
            "t_s": self.t_s,
            "predicted": self.predicted.astype(np.float32),
            "executed_t_s": self.executed_t_s,
            "executed": self.executed.astype(np.float32),
            "commanded_t_s": self.commanded_t_s,
        }
        out.update({f"latent_{s}": v.astype(np.float32) for s, v in self.latents.items()})
        out.update({f"timing_{k}": v for k, v in self.timing_ms.items()})
        return out


class RolloutLog:
    """What a trial records as it runs (inferences, latents, timing, executed poses), turned into a
    :class:`TrialRecording` at the end. Used by the simulated and the hardware trial loops."""

    def __init__(self, sensors: Iterable[str]):
        self.sensors = tuple(sensors)
        self.t_inf: list[float] = []
        self.predicted: list[np.ndarray] = []
        self.latents: dict[str, list[np.ndarray]] = {s: [] for s in self.sensors}
        self.timing: dict[str, list[float]] = {}
        self.exec_t: list[float] = []
        self.executed: list[np.ndarray] = []
        self.commanded_t: list[float] = []

    def commanded(self, t_s: float) -> None:
        """A chunk reached the robot at ``t_s`` (its inference time + the latency)."""
        self.commanded_t.append(t_s)

    def executed_at(self, t_s: float, ee_pose: np.ndarray) -> None:
        """The EE pose (7,) at ``t_s`` (once per f_ds step)."""
        self.exec_t.append(t_s)
        self.executed.append(ee_pose)

    def inferred(self, t_s: float, inference) -> None:
        """One policy inference (an :class:`~tactilab.policy.runtime.Inference`) made at ``t_s``."""
        self.t_inf.append(t_s)
        self.predicted.append(inference.actions)
        for s in self.sensors:
            self.latents[s].append(inference.latents[s][-1])
        for k, v in inference.timing_ms.items():
            self.timing.setdefault(k, []).append(v)

    def recording(
        self,
        result: TrialResult | None,
        true_coverage_mm: float,
        true_angle_deg: float,
        action_horizon: int,
        perturbations: list[dict] | None = None,
        wall_s: float = 0.0,
        stopped_early: bool = False,
    ) -> "TrialRecording":
        return TrialRecording(
            result=result,
            true_coverage_mm=true_coverage_mm,
            true_angle_deg=true_angle_deg,
            t_s=np.asarray(self.t_inf, dtype=np.float64),
            predicted=np.asarray(self.predicted, dtype=np.float64).reshape(-1, action_horizon, 7),
            latents={s: np.asarray(v, dtype=np.float32).reshape(len(v), -1) for s, v in self.latents.items()},
            timing_ms={k: np.asarray(v, dtype=np.float64) for k, v in self.timing.items()},
            executed_t_s=np.asarray(self.exec_t, dtype=np.float64),
            executed=np.asarray(self.executed, dtype=np.float64).reshape(-1, 7),
            commanded_t_s=np.asarray(self.commanded_t, dtype=np.float64),
            perturbations=list(perturbations or []),
            wall_s=wall_s,
            stopped_early=stopped_early,
        )


def cell_observation(
    cell: WorkCell, sensors: Iterable[str], ee_pose: np.ndarray | None = None, sources: Mapping | None = None
) -> dict | None:
    """Latest frame of each sensor + the EE pose (7,) (``ee_pose``, default the robot's measured
    one); None until every sensor has a frame. Any work cell: simulated or real. ``sources``:
    sensor → what to read the frame from (default the cell's sensors; a policy's
    :func:`~tactilab.robot.frame_window.observation_sources` merge the Evetac window)."""
    sources = cell.sensors if sources is None else sources
    obs: dict = {}
    for s in sensors:
        frame = sources[s].latest()
        if frame is None:
            return None
        obs[s] = frame.data
    obs["ee_pose"] = cell.robot.state().ee_pose if ee_pose is None else ee_pose
    return obs


class ChunksInFlight:
    """Chunks the policy has sent that have not reached the robot yet, oldest first.

    With a simulated latency each chunk arrives ``latency_ticks`` after its observation. When
    the latency is one inference period or more, several chunks are on their way at once; each
    is commanded at its own arrival tick, as on the robot, instead of the next inference
    replacing a chunk that was never commanded.
    """

    def __init__(self) -> None:
        self._queue: deque[tuple[int, np.ndarray]] = deque()

    def __len__(self) -> int:
        return len(self._queue)

    def send(self, arrival_tick: int, points: np.ndarray) -> None:
        """Queue ``points`` (control-rate poses, (M, 7)) to reach the robot at ``arrival_tick``."""
        self._queue.append((int(arrival_tick), points))

    def arrived(self, tick: int) -> np.ndarray | None:
        """The newest chunk whose arrival tick has come (older arrived ones are superseded), or None."""
        latest = None
        while self._queue and self._queue[0][0] <= tick:
            latest = self._queue.popleft()[1]
        return latest


@dataclass
class _TrialClock:
    """The control-tick counts of a trial (from the cell's control rate and the policy's f_ds)."""

    period_ticks: int
    latency_ticks: int
    limit_ticks: int
    block_ticks: int
    rate_hz: float

    @classmethod
    def of(cls, cell: SimWorkCell, policy, config: RolloutConfig) -> "_TrialClock":
        rate_hz = cell.config.arm.control_rate_hz
        return cls(
            period_ticks=int(round(rate_hz / policy.f_ds_hz)),
            latency_ticks=int(round(config.latency_s * rate_hz)),
            limit_ticks=int(round(config.time_limit_s * rate_hz)),
            block_ticks=max(1, int(round(config.step_block_s * rate_hz))),
            rate_hz=rate_hz,
        )


class _PolicyDriver:
    """Observes, infers and sends chunks on the f_ds ticks of a simulated trial."""

    def __init__(self, policy, cell: SimWorkCell, clock: _TrialClock, config: RolloutConfig, seed: int, log: RolloutLog):
        self.policy, self.cell, self.clock, self.config, self.log = policy, cell, clock, config, log
        self.noise = inference_rng(seed, config)
        self.ensemble = ChunkEnsemble(config.ensemble_decay) if config.ensemble_decay is not None else None
        self.in_flight = ChunksInFlight()
        self.last = None
        self.sources = observation_sources(cell, getattr(policy, "frame_windows", {}))

    def on_tick(self) -> None:
        """On an f_ds tick observe and maybe infer; then command the newest chunk that has arrived."""
        cell, clock = self.cell, self.clock
        if cell.tick % clock.period_ticks == 0:
            self._observe_and_infer()
        points = self.in_flight.arrived(cell.tick)
        if points is not None:
            cell.robot.command_trajectory(points, replace=True)
            self.log.commanded(cell.time_s())

    def _observe_and_infer(self) -> None:
        cell = self.cell
        ee_pose = cell.robot.ee_pose()
        self.log.executed_at(cell.time_s(), ee_pose)
        obs = cell_observation(cell, self.policy.sensors, ee_pose, self.sources)
        if obs is None:
            return
        self.policy.observe(obs)
        step = cell.tick // self.clock.period_ticks
        if step % self.config.replan_steps == 0:
            self._infer(step)

    def _infer(self, step: int) -> None:
        cell, clock, policy = self.cell, self.clock, self.policy
        self.last = policy.infer(rng=self.noise())
        self.log.inferred(cell.time_s(), self.last)
        actions = self.ensemble.follow(step, self.last.actions) if self.ensemble is not None else self.last.actions
        # actions[0] is the pose for now: the chunk is followed from actions[1], one period on.
        points = interpolate_chunk(actions[1:], policy.f_ds_hz, clock.rate_hz, start_pose=cell.robot.active_target)
        # The points whose time passes while the chunk is in flight are skipped, as the async runner does.
        skipped = min(clock.latency_ticks, len(points) - 1)
        self.in_flight.send(cell.tick + clock.latency_ticks, points[skipped:])


class _TrialEnd:
    """When a simulated trial is over: decided (lit + settle, broken, safety stop) or stroke done."""

    def __init__(self, config: RolloutConfig, clock: _TrialClock):
        self.settle_ticks = int(config.settle_after_lit_s * clock.rate_hz)
        self.retreat_ticks = config.retreat_s * clock.rate_hz
        self.last_contact_tick: int | None = None
        self.decided_tick: int | None = None

    def reached(self, cell: SimWorkCell) -> bool:
        """Check after a cell step; True ends the trial (sets ``cell.finished`` when the stroke is over)."""
        match = cell.match
        if match.last.in_contact:
            self.last_contact_tick = cell.tick
        if self.decided_tick is None and (match.broken or cell.robot.guard.stopped):
            return True
        if self.decided_tick is None and match.events.ignition_t_s is not None:
            self.decided_tick = cell.tick + self.settle_ticks
        if self.decided_tick is not None and cell.tick >= self.decided_tick:
            return True
        if self.last_contact_tick is not None and cell.tick - self.last_contact_tick >= self.retreat_ticks:
            cell.finished = True
            return True
        return False


def run_policy_trial(
    policy,
    pose: MatchPose,
    seed: int,
    perturbations: Iterable[Perturbation] = (),
    config: RolloutConfig = RolloutConfig(),
    cell_config: SimCellConfig | None = None,
    stop: Callable[[], bool] | None = None,
    on_cell: Callable[[SimWorkCell], None] | None = None,
    on_progress: Callable[[SimWorkCell, object | None], None] | None = None,
    realtime: bool = False,
) -> TrialRecording:
    """Run ``policy`` (an :class:`~tactilab.policy.runtime.OnnxPolicy`) for one trial.

    ``seed`` draws the grasp error, match and sensor noise (same seed, same cell) and the
    sampler noise. ``stop()`` (checked every control tick) → True stops the robot, which
    holds its pose, and ends the trial (e-stop, cancel). ``on_cell`` sees
    the cell once built (live views, perturbations added later); ``on_progress(cell,
    last_inference)`` is called every ``step_block_s``. ``realtime`` paces simulated time to
    the wall clock (the live dashboard).
    """
    check_policy_options(policy, config)
    started = time.perf_counter()
    cell = SimWorkCell(cell_config, pose, seed, perturbations=perturbations, grasp_error=config.grasp_error)
    if on_cell is not None:
        on_cell(cell)
    policy.reset()
    clock = _TrialClock.of(cell, policy, config)
    log = RolloutLog(policy.sensors)
    driver = _PolicyDriver(policy, cell, clock, config, seed, log)
    end = _TrialEnd(config, clock)
    stopped_early = False

    while cell.tick < clock.limit_ticks:
        if stop is not None and stop():  # every tick: an e-stop holds the robot from the next one
            cell.robot.estop("stopped")
            stopped_early = True
            break
        if cell.tick % clock.block_ticks == 0:
            if on_progress is not None:
                on_progress(cell, driver.last)
            if realtime:
                ahead = cell.time_s() - (time.perf_counter() - started)
                if ahead > 0:
                    time.sleep(ahead)
        driver.on_tick()
        cell.step()
        if end.reached(cell):
            break

    if not stopped_early and stop is not None and stop():  # the e-stop reached the robot before the check above
        stopped_early = True
    close_sources(driver.sources)
    return log.recording(
        cell.result(),
        cell.true_coverage_m * 1e3,
        math.degrees(cell.true_angle_rad),
        getattr(policy, "action_horizon", 8),
        perturbations=cell.perturbations.log(),
        wall_s=time.perf_counter() - started,
        stopped_early=stopped_early,
    )
