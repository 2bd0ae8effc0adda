"""``tactilab export CHECKPOINT`` (ONNX export of a trained policy) and the ``bench inference`` figures.

Wire into the main parser with :func:`add_policy_commands` on the top-level subparsers
(the object whose ``add_parser("sim", …)`` registers ``tactilab sim``), and call
:func:`bench_inference` from ``tactilab bench inference``. Until then
``python -m tactilab.app.cli_policy export CHECKPOINT …`` and
``python -m tactilab.app.cli_policy bench-inference [--json]`` run the same code.

Every ``--json`` command prints exactly one JSON object on its last stdout line.
"""

from __future__ import annotations

import argparse
import json
import sys


def _print_json(payload: dict) -> None:
    print(json.dumps(payload, default=float))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def export_summary(manifest: dict) -> dict:
    """The JSON line of ``tactilab export``."""
    from tactilab.policy.export import parity_summary

    parity = manifest.get("parity", {})
    return {
        "out_dir": manifest.get("out_dir"),
        "preset": manifest["preset"]["name"],
        "sensors": manifest["sensors"],
        "sampler": manifest["sampler"]["key"],
        "samplers": manifest["samplers"],
        "precisions": sorted(manifest["files"]),
        "opset": manifest["opset"],
        "exporter": manifest["exporter"],
        "parity_tolerance": parity.get("tolerance"),
        "parity_passed": parity.get("passed"),
        "parity_max_abs_diff": parity_summary(manifest),
        "export_s": manifest.get("export_s"),
    }


def cmd_export(args: argparse.Namespace) -> int:
    """``tactilab export``: exit 0 on success, 2 with a one-line reason on a bad path or failed parity."""
    from pathlib import Path

    from tactilab.policy.export import ExportError, ParityError, export_policy

    ckpt = Path(args.checkpoint)
    if not ckpt.exists():
        print(f"error: checkpoint not found: {args.checkpoint}", file=sys.stderr)
        return 2

    def progress(msg: str) -> None:
        if not args.json:
            print(f"  {msg}", file=sys.stderr, flush=True)

    try:
        manifest = export_policy(
            ckpt, out_dir=args.out, fp16=args.fp16, int8=args.int8, exporter=args.exporter, progress=progress
        )
    except ParityError as exc:
        print(f"error: {_first_line(exc)}", file=sys.stderr)
        if args.json:
            _print_json({"error": "parity", "message": _first_line(exc), "parity": exc.parity})
        return 2
    except (ExportError, OSError) as exc:
        print(f"error: {_first_line(exc)}", file=sys.stderr)
        return 2
    summary = export_summary(manifest)
    if not args.json:
        print(
            f"exported {summary['preset']} policy ({','.join(summary['sensors'])}) to {summary['out_dir']} "
            f"in {summary['export_s']} s (opset {summary['opset']}, {summary['exporter']})"
        )
        for precision, per_sampler in summary["parity_max_abs_diff"].items():
            gate = f" (gate {summary['parity_tolerance']:g})" if precision == "fp32" else " (measured)"
            cells = ", ".join(f"{k}: {v:.2e}" if isinstance(v, float) else f"{k}: {v}" for k, v in per_sampler.items())
            print(f"parity {precision}{gate}: {cells}")
    _print_json(summary)
    return 0


def add_policy_commands(subparsers) -> None:
    """Register ``tactilab export CHECKPOINT [--out DIR] [--fp16] [--int8] [--json]``."""
    export = subparsers.add_parser(
        "export",
        help="export a trained policy checkpoint to ONNX (parity-checked against PyTorch)",
        description="Write the policy's encoder, condition and denoiser graphs, normalisation stats, scheduler "
        "tables and manifest.json for the onnxruntime runtime. A parity check against PyTorch (same observation "
        "and noise; max abs diff of the action chunk <= 1e-3 for fp32) runs first; a model that fails it is not "
        "written (exit 2).",
    )
    export.add_argument("checkpoint", help="best.pt / latest.pt of a training run, or the run folder (its best.pt)")
    export.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="output folder (default: <run folder>/onnx; a previous export there is replaced)",
    )
    export.add_argument("--fp16", action="store_true", help="also write fp16 models (for GPU execution providers)")
    export.add_argument(
        "--int8", action="store_true", help="also write int8 dynamically quantised condition/denoiser models (CPU)"
    )
    export.add_argument(
        "--exporter", choices=["dynamo", "torchscript"], default="dynamo", help="torch.onnx exporter (default dynamo)"
    )
    export.add_argument("--json", action="store_true", help="only the JSON line")
    export.set_defaults(func=cmd_export)


def bench_inference(repeats: int | None = None, thesis: bool = True, progress: bool = True) -> dict:
    """The ``tactilab bench inference`` result (see :mod:`tactilab.policy.runtime.inference_bench`)."""
    from tactilab.policy.runtime.inference_bench import bench_inference as run

    def say(msg: str) -> None:
        if progress:
            print(f"  {msg}", file=sys.stderr, flush=True)

    kwargs = {} if repeats is None else {"repeats": int(repeats)}
    return run(thesis=thesis, progress=say, **kwargs)


def cmd_bench_inference(args: argparse.Namespace) -> int:
    result = bench_inference(repeats=args.repeats, thesis=not args.no_thesis, progress=not args.json or sys.stderr.isatty())
    if not args.json:
        for key, value in result.items():
            print(f"{key}: {value}")
    _print_json(result)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """A stand-alone parser (``python -m tactilab.app.cli_policy``) holding these commands."""
    parser = argparse.ArgumentParser(prog="tactilab", description="Policy export and inference benchmark.")
    sub = parser.add_subparsers(dest="command", required=True)
    add_policy_commands(sub)
    bench = sub.add_parser("bench-inference", help="the `tactilab bench inference` figures")
    bench.add_argument("--json", action="store_true")
    bench.add_argument("--repeats", type=int, default=None, help="observations timed per configuration (default 30)")
    bench.add_argument("--no-thesis", action="store_true", help="skip the thesis preset")
    bench.set_defaults(func=cmd_bench_inference)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
