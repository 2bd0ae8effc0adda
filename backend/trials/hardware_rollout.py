"""One closed-loop trial of an exported policy on a real work cell, on the wall clock.

The same execution scheme as the simulated trial (:mod:`.rollout`): every ``1/f_ds`` s the
policy observes the newest frame of each of its sensors and the measured EE pose, infers a
chunk, and the chunk — interpolated to 1 kHz from the target being tracked — replaces the
robot's trajectory buffer (the latest chunk wins). Nothing here can see the match, so the
trial ends when the operator stops it, at the time limit, or when the robot stops itself
(a libfranka reflex, a safety clamp); the operator then logs the outcome.
"""

from __future__ import annotations

import time
from typing import Callable

from tactilab.backend.trials.rollout import (
    RolloutConfig,
    RolloutLog,
    TrialRecording,
    cell_observation,
    check_policy_options,
    inference_rng,
)
from tactilab.policy.runtime.ensemble import ChunkEnsemble
from tactilab.robot.control.interpolation import interpolate_chunk
from tactilab.robot.frame_window import close_sources, observation_sources
from tactilab.robot.interfaces import RobotMode, WorkCell
from tactilab.robot.sim.cell import MatchPose
from tactilab.robot.sim.outcome import Outcome, TrialResult


def run_policy_trial_on_cell(
    policy,
    cell: WorkCell,
    pose: MatchPose,
    seed: int,
    config: RolloutConfig = RolloutConfig(),
    control_rate_hz: float = 1000.0,
    stop: Callable[[], bool] | None = None,
    on_progress: Callable[[WorkCell, object | None], None] | None = None,
) -> TrialRecording:
    """Run ``policy`` on the connected real ``cell`` until stopped, the time limit, or a robot stop.

    ``pose`` is the operator's label of the match in the gripper (stored as the "true" pose:
    hardware cannot measure it). ``stop()`` → True ends the trial; the robot then holds its
    current pose in impedance mode, or stays stopped after an e-stop (the trial then counts as
    ``stopped``, in no tally). Policy sensors the
    cell lacks raise ValueError before the robot moves.
    """
    missing = [s for s in policy.sensors if s not in cell.sensors]
    if missing:
        raise ValueError(f"the policy needs sensor(s) {', '.join(missing)} that this work cell does not have")
    check_policy_options(policy, config)
    started = time.perf_counter()
    robot = cell.robot
    if robot.mode is not RobotMode.IMPEDANCE:
        robot.set_mode(RobotMode.IMPEDANCE)
    sensors = tuple(policy.sensors)
    noise = inference_rng(seed, config)
    policy.reset()
    period_s = 1.0 / policy.f_ds_hz
    log = RolloutLog(sensors)
    last = None
    stopped_early = False
    result: TrialResult | None = None
    t0 = cell.time_s()
    next_t = t0
    step = 0
    ensemble = ChunkEnsemble(config.ensemble_decay) if config.ensemble_decay is not None else None
    sources = observation_sources(cell, getattr(policy, "frame_windows", {}))
    try:
        while True:
            if stop is not None and stop():
                # The operator ending the trial is its normal end; an e-stop (robot stopped) cuts it short.
                stopped_early = robot.mode is RobotMode.STOPPED
                break
            report = robot.safety_report()
            if report.get("stopped"):
                reason = report.get("stop_reason") or "robot stopped"
                result = TrialResult(Outcome.SAFETY_STOP, None, None, None, cell.time_s() - t0, reason)
                break
            now = cell.time_s()
            if now - t0 >= config.time_limit_s:
                break
            ee_pose = robot.state().ee_pose
            obs = cell_observation(cell, sensors, ee_pose, sources)
            log.executed_at(now - t0, ee_pose)
            if obs is not None:
                policy.observe(obs)
                if step % config.replan_steps == 0:
                    last = _infer_and_command(policy, cell, noise(), ensemble, step, now, t0, control_rate_hz, log)
                step += 1
            if on_progress is not None:
                on_progress(cell, last)
            # A late step (slow inference) shifts the cadence rather than bunching the next steps together.
            next_t = max(next_t + period_s, cell.time_s())
            time.sleep(max(0.0, next_t - cell.time_s()))
    finally:
        close_sources(sources)  # the cell outlives the trial: leave no subscriber behind
    if robot.mode is RobotMode.IMPEDANCE:
        robot.command_target(robot.state().ee_pose)  # hold here: drops what the last chunk still had queued
    return log.recording(
        result,
        pose.coverage_mm,
        pose.angle_deg,
        getattr(policy, "action_horizon", 8),
        wall_s=time.perf_counter() - started,
        stopped_early=stopped_early,
    )


def _infer_and_command(
    policy, cell: WorkCell, rng, ensemble, step: int, now: float, t0: float, control_rate_hz: float, log: RolloutLog
):
    """One inference; its chunk interpolated to ``control_rate_hz`` and sent to the robot (the
    points the inference took to compute are already in the past and are skipped)."""
    robot = cell.robot
    last = policy.infer(rng=rng)
    log.inferred(now - t0, last)
    start_pose = robot.state().target_pose
    actions = ensemble.follow(step, last.actions) if ensemble is not None else last.actions
    # actions[0] is the pose for now: the chunk is followed from actions[1], one period on.
    points = interpolate_chunk(actions[1:], policy.f_ds_hz, control_rate_hz, start_pose=start_pose)
    late = int((cell.time_s() - now) * control_rate_hz)
    robot.command_trajectory(points[min(late, len(points) - 1) :], replace=True)
    log.commanded(cell.time_s() - t0)
    return last
