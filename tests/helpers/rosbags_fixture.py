"""Small ROS 1 and ROS 2 bags of a Franka demonstration, written with rosbags' own writers.

Message definitions: ``geometry_msgs``/``sensor_msgs`` from rosbags' type store; the Franka
state and the dv-ros events are declared here with the fields the importer reads (a bag
carries its own definitions, so the importer reads whatever fields a real bag declares).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

FRANKA_STATE_MSG = """
std_msgs/Header header
float64[16] O_T_EE
float64[6] O_F_ext_hat_K
float64[7] q
float64[7] dq
"""
DV_EVENT_MSG = """
uint16 x
uint16 y
time ts
bool polarity
"""
DV_EVENT_ARRAY_MSG = """
std_msgs/Header header
uint32 height
uint32 width
dv_ros_msgs/Event[] events
"""

TOPICS = {
    "franka_state": "/franka_state_controller/franka_states",
    "impedance_target": "/cartesian_impedance_example_controller/equilibrium_pose",
    "gelsight": "/gelsight/image_raw",
    "evetac": "/capture_node/events",
    "realsense": "/camera/color/image_raw",
}
T0_S = 1_700_000_000.25
"""ROS clock of the first Franka state (s)."""


def typestore(ros1: bool):
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = {}
    types.update(get_types_from_msg(FRANKA_STATE_MSG, "franka_msgs/msg/FrankaState"))
    types.update(get_types_from_msg(DV_EVENT_MSG, "dv_ros_msgs/msg/Event"))
    types.update(get_types_from_msg(DV_EVENT_ARRAY_MSG, "dv_ros_msgs/msg/EventArray"))
    store.register(types)
    return store


def _time(store, t_s: float):
    Time = store.types["builtin_interfaces/msg/Time"]
    sec = int(np.floor(t_s))
    return Time(sec=sec, nanosec=int(round((t_s - sec) * 1e9)))


def _header(store, t_s: float, frame: str = ""):
    Header = store.types["std_msgs/msg/Header"]
    has_seq = any(name == "seq" for name, _ in store.fielddefs["std_msgs/msg/Header"][1])
    extra = {"seq": 0} if has_seq else {}
    return Header(stamp=_time(store, t_s), frame_id=frame, **extra)


def franka_pose(k: int) -> np.ndarray:
    """The TCP pose of state ``k``: [x, y, z, qx, qy, qz, qw] (rotation about x)."""
    angle = 0.3 + 0.01 * k
    return np.array([0.4 + 0.001 * k, 0.0, 0.3, np.sin(angle / 2), 0.0, 0.0, np.cos(angle / 2)])


def _o_t_ee(pose: np.ndarray) -> np.ndarray:
    angle = 2 * np.arctan2(pose[3], pose[6])
    c, s = np.cos(angle), np.sin(angle)
    transform = np.eye(4)
    transform[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    transform[:3, 3] = pose[:3]
    return transform.T.reshape(-1)  # franka_ros: column-major


def demo_messages(store, seconds: float = 0.5, *, stamps_back: bool = False, skip: str | None = None):
    """``[(topic, msgtype, t_ns, msg)]`` of a short demonstration: 100 Hz state, 20 Hz target,
    18 Hz GelSight (320 x 240 bgr8), 30 Hz RealSense (64 x 48 rgb8), 50 Hz event arrays (640 x 480)."""
    T = store.types
    out = []

    def add(topic_key, msgtype, t_s, msg):
        if topic_key != skip:
            out.append((TOPICS[topic_key], msgtype, int(round(t_s * 1e9)), msg))

    for k in range(int(seconds * 100)):
        t = T0_S + k * 0.01
        stamp = t - 0.05 if stamps_back and k == 10 else t  # logged in order, stamped out of order
        add(
            "franka_state",
            "franka_msgs/msg/FrankaState",
            t,
            T["franka_msgs/msg/FrankaState"](
                header=_header(store, stamp),
                O_T_EE=_o_t_ee(franka_pose(k)),
                O_F_ext_hat_K=np.arange(6.0) + k,
                q=np.full(7, 0.1 * k),
                dq=np.full(7, 0.01 * k),
            ),
        )
    for k in range(int(seconds * 20)):
        t = T0_S + k * 0.05
        pose = franka_pose(5 * k + 3)
        Pose, Point, Quat = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
        add(
            "impedance_target",
            "geometry_msgs/msg/PoseStamped",
            t,
            T["geometry_msgs/msg/PoseStamped"](
                header=_header(store, t),
                pose=Pose(
                    position=Point(x=pose[0], y=pose[1], z=pose[2]), orientation=Quat(x=pose[3], y=pose[4], z=pose[5], w=pose[6])
                ),
            ),
        )
    for k in range(int(seconds * 18)):
        t = T0_S + 0.002 + k / 18
        bgr = np.full((240, 320, 3), (10 * k % 250, 100, 200), np.uint8)
        add("gelsight", "sensor_msgs/msg/Image", t, image_msg(store, t, bgr, "bgr8"))
    for k in range(int(seconds * 30)):
        t = T0_S + 0.001 + k / 30
        rgb = np.zeros((48, 64, 3), np.uint8)
        rgb[..., 0], rgb[..., 1], rgb[..., 2] = k % 256, 2 * k % 256, 3
        add("realsense", "sensor_msgs/msg/Image", t, image_msg(store, t, rgb, "rgb8"))
    Event = T["dv_ros_msgs/msg/Event"]
    for k in range(int(seconds * 50)):
        t = T0_S + 0.02 * (k + 1)
        events = [
            Event(x=(8 * k + 4 * i) % 640, y=(4 * i) % 480, ts=_time(store, t - 0.02 + 0.004 * i), polarity=bool(i % 2))
            for i in range(5)
        ]
        add(
            "evetac",
            "dv_ros_msgs/msg/EventArray",
            t,
            T["dv_ros_msgs/msg/EventArray"](header=_header(store, t), height=480, width=640, events=events),
        )
    out.sort(key=lambda m: m[2])
    return out


def image_msg(store, t_s: float, pixels: np.ndarray, encoding: str):
    h, w, c = pixels.shape
    return store.types["sensor_msgs/msg/Image"](
        header=_header(store, t_s),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * c,
        data=np.ascontiguousarray(pixels).reshape(-1),
    )


def write_ros1_bag(path: Path, messages=None, **kwargs) -> Path:
    from rosbags.rosbag1 import Writer

    store = typestore(ros1=True)
    messages = demo_messages(store, **kwargs) if messages is None else messages
    with Writer(path) as writer:
        _write_all(writer, store, messages, store.serialize_ros1)
    return path


def write_ros2_bag(path: Path, mcap: bool = True, messages=None, **kwargs) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore(ros1=False)
    messages = demo_messages(store, **kwargs) if messages is None else messages
    plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        _write_all(writer, store, messages, store.serialize_cdr)
    return path


def _write_all(writer, store, messages, serialize) -> None:
    connections = {}
    for topic, msgtype, t_ns, msg in messages:
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
        writer.write(connections[topic], t_ns, serialize(msg, msgtype))


def topic_map_toml(labels: list[tuple[str, float, float, str]], topics: dict | None = None) -> str:
    """A topic map naming ``topics`` (default: all five) and one [[demo]] per (bag, coverage, angle, outcome)."""
    lines = ["[topics]"] + [f'{k} = "{v}"' for k, v in (topics or TOPICS).items()]
    for bag, coverage, angle, outcome in labels:
        lines += ["[[demo]]", f'bag = "{bag}"', f"coverage_mm = {coverage}", f"angle_deg = {angle}", f'outcome = "{outcome}"']
    return "\n".join(lines) + "\n"
