"""``tactilab train …``: train a diffusion policy on a recorded dataset (issue 4, "Training jobs").

::

    tactilab train --dataset NAME --sensors realsense,gelsight,evetac --preset cpu
    tactilab train --resume data/runs/NAME-cpu-…          # after a kill, continue
    tactilab train --dataset NAME --epochs 2 --set lr=3e-4 --json

A tqdm bar (stderr) advances per epoch and shows the running loss; the last stdout line is
one JSON object: the run summary (``state`` "finished"), or ``{"state": "cancelled", …}``
(exit 130) after SIGINT/SIGTERM or a ``CANCEL`` file. Bad input (unknown sensor or preset,
missing dataset, nothing to resume) exits 2 with one ``error: …`` line naming it.
Multi-GPU: see :mod:`tactilab.backend.training.torchrun_worker` (``torchrun``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys


def _print_json(payload: dict) -> None:
    print(json.dumps(payload, default=str), flush=True)


def _raise_interrupt(signum, frame):  # SIGTERM → the same clean stop as Ctrl-C
    raise KeyboardInterrupt


def cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tactilab.backend.training.demo_source import demos_for
    from tactilab.policy.train.args import config_from_args
    from tactilab.policy.train.trainer import TrainingCancelled, train

    try:
        config, resume = config_from_args(args)
        demos = demos_for(config)
    except (ValueError, KeyError) as exc:
        message = exc.args[0] if exc.args else str(exc)
        print(f"error: {message}", file=sys.stderr)
        return 2

    quiet = args.json and not sys.stderr.isatty()
    bar = None

    def progress(event: dict) -> None:
        nonlocal bar
        kind = event["kind"]
        if kind == "start":
            for note in event.get("notes", []):
                print(f"note: {note}", file=sys.stderr)
            bar = tqdm(
                total=event["epochs"],
                initial=event["start_epoch"],
                unit="epoch",
                desc=f"train {config.dataset}",
                file=sys.stderr,
                disable=quiet,
                dynamic_ncols=True,
            )
            if not args.json:
                print(
                    f"run folder: {event['run_dir']}  ({event['train_samples']} samples, {event['steps_per_epoch']} steps/epoch, split {event['split']}, {event['device']})",
                    file=sys.stderr,
                )
        elif kind == "step" and bar is not None:
            bar.set_postfix_str(f"loss {event['loss']:.4f} step {event['step']}/{event['total_steps']}", refresh=True)
        elif kind == "epoch" and bar is not None:
            post = f"loss {event['train_loss']:.4f}"
            if event.get("test_action_err_mm") is not None:
                post += f" test {event['test_action_err_mm']:.1f} mm {event['test_action_err_deg']:.1f}°"
            bar.set_postfix_str(post, refresh=False)
            bar.update(1)

    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        summary = train(config, progress, demos=demos, resume=resume)
    except (TrainingCancelled, KeyboardInterrupt) as exc:
        if bar is not None:
            bar.close()
        message = str(exc) or "interrupted"
        print(f"cancelled: {message}", file=sys.stderr)
        _print_json({"state": "cancelled", "run_dir": str(config.run_dir), "message": message})
        return 130
    except (ValueError, KeyError) as exc:
        if bar is not None:
            bar.close()
        print(f"error: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, old_term)
    if bar is not None:
        bar.close()
    summary = {"state": "finished", **summary}
    if not args.json:
        from tactilab.policy.train.runlog import counted

        final = summary.get("final") or {}
        print(
            f"trained {counted(summary['epochs'], 'epoch')} ({counted(summary['steps'], 'step')}) in {summary['wall_s']} s; "
            f"best epoch {summary['best_epoch']}: {summary['best_path']}; last test error "
            f"{final.get('test_action_err_mm')} mm / {final.get('test_action_err_deg')}°"
        )
    _print_json(summary)
    return 0


def add_train_commands(subparsers) -> None:
    """Register ``train`` on the ``tactilab`` sub-command parsers."""
    from tactilab.policy.train.args import add_train_arguments

    train = subparsers.add_parser("train", help="train a diffusion policy on a recorded dataset (resumable)")
    add_train_arguments(train)
    train.set_defaults(func=cmd_train)


def main(argv: list[str] | None = None) -> int:
    """``python -m tactilab.app.cli_train [train options]`` (the same as ``tactilab train``)."""
    parser = argparse.ArgumentParser(prog="tactilab train", description="Train a diffusion policy on a recorded dataset.")
    from tactilab.policy.train.args import add_train_arguments

    add_train_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return cmd_train(args)
    except BrokenPipeError:
        sys.stderr.close()
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
