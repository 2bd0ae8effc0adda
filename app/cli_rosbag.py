"""``tactilab dataset import-rosbag BAG… --dataset D --topics TOML``: ROS bags in as recorded demos."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tactilab.app.cli_common import add_data_arguments, open_data


def cmd_dataset_import_rosbag(args: argparse.Namespace) -> int:
    from tactilab.backend.demos.rosbag_import import BagError, import_rosbags
    from tactilab.backend.demos.rosbag_topics import TopicMapError, load_topic_map

    try:
        topic_map = load_topic_map(Path(args.topics))
    except TopicMapError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    settings, sessions = open_data(args)
    try:
        demos = import_rosbags([Path(b) for b in args.bags], topic_map, sessions, settings.data_dir, args.dataset)
    except (BagError, TopicMapError) as exc:
        print(f"error: {exc}; nothing was imported", file=sys.stderr)
        return 2
    if not args.json:
        for bag, demo in zip(args.bags, demos):
            counts = ", ".join(f"{n} {s}" for s, n in sorted(demo.frame_counts.items()))
            print(
                f"{bag} → demo {demo.id} ({demo.coverage_class_mm:g} mm, {demo.angle_class_deg:g}°, {demo.outcome}, "
                f"{demo.duration_s:.2f} s: {counts})"
            )
    print(
        json.dumps(
            {
                "dataset": args.dataset,
                "imported": [d.id for d in demos],
                "demos": [
                    {"id": d.id, "bag": b, "outcome": d.outcome, "duration_s": d.duration_s, "frame_counts": d.frame_counts}
                    for b, d in zip(args.bags, demos)
                ],
            }
        )
    )
    return 0


def add_rosbag_commands(dataset_sub) -> None:
    """Register ``import-rosbag`` on the ``tactilab dataset`` subparsers."""
    command = dataset_sub.add_parser(
        "import-rosbag",
        help="import ROS 1 / ROS 2 bags (.bag, rosbag2 SQLite or MCAP) as demos",
        description="Import each bag as one demo of --dataset: the topics the --topics map names become the episode's "
        "streams at their native rates and header time stamps; labels (pose class, outcome) come from the map's "
        "[[demo]] tables or its labels_csv. Every bag is checked before anything is written.",
    )
    command.add_argument("bags", nargs="+", metavar="BAG", help="a ROS 1 .bag file or a ROS 2 bag folder")
    command.add_argument("--dataset", required=True, help="dataset to add the demos to (created if new)")
    command.add_argument("--topics", required=True, help="topic map TOML (see examples/thesis_rosbag_topics.toml)")
    add_data_arguments(command)
    command.set_defaults(func=cmd_dataset_import_rosbag)
