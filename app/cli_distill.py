"""``tactilab distill RUN --out DIR``: a diffusion policy's sampler distilled into a one-step student.

Prints progress on stderr and one JSON object on the last line of stdout: the student's ``best.pt``
(export it with ``tactilab export``), how closely it follows the teacher on the held-out demos, and
the minutes it took (:mod:`tactilab.policy.train.distill`).
"""

from __future__ import annotations

import argparse
import json
import sys


def cmd_distill(args: argparse.Namespace) -> int:
    """Exit 0 with the summary, 2 with a one-line reason for bad input (before any work)."""
    from pathlib import Path

    from tactilab.backend.training.demo_source import demos_for
    from tactilab.policy.train.config import TrainConfig
    from tactilab.policy.train.distill import DistillConfig, distill, load_teacher

    try:
        config = DistillConfig(
            teacher=args.teacher,
            out_dir=args.out,
            passes=args.passes,
            epochs=args.epochs,
            batch_size=args.batch_size,
            lr=args.lr,
            teacher_steps=args.teacher_steps,
            seed=args.seed,
            num_threads=args.threads,
        )
        teacher = load_teacher(args.teacher)
        ckpt = teacher[2]
        if (Path(args.out) / "best.pt").exists():
            raise ValueError(f"{args.out} already holds a best.pt; choose another --out")
        train_config = TrainConfig.from_dict(ckpt["train_config"])
        if args.data_dir is not None:
            train_config.data_dir = args.data_dir
        demos = demos_for(train_config)
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (ValueError, KeyError) as exc:
        print(f"error: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 2

    def progress(event: dict) -> None:
        if event["kind"] == "pairs":
            print(f"  teacher chunks: view {event['pass']}/{event['passes']}", file=sys.stderr, flush=True)
        elif event["kind"] == "epoch" and (event["epoch"] % 5 == 0 or event["epoch"] == event["epochs"]):
            print(f"  student epoch {event['epoch']}/{event['epochs']} loss {event['loss']}", file=sys.stderr, flush=True)

    summary = distill(config, demos, progress, teacher=teacher)
    if not args.json:
        print(
            f"student {summary['student']}: {summary['student_vs_teacher_mm']} mm from the teacher's chunks on "
            f"{summary['eval_samples']} held-out samples; action error {summary['student_action_err_mm']} mm "
            f"(teacher {summary['teacher_action_err_mm']}); {summary['wall_s'] / 60:.1f} min"
        )
    print(json.dumps(summary, default=str))
    return 0


def add_distill_command(sub) -> None:
    """Register ``distill`` on the ``tactilab`` sub-command parsers."""
    p = sub.add_parser("distill", help="distil a diffusion policy's DDIM sampler into a one-step flow student")
    p.add_argument("teacher", help="the teacher's run folder or best.pt (diffusion head)")
    p.add_argument("--out", required=True, help="folder for the student's best.pt (then: tactilab export OUT/best.pt)")
    p.add_argument("--passes", type=int, default=8, help="augmented views of the train split, one noise pair each (1..64)")
    p.add_argument("--epochs", type=int, default=30, help="student epochs over all pairs (1..1000)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4, help="AdamW peak learning rate (cosine to 0)")
    p.add_argument("--teacher-steps", type=int, default=None, help="the teacher's DDIM steps (default: its preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: the usable cores)")
    p.add_argument("--data-dir", default=None, help="where the teacher's dataset lives (default: the one it trained from)")
    p.add_argument("--json", action="store_true", help="only the JSON line on stdout")
    p.set_defaults(func=cmd_distill)
