"""``tactilab study``: the sensor-combination study of thesis chapter 6, end to end and resumable."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from tactilab.app.cli_common import add_draw_arguments, add_precision_argument
from tactilab.policy.train.args import add_preset_set_argument
from tactilab.policy.train.cpu_kernels import CPU_KERNELS

PLAN_NAMES = ("thesis", "fast", "tiny")
"""The keys of ``STUDY_PLANS``, spelled out so that building the parser imports no simulator."""

REPORT_SUMMARY_KEYS = (
    "success_by_combo",
    "success_ci95",
    "success_by_seed",
    "success_at_latency",
    "train_minutes",
    "policy_minutes",
    "train_machine",
    "robustness",
    "eval_trials_per_hour",
    "stage_minutes",
    "ranking",
    "targets",
)


def plan_from_args(args: argparse.Namespace):
    """The named study plan with the command line's changes (ValueError for a bad value)."""
    from tactilab.backend.study.plan import STUDY_PLANS, collected_dataset

    plan = STUDY_PLANS[args.plan]
    changes = {}
    if args.workers is not None:
        changes["workers"] = args.workers
    if args.seeds is not None:
        changes["seeds"] = args.seeds
    if args.head is not None:
        changes["head"] = args.head
    if args.preset is not None:
        changes["preset"] = args.preset
    if args.demos_from is not None:
        changes["dataset"] = collected_dataset(args.demos_from)
    if args.collect is not None:
        changes["collection_plan"] = args.collect
    overrides = {**({"encoder": args.encoder} if args.encoder is not None else {}), **dict(args.preset_set)}
    if overrides:
        changes["preset_overrides"] = {**plan.preset_overrides, **overrides}
    if args.epochs is not None:
        changes["train_epochs"] = args.epochs
    policy_options = {
        k: v
        for k, v in (
            ("chunk_samples", args.chunk_samples),
            ("noise_scale", args.noise_scale),
            ("precision", args.precision),
            ("draw_threads", args.draw_threads),
        )
        if v is not None
    }
    if policy_options:
        changes["rollout_options"] = {**plan.rollout_options, **policy_options}
    for field in ("screen_candidates", "screen_epochs"):
        if getattr(args, field) is not None:
            changes[field] = getattr(args, field)
    if args.no_latency_eval:
        changes["latency_eval"] = False
    train_options = {
        k: v for k, v in (("eval_every_epochs", args.eval_every), ("cpu_kernels", args.cpu_kernels)) if v is not None
    }
    if train_options:
        changes["train_options"] = {**plan.train_options, **train_options}
    for key, value in changes.items():  # one at a time, as each replace validates the plan
        plan = dataclasses.replace(plan, **{key: value})
    return plan


def cmd_study(args: argparse.Namespace) -> int:
    from tactilab.app.settings import Settings
    from tactilab.backend.storage.db import init_db

    settings = Settings.from_env(data_dir=args.data_dir, database_url=args.database_url)
    try:
        plan = plan_from_args(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    sessions = init_db(settings.resolved_database_url)
    name = args.name or plan.name
    if args.action == "report":
        return _print_report(args, settings, sessions, plan, name)
    return _run(args, settings, sessions, plan, name)


def _print_report(args, settings, sessions, plan, name: str) -> int:
    from tactilab.backend.study.report import build_report

    report = build_report(settings.data_dir, sessions, plan, name, with_figures=False)
    if not args.json:
        for key in REPORT_SUMMARY_KEYS:
            print(f"{key}: {json.dumps(report[key], default=str)}")
    print(json.dumps(report, default=str))
    return 0


def _progress_printer(args, name: str):
    def progress(kind: str, info: dict) -> None:
        if args.json and not sys.stderr.isatty():
            return
        if kind == "stage":
            extra = f" ({info['minutes']:.2f} min)" if "minutes" in info else ""
            print(f"[study {name}] {info['stage']}: {info['state']}{extra}", file=sys.stderr, flush=True)
        elif kind == "epoch":
            print(
                f"  {info['stage']} (seed {info.get('seed')}) epoch {info['epoch']}/{info['epochs']} loss {info['train_loss']} "
                f"test {info['test_action_err_mm']} mm",
                file=sys.stderr,
                flush=True,
            )
        elif kind == "trial" and (info["done"] % 20 == 0 or info["done"] == info["total"]):
            print(f"  {info['stage']}: {info['done']}/{info['total']} trials", file=sys.stderr, flush=True)

    return progress


def _run(args, settings, sessions, plan, name: str) -> int:
    from tactilab.backend.study.lock import StudyRunning
    from tactilab.backend.study.runner import run_study

    try:
        state = run_study(
            settings.data_dir,
            sessions,
            plan,
            name,
            _progress_printer(args, name),
            database_url=settings.database_url,
            only=tuple(args.only) if args.only else None,
        )
    except (KeyError, ValueError) as exc:
        print(f"error: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 2
    except StudyRunning as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3
    minutes = {k: v.get("minutes") for k, v in state["stages"].items()}
    done = sum(v.get("done", False) for v in state["stages"].values())
    print(json.dumps({"study": name, "plan": plan.name, "stages_done": done, "stage_minutes": minutes}))
    return 0


def add_study_commands(sub) -> None:
    study = sub.add_parser(
        "study",
        help="the sensor-combination study (collect, train, export, evaluate, analyse); 'study report' prints its results",
    )
    study.add_argument("action", nargs="?", choices=["run", "report"], default="run")
    study.add_argument("--plan", choices=list(PLAN_NAMES), default="thesis")
    study.add_argument("--name", default=None, help="study name (default: the plan's); its state is <data-dir>/studies/<name>")
    study.add_argument("--workers", type=int, default=None, help="trial / collection worker processes (default 2)")
    study.add_argument("--data-dir", default=None)
    study.add_argument("--database-url", default=None)
    study.add_argument(
        "--only",
        action="append",
        metavar="COMBO",
        default=None,
        help="work on this combination only this time (slug as in the report, e.g. RS-GS; repeatable); "
        "collect runs first, the others wait for a later run",
    )
    study.add_argument(
        "--seeds",
        type=int,
        default=None,
        metavar="N",
        help="train and evaluate each combination with N seeds (1..16; default: the plan's, 1); "
        "the report pools them and gives each seed's rate",
    )
    _add_training_arguments(study)
    study.add_argument(
        "--demos-from",
        default=None,
        metavar="STUDY",
        help="train on the demonstrations another study collected (compare recipes on the same demos) instead of collecting",
    )
    study.add_argument(
        "--collect",
        default=None,
        metavar="PLAN",
        help="collection plan of the study's demonstrations (default: the plan's, thesis-jostled), e.g. "
        "thesis-jostled-full-stroke; see `tactilab demo collect --help`",
    )
    study.add_argument(
        "--no-latency-eval",
        action="store_true",
        help="skip the second evaluation of seed 0 at the policy's own measured inference latency "
        "(halves the trials; the report then has no success_at_latency for it)",
    )
    add_draw_arguments(study, default_note="the plan's")
    add_precision_argument(study, default_note="the plan's (int8: the policies are exported with their int8 models too)")
    _add_screen_arguments(study)
    study.add_argument("--json", action="store_true", help="only the JSON line on stdout")
    study.set_defaults(func=cmd_study)


def _add_training_arguments(study) -> None:
    """What every training run of the study changes: head, encoder, epochs, evaluation, kernels, preset."""
    study.add_argument(
        "--head", choices=["ddpm", "flow"], default=None, help="action head of every policy (default: the preset's)"
    )
    study.add_argument(
        "--encoder",
        choices=["resnet18", "light", "light-keypoints"],
        default=None,
        help="image encoders of every policy: one ResNet18 per sensor or the light modality stems (default: the preset's)",
    )
    study.add_argument(
        "--epochs", type=int, default=None, metavar="N", help="training epochs per combination (default: the plan's)"
    )
    study.add_argument(
        "--eval-every",
        type=int,
        default=None,
        metavar="N",
        help="evaluate sampled actions every N training epochs (default 1; the last epoch always)",
    )
    study.add_argument(
        "--cpu-kernels",
        choices=list(CPU_KERNELS),
        default=None,
        help="CPU kernels of every training step (see `tactilab train --help`; default torch's)",
    )
    study.add_argument(
        "--preset",
        default=None,
        help="policy preset of every training run (default: the plan's, cpu); see `tactilab train --help`",
    )
    add_preset_set_argument(study, "change one preset field of every training run (repeatable), e.g. --set noise_draws=2")


def _add_screen_arguments(study) -> None:
    study.add_argument(
        "--screen-candidates",
        type=int,
        default=None,
        metavar="N",
        help="try N training seeds per policy for --screen-epochs epochs of the full schedule and train on only "
        "the one with the lowest held-out action error (1..8; default 1: no screen; costs (N-1) x the screen epochs)",
    )
    study.add_argument(
        "--screen-epochs",
        type=int,
        default=None,
        metavar="E",
        help="epoch at which the screen compares its candidates (default 12; below the training epochs)",
    )
