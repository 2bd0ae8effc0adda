"""The match against the striker plate: tip contact, grasp slip, ignition, breakage.

Called once per 1 kHz physics tick by the cell with the tip's position and
velocity; returns the contact force on the tip, which the cell feeds back to
the arm through the tip Jacobian. Works on Python floats: a numpy call costs
about a microsecond and this runs 1000 times per simulated second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tactilab.robot.sim.sensor_scene import PlateGeometry


@dataclass(frozen=True)
class MatchParams:
    """Contact and task physics. Thesis values where it gives them, else marked assumptions."""

    contact_stiffness_n_per_m: float = 2000.0
    """Penalty normal stiffness of head + gel grasp + plate in series. Assumption:
    the match pivots in the soft gel pads, so the held tip is far softer than
    wood on plastic; with the 1200 N/m controller in series ~750 N/m at the tip."""
    contact_damping_n_s_per_m: float = 25.0
    """Normal damping (gel losses). Assumption: ~0.1 of critical for the arm's
    5–10 kg apparent mass at the tip, enough to stop contact chatter at 1 kHz."""
    head_radius_m: float = 0.002
    """Match head radius (thesis §4.1: 4 mm section)."""
    friction_strip: float = 0.6
    """Coulomb friction of the head on striker paper (rough glass-powder coating). Assumption."""
    friction_plate: float = 0.3
    """Coulomb friction on the bare 3D-printed plate. Assumption."""
    friction_smoothing_m_per_s: float = 0.004
    """Velocity over which friction ramps to its Coulomb value, keeps 1 kHz explicit steps stable. Assumption."""
    ignition_force_min_n: float = 0.8
    """Below this normal force the head only polishes the strip. Assumption."""
    ignition_force_max_n: float = 4.5
    """Above this the head digs in and crumbles instead of igniting. Assumption."""
    ignition_speed_min_m_per_s: float = 0.06
    """Minimum sliding speed for frictional heating to outrun conduction. Assumption."""
    ignition_work_j: float = 0.020
    """Friction work within the force/speed window that lights a median match. Assumption:
    about 17 mm of good stroke at 2 N and 0.6 friction (strips are ~20 mm of a 60–75 mm stroke)."""
    ignition_work_spread: float = 0.25
    """Log-normal spread of the ignition work between matches (match-to-match quality). Assumption."""
    heat_decay_time_s: float = 0.8
    """Friction heat accumulated in the head relaxes with this time constant. Assumption."""
    break_moment_n_m: float = 0.42
    """Bending moment at the grasp edge that snaps the stick. Assumption: thin cheap
    matches; at ~85 mm free length this is ~5 N across the stick."""
    break_moment_spread: float = 0.12
    """Relative spread of the breaking moment between matches. Assumption."""
    grip_force_n: float = 20.0
    """Gripper squeeze on the match. Assumption: Franka gripper default grasp force range."""
    gel_friction: float = 1.0
    """Silicone gel on wood. Assumption."""
    grip_lever_base_m: float = 0.002
    """Lever of the grip friction about the grasp with no coverage. Assumption."""
    slip_viscosity_n_m_s_per_rad: float = 0.6
    """Resistance to in-hand rotation once the grip moment is exceeded. Assumption."""
    gel_rotational_stiffness_n_m_per_rad: float = 6.0
    """Elastic in-hand rotation below the slip limit (gel shear). Assumption."""
    flame_duration_s: float = 5.0
    """A safety match burns a few seconds after lighting (thesis §4.1: wait for the fire to go out)."""
    broken_stub_fraction: float = 0.35
    """Fraction of the free length left on the stub after breaking. Assumption."""

    def grip_moment_limit_n_m(self, coverage_m: float) -> float:
        """Moment the grasp holds before the match rotates in the hand (N·m): more coverage holds more."""
        return self.gel_friction * self.grip_force_n * (self.grip_lever_base_m + 0.25 * max(coverage_m, 0.0))


@dataclass
class MatchEvents:
    """What happened to the match during a trial (times in s on the cell clock)."""

    first_contact_t_s: float | None = None
    first_strip_contact_t_s: float | None = None
    ignition_t_s: float | None = None
    break_t_s: float | None = None
    strip_slide_m: float = 0.0
    """Distance slid on the strip while in contact."""
    off_strip_slide_m: float = 0.0
    """Distance slid on the plate outside the strip."""
    window_slide_m: float = 0.0
    """Distance slid on the strip inside the ignition force/speed window."""
    max_normal_force_n: float = 0.0
    strip_contact_s: float = 0.0
    """Time the head touched the strip; split below into why it did not heat the head."""
    strip_light_s: float = 0.0
    """… pressing below ``ignition_force_min_n`` (polishing)."""
    strip_heavy_s: float = 0.0
    """… pressing above ``ignition_force_max_n`` (digging in)."""
    strip_slow_s: float = 0.0
    """… force in the window but sliding slower than ``ignition_speed_min_m_per_s``."""
    heat_fraction: float = 0.0
    """Friction work in the window as a fraction of this match's ignition work (1 = lit)."""
    touchdown_m: float | None = None
    """Where the head first touched the plate, up the strip (the stroke direction) from its centre (m)."""
    liftoff_m: float | None = None
    """Where it touched last, on the same axis (m): with ``touchdown_m``, where on the strip the stroke ran
    (a policy that starts the stroke in the air touches down further up than its demonstrations)."""
    slip_rad: float = 0.0
    """Accumulated in-hand rotation from slip (signed)."""

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class ContactResult:
    """Per-tick contact output (world frame)."""

    force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    normal_force_n: float = 0.0
    sliding_speed_m_per_s: float = 0.0
    in_contact: bool = False
    on_strip: bool = False


class MatchPhysics:
    """State of one match in the hand and its interaction with the plate."""

    def __init__(self, params: MatchParams, plate: PlateGeometry, rng: np.random.Generator):
        self.params = params
        self.plate = plate
        self._center = tuple(float(v) for v in plate.center_m)
        self._normal = tuple(float(v) for v in plate.normal)
        self._along = tuple(float(v) for v in plate.strip_direction)
        self._across = tuple(float(v) for v in plate.lateral)
        self.ignition_work_j = params.ignition_work_j * math.exp(params.ignition_work_spread * rng.standard_normal())
        self.break_moment_n_m = params.break_moment_n_m * (
            1.0 + params.break_moment_spread * float(np.clip(rng.standard_normal(), -2.5, 2.5))
        )
        self.heat_j = 0.0
        self.lit = False
        self.broken = False
        self.events = MatchEvents()
        self.last = ContactResult()
        self.grip_moment_n_m = 0.0
        """In-plane moment the grasp currently carries (N·m, about EE y)."""

    def flame_age_s(self, t_s: float) -> float:
        """Seconds since ignition, 0 when not lit."""
        return t_s - self.events.ignition_t_s if self.lit and self.events.ignition_t_s is not None else 0.0

    def flame_burning(self, t_s: float) -> bool:
        return self.lit and self.flame_age_s(t_s) < self.params.flame_duration_s

    def gap_m(self, tip: list[float]) -> float:
        """Distance of the head's surface from the plate plane (m); negative when pressed in."""
        cx, cy, cz = self._center
        nx, ny, nz = self._normal
        return (tip[0] - cx) * nx + (tip[1] - cy) * ny + (tip[2] - cz) * nz - self.params.head_radius_m

    def free_tick(self, dt_s: float) -> None:
        """A tick without contact: only the head's friction heat relaxes."""
        if self.heat_j > 0.0:
            self.heat_j *= 1.0 - dt_s / self.params.heat_decay_time_s
        if self.last.in_contact:
            self.last = ContactResult()
        self.grip_moment_n_m = 0.0

    def step(
        self,
        t_s: float,
        dt_s: float,
        tip: tuple[float, float, float],
        tip_velocity: tuple[float, float, float],
        lever: tuple[float, float, float],
        pad_axis: tuple[float, float, float],
        coverage_m: float,
    ) -> ContactResult:
        """Advance one tick.

        ``tip`` / ``tip_velocity`` in world (m, m/s); ``lever`` is the vector from
        the grasp edge to the tip (m, world), ``pad_axis`` the EE y axis in the
        world (the in-hand rotation axis). Returns the force on the tip.
        Also updates the in-hand moment (:attr:`grip_moment_n_m`) the cell uses for slip.
        """
        p = self.params
        cx, cy, cz = self._center
        nx, ny, nz = self._normal
        rx, ry, rz = tip[0] - cx, tip[1] - cy, tip[2] - cz
        gap = rx * nx + ry * ny + rz * nz - p.head_radius_m
        if self.heat_j > 0.0:
            self.heat_j *= 1.0 - dt_s / p.heat_decay_time_s
        if gap >= 0.0 or self.broken:
            return self._no_contact()
        ax, ay, az = self._along
        bx, by, bz = self._across
        along = rx * ax + ry * ay + rz * az
        across = rx * bx + ry * by + rz * bz
        if along * along + across * across > self.plate.radius_m**2 or gap < -0.02:
            # Beside the disc, or far behind its surface (passed the edge): no contact.
            return self._no_contact()
        on_strip = abs(across) <= 0.5 * self.plate.strip_width_m and abs(along) <= 0.5 * self.plate.strip_length_m
        force, normal, speed, mu = self._penalty_contact_force(gap, tip_velocity, on_strip)
        self._record_contact(t_s, dt_s, normal, speed, on_strip, -along)
        if (
            on_strip
            and not self.lit
            and p.ignition_force_min_n <= normal <= p.ignition_force_max_n
            and speed >= p.ignition_speed_min_m_per_s
        ):
            self._heat_towards_ignition(t_s, dt_s, mu, normal, speed)
        self._load_grasp_and_stick(t_s, force, lever, pad_axis)
        self.last = ContactResult(force, normal, speed, True, on_strip)
        return self.last

    def _no_contact(self) -> ContactResult:
        self.grip_moment_n_m = 0.0
        self.last = ContactResult()
        return self.last

    def _penalty_contact_force(
        self, gap_m: float, tip_velocity: tuple[float, float, float], on_strip: bool
    ) -> tuple[tuple[float, float, float], float, float, float]:
        """Force on the tip (N, world) from a spring-damper normal and smoothed Coulomb friction.

        Returns ``(force_n, normal_force_n, sliding_speed_m_per_s, friction_coefficient)``.
        """
        p = self.params
        nx, ny, nz = self._normal
        vx, vy, vz = tip_velocity
        vn = vx * nx + vy * ny + vz * nz
        normal = max(0.0, -p.contact_stiffness_n_per_m * gap_m - p.contact_damping_n_s_per_m * vn)
        tx, ty, tz = vx - vn * nx, vy - vn * ny, vz - vn * nz
        speed = math.sqrt(tx * tx + ty * ty + tz * tz)
        mu = p.friction_strip if on_strip else p.friction_plate
        scale = -mu * normal / math.sqrt(speed * speed + p.friction_smoothing_m_per_s**2)
        force = (normal * nx + scale * tx, normal * ny + scale * ty, normal * nz + scale * tz)
        return force, normal, speed, mu

    def _record_contact(
        self, t_s: float, dt_s: float, normal_n: float, speed_m_per_s: float, on_strip: bool, up_strip_m: float
    ) -> None:
        """First-contact times and places, peak force and sliding distance on and off the strip."""
        ev = self.events
        if ev.first_contact_t_s is None and normal_n > 0.05:
            ev.first_contact_t_s = t_s
            ev.touchdown_m = up_strip_m
        if on_strip and ev.first_strip_contact_t_s is None and normal_n > 0.05:
            ev.first_strip_contact_t_s = t_s
        ev.max_normal_force_n = max(ev.max_normal_force_n, normal_n)
        if normal_n > 0.05:
            ev.liftoff_m = up_strip_m
            if on_strip:
                ev.strip_slide_m += speed_m_per_s * dt_s
                self._record_strip_window(dt_s, normal_n, speed_m_per_s)
            else:
                ev.off_strip_slide_m += speed_m_per_s * dt_s

    def _record_strip_window(self, dt_s: float, normal_n: float, speed_m_per_s: float) -> None:
        """Where the strip contact fell relative to the ignition window: the weak-strike diagnosis."""
        ev, p = self.events, self.params
        ev.strip_contact_s += dt_s
        if normal_n < p.ignition_force_min_n:
            ev.strip_light_s += dt_s
        elif normal_n > p.ignition_force_max_n:
            ev.strip_heavy_s += dt_s
        elif speed_m_per_s < p.ignition_speed_min_m_per_s:
            ev.strip_slow_s += dt_s

    def _heat_towards_ignition(self, t_s: float, dt_s: float, mu: float, normal_n: float, speed_m_per_s: float) -> None:
        """Friction work inside the ignition window heats the head; enough of it lights the match."""
        self.events.window_slide_m += speed_m_per_s * dt_s
        self.heat_j += mu * normal_n * speed_m_per_s * dt_s
        self.events.heat_fraction = self.heat_j / self.ignition_work_j
        if self.heat_j >= self.ignition_work_j:
            self.lit = True
            self.events.ignition_t_s = t_s

    def _load_grasp_and_stick(
        self,
        t_s: float,
        force_n: tuple[float, float, float],
        lever: tuple[float, float, float],
        pad_axis: tuple[float, float, float],
    ) -> None:
        """Moment of the tip force about the grasp edge: the in-plane part rotates the match in
        the hand (:attr:`grip_moment_n_m`); the whole bending moment breaks an unlit stick."""
        fx, fy, fz = force_n
        lx, ly, lz = lever
        mx, my, mz = ly * fz - lz * fy, lz * fx - lx * fz, lx * fy - ly * fx
        px, py, pz = pad_axis
        self.grip_moment_n_m = mx * px + my * py + mz * pz
        bending = math.sqrt(mx * mx + my * my + mz * mz)
        if bending > self.break_moment_n_m and not self.lit:
            self.broken = True
            self.events.break_t_s = t_s

    def slip_rate_rad_per_s(self, coverage_m: float) -> float:
        """In-hand rotation rate from the current grasp moment (rad/s, about EE y)."""
        limit = self.params.grip_moment_limit_n_m(coverage_m)
        excess = abs(self.grip_moment_n_m) - limit
        if excess <= 0.0:
            return 0.0
        return math.copysign(excess / self.params.slip_viscosity_n_m_s_per_rad, self.grip_moment_n_m)

    def elastic_rotation_rad(self, coverage_m: float) -> float:
        """Gel shear rotation of the match under the current moment (rad), capped at the slip limit."""
        limit = self.params.grip_moment_limit_n_m(coverage_m)
        moment = max(-limit, min(limit, self.grip_moment_n_m))
        return moment / self.params.gel_rotational_stiffness_n_m_per_rad
