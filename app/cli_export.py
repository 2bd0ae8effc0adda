"""``tactilab dataset export-lerobot NAME OUT``: a recorded dataset in LeRobot's v3.0 layout.

Wire into the main parser with :func:`add_export_commands` on the ``dataset`` subparsers
(the object whose ``add_parser("stats", …)`` registers ``tactilab dataset stats``). Until
then ``python -m tactilab.app.cli_export export-lerobot NAME OUT …`` runs the same command.
"""

from __future__ import annotations

import argparse
import json
import sys

from tactilab.app.cli_common import add_data_arguments, open_data


def cmd_dataset_export_lerobot(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tactilab.backend.export.lerobot import ExportError, export_lerobot

    settings, sessions = open_data(args)
    bars: list = []  # the bar appears with the first episode, not for a refused export

    def progress(done: int, total: int, info: dict | None) -> None:
        if not bars:
            bars.append(
                tqdm(
                    total=total,
                    unit="episode",
                    desc=f"export {args.name}",
                    file=sys.stderr,
                    disable=args.json and not sys.stderr.isatty(),
                )
            )
        bar = bars[0]
        bar.n = done
        if info is not None:
            bar.set_postfix_str(f"demo {info['demo_id']}: {info['frames']} frames")
        bar.refresh()

    try:
        summary = export_lerobot(
            settings.data_dir,
            sessions,
            args.name,
            args.out,
            fps=args.fps,
            include_incomplete=args.include_incomplete,
            progress=progress,
            action=args.action.replace("-", "_"),
            cameras=args.cameras,
            vcodec=args.vcodec,
        )
    except ExportError as exc:
        for bar in bars:
            bar.close()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for bar in bars:
        bar.close()
    if not args.json:
        skipped = f", skipped {len(summary['skipped'])} incomplete demo(s)" if summary["skipped"] else ""
        print(
            f"exported {summary['episodes']} episodes, {summary['frames']} frames at {summary['fps']} fps "
            f"to {summary['out_dir']} ({summary['mb']} MB, {summary['wall_s']} s){skipped}"
        )
    print(json.dumps(summary))
    return 0


def add_export_commands(dataset_sub) -> None:
    """Register ``export-lerobot`` on the ``tactilab dataset`` subparsers."""
    from tactilab.backend.export.lerobot_options import CAMERA_MODES, VIDEO_CODECS

    export = dataset_sub.add_parser(
        "export-lerobot",
        help="write a dataset in LeRobot's v3.0 layout (parquet at --fps, cameras as video, meta/)",
        description="Write the dataset's complete demos in LeRobot's dataset v3.0 layout: one parquet row per "
        "frame at --fps (aligned like the training sampler), cameras as AV1/H.264 video or PNG in the parquet, "
        "meta/info.json, meta/stats.json, meta/tasks.parquet and the episodes index. OUT must not "
        "exist or be empty.",
    )
    export.add_argument("name", help="dataset name")
    export.add_argument("out", help="output folder (must not exist, or be empty)")
    export.add_argument(
        "--fps",
        type=float,
        default=30.0,
        help="frames per second, a whole number 1-100 (default 30, the wrist camera's rate; slower sensors repeat frames)",
    )
    export.add_argument("--include-incomplete", action="store_true", help="also export demos marked incomplete")
    export.add_argument(
        "--action",
        choices=["next-ee-pose", "target-pose"],
        default="next-ee-pose",
        help="action of frame t: the TCP pose of frame t+1 (default) or the impedance target at t",
    )
    export.add_argument(
        "--cameras",
        choices=list(CAMERA_MODES),
        default="video",
        help="video: GelSight and RealSense as MP4 video, Evetac as PNG (lossy video smears its events); "
        "all-video; image: every camera as PNG in the parquet (default video)",
    )
    export.add_argument(
        "--vcodec", choices=list(VIDEO_CODECS), default="av1", help="video codec: av1 (SVT-AV1, LeRobot's default) or h264"
    )
    add_data_arguments(export)
    export.set_defaults(func=cmd_dataset_export_lerobot)


def build_parser() -> argparse.ArgumentParser:
    """A stand-alone parser (``python -m tactilab.app.cli_export``) holding just this command."""
    parser = argparse.ArgumentParser(prog="tactilab dataset", description="Export datasets of demonstrations.")
    add_export_commands(parser.add_subparsers(dest="dataset_command", required=True))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
