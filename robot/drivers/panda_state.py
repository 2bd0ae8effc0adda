"""libfranka's ``RobotState`` (as panda-py hands it out) → tactilab's :class:`RobotState`.

Only the fields tactilab records are read: ``q``, ``dq``, ``O_T_EE`` and
``O_F_ext_hat_K``. Everything here is plain arithmetic on lists, so it is tested
without a robot and runs every 1 kHz tick.
"""

from __future__ import annotations

import numpy as np

from tactilab.robot.interfaces import RobotMode, RobotState
from tactilab.robot.rotations import rotation_to_quaternion_xyzw

__all__ = ["pose_from_o_t_ee", "wrench_from_o_f_ext_hat_k", "robot_state_from_libfranka", "active_errors"]

LIBFRANKA_WRENCH_SIGN = -1.0
"""libfranka reports ``O_F_ext_hat_K`` as the wrench the robot applies to the environment
("forces applied by the robot to the environment are positive", libfranka's RobotState
docs); tactilab's ``external_wrench`` is the wrench the environment applies to the TCP (the
simulator adds it to the joint torques as ``J^T F``), hence the sign flip."""


def pose_from_o_t_ee(o_t_ee) -> np.ndarray:
    """Pose ``[x, y, z, qx, qy, qz, qw]`` (m, scalar-last) from libfranka's ``O_T_EE``.

    ``O_T_EE`` is the 4×4 base ← end-effector transform flattened **column-major**
    (16 values): ``[R00, R10, R20, 0, R01, R11, R21, 0, R02, R12, R22, 0, x, y, z, 1]``.
    Reading it row-major would transpose the rotation (the inverse orientation) and
    take the translation from the bottom row, silently.
    """
    m = np.asarray(o_t_ee, dtype=float).reshape(16)
    rotation = m[:12].reshape(3, 4)[:, :3].T
    quat = rotation_to_quaternion_xyzw(rotation)
    return np.array((m[12], m[13], m[14], *quat))


def wrench_from_o_f_ext_hat_k(o_f_ext_hat_k) -> np.ndarray:
    """External wrench on the TCP (6,), N and N·m, base-frame axes, tactilab's sign.

    The moments are about libfranka's stiffness frame K, which is the end effector
    frame unless changed (``Robot.set_K``); set the end effector in Desk to the TCP so
    that K is the TCP, as tactilab's wrenches assume.
    """
    return LIBFRANKA_WRENCH_SIGN * np.asarray(o_f_ext_hat_k, dtype=float).reshape(6)


def robot_state_from_libfranka(state, t_s: float, target_pose: np.ndarray, mode: RobotMode) -> RobotState:
    """One :class:`RobotState` sample from a libfranka state taken at cell time ``t_s``."""
    return RobotState(
        t_s=float(t_s),
        q_rad=np.asarray(state.q, dtype=float).reshape(7),
        dq_rad_per_s=np.asarray(state.dq, dtype=float).reshape(7),
        ee_pose=pose_from_o_t_ee(state.O_T_EE),
        external_wrench=wrench_from_o_f_ext_hat_k(state.O_F_ext_hat_K),
        target_pose=np.array(target_pose, dtype=float).reshape(7),
        mode=mode,
    )


def active_errors(state) -> str:
    """The robot's active (or last motion's) error flags as one line, "" when there are none.

    libfranka's ``Errors`` is falsy when no flag is set and prints as the list of set
    flag names, e.g. ``[cartesian_reflex]``.
    """
    for name in ("current_errors", "last_motion_errors"):
        errors = getattr(state, name, None)
        if errors is not None and bool(errors):
            return f"{name} {errors}"
    return ""
