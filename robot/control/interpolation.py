"""Upsampling of policy action chunks to the 1 kHz control rate (thesis §4.4).

Poses are ``[x, y, z, qx, qy, qz, qw]``: metres, and a scalar-last unit
quaternion (the project-wide convention). Position is interpolated linearly,
orientation by spherical linear interpolation (slerp).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["slerp", "interpolate_chunk"]

# Above this |cos(angle)| the slerp weights become 0/0-ish (sin of a tiny
# angle); a normalised lerp is accurate to well below 1e-9 rad there.
_NLERP_DOT = 0.9995


def slerp(q0: np.ndarray, q1: np.ndarray, s: float | np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (x, y, z, w).

    Args:
        q0, q1: (4,) scalar-last unit quaternions.
        s: interpolation parameter in [0, 1], a scalar or a 1-d array.

    Returns:
        (4,) for a scalar ``s``, (len(s), 4) for an array; unit norm.

    Takes the shortest path: when ``q0·q1 < 0`` the path starts from ``-q0``
    (the same rotation), so antipodal inputs give a constant rotation. The
    hemisphere of ``q1`` is kept so that ``s = 1`` returns ``q1`` exactly
    (the targets the policy produced are published bit for bit); ``s = 0``
    returns ``q0`` exactly, or ``-q0`` when the flip applied.
    """
    if isinstance(s, float | int):
        return _slerp_scalar(q0, q1, float(s))
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    s_arr = np.asarray(s, dtype=float)
    scalar = s_arr.ndim == 0
    s_col = s_arr.reshape(-1, 1)

    dot = float(q0 @ q1)
    if dot < 0.0:
        q0, dot = -q0, -dot
    if dot > _NLERP_DOT:
        out = q0 + s_col * (q1 - q0)
    else:
        angle = np.arccos(min(dot, 1.0))
        sin_angle = np.sin(angle)
        out = np.sin((1.0 - s_col) * angle) / sin_angle * q0 + np.sin(s_col * angle) / sin_angle * q1
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    # Exact endpoints regardless of round-off in the weights above.
    out[s_col[:, 0] == 0.0] = q0
    out[s_col[:, 0] == 1.0] = q1
    return out[0] if scalar else out


def _slerp_scalar(q0, q1, s: float) -> np.ndarray:
    """:func:`slerp` for one scalar ``s`` on plain floats (the 1 kHz path: ~10× faster)."""
    ax, ay, az, aw = (float(v) for v in q0)
    bx, by, bz, bw = (float(v) for v in q1)
    dot = ax * bx + ay * by + az * bz + aw * bw
    if dot < 0.0:
        ax, ay, az, aw, dot = -ax, -ay, -az, -aw, -dot
    if s == 0.0:
        return np.array((ax, ay, az, aw))
    if s == 1.0:
        return np.array((bx, by, bz, bw))
    if dot > _NLERP_DOT:
        wa, wb = 1.0 - s, s
    else:
        angle = math.acos(min(dot, 1.0))
        sin_angle = math.sin(angle)
        wa, wb = math.sin((1.0 - s) * angle) / sin_angle, math.sin(s * angle) / sin_angle
    x, y, z, w = wa * ax + wb * bx, wa * ay + wb * by, wa * az + wb * bz, wa * aw + wb * bw
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    return np.array((x / norm, y / norm, z / norm, w / norm))


def _unit_quaternions(poses: np.ndarray) -> np.ndarray:
    """Copy of ``poses`` with unit quaternions; rows already unit are untouched."""
    poses = poses.copy()
    norms = np.linalg.norm(poses[:, 3:], axis=1)
    if norms.min() < 1e-6:
        raise ValueError("pose quaternion has (near) zero norm")
    off = np.abs(norms - 1.0) > 1e-12
    poses[off, 3:] /= norms[off, None]
    return poses


def interpolate_chunk(
    poses: np.ndarray,
    source_rate_hz: float,
    control_rate_hz: float = 1000.0,
    start_pose: np.ndarray | None = None,
) -> np.ndarray:
    """Turn a chunk of poses at ``source_rate_hz`` into 1 kHz target points.

    Args:
        poses: (T, 7) poses ``[x, y, z, qx, qy, qz, qw]`` at f_ds, e.g. the
            T_a = 8 actions of one policy inference at 10 Hz.
        source_rate_hz: rate of ``poses`` (f_ds), Hz.
        control_rate_hz: controller rate, Hz (1000 for the Panda).
        start_pose: (7,) pose the robot is being driven to now (normally the
            last published target). ``None``: start at ``poses[0]``.

    Returns:
        (N, 7) points, one per control tick. Each segment lasts
        ``n = round(control_rate_hz / source_rate_hz)`` ticks (100 for
        10 Hz → 1 kHz); the start of a segment is not emitted (it is where we
        already are), its end is. So ``N = T·n`` with ``start_pose`` and
        ``N = (T - 1)·n`` without; point ``k`` (0-based) is the target for
        ``(k + 1)/control_rate_hz`` s after the chunk starts, and the last
        point equals ``poses[-1]`` exactly (as do all segment ends,
        ``points[n-1::n]``) — after normalising its quaternion if that was
        not unit (denormalised policy output rarely is). Quaternions between two poses lie in the
        hemisphere of the later pose (see :func:`slerp`).
    """
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) == 0:
        raise ValueError(f"poses must be (T, 7) with T >= 1, got {poses.shape}")
    ticks = int(round(control_rate_hz / source_rate_hz))
    if ticks < 1:
        raise ValueError("source_rate_hz must not exceed control_rate_hz")
    if start_pose is None:
        waypoints = poses
    else:
        waypoints = np.vstack([np.asarray(start_pose, dtype=float).reshape(1, 7), poses])
    waypoints = _unit_quaternions(waypoints)
    segments = len(waypoints) - 1
    if segments == 0:
        return np.empty((0, 7))

    s = np.arange(1, ticks + 1) / ticks  # (ticks,), ends at exactly 1.0
    out = np.empty((segments * ticks, 7))
    starts, ends = waypoints[:-1], waypoints[1:]
    out[:, :3] = (starts[:, None, :3] + s[None, :, None] * (ends[:, None, :3] - starts[:, None, :3])).reshape(-1, 3)
    for i in range(segments):
        out[i * ticks : (i + 1) * ticks, 3:] = slerp(starts[i, 3:], ends[i, 3:], s)
    # Linear interpolation leaves a last-bit error at s = 1; restore exactness.
    out[ticks - 1 :: ticks] = ends
    return out
