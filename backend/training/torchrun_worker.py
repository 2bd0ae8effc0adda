"""Multi-GPU / multi-process training through ``torchrun`` (DistributedDataParallel).

One process per GPU (or per CPU share), each running :func:`tactilab.policy.train.trainer.train`
with a :class:`~tactilab.policy.train.distributed.DistContext`::

    # all GPUs of one machine (backend nccl, bf16 autocast):
    torchrun --standalone --nproc_per_node=gpu -m tactilab.backend.training.torchrun_worker \\
        --dataset thesis --sensors realsense,gelsight,evetac --preset thesis

    # 2 CPU processes (backend gloo), e.g. to try it without a GPU:
    torchrun --standalone --nproc_per_node=2 -m tactilab.backend.training.torchrun_worker \\
        --dataset tiny --preset cpu --device cpu --epochs 1

    # resume a killed distributed run (same options as tactilab train --resume):
    torchrun --standalone --nproc_per_node=gpu -m tactilab.backend.training.torchrun_worker --resume data/runs/…

(``python -m torch.distributed.run`` is the same as ``torchrun``.) The options are those of
``tactilab train`` (:mod:`tactilab.policy.train.args`) plus ``--backend``. What differs from one process:

- backend: ``nccl`` when the processes train on CUDA, ``gloo`` on CPU (``--backend`` overrides);
  process ``LOCAL_RANK`` uses GPU ``LOCAL_RANK``; on CPU each process gets
  usable cores / ``LOCAL_WORLD_SIZE`` torch threads;
- the training batch indices of every epoch are one seeded permutation, padded to a
  multiple of the world size and dealt out round-robin (``EpochShardSampler``, like
  ``DistributedSampler``); ``--batch-size`` is per process, so the global batch is
  world size × batch size (scale ``--set lr=…`` accordingly);
- gradients are averaged by DDP; the EMA runs on every rank (identical weights); the
  test-split evaluation is sharded and its sums all-reduced;
- only rank 0 writes ``config.json``, ``normalizers.json``, ``metrics.jsonl``,
  ``status.json``, ``latest.pt`` and ``best.pt``; ``latest.pt`` holds the RNG states of every
  rank, so a resume with the same world size is exact;
- rank 0 prints one ``{"ddp_rank": r, …}`` JSON line per rank when done (steps, samples, a
  checksum of its weights: equal on all ranks); rank 0 then prints the run summary as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from datetime import timedelta


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    return int(value) if value not in (None, "") else default


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from tactilab.policy.train.args import add_train_arguments

    parser = argparse.ArgumentParser(
        prog="torchrun … -m tactilab.backend.training.torchrun_worker", description=__doc__.splitlines()[0]
    )
    add_train_arguments(parser)
    parser.add_argument("--backend", choices=["nccl", "gloo"], default=None, help="default: nccl on CUDA, gloo on CPU")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    import torch
    import torch.distributed as dist

    from tactilab.backend.training.demo_source import demos_for
    from tactilab.policy.train.args import config_from_args
    from tactilab.policy.train.trainer import DistContext, TrainingCancelled, train

    args = parse_args(argv)
    ctx = DistContext(
        rank=_env_int("RANK", 0),
        world_size=_env_int("WORLD_SIZE", 1),
        local_rank=_env_int("LOCAL_RANK", 0),
        local_world_size=_env_int("LOCAL_WORLD_SIZE", _env_int("WORLD_SIZE", 1)),
    )
    try:
        config, resume = config_from_args(args)
    except (ValueError, KeyError) as exc:
        if ctx.rank == 0:
            print(f"error: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 2
    on_cuda = config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available())
    backend = args.backend or ("nccl" if on_cuda else "gloo")
    if ctx.world_size > 1 and not dist.is_initialized():
        kwargs = {}
        if backend == "nccl":
            torch.cuda.set_device(ctx.local_rank)
            kwargs["device_id"] = torch.device("cuda", ctx.local_rank)
        dist.init_process_group(backend=backend, timeout=timedelta(minutes=30), **kwargs)

    def report(event: dict) -> None:
        if event["kind"] == "epoch":
            print(
                f"epoch {event['epoch']}/{event['epochs']} loss {event['train_loss']} "
                f"test {event.get('test_action_err_mm')} mm {event.get('test_action_err_deg')} deg",
                file=sys.stderr,
                flush=True,
            )

    progress = report if ctx.rank == 0 and not args.json else None
    code = 0
    try:
        summary = train(config, progress, demos=demos_for(config), resume=resume, dist=ctx)
        rank_line = {
            "ddp_rank": ctx.rank,
            "world_size": ctx.world_size,
            "backend": backend if ctx.world_size > 1 else None,
            "steps": summary["steps"],
            "rank_samples": summary.get("rank_samples"),
            "param_checksum": summary.get("param_checksum"),
        }
        # Ranks share one stdout pipe; gathering to rank 0 keeps the JSON lines whole.
        rank_lines = [rank_line]
        if ctx.world_size > 1:
            rank_lines = [None] * ctx.world_size
            dist.all_gather_object(rank_lines, rank_line)
        if ctx.rank == 0:
            for line in rank_lines:
                print(json.dumps(line), flush=True)
            print(json.dumps({"state": "finished", **summary}, default=str), flush=True)
    except (TrainingCancelled, KeyboardInterrupt) as exc:
        if ctx.rank == 0:
            print(
                json.dumps({"state": "cancelled", "run_dir": str(config.run_dir), "message": str(exc) or "interrupted"}),
                flush=True,
            )
        code = 130
    except (ValueError, KeyError) as exc:
        if ctx.rank == 0:
            print(f"error: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        code = 2
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
