"""``tactilab evaluate POLICY [POLICY …]``: the thesis evaluation protocol on exported policies.

18 poses × ``--trials-per-pose`` trials with grasp error and the study's trial seeds, on the simulated
cell; several policies are followed as one ensemble (the mean of their chunks). Prints the success
with its Wilson 95 % interval and n, the outcomes and the wall time; ``--json``: one JSON object on
the last line.
"""

from __future__ import annotations

import argparse
import json
import sys

from tactilab.app.cli_common import add_draw_arguments, add_precision_argument


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Exit 0 after the trials ran, 2 with a one-line reason for bad input (before any trial runs)."""
    from tactilab.backend.trials.protocol_eval import check_evaluation, run_evaluation
    from tactilab.backend.trials.rollout import RolloutConfig

    try:
        rollout = RolloutConfig(
            chunk_samples=args.chunk_samples,
            noise_scale=args.noise_scale,
            precision=args.precision,
            draw_threads=args.draw_threads,
            latency_s=_bounded("--latency-ms", args.latency_ms, 0.0, 1000.0) / 1e3,
            grasp_error=not args.no_grasp_error,
            time_limit_s=_bounded("--time-limit", args.time_limit, 0.1, 60.0),
        )
        dirs = check_evaluation(args.policy, args.trials_per_pose, args.workers, rollout)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def progress(done: int, total: int) -> None:
        if not args.json and (done % max(1, total // 20) == 0 or done == total):
            print(f"  trials {done}/{total}", file=sys.stderr, flush=True)

    result = run_evaluation(dirs, args.trials_per_pose, rollout, args.workers, on_progress=progress)
    if args.json:
        print(json.dumps(result))
        return 0
    lo, hi = result["success_ci95"]
    kind = f"ensemble of {len(result['policies'])}" if result["ensemble"] else "policy"
    print(
        f"{kind}: lit {result['lit']} of {result['trials']} ({100 * result['success_rate']:.1f} %, "
        f"Wilson 95 % {100 * lo:.1f}–{100 * hi:.1f} %)"
    )
    print("outcomes: " + ", ".join(f"{k} {v}" for k, v in result["outcomes"].items()))
    print(
        f"draws {result['chunk_samples']}, {result['precision']}, noise scale {result['noise_scale']}, latency {1e3 * result['latency_s']:.0f} ms; "
        f"median inference {result['median_inference_ms']} ms; {result['wall_min']} min on {result['workers']} "
        f"workers ({result['cpu_model']})"
    )
    return 0


def _bounded(option: str, value: float, low: float, high: float) -> float:
    import math

    if not math.isfinite(value) or not low <= value <= high:
        raise ValueError(f"{option} must be within {low:g}..{high:g}, got {value}")
    return value


def add_evaluate_command(sub) -> None:
    """Register ``tactilab evaluate`` on the top-level subparsers."""
    evaluate = sub.add_parser(
        "evaluate",
        help="the thesis evaluation protocol (18 poses × N trials) on exported policies; several: one ensemble",
        description=__doc__.splitlines()[0],
    )
    evaluate.add_argument("policy", nargs="+", help="export folder(s) (tactilab export output); several: an ensemble")
    evaluate.add_argument("--trials-per-pose", type=int, default=20, metavar="N", help="trials per pose (default 20)")
    add_draw_arguments(evaluate)
    add_precision_argument(evaluate)
    evaluate.add_argument("--latency-ms", type=float, default=0.0, help="simulated inference latency (default 0)")
    evaluate.add_argument("--time-limit", type=float, default=14.0, help="simulated seconds per trial at most (default 14)")
    evaluate.add_argument("--no-grasp-error", action="store_true", help="no random in-hand pose error")
    evaluate.add_argument("--workers", type=int, default=2, help="trial worker processes (default 2)")
    evaluate.add_argument("--json", action="store_true", help="only the JSON line on stdout")
    evaluate.set_defaults(func=cmd_evaluate)
