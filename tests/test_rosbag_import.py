"""ROS bag import: bags written with rosbags' own writers (ROS 1, ROS 2 MCAP and SQLite) become
ordinary demos whose streams read back as the bag's messages; bad bags cost one line and nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers.rosbags_fixture import T0_S, TOPICS, franka_pose, topic_map_toml, write_ros1_bag, write_ros2_bag

from tactilab.app.cli import main
from tactilab.backend.demos.catalog import list_demos
from tactilab.backend.storage.db import init_db
from tactilab.policy.episodes.writer import EpisodeReader
from tactilab.robot.drivers.gelsight_mini import GelSightMiniConfig, to_recording_frame


def _import(tmp_path, bags, labels, capsys, topics=None):
    (tmp_path / "map.toml").write_text(topic_map_toml(labels, topics))
    data = tmp_path / "data"
    rc = main(
        [
            "dataset",
            "import-rosbag",
            *map(str, bags),
            "--dataset",
            "ros",
            "--topics",
            str(tmp_path / "map.toml"),
            "--data-dir",
            str(data),
            "--json",
        ]
    )
    out, err = capsys.readouterr()
    return rc, out, err, data


def test_ros1_and_ros2_bags_import_as_demos_with_native_rates_and_stamps(tmp_path, capsys):
    bags = [
        write_ros1_bag(tmp_path / "a.bag"),
        write_ros2_bag(tmp_path / "b", mcap=True),
        write_ros2_bag(tmp_path / "c", mcap=False),
    ]
    labels = [("a.bag", 14, 10, "lit"), ("b", 7, -20, "broken"), ("c", 21, 30, "unlabelled")]
    rc, out, err, data = _import(tmp_path, bags, labels, capsys)
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert len(summary["imported"]) == 3
    demos = list_demos(init_db(f"sqlite:///{data}/tactilab.db"), "ros")
    assert [(d.coverage_class_mm, d.angle_class_deg, d.outcome, d.status) for d in demos] == [
        (14, 10, "lit", "complete"),
        (7, -20, "broken", "complete"),
        (21, 30, "unlabelled", "complete"),
    ]
    for demo in demos:
        reader = EpisodeReader(data / demo.episode_path)
        assert sorted(reader.streams()) == ["evetac", "evetac_events", "gelsight", "proprio", "realsense"]
        _check_proprio(reader)
        _check_cameras(reader)
        _check_events(reader)
        assert demo.duration_s == pytest.approx(0.49, abs=1e-6)


def _check_proprio(reader):
    t = reader.timestamps("proprio")
    np.testing.assert_allclose(t, np.arange(50) * 0.01, atol=1e-6)  # relative to the first state, 100 Hz
    np.testing.assert_allclose(reader.read("proprio", "ee_pose"), np.array([franka_pose(k) for k in range(50)]), atol=1e-9)
    np.testing.assert_allclose(reader.read("proprio", "q")[7], np.full(7, 0.7))
    np.testing.assert_allclose(reader.read("proprio", "wrench")[3], np.arange(6.0) + 3)
    # the target held from the latest equilibrium pose (20 Hz): state 12 (0.12 s) sees target 2 (0.10 s)
    np.testing.assert_allclose(reader.read("proprio", "target_pose")[12], franka_pose(5 * 2 + 3), atol=1e-9)
    assert reader.attrs["proprio_rate_hz"] == pytest.approx(100.0, rel=1e-3)


def _check_cameras(reader):
    np.testing.assert_allclose(reader.timestamps("realsense"), 0.001 + np.arange(15) / 30, atol=1e-6)
    frames = reader.read("realsense", "frames")
    assert frames.shape == (15, 48, 64, 3)
    assert frames[4, 0, 0].tolist() == [4, 8, 3]
    gelsight = reader.read("gelsight", "frames")
    assert gelsight.shape == (9, 120, 160, 3)
    bgr = np.full((240, 320, 3), (30, 100, 200), np.uint8)
    np.testing.assert_array_equal(gelsight[3], to_recording_frame(bgr, GelSightMiniConfig(border_crop_fraction=1 / 7)))


def _check_events(reader):
    events = reader.read("evetac_events", "x"), reader.read("evetac_events", "y"), reader.read("evetac_events", "p")
    assert len(events[0]) == 125
    # the first array (k = 0): x = 4 i, y = 4 i at 640 x 480, binned by 4 → (i, i); polarity alternates
    assert events[0][:5].tolist() == [0, 1, 2, 3, 4] and events[1][:5].tolist() == [0, 1, 2, 3, 4]
    assert events[2][:5].tolist() == [-1, 1, -1, 1, -1]
    frame_t = reader.timestamps("evetac")
    np.testing.assert_allclose(np.diff(frame_t), 0.01, atol=1e-9)  # 10 ms windows, empty ones included
    first = reader.read("evetac", "frames", slice(0, 1))[0]
    assert first[1, 1] == 255 and first[2, 2] == 0 and first[50, 50] == 127


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("missing_topic", "topic /camera/color/image_raw (realsense) is not in the bag"),
        (
            "wrong_type",
            "bad.bag: topic /cartesian_impedance_example_controller/equilibrium_pose (impedance_target) is "
            "sensor_msgs/msg/Image, expected geometry_msgs/msg/PoseStamped",
        ),
        ("no_messages", "topic /capture_node/events (evetac) has no messages"),
        ("stamps_back", "goes back"),
        ("no_label", "no label in"),
    ],
)
def test_a_bad_bag_costs_one_line_and_writes_nothing(tmp_path, capsys, case, expected):
    good = write_ros1_bag(tmp_path / "good.bag", seconds=0.2)
    labels = [("good.bag", 14, 10, "lit"), ("bad.bag", 14, 10, "lit")]
    if case == "missing_topic":
        bad = write_ros1_bag(tmp_path / "bad.bag", seconds=0.2, skip="realsense")
    elif case == "wrong_type":
        bad = write_ros1_bag(tmp_path / "bad.bag", messages=_images_on_target_topic())
    elif case == "no_messages":
        bad = _bag_with_silent_topic(tmp_path / "bad.bag")
    elif case == "stamps_back":
        bad = write_ros2_bag(tmp_path / "bad", seconds=0.2, stamps_back=True)  # ROS 2 MCAP: a folder
        labels[1] = ("bad", 14, 10, "lit")
    else:
        bad = write_ros1_bag(tmp_path / "bad.bag", seconds=0.2)
        labels = labels[:1]
    rc, out, err, data = _import(tmp_path, [good, bad], labels, capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], err
    assert not (data / "datasets").exists()
    assert list_demos(init_db(f"sqlite:///{data}/tactilab.db")) == []


def _images_on_target_topic():
    from helpers.rosbags_fixture import demo_messages, image_msg, typestore

    store = typestore(ros1=True)
    messages = demo_messages(store, seconds=0.2, skip="impedance_target")
    image = image_msg(store, T0_S, np.zeros((4, 4, 3), np.uint8), "rgb8")
    return [(TOPICS["impedance_target"], "sensor_msgs/msg/Image", int(T0_S * 1e9), image), *messages]


def _bag_with_silent_topic(path):
    """A ROS 1 bag whose event topic is declared but has no message."""
    from helpers.rosbags_fixture import demo_messages, typestore
    from rosbags.rosbag1 import Writer

    store = typestore(ros1=True)
    messages = [m for m in demo_messages(store, seconds=0.2) if m[0] != TOPICS["evetac"]]
    with Writer(path) as writer:
        writer.add_connection(TOPICS["evetac"], "dv_ros_msgs/msg/EventArray", typestore=store)
        connections = {}
        for topic, msgtype, t_ns, msg in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(connections[topic], t_ns, store.serialize_ros1(msg, msgtype))
    return path


def test_thesis_topic_map_example_parses():
    from pathlib import Path

    from tactilab.backend.demos.rosbag_topics import load_topic_map

    topic_map = load_topic_map(Path(__file__).parent.parent / "examples" / "thesis_rosbag_topics.toml")
    assert topic_map.topics["franka_state"] == "/franka_state_controller/franka_states"
    assert topic_map.label_for(Path("/bags/demo_002.bag")).outcome == "broken"
    assert T0_S > 0
