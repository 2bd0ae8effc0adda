"""``tactilab demo …`` and ``tactilab dataset …``: recording demonstrations and inspecting datasets."""

from __future__ import annotations

import argparse
import json
import sys
import time

from tactilab.app.cli_common import add_data_arguments, open_data


def cmd_demo_collect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tactilab.backend.demos.collection import collect, plan_items

    try:
        plan_items(args.plan)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    settings, sessions = open_data(args)
    started = time.perf_counter()
    bar = tqdm(
        total=None, unit="demo", desc=f"collect {args.dataset}", file=sys.stderr, disable=args.json and not sys.stderr.isatty()
    )

    def progress(done: int, total: int, outcome) -> None:
        if bar.total is None:
            bar.reset(total=total)
        bar.n = done
        if outcome is not None:
            bar.set_postfix_str(f"last: {outcome.outcome} in {outcome.wall_s:.1f}s")
        bar.refresh()

    try:
        summary = collect(
            settings.data_dir, sessions, args.dataset, args.plan, resume=args.resume, workers=args.workers, progress=progress
        )
    except ValueError as exc:
        bar.close()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    bar.close()
    summary["wall_s"] = round(time.perf_counter() - started, 1)
    if not args.json:
        print(f"recorded {summary['recorded']} demos ({summary['already_present']} were already there) in {summary['wall_s']} s")
    print(json.dumps(summary))
    return 0


def cmd_demo_record(args: argparse.Namespace) -> int:
    from tactilab.backend.demos.catalog import UnknownPoseLabel
    from tactilab.backend.demos.recorder import DemoRequest, Recorder

    settings, sessions = open_data(args)
    recorder = Recorder(settings.data_dir, sessions, realtime=False)
    try:
        summary = recorder.record(DemoRequest(args.dataset, args.coverage, args.angle, args.seed, args.note))
    except (UnknownPoseLabel, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.json:
        print(f"demo {summary.id}: {summary.outcome} in {summary.duration_s:.2f} s, frames {summary.frame_counts}")
    print(json.dumps(summary.as_dict()))
    return 0


def cmd_demo_list(args: argparse.Namespace) -> int:
    from tactilab.backend.demos.catalog import list_demos

    _, sessions = open_data(args)
    demos = list_demos(sessions, args.dataset)
    if not args.json:
        print(f"{'id':>5} {'dataset':<16} {'cov':>4} {'ang':>4} {'status':<10} {'outcome':<12} {'dur s':>6}  note")
        for d in demos:
            duration = f"{d.duration_s:6.2f}" if d.duration_s is not None else "     -"
            print(
                f"{d.id:>5} {d.dataset:<16} {d.coverage_class_mm:>4g} {d.angle_class_deg:>4g} {d.status:<10} {d.outcome or '-':<12} {duration}  {d.operator_note}"
            )
    print(json.dumps({"demos": [d.as_dict() for d in demos]}))
    return 0


def cmd_dataset_stats(args: argparse.Namespace) -> int:
    from tactilab.backend.demos.catalog import dataset_stats

    _, sessions = open_data(args)
    try:
        stats = dataset_stats(sessions, args.name)
    except KeyError as exc:
        print(f"error: {exc.args[0]}", file=sys.stderr)
        return 2
    if not args.json:
        angles = list(next(iter(stats["counts_grid"].values())))
        print(
            f"dataset {stats['dataset']}: {stats['complete']} complete demos, success {stats['success_rate']}, status {stats['by_status']}"
        )
        print("coverage \\ angle " + " ".join(f"{a:>5}" for a in angles))
        for coverage, row in stats["counts_grid"].items():
            print(f"{coverage + ' mm':>16} " + " ".join(f"{row[a]:>5}" for a in angles))
        d = stats["duration_s"]
        print(f"duration s: mean {d['mean']} min {d['min']} max {d['max']} total {d['total']}")
    print(json.dumps(stats))
    return 0


def non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def add_data_commands(sub) -> None:
    demo = sub.add_parser("demo", help="record and list demonstrations")
    demo_sub = demo.add_subparsers(dest="demo_command", required=True)

    collect = demo_sub.add_parser("collect", help="record a whole plan of demonstrations (simulator)")
    collect.add_argument("--dataset", required=True)
    collect.add_argument(
        "--plan",
        default="thesis",
        help="thesis (108 demos, Table 5.1), thesis-jostled (pushes during each approach), its variants "
        "thesis-jostled-restart, thesis-jostled-approach, thesis-jostled-wide, thesis-jostled-long-press and thesis-jostled-full-stroke, thesis-x4 (Table 5.1 "
        "four times, new seeds) or tiny; docs/commands.md",
    )
    collect.add_argument("--resume", action="store_true", help="continue an interrupted collection")
    collect.add_argument("--workers", type=int, default=2, help="parallel simulator processes")
    add_data_arguments(collect)
    collect.set_defaults(func=cmd_demo_collect)

    record = demo_sub.add_parser("record", help="record one demonstration for a pose label")
    record.add_argument("--dataset", required=True)
    record.add_argument("--coverage", type=float, required=True, help="coverage class, mm (7, 14, 21)")
    record.add_argument("--angle", type=float, required=True, help="angle class, degrees (-20 … 30)")
    record.add_argument("--seed", type=non_negative_int, default=None)
    record.add_argument("--note", default="")
    add_data_arguments(record)
    record.set_defaults(func=cmd_demo_record)

    listing = demo_sub.add_parser("list", help="list demonstrations")
    listing.add_argument("--dataset", default=None)
    add_data_arguments(listing)
    listing.set_defaults(func=cmd_demo_list)

    dataset = sub.add_parser("dataset", help="datasets of demonstrations")
    dataset_sub = dataset.add_subparsers(dest="dataset_command", required=True)
    stats = dataset_sub.add_parser("stats", help="the Table 5.1 grid of counts, durations, success")
    stats.add_argument("name")
    add_data_arguments(stats)
    stats.set_defaults(func=cmd_dataset_stats)

    from tactilab.app.cli_export import add_export_commands
    from tactilab.app.cli_rosbag import add_rosbag_commands

    add_export_commands(dataset_sub)
    add_rosbag_commands(dataset_sub)
