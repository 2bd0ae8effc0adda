"""The simulated match-lighting work cell: Panda + match + plate + three sensors at 1 kHz.

One :class:`SimWorkCell` is one trial (or one demonstration): it is built
for a match pose and a seed, stepped tick by tick (1 ms), and asked for its
:class:`~tactilab.robot.sim.outcome.TrialResult` at the end. Everything
random comes from the seed, split into independent streams (grasp, match,
wrench noise, each sensor) so that rendering a sensor or not never changes
the physics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Iterable

import numpy as np
import pinocchio as pin

from tactilab.robot.control import CartesianImpedanceController, ImpedanceConfig, SafetyConfig
from tactilab.robot.interfaces import SampleCallback, WorkCell
from tactilab.robot.sim.arm import ArmParams, load_panda, solve_ik
from tactilab.robot.sim.match_physics import MatchParams, MatchPhysics
from tactilab.robot.sim.outcome import TrialResult, classify
from tactilab.robot.sim.perturbation import Perturbation, PerturbationKind, PerturbationSchedule
from tactilab.robot.sim.sensor_scene import GraspGeometry, PlateGeometry, SensorScene
from tactilab.robot.sim.sensors import EvetacConfig, GelSightConfig, RealSenseConfig
from tactilab.robot.sim.sim_robot import SimRobot
from tactilab.robot.sim.sim_sensors import SimSensorRig

HOME_SEED_Q = np.array([0.0, -0.9, 0.0, -2.8, 0.0, 3.0, 0.79])
"""IK seed on the elbow-up branch that points the hand forward at the plate."""


def hand_rotation(pitch_rad: float) -> np.ndarray:
    """EE orientation with the fingers' y axis along world −y and EE z at ``pitch_rad``.

    ``pitch_rad`` is the angle of EE z in the world x–z plane measured from
    world +z towards +x (π/2: pointing forward, π: pointing down). All poses of
    the task are of this planar family; only the demonstrator's variation and
    the policy leave it.
    """
    c, s = math.cos(pitch_rad - math.pi), math.sin(pitch_rad - math.pi)
    rot_y = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return rot_y @ np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class MatchPose:
    """A labelled in-hand pose: the thesis' coverage class (mm) and angle class (deg)."""

    coverage_mm: float
    angle_deg: float


COVERAGE_CLASSES_MM = (7.0, 14.0, 21.0)
"""Thesis §5.2: Short, Middle, Long."""
ANGLE_CLASSES_DEG = (-20.0, -10.0, 0.0, 10.0, 20.0, 30.0)
THESIS_POSES = tuple(MatchPose(c, a) for c in COVERAGE_CLASSES_MM for a in ANGLE_CLASSES_DEG)


@dataclass(frozen=True)
class SimCellConfig:
    """Everything that defines the simulated cell; every number has a unit and a reason."""

    arm: ArmParams = field(default_factory=ArmParams)
    impedance: ImpedanceConfig = field(default_factory=ImpedanceConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    match: MatchParams = field(default_factory=MatchParams)
    grasp: GraspGeometry = field(default_factory=GraspGeometry)
    plate: PlateGeometry = field(default_factory=PlateGeometry)
    gelsight: GelSightConfig = field(default_factory=GelSightConfig)
    evetac: EvetacConfig = field(default_factory=EvetacConfig)
    realsense: RealSenseConfig = field(default_factory=RealSenseConfig)
    render_sensors: bool = True
    """False runs physics only (benchmarks, demonstrator statistics)."""
    proprio_rate_hz: float = 600.0
    """Thesis Table 4.1: proprioception recorded at 600 Hz."""
    home_position_m: tuple[float, float, float] = (0.45, 0.0, 0.56)
    """Start TCP position, ~12 cm in front of the plate. Assumption (thesis: a fixed start pose)."""
    home_pitch_deg: float = 125.0
    """Start EE z direction: forward and 35° down (see :func:`hand_rotation`)."""
    grasp_error_coverage_mm: float = 6.0
    """Thesis §5.2: coverage has an average error of ±6 mm (uniform here)."""
    grasp_error_angle_deg: float = 5.0
    """Thesis §5.2: angle has an average error of ±5° (uniform here)."""
    wrench_noise_n: float = 0.08
    """Std of the external wrench estimate noise (N), like the Panda's torque-based estimate. Assumption."""
    time_limit_s: float = 20.0
    """A trial that has not finished by then is a timeout (or no_contact)."""


def with_home_shift(config: SimCellConfig, along_m: float, normal_m: float) -> SimCellConfig:
    """``config`` with its start TCP position moved ``along_m`` up the strip and ``normal_m`` away from
    the plate (metres; negative: down the strip / towards the plate); the start orientation is kept."""
    plate = config.plate
    home = np.asarray(config.home_position_m, dtype=float)
    home = home + along_m * np.asarray(plate.stroke_direction) + normal_m * np.asarray(plate.normal)
    return replace(config, home_position_m=tuple(float(v) for v in home))


class SimWorkCell(WorkCell):
    """A simulated trial: construct, then :meth:`step` / :meth:`run`, then :meth:`result`."""

    def __init__(
        self,
        config: SimCellConfig | None = None,
        pose: MatchPose = MatchPose(14.0, 0.0),
        seed: int = 0,
        perturbations: Iterable[Perturbation] = (),
        grasp_error: bool = True,
    ):
        self.config = config = config or SimCellConfig()
        self.pose_label = pose
        self.seed = seed
        streams = np.random.SeedSequence(seed).spawn(6)
        grasp_rng, match_rng, noise_rng = (np.random.default_rng(s) for s in streams[:3])
        self._sensor_seeds = streams[3:]

        if grasp_error:
            dc = grasp_rng.uniform(-1.0, 1.0) * config.grasp_error_coverage_mm
            da = grasp_rng.uniform(-1.0, 1.0) * config.grasp_error_angle_deg
        else:
            dc = da = 0.0
        self.true_coverage_m = max(0.5, pose.coverage_mm + dc) * 1e-3
        self.true_angle_rad = math.radians(pose.angle_deg + da)
        """True in-hand pose at grasp time (before any slip)."""
        self.slip_angle_rad = 0.0
        self._noise_rng = noise_rng
        self._noise_block = np.zeros((0, 6))
        self._noise_index = 0

        self.model, self.visual_model, self.tcp_frame = load_panda(config.arm)
        self.data = self.model.createData()
        self.dt_s = 1.0 / config.arm.control_rate_hz
        self.tick = 0
        self.home_rotation = hand_rotation(math.radians(config.home_pitch_deg))
        self.q = solve_ik(self.model, self.tcp_frame, np.array(config.home_position_m), self.home_rotation, HOME_SEED_Q)
        self.dq = np.zeros(self.model.nv)
        controller = CartesianImpedanceController(config.impedance, nullspace_target_q=self.q.copy())
        joint_limits_rad = (self.model.lowerPositionLimit, self.model.upperPositionLimit)
        self.robot = SimRobot(self, controller, config.safety, joint_limits_rad)
        self.match = MatchPhysics(config.match, config.plate, match_rng)
        self.perturbations = PerturbationSchedule.of(perturbations)
        self._subscribers: list[SampleCallback] = []
        self.finished = False
        self._proprio_period_ticks = config.arm.control_rate_hz / config.proprio_rate_hz
        self._next_proprio_tick = 0.0
        self._tip_offset = np.zeros(3)
        self._wrench_nonzero = False
        self._tip_offset_angle = math.nan
        self._tip_offset_broken = False
        self._lever = np.zeros(3)
        self._contact_wrench = np.zeros(6)
        self._perturbation_wrench = np.zeros(6)
        self.tip_push_n = 0.0
        self.blackout = False
        self._update_kinematics()
        self.robot.reset_target()
        self.rig = SimSensorRig(self, config, self._sensor_seeds, self.publish) if config.render_sensors else None
        self.sensors = self.rig.sensors if self.rig else {}

    # --- WorkCell interface -------------------------------------------------
    def time_s(self) -> float:
        # Divide rather than multiply by dt: 7520 / 1000 is exactly 7.52, 7520 * 0.001 is not.
        return self.tick / self.config.arm.control_rate_hz

    def subscribe(self, callback: SampleCallback) -> Callable[[], None]:
        self._subscribers.append(callback)
        return lambda: self._subscribers.remove(callback) if callback in self._subscribers else None

    def close(self) -> None:
        self._subscribers.clear()

    def publish(self, stream: str, t_s: float, payload: object) -> None:
        for callback in list(self._subscribers):
            callback(stream, t_s, payload)

    # --- match state --------------------------------------------------------
    @property
    def match_angle_rad(self) -> float:
        """Current in-hand angle: grasp angle + slip + elastic gel rotation."""
        return self.true_angle_rad + self.slip_angle_rad + self.match.elastic_rotation_rad(self.true_coverage_m)

    def tip_offset_in_ee(self) -> np.ndarray:
        """Current tip position in the EE frame (m); a short stub once broken."""
        grasp = self.config.grasp
        offset = grasp.tip_offset_in_ee(self.match_angle_rad, self.true_coverage_m)
        if self.match.broken:
            edge = np.array([0.0, 0.0, grasp.pad_edge_z_m])
            offset = edge + self.config.match.broken_stub_fraction * (offset - edge)
        return offset

    def _update_kinematics(self) -> None:
        self.jacobian = pin.computeFrameJacobian(self.model, self.data, self.q, self.tcp_frame, pin.LOCAL_WORLD_ALIGNED)
        placement = self.data.oMf[self.tcp_frame]
        self.ee_position = placement.translation
        self.ee_rotation = placement.rotation
        angle = self.match_angle_rad
        if angle != self._tip_offset_angle or self.match.broken != self._tip_offset_broken:
            self._tip_offset = self.tip_offset_in_ee()
            self._lever_local = self._tip_offset - np.array([0.0, 0.0, self.config.grasp.pad_edge_z_m])
            self._tip_offset_angle, self._tip_offset_broken = angle, self.match.broken
        self._lever = self.ee_rotation @ self._lever_local
        self._tip_arm = self.ee_rotation @ self._tip_offset
        self.tip_position = self.ee_position + self._tip_arm

    # --- the 1 kHz tick -----------------------------------------------------
    def step(self) -> None:
        """Advance the cell by one control tick (1 ms)."""
        if self.tick == 0 and self._subscribers and self._next_proprio_tick == 0.0:
            # The t = 0 sample, published once someone has had the chance to subscribe.
            self._next_proprio_tick = self._proprio_period_ticks
            self.publish("proprio", 0.0, self.robot.state())
        t = self.time_s()
        robot = self.robot
        self._apply_perturbations(t)
        tau = robot.control_torque(self.q, self.dq, self.jacobian, self.ee_position, self.ee_rotation)

        match = self.match
        tip = self.tip_position.tolist()
        wrench = self._contact_wrench
        if match.gap_m(tip) < 0.0 or self.tip_push_n:
            twist = (self.jacobian @ self.dq).tolist()
            rx, ry, rz = self._tip_arm.tolist()
            vx, vy, vz, wx, wy, wz = twist
            tip_velocity = (vx + wy * rz - wz * ry, vy + wz * rx - wx * rz, vz + wx * ry - wy * rx)
            pad_axis = self.ee_rotation[:, 1].tolist()
            lever = self._lever.tolist()
            fx, fy, fz = match.step(t, self.dt_s, tip, tip_velocity, lever, pad_axis, self.true_coverage_m).force_n
            if self.tip_push_n:
                # Tactile perturbation: a push across the stick in the pad plane (EE x).
                px, py, pz = (self.tip_push_n * self.ee_rotation[:, 0]).tolist()
                fx, fy, fz = fx + px, fy + py, fz + pz
                lx, ly, lz = lever
                match.grip_moment_n_m += (
                    (ly * pz - lz * py) * pad_axis[0] + (lz * px - lx * pz) * pad_axis[1] + (lx * py - ly * px) * pad_axis[2]
                )
        else:
            match.free_tick(self.dt_s)
            fx = fy = fz = 0.0
        if fx or fy or fz:
            wrench[:] = (fx, fy, fz, ry * fz - rz * fy, rz * fx - rx * fz, rx * fy - ry * fx)
            tau = tau + self.jacobian.T @ (wrench + self._perturbation_wrench)
        else:
            if self._wrench_nonzero:
                wrench[:] = 0.0
            if self.robot.perturbing:
                tau = tau + self.jacobian.T @ self._perturbation_wrench
        self._wrench_nonzero = bool(fx or fy or fz)
        tau -= self.config.arm.joint_damping_n_m_s_per_rad * self.dq

        slip_rate = match.slip_rate_rad_per_s(self.true_coverage_m) if match.grip_moment_n_m else 0.0
        if slip_rate:
            self.slip_angle_rad += slip_rate * self.dt_s
            self.match.events.slip_rad = self.slip_angle_rad

        ddq = pin.aba(self.model, self.data, self.q, self.dq, tau)
        self.dq += ddq * self.dt_s
        self.q = self.q + self.dq * self.dt_s
        self.tick += 1
        self._update_kinematics()
        robot.after_tick(self.external_wrench_estimate_fn)

        if self.rig is not None:
            self.rig.after_tick(self.time_s())
        if self._subscribers and self.tick >= self._next_proprio_tick:
            self._next_proprio_tick += self._proprio_period_ticks
            self.publish("proprio", self.time_s(), robot.state())

    @property
    def ee_linear_velocity(self) -> np.ndarray:
        """TCP linear velocity in the world (m/s)."""
        return self.jacobian[:3] @ self.dq

    def external_wrench_estimate_fn(self) -> np.ndarray:
        """External wrench at the TCP as the robot would estimate it (N, N·m), with sensor noise."""
        if self._noise_index >= len(self._noise_block):
            # Drawn a second at a time: one generator call per tick costs more than the tick's physics.
            self._noise_block = self.config.wrench_noise_n * self._noise_rng.standard_normal((1000, 6))
            self._noise_index = 0
        noise = self._noise_block[self._noise_index]
        self._noise_index += 1
        return self._contact_wrench + self._perturbation_wrench + noise

    def _apply_perturbations(self, t: float) -> None:
        if not self.perturbations.items:
            return
        in_approach = self.match.events.first_contact_t_s is None
        active = self.perturbations.update(t, in_approach)
        self._perturbation_wrench[:] = 0.0
        self.tip_push_n = 0.0
        self.blackout = False
        for item in active:
            kind = item.perturbation.kind
            if kind is PerturbationKind.FORCE:
                if item.direction is None:
                    d = item.perturbation.direction or tuple(self.ee_rotation[:, 1])
                    item.direction = tuple(float(v) for v in np.asarray(d) / np.linalg.norm(d))
                self._perturbation_wrench[:3] += item.perturbation.magnitude * np.asarray(item.direction)
            elif kind is PerturbationKind.VISUAL:
                self.blackout = True
            elif kind is PerturbationKind.TACTILE:
                self.tip_push_n += item.perturbation.magnitude
        self.robot.perturbing = bool(np.any(self._perturbation_wrench))

    # --- running and results ------------------------------------------------
    def run(self, duration_s: float, driver: Callable[["SimWorkCell"], bool] | None = None) -> None:
        """Step for ``duration_s``; ``driver(cell)`` is called before every tick and
        returns True when the trial is finished (it stops the loop)."""
        end_tick = self.tick + int(round(duration_s / self.dt_s))
        while self.tick < end_tick:
            if driver is not None and driver(self):
                self.finished = True
                return
            self.step()

    def sensor_scene(self) -> SensorScene:
        """Snapshot of what the sensors see now."""
        wrench_ee = self.ee_rotation.T @ self._contact_wrench[:3]
        if self.tip_push_n:
            wrench_ee = wrench_ee + np.array([self.tip_push_n, 0.0, 0.0])
        in_plane = math.hypot(wrench_ee[0], wrench_ee[2])
        t = self.time_s()
        return SensorScene(
            t_s=t,
            match_angle_rad=self.match_angle_rad,
            match_coverage_m=self.true_coverage_m,
            grip_force_n=self.config.match.grip_force_n,
            pad_normal_load_n=abs(float(wrench_ee[1])) + 0.3 * in_plane,
            pad_shear_n=0.5 * np.array([wrench_ee[0], wrench_ee[2]]),
            sliding_speed_m_per_s=self.match.last.sliding_speed_m_per_s,
            in_contact=self.match.last.in_contact,
            tip_normal_force_n=self.match.last.normal_force_n,
            ee_accel_m_per_s2=np.zeros(3),
            ee_position_m=self.ee_position.copy(),
            ee_rotation=self.ee_rotation.copy(),
            tip_position_m=self.tip_position.copy(),
            lit=self.match.flame_burning(t),
            flame_age_s=self.match.flame_age_s(t),
            broken=self.match.broken,
            broken_free_length_m=float(np.linalg.norm(self._lever)) if self.match.broken else 0.0,
            realsense_blackout=self.blackout,
            tip_push_n=self.tip_push_n,
        )

    def result(self) -> TrialResult:
        """Outcome so far (final once the trial is finished or timed out)."""
        return classify(self.match.events, self.time_s(), self.finished, self.robot.guard.stop_reason)
