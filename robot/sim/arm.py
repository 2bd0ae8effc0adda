"""The simulated Panda arm: pinocchio model loading, forward dynamics step, inverse kinematics."""

from __future__ import annotations

import functools
import importlib.metadata
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from tactilab.robot.rotations import rotation_to_quaternion_xyzw

TCP_FRAME = "panda_hand_tcp"
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")


@dataclass(frozen=True)
class ArmParams:
    """Dynamics parameters of the simulated arm."""

    control_rate_hz: float = 1000.0
    """Thesis §4.5: Panda's torque loop runs at 1 kHz."""
    armature_kg_m2: float = 0.1
    """Reflected rotor inertia per joint. Assumption: the URDF omits it; 0.1 kg·m²
    is the value common Panda models use, and without it joint 7 (0.007 kg·m²)
    makes the thesis' rotational damping unstable at 1 kHz."""
    joint_damping_n_m_s_per_rad: float = 0.5
    """Viscous joint friction. Assumption: small against the controller's damping."""
    finger_opening_m: float = 0.002
    """Locked finger joint value (each finger), closed on a 4 mm match."""


def panda_share_dir() -> Path:
    """The folder that holds example-robot-data's robots (the wheel has no Python module)."""
    return Path(str(importlib.metadata.distribution("example-robot-data").locate_file("cmeel.prefix/share")))


def panda_urdf_path() -> Path:
    return panda_share_dir() / "example-robot-data/robots/panda_description/urdf/panda.urdf"


@functools.lru_cache(maxsize=4)
def _load_reduced(armature_kg_m2: float, finger_opening_m: float) -> tuple[pin.Model, pin.GeometryModel]:
    full = pin.buildModelFromUrdf(str(panda_urdf_path()))
    visual = pin.buildGeomFromUrdf(full, str(panda_urdf_path()), pin.GeometryType.VISUAL, package_dirs=[str(panda_share_dir())])
    q_lock = pin.neutral(full)
    lock_ids = [full.getJointId(name) for name in FINGER_JOINTS]
    for jid in lock_ids:
        q_lock[full.joints[jid].idx_q] = finger_opening_m
    model, visual_reduced = pin.buildReducedModel(full, visual, lock_ids, q_lock)
    # Gravity is compensated by the robot itself (as on the real Panda); exact
    # compensation is the same as integrating without gravity, one call less per tick.
    model.gravity.linear[:] = 0.0
    model.armature[:] = armature_kg_m2
    return model, visual_reduced


def load_panda(params: ArmParams = ArmParams()) -> tuple[pin.Model, pin.GeometryModel, int]:
    """The 7-DoF reduced Panda (fingers locked), its visual geometry and the TCP frame id.

    The model is shared between cells (cached); each cell creates its own ``pin.Data``.
    """
    model, visual = _load_reduced(params.armature_kg_m2, params.finger_opening_m)
    return model, visual, model.getFrameId(TCP_FRAME)


def quaternion_to_rotation(quat_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) → 3x3 rotation matrix."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    return pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()


def tcp_pose(model: pin.Model, data: pin.Data, frame_id: int, q: np.ndarray) -> np.ndarray:
    """TCP pose (7,) for joint positions ``q``."""
    pin.framesForwardKinematics(model, data, q)
    placement = data.oMf[frame_id]
    return np.concatenate([placement.translation, rotation_to_quaternion_xyzw(placement.rotation)])


def solve_ik(
    model: pin.Model,
    frame_id: int,
    position_m: np.ndarray,
    rotation: np.ndarray,
    q_init: np.ndarray,
    iterations: int = 2000,
    tolerance: float = 1e-6,
) -> np.ndarray:
    """Damped least-squares IK for the TCP; stays inside joint limits.

    Raises ``ValueError`` if the pose is not reached (error above 1 mm / 0.01 rad).
    """
    data = model.createData()
    q = np.array(q_init, dtype=float)
    target = pin.SE3(rotation, np.asarray(position_m, dtype=float))
    damping = 1e-4
    max_step_rad = 0.1
    for _ in range(iterations):
        pin.framesForwardKinematics(model, data, q)
        error = pin.log6(data.oMf[frame_id].actInv(target)).vector
        if np.linalg.norm(error) < tolerance:
            break
        jac = pin.computeFrameJacobian(model, data, q, frame_id, pin.LOCAL)
        step = jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(6), error)
        # Small steps keep the Newton iteration in the basin of the seed's branch.
        step *= min(1.0, max_step_rad / max(np.abs(step).max(), 1e-12))
        q = np.clip(q + step, model.lowerPositionLimit, model.upperPositionLimit)
    pin.framesForwardKinematics(model, data, q)
    error = pin.log6(data.oMf[frame_id].actInv(target)).vector
    if np.linalg.norm(error[:3]) > 1e-3 or np.linalg.norm(error[3:]) > 1e-2:
        raise ValueError(f"IK did not reach the pose (residual {np.linalg.norm(error):.4f})")
    return q
