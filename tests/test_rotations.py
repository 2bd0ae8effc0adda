"""The one rotation → quaternion conversion: scalar-last, w ≥ 0, equal to pinocchio's to the bit."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from tactilab.robot.rotations import rotation_to_quaternion_xyzw


def _random_rotations(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    rotations = []
    for k in range(n):
        coeffs = rng.standard_normal(4)
        if k % 2:
            coeffs[3] *= 0.05  # near-π rotations: trace ≤ 0, the largest-diagonal branch
        rotations.append(pin.Quaternion(*coeffs).normalized().toRotationMatrix())
    return rotations


def test_quaternion_is_pinocchios_in_the_w_nonnegative_hemisphere() -> None:
    rotations = _random_rotations(2000)
    assert sum(np.trace(r) <= 0.0 for r in rotations) > 500  # both branches are exercised
    for rotation in rotations:
        quat = np.array(rotation_to_quaternion_xyzw(rotation))
        expected = pin.Quaternion(rotation).coeffs().copy()  # pinocchio stores (x, y, z, w)
        expected = expected if expected[3] >= 0.0 else -expected
        assert quat[3] >= 0.0
        assert np.array_equal(quat, expected)


def test_quaternion_order_is_scalar_last() -> None:
    # 90° about z: (x, y, z, w) = (0, 0, sin 45°, cos 45°).
    quarter_turn_z = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(rotation_to_quaternion_xyzw(quarter_turn_z), (0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)), atol=1e-15)
    # 180° about x: trace −1, w = 0.
    half_turn_x = np.diag([1.0, -1.0, -1.0])
    assert rotation_to_quaternion_xyzw(half_turn_x) == (1.0, 0.0, 0.0, 0.0)
