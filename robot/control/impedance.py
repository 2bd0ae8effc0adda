"""Cartesian impedance controller for the Franka Panda (thesis §3.2, §4.5).

The same code drives the simulated arm and, later, the real one (through a
torque interface). One call of :meth:`CartesianImpedanceController.torque`
is one 1 kHz control tick.

Conventions (project-wide):

* Quaternions are **scalar-last** ``(x, y, z, w)``, Hamilton product,
  unit norm; a pose is ``[x, y, z, qx, qy, qz, qw]`` in metres.
* The Jacobian is pinocchio's ``LOCAL_WORLD_ALIGNED`` frame Jacobian of the
  TCP: rows ``vx, vy, vz, wx, wy, wz`` with world-aligned axes, so the 6-d
  error, stiffness and wrenches below are all expressed in world axes at
  the TCP.
* Gravity is compensated outside (as on the real robot): the torque returned
  here is the control torque ``tau_c`` of eq. (3.31) only.

Control law (eqs. 3.32-3.35):

    tau = J^T (K dx - D J dq)
        + (I - J^T (J^T)^+) (K_n (q_n - q) - D_n dq)
        + J^T F_ext

with ``D = 2 sqrt(K)`` and ``D_n = 2 sqrt(K_n)`` (the thesis's "critical"
damping; critical only for a unit apparent mass, see the tests for what it
gives on the Panda).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tactilab.robot.rotations import rotation_to_quaternion_xyzw

__all__ = ["ImpedanceConfig", "CartesianImpedanceController"]

try:
    # numpy's own LAPACK gufunc behind np.linalg.solve, minus ~3 µs of argument
    # checking per call; at 1 kHz that is 10 % of a simulated tick.
    from numpy.linalg._umath_linalg import solve1 as _solve
except ImportError:  # pragma: no cover - numpy layout changed
    _solve = np.linalg.solve


@dataclass(frozen=True)
class ImpedanceConfig:
    """Gains of the Cartesian impedance controller.

    task_stiffness: diagonal of K, (N/m, N/m, N/m, N·m/rad, N·m/rad, N·m/rad)
        along world-aligned axes at the TCP (thesis Table 5.6).
    nullspace_stiffness: K_n in N·m/rad, a scalar for all joints or 7 values.
    error_smoothing_eta: eta of the error low-pass, eq. (4.12), per 1 kHz
        tick, in (0, 1]; 1 disables the filter.
    use_external_wrench_feedforward: add ``J^T F_ext`` when a wrench is given.
    """

    task_stiffness: tuple[float, ...] = (1200.0, 1200.0, 1200.0, 50.0, 140.0, 50.0)
    nullspace_stiffness: float | tuple[float, ...] = 1.0
    error_smoothing_eta: float = 0.1
    use_external_wrench_feedforward: bool = True

    def __post_init__(self) -> None:
        if len(self.task_stiffness) != 6 or min(self.task_stiffness) < 0:
            raise ValueError("task_stiffness needs 6 non-negative values")
        kn = np.broadcast_to(np.asarray(self.nullspace_stiffness, dtype=float), (7,))
        if kn.min() < 0:
            raise ValueError("nullspace_stiffness must be non-negative")
        if not 0.0 < self.error_smoothing_eta <= 1.0:
            raise ValueError("error_smoothing_eta must lie in (0, 1]")


class CartesianImpedanceController:
    """Torque-level Cartesian impedance controller with nullspace regulation.

    Args:
        config: gains, see :class:`ImpedanceConfig`.
        nullspace_target_q: (7,) joint configuration in rad that the
            redundancy is pulled towards (e.g. the ready pose).
    """

    def __init__(self, config: ImpedanceConfig, nullspace_target_q: np.ndarray) -> None:
        self.config = config
        self._k = np.array(config.task_stiffness, dtype=float)
        self._d = 2.0 * np.sqrt(self._k)
        self._kn = np.broadcast_to(np.asarray(config.nullspace_stiffness, dtype=float), (7,)).copy()
        self._dn = 2.0 * np.sqrt(self._kn)
        self._eta = float(config.error_smoothing_eta)
        self._use_wrench = bool(config.use_external_wrench_feedforward)
        self.nullspace_target_q = np.array(nullspace_target_q, dtype=float).reshape(7)
        self._k_list = self._k.tolist()
        self._d_list = self._d.tolist()
        self._error_list = [0.0] * 6

    def reset(self) -> None:
        """Clear the error low-pass; call when (re)starting to control."""
        self._error_list = [0.0] * 6

    @property
    def last_error(self) -> np.ndarray:
        """Filtered 6-d error of the last tick (m ×3, quaternion-vector ×3), a copy."""
        return np.array(self._error_list)

    def raw_error(
        self,
        position: np.ndarray,
        rotation: np.ndarray,
        target_position: np.ndarray,
        target_quaternion: np.ndarray,
    ) -> np.ndarray:
        """Unfiltered 6-d error ``x_d - x`` in world axes, eqs. (4.9)-(4.11).

        The first three entries are metres; the last three are the vector part
        of the error quaternion (sin(angle/2)·axis, dimensionless, ≈ angle/2
        for small angles, as in the thesis and libfranka's example).
        """
        return np.array(self._raw_error_floats(position, rotation, target_position, target_quaternion))

    @staticmethod
    def _raw_error_floats(position, rotation, target_position, target_quaternion) -> tuple[float, ...]:
        px, py, pz = position.tolist()
        tx, ty, tz = target_position.tolist()
        x, y, z, w = rotation_to_quaternion_xyzw(rotation)
        dx, dy, dz, dw = target_quaternion.tolist()
        # Sign: the thesis writes -R Im(θ⁻¹θ_d) because libfranka's example
        # forms the error as x - x_d and then applies -K; we form x_d - x
        # (eq. 4.9) and apply +K, so the rotational error is +R Im(θ⁻¹θ_d),
        # which points along the axis that turns the TCP towards the target.
        # θ and -θ are the same rotation; flipping θ_d into θ's hemisphere
        # makes the error take the short way round (|angle| ≤ π) instead of
        # winding the wrist the long way.
        if x * dx + y * dy + z * dz + w * dw < 0.0:
            dx, dy, dz, dw = -dx, -dy, -dz, -dw
        # Im(θ⁻¹ ⊗ θ_d) with θ⁻¹ = (-x, -y, -z, w) for a unit quaternion.
        ex = w * dx - x * dw - y * dz + z * dy
        ey = w * dy - y * dw - z * dx + x * dz
        ez = w * dz - z * dw - x * dy + y * dx
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation.tolist()
        return (
            tx - px,
            ty - py,
            tz - pz,
            r00 * ex + r01 * ey + r02 * ez,
            r10 * ex + r11 * ey + r12 * ez,
            r20 * ex + r21 * ey + r22 * ez,
        )

    def nullspace_torque(self, q: np.ndarray, dq: np.ndarray, jacobian: np.ndarray) -> np.ndarray:
        """Nullspace term ``(I - J^T (J^T)^+)(K_n (q_n - q) - D_n dq)`` in N·m.

        ``(J^T)^+ = (J J^T)^-1 J`` for a full-row-rank J, so the projection is
        one 6×6 linear solve; np.linalg.pinv (an SVD) costs several times more
        at 1 kHz. J @ result is zero up to round-off.
        """
        tau_ref = self._kn * (self.nullspace_target_q - q) - self._dn * dq
        return tau_ref - jacobian.T @ np.linalg.solve(jacobian @ jacobian.T, jacobian @ tau_ref)

    def torque(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        jacobian: np.ndarray,
        position: np.ndarray,
        rotation: np.ndarray,
        target_position: np.ndarray,
        target_quaternion: np.ndarray,
        external_wrench: np.ndarray | None = None,
    ) -> np.ndarray:
        """Control torque (7,) in N·m for one 1 kHz tick.

        Args:
            q, dq: (7,) joint positions (rad) and velocities (rad/s).
            jacobian: (6, 7) LOCAL_WORLD_ALIGNED TCP Jacobian.
            position: (3,) current TCP position in the world, m.
            rotation: (3, 3) current TCP orientation (world ← TCP).
            target_position: (3,) desired TCP position, m.
            target_quaternion: (4,) desired orientation, scalar-last (x,y,z,w).
            external_wrench: optional (6,) feedforward wrench at the TCP in
                world axes (N ×3, N·m ×3), added as ``J^T F_ext`` exactly as
                given: pass the wrench the robot should exert.

        The error is low-passed per call (eq. 4.12) before the spring acts;
        damping uses the unfiltered TCP velocity ``J dq``.
        """
        raw = self._raw_error_floats(position, rotation, target_position, target_quaternion)
        # The filter starts from zero error after reset(): the thesis filter
        # has no special first step, and ramping in from zero means a target
        # that is off by a few cm when control is switched on does not hit
        # the arm with the full K·Δx step in the first millisecond.
        # The 6-vectors are handled as floats: cheaper than numpy calls at 1 kHz.
        eta = self._eta
        error = [e + eta * (r - e) for e, r in zip(self._error_list, raw)]
        self._error_list = error
        velocity = (jacobian @ dq).tolist()
        wrench = [k * e - d * v for k, e, d, v in zip(self._k_list, error, self._d_list, velocity)]
        if external_wrench is not None and self._use_wrench:
            wrench = [w + f for w, f in zip(wrench, np.asarray(external_wrench, dtype=float).tolist())]
        tau_ref = self._kn * (self.nullspace_target_q - q) - self._dn * dq
        # One J^T product for task and nullspace parts together:
        # J^T w + (tau_ref - J^T (J J^T)^-1 J tau_ref) = J^T (w - y) + tau_ref.
        y = _solve(jacobian @ jacobian.T, jacobian @ tau_ref)
        return jacobian.T @ (np.array(wrench) - y) + tau_ref
