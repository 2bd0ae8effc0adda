"""The documented fields of a policy export's manifest: the format version and named conventions.

``docs/policy-format.md`` is the full statement; this module writes what it promises into each
``manifest.json`` and reads both the current manifests (names) and older ones (OpenCV's integer
flags, no ``format_version``).
"""

from __future__ import annotations

from typing import Mapping

import cv2

POLICY_FORMAT_VERSION = 2
"""1: the first exports (interpolation as an OpenCV integer, conventions only in our code);
2: ``format_version``, ``conventions`` and named interpolation in ``image_specs``."""

INTERPOLATIONS: dict[str, int] = {
    "INTER_NEAREST": cv2.INTER_NEAREST,
    "INTER_LINEAR": cv2.INTER_LINEAR,
    "INTER_CUBIC": cv2.INTER_CUBIC,
    "INTER_AREA": cv2.INTER_AREA,
    "INTER_LANCZOS4": cv2.INTER_LANCZOS4,
}
"""Resize methods by their OpenCV names (the flag values differ between libraries: PIL's 3 is bicubic)."""

CONVENTIONS: dict[str, str] = {
    "pose": "[x, y, z, qx, qy, qz, qw]: TCP position (m) in the robot base frame, unit quaternion (scalar last)",
    "quaternion_hemisphere": "before scaling, q becomes -q when q . quat_reference < 0 (normalizers.json quat_reference; none: unchanged)",
    "lowdim_scaling": "v_norm = (v - (max + min) / 2) / ((max - min) / 2) per dimension, [min, max] -> [-1, 1]; "
    "where max - min < eps the half range is 1 (normalizers.json lowdim.<key>)",
    "image_crop": "roi_hw (h, w) box at y0 = (H - h) // 2 + roi_offset[0], x0 = (W - w) // 2 + roi_offset[1] of the "
    "recorded H x W frame (none: the whole frame), then resized to out_hw with the named OpenCV interpolation",
    "image_scaling": "x = (u8 / 255 - mean[c]) / std[c] per channel, NCHW float32; where std < eps it is 1 "
    "(normalizers.json images.<sensor>)",
    "action_output": "chunk (T_p, 7) in normalised units -> inverse lowdim_scaling with lowdim.action -> rows "
    "action_start .. action_start + T_a - 1 -> quaternions divided by their norm",
}
"""What a consumer must do, by name, in every manifest (``docs/policy-format.md`` has the detail)."""


def interpolation_name(flag: int) -> str:
    """OpenCV flag → its name (ValueError for a flag without one here)."""
    for name, value in INTERPOLATIONS.items():
        if value == int(flag):
            return name
    raise ValueError(f"interpolation flag {flag!r} has no name (known: {', '.join(INTERPOLATIONS)})")


def interpolation_flag(value: int | str) -> int:
    """A manifest's interpolation — a name (format 2) or OpenCV's integer (format 1) — as the OpenCV flag."""
    if isinstance(value, str):
        try:
            return INTERPOLATIONS[value]
        except KeyError:
            raise ValueError(f"interpolation {value!r} is not one of {', '.join(INTERPOLATIONS)}") from None
    return int(value)


def named_image_spec(spec: Mapping) -> dict:
    """An ``ImageSpec.to_dict()`` with its interpolation named."""
    return {**spec, "interpolation": interpolation_name(interpolation_flag(spec["interpolation"]))}


def format_fields(image_specs: Mapping[str, Mapping]) -> dict:
    """The manifest fields this format adds: version, conventions, image specs with named interpolation."""
    return {
        "format_version": POLICY_FORMAT_VERSION,
        "conventions": dict(CONVENTIONS),
        "image_specs": {sensor: named_image_spec(spec) for sensor, spec in image_specs.items()},
    }


def manifest_format_version(manifest: Mapping) -> int:
    """The format version of a manifest (1 for the exports written before it was recorded)."""
    return int(manifest.get("format_version", 1))
