"""Target filtering and contact-force stop between the policy and the controller.

The robot never gets a target outside its workspace box or a jump
larger than a configured step. Every intervention is counted; none is silent.
Poses are ``[x, y, z, qx, qy, qz, qw]`` (m, scalar-last unit quaternion) in
the robot base / world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tactilab.robot.control.interpolation import slerp

__all__ = ["SafetyConfig", "SafetyGuard"]


@dataclass(frozen=True)
class SafetyConfig:
    """Limits applied to every 1 kHz target (assumptions; the thesis gives none).

    workspace_min_m / workspace_max_m: axis-aligned TCP box in the base frame,
        m. Assumption: spans the striker plate in front of the robot
        (~0.4-0.6 m out) with margin, 5 cm above the table, inside reach.
    max_target_step_m: largest TCP target move per tick, m. 0.002 = 2 m/s is
        a jump guard, not a speed limit: far above demonstrated speeds and
        about the Panda's 1.7 m/s Cartesian limit.
    max_target_rotation_step_rad: largest target rotation per tick, rad
        (0.01 = 10 rad/s, again a jump guard).
    contact_force_limit_n: TCP force norm that latches a stop, N (assumption:
        a little above the Panda's default ~20 N collision thresholds).
    """

    workspace_min_m: tuple[float, float, float] = (0.25, -0.35, 0.05)
    workspace_max_m: tuple[float, float, float] = (0.80, 0.35, 0.70)
    max_target_step_m: float = 0.002
    max_target_rotation_step_rad: float = 0.01
    contact_force_limit_n: float = 25.0

    def __post_init__(self) -> None:
        if any(lo >= hi for lo, hi in zip(self.workspace_min_m, self.workspace_max_m)):
            raise ValueError("workspace_min_m must be below workspace_max_m on every axis")
        if min(self.max_target_step_m, self.max_target_rotation_step_rad, self.contact_force_limit_n) <= 0:
            raise ValueError("step and force limits must be positive")


_COUNTER_NAMES = (
    "workspace_clamps",
    "step_clamps",
    "rotation_step_clamps",
    "force_stops",
    "held_while_stopped",
)


class SafetyGuard:
    """Clamps targets into the workspace and step limits; latches force stops.

    After a stop, :meth:`filter_target` holds the previous target (counted in
    ``held_while_stopped``) until :meth:`reset`, so a policy that keeps
    pushing cannot drive the arm on after a contact-force violation.
    """

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.config = config or SafetyConfig()
        self._lo = np.array(self.config.workspace_min_m, dtype=float)
        self._hi = np.array(self.config.workspace_max_m, dtype=float)
        self.counters: dict[str, int] = dict.fromkeys(_COUNTER_NAMES, 0)
        self.stopped = False
        self.stop_reason: str | None = None

    def reset(self) -> None:
        """Clear the stop latch and all counters (start of a trial)."""
        self.counters = dict.fromkeys(_COUNTER_NAMES, 0)
        self.stopped = False
        self.stop_reason = None

    def filter_target(self, target_pose: np.ndarray, previous_target: np.ndarray | None) -> np.ndarray:
        """Safe version of ``target_pose`` (7,), given the last target sent.

        Order: clamp the position into the box; then, if ``previous_target``
        is given, limit the position step by its length (direction kept) and
        the rotation step by slerping from the previous orientation towards
        the target; finally renormalise the quaternion. The previous target
        was itself filtered, so the box clamp still holds after the step
        limit (the box is convex). Returns a new array.
        """
        # Plain floats: this runs every 1 kHz tick and numpy's per-call
        # overhead on 3- and 4-vectors costs more than the arithmetic.
        x, y, z, qx, qy, qz, qw = np.asarray(target_pose, dtype=float).reshape(7).tolist()
        if self.stopped and previous_target is not None:
            self.counters["held_while_stopped"] += 1
            return np.array(previous_target, dtype=float).reshape(7)

        (lx, ly, lz), (hx, hy, hz) = self.config.workspace_min_m, self.config.workspace_max_m
        cx, cy, cz = min(max(x, lx), hx), min(max(y, ly), hy), min(max(z, lz), hz)
        if (cx, cy, cz) != (x, y, z):
            self.counters["workspace_clamps"] += 1
            x, y, z = cx, cy, cz

        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if norm < 1e-6:
            raise ValueError("target quaternion has (near) zero norm")
        qx, qy, qz, qw = qx / norm, qy / norm, qz / norm, qw / norm

        if previous_target is not None:
            px, py, pz, pqx, pqy, pqz, pqw = np.asarray(previous_target, dtype=float).reshape(7).tolist()
            sx, sy, sz = x - px, y - py, z - pz
            length = math.sqrt(sx * sx + sy * sy + sz * sz)
            max_step = self.config.max_target_step_m
            if length > max_step:
                self.counters["step_clamps"] += 1
                scale = max_step / length
                x, y, z = px + sx * scale, py + sy * scale, pz + sz * scale

            pnorm = math.sqrt(pqx * pqx + pqy * pqy + pqz * pqz + pqw * pqw)
            cos_half = min(abs(pqx * qx + pqy * qy + pqz * qz + pqw * qw) / pnorm, 1.0)
            angle = 2.0 * math.acos(cos_half)
            max_rot = self.config.max_target_rotation_step_rad
            if angle > max_rot:
                self.counters["rotation_step_clamps"] += 1
                prev_quat = np.array((pqx, pqy, pqz, pqw)) / pnorm
                quat = slerp(prev_quat, np.array((qx, qy, qz, qw)), max_rot / angle)
                qx, qy, qz, qw = (quat / np.linalg.norm(quat)).tolist()
        return np.array((x, y, z, qx, qy, qz, qw))

    def check_wrench(self, wrench: np.ndarray) -> bool:
        """True when the force part of ``wrench`` (6,) [N, N·m] exceeds the limit.

        The first violation latches ``stopped`` with a ``stop_reason`` and
        counts one ``force_stops``; further violations while stopped keep the
        first reason and are not counted again (one stop, one count).
        """
        fx, fy, fz = float(wrench[0]), float(wrench[1]), float(wrench[2])
        force = math.sqrt(fx * fx + fy * fy + fz * fz)
        if force <= self.config.contact_force_limit_n:
            return False
        if not self.stopped:
            self.stopped = True
            self.stop_reason = f"contact force {force:.1f} N exceeds the {self.config.contact_force_limit_n:.1f} N limit"
            self.counters["force_stops"] += 1
        return True
