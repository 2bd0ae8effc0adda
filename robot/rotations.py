"""Rotation matrix → quaternion, the one conversion the controller, the simulator and the drivers share.

Poses in tactilab are ``[x, y, z, qx, qy, qz, qw]``: the quaternion is scalar-last and kept in
the hemisphere ``qw ≥ 0``, so the same orientation is always written the same way in recorded
data (a policy never sees a sign flip that is not a rotation).
"""

from __future__ import annotations

import math

import numpy as np


def rotation_to_quaternion_xyzw(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)`` (scalar last, ``w ≥ 0``) of a 3×3 rotation matrix.

    The arithmetic is Eigen's (and so pinocchio's ``pin.Quaternion(R)``) operation for
    operation: branch on the trace, else on the largest diagonal term, so the square root
    never takes a near-zero argument; the result equals pinocchio's to the last bit. Plain
    Python floats because for nine numbers that is faster than numpy's per-call overhead
    (the controller calls this every 1 ms tick).
    """
    rows = rotation.tolist()
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rows
    trace = r00 + (r11 + r22)  # Eigen's summation order
    if trace > 0.0:  # then w = root / 2 > 0 already
        root = math.sqrt(trace + 1.0)
        half_over_root = 0.5 / root
        return (r21 - r12) * half_over_root, (r02 - r20) * half_over_root, (r10 - r01) * half_over_root, 0.5 * root
    x, y, z, w = _from_largest_diagonal(rows)
    if w < 0.0:
        return -x, -y, -z, -w
    return x, y, z, w


def _from_largest_diagonal(m: list[list[float]]) -> tuple[float, float, float, float]:
    """The trace ≤ 0 case: start from the axis with the largest diagonal term."""
    i = 0
    if m[1][1] > m[0][0]:
        i = 1
    if m[2][2] > m[i][i]:
        i = 2
    j, k = (i + 1) % 3, (i + 2) % 3
    root = math.sqrt(m[i][i] - m[j][j] - m[k][k] + 1.0)
    half_over_root = 0.5 / root
    xyz = [0.0, 0.0, 0.0]
    xyz[i] = 0.5 * root
    xyz[j] = (m[j][i] + m[i][j]) * half_over_root
    xyz[k] = (m[k][i] + m[i][k]) * half_over_root
    return xyz[0], xyz[1], xyz[2], (m[k][j] - m[j][k]) * half_over_root
