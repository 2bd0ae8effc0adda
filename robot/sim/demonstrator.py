"""A scripted expert standing in for kinesthetic teaching.

It knows the true in-hand match pose (a person looks at the match before
demonstrating) with a little perception noise, and the plate. It drives the
impedance target the way a guiding hand would: approach above the strip,
move in slowly until it feels the contact (force on the wrist, with a human
reaction delay), press to a chosen force, strike up the strip while keeping
the pressure, lift off as soon as the flame appears (or the stroke ends),
retreat to the start pose and wait for the flame to die.

Every choice varies per demonstration (speed, force, timing, attack angle,
start point), sampled from the trial seed.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from tactilab.robot.control.interpolation import slerp
from tactilab.robot.rotations import rotation_to_quaternion_xyzw
from tactilab.robot.sim.cell import SimWorkCell, hand_rotation


@dataclass(frozen=True)
class DemonstratorParams:
    """Ranges of the expert's choices (uniform); lengths m, speeds m/s, forces N, times s."""

    attack_tilt_deg: tuple[float, float] = (24.0, 36.0)
    """Match tilt away from the plate normal, head trailing the stroke."""
    pose_noise_angle_deg: float = 1.5
    """Std of the person's estimate of the in-hand angle."""
    pose_noise_coverage_m: float = 0.001
    start_along_m: tuple[float, float] = (-0.042, -0.028)
    """First contact point along the strip from the plate centre (negative: lower half)."""
    start_across_std_m: float = 0.002
    standoff_m: tuple[float, float] = (0.020, 0.030)
    """Distance in front of the plate where the slow approach starts."""
    transfer_time_s: tuple[float, float] = (1.2, 1.8)
    approach_speed_m_per_s: tuple[float, float] = (0.008, 0.015)
    contact_threshold_n: float = 0.4
    reaction_delay_s: tuple[float, float] = (0.06, 0.12)
    press_force_n: tuple[float, float] = (1.6, 2.8)
    press_settle_s: tuple[float, float] = (0.25, 0.40)
    stroke_length_m: tuple[float, float] = (0.060, 0.075)
    stroke_speed_m_per_s: tuple[float, float] = (0.075, 0.14)
    """Mean speed of the minimum-jerk stroke (its peak is 1.875× the mean)."""
    lift_m: float = 0.06
    lift_time_s: float = 0.5
    retreat_time_s: tuple[float, float] = (1.0, 1.4)
    wait_s: tuple[float, float] = (1.5, 2.5)
    press_stiffness_guess_n_per_m: float = 900.0
    """The person's feel for how far to push per newton: feed-forward of the press."""
    force_gain_m_per_n_s: float = 0.008
    """Integral correction of the press depth from the felt force error."""
    force_filter_s: float = 0.02
    lift_on_flame: bool = True
    """Lift off as soon as the flame is seen (thesis); False: finish the planned stroke, then lift."""


WIDE_TOUCHDOWN = DemonstratorParams(start_along_m=(-0.042, -0.002))
"""The expert touching down anywhere on the strip's lower half (the default: its lowest 14 mm), so the
demonstrations also hold full strokes that start late on the strip. Why: policies that start the
stroke before touching down land ~20 mm further up the strip than any default demo and, in states no
demo shows, lift off after a third of a stroke. Measured: trained on these demos the same recipe lit
9 of 90 trials instead of 35 (it hovered in front of the wider target); docs/results.md, "The weak
strike"."""


LONG_PRESS = DemonstratorParams(press_settle_s=(0.5, 0.8))
"""The expert pressing 0.5–0.8 s before it strokes (the default: 0.25–0.4 s), so that "pressed, not yet
moving" is a state a policy sees for several of its 10 Hz steps. Why: policies start the stroke while
still in the air (docs/results.md, "The weak strike"); what the press teaches leaks into the states just
before contact, and a longer press makes that "hold", not "stroke". Measured: 41 of 90 lit against 35 on
the default demos (one seed each, within the noise); the late touchdown remained."""

FULL_STROKE = DemonstratorParams(lift_on_flame=False)
"""The expert finishing every stroke it planned (60–75 mm) before it lifts, lit or not (the default lifts
one reaction time after ignition). Why: 30 of 40 default demos lift on the flame, 0.3–0.5 s into the
stroke, a cue that comes one reaction time before the lift and that a 10 Hz policy cannot foresee. The
policy learns "lift about half-way up the strip" from where it is, not from whether the match has lit,
and its own strokes, which heat the head more slowly, end before they ignite (the ``short`` weak
strikes). With this expert the lift is set by the stroke's progress, which the policy observes.
Measured (the 48-epoch ``cpu`` recipe, two seeds, 720 trials): 58.5 % lit against 44.9 % on the default
demos, weak strikes 22.5 % against 31.4 %, the seeds 6 points apart instead of 25 (docs/results.md,
"An expert that finishes its stroke")."""

EXPERT_VARIANTS: dict[str, DemonstratorParams] = {
    "wide": WIDE_TOUCHDOWN,
    "long-press": LONG_PRESS,
    "full-stroke": FULL_STROKE,
}
"""Named changes of the expert's choices for collection plans (``thesis-jostled-<name>``)."""


class Phase(str, enum.Enum):
    TRANSFER = "transfer"
    APPROACH = "approach"
    PRESS = "press"
    STROKE = "stroke"
    LIFT = "lift"
    RETREAT = "retreat"
    WAIT = "wait"
    DONE = "done"


def min_jerk(x: float) -> float:
    """Minimum-jerk profile 0→1 for x in [0, 1]."""
    x = min(max(x, 0.0), 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


class Demonstrator:
    """Call :meth:`__call__` once per tick as the cell's driver; returns True when done."""

    def __init__(self, cell: SimWorkCell, params: DemonstratorParams = DemonstratorParams(), seed: int | None = None):
        self.params = p = params
        rng = np.random.default_rng(np.random.SeedSequence(cell.seed if seed is None else seed, spawn_key=(7,)))
        u = lambda lo_hi: float(rng.uniform(*lo_hi))  # noqa: E731
        plate = cell.config.plate
        self.normal = plate.normal
        self.stroke_dir = plate.stroke_direction
        angle_est = cell.true_angle_rad + math.radians(p.pose_noise_angle_deg) * rng.standard_normal()
        coverage_est = cell.true_coverage_m + p.pose_noise_coverage_m * rng.standard_normal()
        psi_normal_in = math.atan2(-self.normal[0], -self.normal[2])
        tilt = math.radians(u(p.attack_tilt_deg))
        self.rotation = hand_rotation(psi_normal_in + tilt + angle_est)
        self.quat = np.array(rotation_to_quaternion_xyzw(self.rotation))
        self.tip_offset_world = self.rotation @ cell.config.grasp.tip_offset_in_ee(angle_est, coverage_est)
        start = np.asarray(plate.center_m) + u(p.start_along_m) * self.stroke_dir
        start = start + p.start_across_std_m * rng.standard_normal() * plate.lateral
        self.contact_point = start + (cell.config.match.head_radius_m) * self.normal
        self.standoff = u(p.standoff_m)
        self.transfer_time = u(p.transfer_time_s)
        self.approach_speed = u(p.approach_speed_m_per_s)
        self.reaction_delay = u(p.reaction_delay_s)
        self.press_force = u(p.press_force_n)
        self.press_settle = u(p.press_settle_s)
        self.stroke_length = u(p.stroke_length_m)
        self.stroke_time = self.stroke_length / u(p.stroke_speed_m_per_s)
        self.retreat_time = u(p.retreat_time_s)
        self.wait_time = u(p.wait_s)

        self.home_pose = cell.robot.ee_pose()
        self.phase = Phase.TRANSFER
        self.phase_start = 0.0
        self.depth = 0.0
        self.depth_integral = 0.0
        self.force_filtered = 0.0
        self.contact_felt_at: float | None = None
        self.phase_log: list[tuple[str, float]] = [(Phase.TRANSFER.value, 0.0)]
        self._lift_from = np.zeros(3)
        self._retreat_from = np.zeros(7)

    # --- helpers -------------------------------------------------------------
    def _tcp_for_tip(self, tip: np.ndarray) -> np.ndarray:
        return np.concatenate([tip - self.tip_offset_world, self.quat])

    def _enter(self, phase: Phase, t: float) -> None:
        self.phase = phase
        self.phase_start = t
        self.phase_log.append((phase.value, t))

    def _felt_force(self, cell: SimWorkCell) -> float:
        """Contact force along the plate normal as the person feels it (N), low-passed."""
        wrench = cell.robot.wrench_estimate
        felt = float(wrench[0] * self.normal[0] + wrench[1] * self.normal[1] + wrench[2] * self.normal[2])
        alpha = cell.dt_s / self.params.force_filter_s
        self.force_filtered += alpha * (felt - self.force_filtered)
        return self.force_filtered

    def _press_target(self, cell: SimWorkCell, t: float, along_m: float) -> np.ndarray:
        p = self.params
        ramp = min(1.0, (t - self.press_began) / 0.15)
        wanted = self.press_force * ramp
        error = wanted - self.force_filtered
        self.depth_integral += p.force_gain_m_per_n_s * error * cell.dt_s
        depth = wanted / p.press_stiffness_guess_n_per_m + self.depth_integral
        tip = self.contact_point + along_m * self.stroke_dir - depth * self.normal
        return self._tcp_for_tip(tip)

    # --- driver ---------------------------------------------------------------
    def __call__(self, cell: SimWorkCell) -> bool:
        t = cell.time_s()
        p = self.params
        elapsed = t - self.phase_start
        self._felt_force(cell)
        match = cell.match
        if self.phase is Phase.TRANSFER:
            s = min_jerk(elapsed / self.transfer_time)
            goal = self._tcp_for_tip(self.contact_point + self.standoff * self.normal)
            pose = np.empty(7)
            pose[:3] = self.home_pose[:3] + s * (goal[:3] - self.home_pose[:3])
            pose[3:] = slerp(self.home_pose[3:], self.quat, s)
            cell.robot.command_target(pose)
            if elapsed >= self.transfer_time:
                self._enter(Phase.APPROACH, t)
        elif self.phase is Phase.APPROACH:
            travel = self.approach_speed * elapsed
            tip_target = self.contact_point + (self.standoff - travel) * self.normal
            cell.robot.command_target(self._tcp_for_tip(tip_target))
            if self.contact_felt_at is None and self.force_filtered > p.contact_threshold_n:
                self.contact_felt_at = t
            if self.contact_felt_at is not None and t - self.contact_felt_at >= self.reaction_delay:
                # Re-anchor on where the tip actually touched (the person follows the
                # surface), starting the press depth where the approach target already
                # is so that the hand does not jump.
                self.contact_point = cell.tip_position.copy()
                self.depth_integral = float(np.dot(self.contact_point - tip_target, self.normal))
                self.press_began = t
                self._enter(Phase.PRESS, t)
            elif travel > self.standoff + 0.03:
                self._enter(Phase.LIFT, t)
                self._lift_from = cell.robot.ee_pose()[:3]
        elif self.phase is Phase.PRESS:
            cell.robot.command_target(self._press_target(cell, t, 0.0))
            if elapsed >= self.press_settle:
                self._enter(Phase.STROKE, t)
        elif self.phase is Phase.STROKE:
            along = self.stroke_length * min_jerk(elapsed / self.stroke_time)
            cell.robot.command_target(self._press_target(cell, t, along))
            flame_seen = match.lit and t - match.events.ignition_t_s >= self.reaction_delay
            stop_now = match.broken or (flame_seen and p.lift_on_flame)
            if elapsed >= self.stroke_time or stop_now:
                self._lift_from = cell.robot.active_target[:3]
                self._enter(Phase.LIFT, t)
        elif self.phase is Phase.LIFT:
            s = min_jerk(elapsed / p.lift_time_s)
            pose = self._tcp_for_tip(np.zeros(3))
            pose[:3] = self._lift_from + s * p.lift_m * self.normal + 0.3 * s * p.lift_m * self.stroke_dir
            cell.robot.command_target(pose)
            if elapsed >= p.lift_time_s:
                self._retreat_from = pose
                self._enter(Phase.RETREAT, t)
        elif self.phase is Phase.RETREAT:
            s = min_jerk(elapsed / self.retreat_time)
            pose = np.empty(7)
            pose[:3] = self._retreat_from[:3] + s * (self.home_pose[:3] - self._retreat_from[:3])
            pose[3:] = slerp(self._retreat_from[3:], self.home_pose[3:], s)
            cell.robot.command_target(pose)
            if elapsed >= self.retreat_time:
                self._enter(Phase.WAIT, t)
        elif self.phase is Phase.WAIT:
            if elapsed >= self.wait_time:
                self._enter(Phase.DONE, t)
        return self.phase is Phase.DONE
