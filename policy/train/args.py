"""Command-line options of a training run, shared by ``tactilab train`` and the ``torchrun`` entry (:mod:`.ddp`).

Only argparse here; :func:`config_from_args` turns the options into a :class:`TrainConfig`
(or, with ``--resume RUN_DIR``, the run's saved one with the given overrides).
"""

from __future__ import annotations

import argparse
import json
import os

from tactilab.policy.train.cpu_kernels import CPU_KERNELS


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def add_preset_set_argument(parser: argparse.ArgumentParser, help_text: str) -> None:
    """``--set KEY=VALUE`` (repeatable) → ``args.preset_set``, a list of (field, value) pairs."""
    parser.add_argument(
        "--set", dest="preset_set", action="append", type=preset_assignment, default=[], metavar="KEY=VALUE", help=help_text
    )


def preset_assignment(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` → (key, JSON value, or the string itself when it is not JSON)."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return key.strip(), parsed


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Every ``tactilab train`` option on ``parser``: what to train, how long, the data recipe, where it runs."""
    _add_model_arguments(parser)
    _add_schedule_arguments(parser)
    _add_data_arguments(parser)
    _add_runtime_arguments(parser)
    return parser


def _add_model_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", default=None, help="recorded dataset to train on (required unless --resume)")
    parser.add_argument(
        "--sensors", default=None, help="comma-separated subset of realsense,gelsight,evetac (default: all three)"
    )
    parser.add_argument(
        "--preset", default=None, help="policy preset: cpu (default), cpu-flow (the cpu preset with the flow head) or thesis"
    )
    add_preset_set_argument(parser, "change one preset field for this run (repeatable), e.g. --set lr=3e-4")
    parser.add_argument(
        "--head",
        choices=["ddpm", "flow"],
        default=None,
        help="action head: ddpm (diffusion, sampled with DDPM / DDIM) or flow (flow matching, Euler steps); "
        "default: the preset's",
    )


def _add_schedule_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--epochs", type=positive_int, default=None, help="epochs (default: the preset's)")
    parser.add_argument("--max-steps", type=positive_int, default=None, help="stop after this many optimiser steps")
    parser.add_argument("--batch-size", type=positive_int, default=None, help="batch size per process (default: the preset's)")
    parser.add_argument("--seed", type=non_negative_int, default=None, help="seed of everything (default 0)")
    parser.add_argument(
        "--run-dir", default=None, help="run folder (default <data-dir>/runs/<dataset>-<preset>-<sensors>-<time>)"
    )
    parser.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue the run in RUN_DIR from its last checkpoint")
    parser.add_argument("--eval-every", type=positive_int, default=None, help="evaluate every N epochs (default 1)")
    parser.add_argument("--eval-samples", type=positive_int, default=None, help="test samples per evaluation (default 512)")


def _add_data_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--action",
        dest="action_field",
        choices=["target_pose", "ee_pose"],
        default=None,
        help="what the policy commands: the impedance target (default) or the measured EE pose (thesis)",
    )
    parser.add_argument(
        "--relative-actions",
        action="store_true",
        default=None,
        help="action positions relative to the current EE position (orientations absolute)",
    )
    parser.add_argument(
        "--trim-after-contact",
        dest="trim_after_contact_s",
        type=float,
        default=None,
        metavar="S",
        help="train only up to S seconds after each demo's last contact (drops lift / retreat / wait)",
    )
    parser.add_argument(
        "--ee-noise-mm",
        type=float,
        default=None,
        metavar="MM",
        help="training only: Gaussian noise (std, mm) on each observed EE position, per step "
        "(breaks the policy's reliance on the EE-pose history; default 0)",
    )
    parser.add_argument(
        "--realsense-roi",
        type=_roi,
        default=None,
        metavar="H,W[,DY,DX]",
        help="RealSense crop (px of the recorded frame) before the resize; default the centre 180 px "
        "square of the simulator's 240x320 frame (a real 640x480 camera: e.g. 360,360)",
    )
    parser.add_argument("--split", choices=["auto", "thesis", "none"], default=None, help="train/test split (default auto)")


def _add_runtime_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default=None, help="default auto: CUDA when present")
    parser.add_argument("--num-workers", type=non_negative_int, default=None, help="DataLoader worker processes (default 0)")
    parser.add_argument(
        "--threads", type=positive_int, default=None, help="torch CPU threads (default: usable cores / local processes)"
    )
    parser.add_argument(
        "--cpu-kernels",
        choices=list(CPU_KERNELS),
        default=None,
        help="CPU kernels of the training step: torch's default, or oneDNN matrix products and plain attention "
        "(1.2x faster steps on the lab's AMD EPYC; the run's config.json records the product's measured precision)",
    )
    parser.add_argument("--data-dir", default=None, help="data folder (default ./data or $TACTILAB_DATA_DIR)")
    parser.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite in the data folder)")
    parser.add_argument("--json", action="store_true", help="only the JSON line on stdout")


def _roi(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected H,W or H,W,DY,DX in px, got {text!r}") from None
    if len(values) not in (2, 4) or values[0] <= 0 or values[1] <= 0:
        raise argparse.ArgumentTypeError(f"expected H,W or H,W,DY,DX in px with H, W > 0, got {text!r}")
    return values


def config_from_args(args: argparse.Namespace):
    """``(TrainConfig, resume: bool)``; ValueError with a one-line message on bad input."""
    from tactilab.policy.train.config import TrainConfig, resume_config

    overrides = {
        "epochs": args.epochs,
        "max_steps": args.max_steps,
        "batch_size": args.batch_size,
        "eval_every_epochs": args.eval_every,
        "eval_max_samples": args.eval_samples,
        "device": args.device,
        "num_workers": args.num_workers,
        "num_threads": args.threads,
        "cpu_kernels": args.cpu_kernels,
    }
    if args.resume:
        for name in (
            "dataset",
            "sensors",
            "preset",
            "head",
            "seed",
            "split",
            "action_field",
            "relative_actions",
            "trim_after_contact_s",
            "realsense_roi",
            "ee_noise_mm",
        ):
            if getattr(args, name) is not None:
                raise ValueError(f"--{name} cannot change on --resume (the run folder fixes it)")
        if args.preset_set:
            raise ValueError("--set cannot change on --resume (the run folder fixes the preset)")
        if args.run_dir is not None and os.path.abspath(args.run_dir) != os.path.abspath(args.resume):
            raise ValueError("--run-dir and --resume name different folders")
        overrides["data_dir"] = args.data_dir
        overrides["database_url"] = args.database_url
        return resume_config(args.resume, **overrides), True
    if not args.dataset:
        raise ValueError("--dataset is required (or --resume RUN_DIR)")
    # The same defaults as tactilab.app.settings.Settings (flags over environment over defaults).
    data_dir = args.data_dir or os.environ.get("TACTILAB_DATA_DIR") or "data"
    database_url = args.database_url or os.environ.get("TACTILAB_DATABASE_URL") or None
    config = TrainConfig(
        dataset=args.dataset,
        sensors=tuple(args.sensors.split(",")) if args.sensors is not None else ("realsense", "gelsight", "evetac"),
        preset=args.preset or "cpu",
        preset_overrides={**({"head": args.head} if args.head else {}), **dict(args.preset_set)},
        seed=args.seed if args.seed is not None else 0,
        split=args.split or "auto",
        action_field=args.action_field or "target_pose",
        relative_actions=bool(args.relative_actions),
        trim_after_contact_s=args.trim_after_contact_s,
        realsense_roi=args.realsense_roi,
        ee_pose_noise_m=(args.ee_noise_mm or 0.0) * 1e-3,
        data_dir=str(data_dir),
        database_url=database_url,
        run_dir=args.run_dir,
        **{k: v for k, v in overrides.items() if v is not None},
    )
    return config, False
