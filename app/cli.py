"""The ``tactilab`` command line: ``serve``, ``sim run``, ``bench``, ``doctor`` and the data / train / policy / study commands.

Every ``--json`` command prints exactly one JSON object on its last stdout line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

from tactilab.app.cli_data import add_data_commands
from tactilab.app.cli_distill import add_distill_command
from tactilab.app.cli_doctor import add_doctor_command
from tactilab.app.cli_evaluate import add_evaluate_command
from tactilab.app.cli_policy import add_policy_commands
from tactilab.app.cli_study import add_study_commands
from tactilab.app.cli_train import add_train_commands


def _print_json(payload: dict) -> None:
    print(json.dumps(payload, default=float))


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from tactilab.app.server import create_app
    from tactilab.app.settings import Settings

    settings = Settings.from_env(
        data_dir=args.data_dir,
        host=args.host,
        port=args.port,
        robot_backend=args.robot_backend,
        viser_port=args.viser_port,
        database_url=args.database_url,
        operator_token=args.token,
        hardware_config=args.hardware_config,
        stop_port=args.stop_port,
    )
    if args.no_viser:
        settings = dataclasses.replace(settings, viser=False)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    try:
        app = create_app(settings)
    except ValueError as exc:  # unknown backend, bad hardware description: one line, not a traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(
        f"tactilab: dashboard http://{settings.host}:{settings.port}/live  API docs /docs  backend={settings.robot_backend}  "
        f"data={settings.data_dir}",
        flush=True,
    )
    print(
        f"tactilab: operator token in {settings.data_dir / 'operator_token'} (pages on this machine use it automatically)",
        flush=True,
    )
    app.state.announce = lambda line: print(line, flush=True)
    # The stop channel's thread gets the GIL within this interval while the event loop is busy
    # (Python's default is 5 ms, paid once per blocking call the thread makes).
    sys.setswitchinterval(switch_interval_s())
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="warning", ws_ping_interval=20)
    return 0


def switch_interval_s() -> float:
    """``TACTILAB_SWITCH_INTERVAL_MS`` (for measuring its effect) or :data:`stop_channel.SWITCH_INTERVAL_S`."""
    import os

    from tactilab.app.stop_channel import SWITCH_INTERVAL_S

    value = os.environ.get("TACTILAB_SWITCH_INTERVAL_MS")
    return float(value) / 1e3 if value else SWITCH_INTERVAL_S


def cmd_sim_run(args: argparse.Namespace) -> int:
    from tactilab.robot.sim.cell import MatchPose, SimCellConfig
    from tactilab.robot.sim.sim_bench import run_demo
    from tactilab.robot.sim.snapshot import SnapshotRecorder

    if not 0.0 < args.coverage <= 40.0:
        print(f"error: --coverage must be in (0, 40] mm, got {args.coverage}", file=sys.stderr)
        return 2
    if not -45.0 <= args.angle <= 45.0:
        print(f"error: --angle must be in [-45, 45] degrees, got {args.angle}", file=sys.stderr)
        return 2
    config = SimCellConfig(render_sensors=args.snapshot is not None)
    recorder = SnapshotRecorder(Path(args.snapshot)) if args.snapshot else None
    cell, demo, wall = run_demo(
        MatchPose(args.coverage, args.angle), args.seed, config, observer=recorder.attach if recorder else None
    )
    result = cell.result()
    payload = {
        **result.as_dict(),
        "pose_label": {"coverage_mm": args.coverage, "angle_deg": args.angle},
        "true_pose": {
            "coverage_mm": round(cell.true_coverage_m * 1e3, 3),
            "angle_deg": round(math.degrees(cell.true_angle_rad), 3),
        },
        "seed": args.seed,
        "slip_deg": round(math.degrees(cell.slip_angle_rad), 3),
        "max_normal_force_n": round(cell.match.events.max_normal_force_n, 3),
        "phases": demo.phase_log,
        "safety": cell.robot.safety_report(),
        "simulated_s": round(cell.time_s(), 3),
        "wall_s": round(wall, 3),
    }
    if recorder is not None:
        payload["snapshots"] = recorder.write(cell, demo)
    if not args.json:
        first = "-" if result.first_contact_t_s is None else f"{result.first_contact_t_s:.3f} s"
        ignition = "-" if result.ignition_t_s is None else f"{result.ignition_t_s:.3f} s"
        print(f"outcome: {result.outcome.value}   first contact: {first}   ignition: {ignition}   end: {result.end_t_s:.3f} s")
        if recorder is not None:
            print("snapshots:", ", ".join(payload["snapshots"]))
    _print_json(payload)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from tactilab.robot.sim import sim_bench as bench

    if args.what == "sim":
        result = bench.bench_sim(repeats=args.repeats)
    elif args.what == "demonstrator":

        def progress(done: int, total: int) -> None:
            if not args.json or sys.stderr.isatty():
                print(f"\r  {done}/{total} demonstrations", end="", file=sys.stderr, flush=True)

        result = bench.bench_demonstrator(seeds=args.seeds, workers=args.workers, progress=progress)
        print(file=sys.stderr)
    elif args.what == "dataset":
        from tactilab.backend.demos.recording_bench import bench_recording
        from tactilab.policy.data.loader_bench import bench_loader

        loader = bench_loader(batch_size=64)
        recording = bench_recording(repeats=args.repeats)
        result = {
            "samples_per_s": round(loader["samples_per_s"], 1),
            "batch_size": loader["batch_size"],
            "sensors": loader["sensors"],
            **recording,
        }
    elif args.what == "inference" and args.policy:
        from tactilab.policy.runtime.inference_bench import bench_export

        result = bench_export(args.policy)
    elif args.what == "inference":
        from tactilab.app.cli_policy import bench_inference

        result = bench_inference(progress=not args.json or sys.stderr.isatty())
    elif args.what == "train":
        from tactilab.policy.train.train_bench import bench_train

        result = bench_train(preset="cpu", compare=("cpu-flow", "cpu-light-flow", "cpu-fast"), kernels=("onednn",))
    elif args.what == "api":
        from tactilab.app.api_bench import bench_api

        def say(msg: str) -> None:
            if not args.json or sys.stderr.isatty():
                print(f"  {msg}", file=sys.stderr, flush=True)

        result = bench_api(
            duration_s=args.duration,
            rate_hz=args.rate,
            workers=args.campaign_workers,
            export_dir=args.policy,
            progress=say,
            campaign=not args.no_campaign,
            windows=args.repeats,
            capacity_rates=tuple(float(r) for r in args.capacity_rates.split(",") if r),
        )
    elif args.what == "faults":
        from tactilab.app.faults_bench import bench_faults

        def say(msg: str) -> None:
            if not args.json or sys.stderr.isatty():
                print(f"  {msg}", file=sys.stderr, flush=True)

        result = bench_faults(progress=say, flood_s=args.duration, export_dir=args.policy)
    else:  # argparse restricts choices; kept for clarity
        raise AssertionError(args.what)
    if not args.json:
        for key, value in result.items():
            if key != "per_pose_success":
                print(f"{key}: {value}")
    _print_json(result)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tactilab", description="Teach a robot a tactile skill from demonstrations.")
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run the API/dashboard on the simulator (or the configured backend)")
    serve.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="HTTP port (default 8000)")
    serve.add_argument("--data-dir", default=None, help="data folder (default ./data)")
    serve.add_argument("--robot-backend", default=None, help="work cell backend: sim (default) or real")
    serve.add_argument(
        "--hardware-config",
        default=None,
        metavar="TOML",
        help="hardware description of the real cell (default <data-dir>/hardware.toml if present)",
    )
    serve.add_argument("--viser-port", type=int, default=None, help="port of the 3D view (default 8080)")
    serve.add_argument("--no-viser", action="store_true", help="do not start the 3D view")
    serve.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite in the data folder)")
    serve.add_argument("--token", default=None, help="operator token (default: generated into <data-dir>/operator_token)")
    serve.add_argument(
        "--stop-port", type=int, default=None, help="loopback port of the e-stop channel (default: --port + 1, else any free one)"
    )
    serve.set_defaults(func=cmd_serve)

    sim = sub.add_parser("sim", help="the simulated work cell")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True)
    run = sim_sub.add_parser("run", help="run the scripted demonstrator once and print the outcome")
    run.add_argument("--coverage", type=float, default=14.0, help="match coverage class in mm (7, 14, 21)")
    run.add_argument("--angle", type=float, default=0.0, help="match angle class in degrees (-20 … 30)")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--snapshot", default=None, metavar="DIR", help="write sensor PNGs at first contact and mid-strike")
    run.add_argument("--json", action="store_true", help="only the JSON line")
    run.set_defaults(func=cmd_sim_run)

    add_data_commands(sub)
    add_train_commands(sub)
    add_policy_commands(sub)
    add_study_commands(sub)
    add_evaluate_command(sub)
    add_distill_command(sub)
    add_doctor_command(sub)

    bench = sub.add_parser("bench", help="benchmarks; --json prints one JSON object on the last line")
    bench.add_argument("what", choices=["sim", "demonstrator", "dataset", "train", "inference", "api", "faults"])
    bench.add_argument("--json", action="store_true")
    bench.add_argument("--repeats", type=int, default=3, help="sim/dataset: repeats for the median; api: load windows")
    bench.add_argument("--seeds", type=int, default=20, help="demonstrator: seeds per pose")
    bench.add_argument("--workers", type=int, default=2, help="demonstrator: worker processes")
    bench.add_argument("--duration", type=float, default=10.0, help="api: seconds of load; faults: seconds of the GET flood")
    bench.add_argument(
        "--rate", type=float, default=100.0, help="api: requests per second (half state reads, half outcome posts)"
    )
    bench.add_argument(
        "--capacity-rates",
        default="50,100,150,200,300,400",
        help="api: rates (requests/s) of the capacity sweep, comma-separated; empty: no sweep",
    )
    bench.add_argument("--campaign-workers", type=int, default=1, help="api: trial worker processes of the background campaign")
    bench.add_argument("--no-campaign", action="store_true", help="api: the same load on an idle server (the baseline)")
    bench.add_argument(
        "--policy",
        default=None,
        help="api: export folder to run (default: a tiny untrained export); "
        "inference: time this export's samplers instead of untrained presets",
    )
    bench.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError:
        # The reader (e.g. `| head`) went away; that is not an error of ours.
        sys.stderr.close()
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
