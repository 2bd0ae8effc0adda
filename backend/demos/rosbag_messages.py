"""ROS messages → samples of our streams: one converter per (stream, message type).

Each converter takes a message deserialised by ``rosbags`` and returns ``(stamp_s, sample)``:
the message's header time stamp (s, ROS clock) and the sample as our fields. Message type
names are the ``pkg/msg/Name`` form ``rosbags`` gives ROS 1 and ROS 2 types alike.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
import pinocchio as pin

from tactilab.robot.evetac_frames import EVENT_DTYPE

Converter = Callable[[object], tuple[float, object]]

FRANKA_STATE_TYPE = "franka_msgs/msg/FrankaState"
POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
DV_EVENTS_TYPE = "dv_ros_msgs/msg/EventArray"
DV_ROS2_EVENTS_TYPE = "dv_ros2_msgs/msg/EventArray"
DVS_EVENTS_TYPE = "dvs_msgs/msg/EventArray"

_IMAGE_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
_TO_RGB = {"bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB, "mono8": cv2.COLOR_GRAY2RGB}


class MessageError(ValueError):
    """A message cannot become a sample (unknown encoding, wrong size, …)."""


def stamp_s(header) -> float:
    """A ``std_msgs/Header`` time stamp in seconds."""
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def _pose_of_transform(column_major_4x4) -> np.ndarray:
    """franka_ros' ``O_T_EE`` (16 values, column-major) → [x, y, z, qx, qy, qz, qw] (m)."""
    transform = np.asarray(column_major_4x4, dtype=np.float64).reshape(4, 4).T
    quat = pin.Quaternion(transform[:3, :3]).coeffs()  # (x, y, z, w)
    return np.concatenate([transform[:3, 3], quat])


def franka_state_sample(msg) -> tuple[float, dict]:
    """``franka_msgs/FrankaState``: joints (rad, rad/s), EE pose, external wrench in base axes (N, N·m)."""
    return stamp_s(msg.header), {
        "q": np.asarray(msg.q, dtype=np.float64),
        "dq": np.asarray(msg.dq, dtype=np.float64),
        "ee_pose": _pose_of_transform(msg.O_T_EE),
        "wrench": np.asarray(msg.O_F_ext_hat_K, dtype=np.float64),
    }


def pose_stamped_sample(msg) -> tuple[float, np.ndarray]:
    """``geometry_msgs/PoseStamped`` (the impedance controller's equilibrium pose) → [x, y, z, qx, qy, qz, qw]."""
    p, q = msg.pose.position, msg.pose.orientation
    return stamp_s(msg.header), np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)


def image_sample(msg) -> tuple[float, np.ndarray]:
    """``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) → RGB uint8 (H, W, 3)."""
    channels = _IMAGE_CHANNELS.get(msg.encoding)
    if channels is None:
        raise MessageError(f"image encoding {msg.encoding!r} is not one of {', '.join(_IMAGE_CHANNELS)}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * channels or data.size < h * step:
        raise MessageError(f"image of {w}x{h} {msg.encoding} holds {data.size} bytes (step {step})")
    pixels = data[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if msg.encoding == "rgb8":
        return stamp_s(msg.header), np.ascontiguousarray(pixels)
    if channels == 1:
        pixels = pixels[..., 0]
    return stamp_s(msg.header), cv2.cvtColor(pixels, _TO_RGB[msg.encoding])


def compressed_image_sample(msg) -> tuple[float, np.ndarray]:
    """``sensor_msgs/CompressedImage`` (JPEG or PNG) → RGB uint8 (H, W, 3)."""
    bgr = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise MessageError(f"compressed image (format {msg.format!r}) does not decode")
    return stamp_s(msg.header), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def event_array_sample(msg) -> tuple[float, dict]:
    """``dv_ros_msgs`` / ``dv_ros2_msgs`` / ``dvs_msgs`` ``EventArray`` → events (t s, x, y px, p ±1) and the sensor size."""
    events = np.empty(len(msg.events), EVENT_DTYPE)
    for i, event in enumerate(msg.events):
        events[i] = (float(event.ts.sec) + 1e-9 * float(event.ts.nanosec), event.x, event.y, 1 if event.polarity else -1)
    return stamp_s(msg.header), {"events": events, "width_px": int(msg.width), "height_px": int(msg.height)}


CONVERTERS: dict[str, dict[str, Converter]] = {
    "franka_state": {FRANKA_STATE_TYPE: franka_state_sample},
    "impedance_target": {POSE_STAMPED_TYPE: pose_stamped_sample},
    "gelsight": {IMAGE_TYPE: image_sample, COMPRESSED_IMAGE_TYPE: compressed_image_sample},
    "realsense": {IMAGE_TYPE: image_sample, COMPRESSED_IMAGE_TYPE: compressed_image_sample},
    "evetac": {DV_EVENTS_TYPE: event_array_sample, DV_ROS2_EVENTS_TYPE: event_array_sample, DVS_EVENTS_TYPE: event_array_sample},
}
"""Stream of the topic map → the message types it accepts and how each becomes a sample."""
