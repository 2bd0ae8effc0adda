"""Training jobs of the diffusion policy: :func:`train` runs a :class:`~.config.TrainConfig`.

One run = one folder (``run_dir``, see :mod:`.runlog` for the files). :func:`train`

1. opens the given demos' episodes and builds train/test :class:`SequenceDataset` s
   (horizons from the preset). Split ``"auto"``: the thesis per-pose split (§5.3.1) when
   every pose has enough demos for it (the thesis counts, Table 5.1, or more), else every
   demo trains and there is no test split (a note says so, and the evaluation runs on the
   train demos without augmentation);
2. builds ``DiffusionPolicy(preset, sensors)``, AdamW (preset ``lr``, ``weight_decay``; no
   decay on biases and norms), a per-step LR schedule (linear warm-up of
   ``min(preset.warmup_steps, total_steps // 10)`` steps, then cosine to 0), an EMA of the
   weights (preset ``ema_decay``), gradient clipping (preset ``grad_clip_norm``);
3. trains ``epochs`` epochs (or ``max_steps`` optimiser steps); on CUDA (``device="auto"``
   with a GPU) under bf16 autocast, on CPU in plain fp32 with ``torch.set_num_threads`` =
   the cores this process may use (divided among the local ranks of a distributed run);
4. every ``eval_every_epochs`` epochs and after the last one evaluates the **EMA** policy on
   the test split: test loss, and the error of *sampled* actions in mm and degrees
   (:mod:`.evaluation`); ``best.pt`` keeps the EMA policy with the lowest
   ``err_mm + err_deg``;
5. at each epoch end writes ``latest.pt`` (atomically), appends the epoch's row to
   ``metrics.jsonl`` and replaces ``status.json``.

Seeding: python/numpy/torch are seeded from ``seed``; the shuffling order, the
augmentation draws and the DataLoader's worker seeds are reseeded at every epoch from
``(seed, epoch)``, the diffusion noise of training comes from a generator of its own and the
evaluation uses fixed generators. Every state is in ``latest.pt``, so a run killed at any
point (SIGKILL included) and resumed (``resume=True`` / ``tactilab train --resume RUN_DIR``)
continues from its last finished epoch and produces the same losses as a run that was
never interrupted (same machine, same thread count).

Multi-process (``torchrun``) runs go through :mod:`.ddp`, which calls :func:`train` with a
:class:`DistContext`; only rank 0 writes files.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from pathlib import Path
from typing import Callable, Sequence

import torch

from tactilab.policy.data.recorded import RecordedDemo
from tactilab.policy.train import runlog
from tactilab.policy.train.config import TrainConfig
from tactilab.policy.train.cpu_kernels import cpu_kernels
from tactilab.policy.train.cpu_threads import cpu_threads, usable_cores
from tactilab.policy.train.distributed import DistContext, derive_seed, gather
from tactilab.policy.train.steps import TrainingCancelled, image_specs_for, open_datasets, resolve_device, train_step
from tactilab.policy.train.training_run import TrainingRun

__all__ = [
    "train",
    "train_step",
    "open_datasets",
    "image_specs_for",
    "TrainConfig",
    "TrainingCancelled",
    "DistContext",
    "derive_seed",
]


def _final_status(run_dir: Path, state: str, message: str) -> None:
    """``status.json`` → ``state`` with ``message``, keeping the progress fields of the last update."""
    st = runlog.read_json(run_dir / runlog.STATUS_FILE, {}) or {}
    extra = {k: v for k, v in st.items() if k not in ("state", "progress", "pid", "message", "updated_at")}
    runlog.write_status(run_dir, state, st.get("progress", 0.0), message, **extra)


def train(
    config: TrainConfig,
    progress: Callable[[dict], None] | None = None,
    *,
    demos: Sequence[RecordedDemo],
    resume: bool = False,
    should_stop: Callable[[], bool] | None = None,
    dist: DistContext | None = None,
    until_epoch: int | None = None,
) -> dict:
    """Run (or, ``resume=True``, continue) the training of ``config``; returns a summary dict.

    ``progress(event)``: called with ``{"kind": "start", ...}``, ``{"kind": "step", "epoch",
    "step", "total_steps", "loss", "lr"}`` (every step on CPU, every 10th on CUDA),
    ``{"kind": "epoch", **metrics_row}`` and ``{"kind": "end", **summary}`` (rank 0 only).
    ``should_stop()``: checked after every step, like the ``CANCEL`` file; either stops the run
    with state ``cancelled`` (the last finished epoch stays resumable) and raises
    :class:`TrainingCancelled`. ``demos``: what the dataset holds (the backend's
    ``demos_for(config)``). Errors: KeyError (no demos), ValueError (bad configuration,
    existing run without ``resume``).
    ``until_epoch``: end this call after that epoch (evaluated there) and leave the run ``paused``; the
    LR schedule still spans the whole run, so resuming it later gives the run that never paused
    (a study screens candidate seeds this way). None: train to the end.
    """
    if until_epoch is not None and (isinstance(until_epoch, bool) or int(until_epoch) != until_epoch or until_epoch < 1):
        raise ValueError(f"until_epoch must be an integer >= 1, got {until_epoch!r}")
    dist = dist or DistContext()
    preset = config.resolved_preset()
    device = resolve_device(config.device, dist)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        torch.backends.cudnn.benchmark = True
        threads = nullcontext()
    else:
        threads = cpu_threads(config.num_threads or max(1, usable_cores() // max(dist.local_world_size, 1)))
    kernels = cpu_kernels(config.cpu_kernels if device.type == "cpu" else "default")
    with threads, kernels:
        return _train_in_run_dir(config, preset, device, progress, resume, should_stop, dist, demos, until_epoch)


def _train_in_run_dir(config, preset, device, progress, resume, should_stop, dist, demos, until_epoch) -> dict:
    run_dir = Path(config.run_dir) if config.run_dir is not None else None
    if run_dir is None:
        if resume:
            raise ValueError("resume needs the run folder (run_dir)")
        run_dir = config.default_run_dir()
        if dist.distributed:  # every rank must agree on the folder
            run_dir = Path(gather(str(run_dir), dist)[0])
        config.run_dir = str(run_dir)
    latest_path = run_dir / "latest.pt"
    if not demos:
        raise KeyError(f"dataset {config.dataset!r} has no complete demos")
    if not resume and latest_path.exists():
        raise ValueError(f"run folder {str(run_dir)!r} already holds a run; resume it (--resume) or choose another --run-dir")
    if dist.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / runlog.CANCEL_FILE).unlink(missing_ok=True)
        runlog.write_status(run_dir, "starting", 0.0, "building datasets")
    started = time.perf_counter()
    try:
        return _train(config, preset, device, run_dir, progress, resume, should_stop, dist, started, demos, until_epoch)
    except TrainingCancelled as exc:
        if dist.is_main:
            _final_status(run_dir, "cancelled", str(exc) or "cancelled")
        raise
    except KeyboardInterrupt:
        if dist.is_main:
            _final_status(run_dir, "cancelled", "interrupted (SIGINT/SIGTERM); resume continues from the last finished epoch")
        raise
    except BaseException as exc:
        if dist.is_main:
            _final_status(run_dir, "failed", f"{type(exc).__name__}: {exc}")
        raise


def _train(config, preset, device, run_dir, progress, resume, should_stop, dist, started, demos, until_epoch) -> dict:
    emit = progress if (progress is not None and dist.is_main) else (lambda event: None)
    run = TrainingRun(config, preset, device, run_dir, dist, demos, emit, pause_epoch=until_epoch)
    resumed = run.resume(resume)
    run.write_config()
    first = (
        f"starting epoch {run.start_epoch + 1}/{run.n_epochs}"
        if run.start_epoch < run.n_epochs
        else f"epoch {run.start_epoch}/{run.n_epochs} done"
    )
    run.status("running", f"{first}, step {run.global_step}/{run.total_steps}", run.start_epoch)
    for epoch in range(run.start_epoch, min(run.n_epochs, run.pause_epoch or run.n_epochs)):
        if run.global_step >= run.total_steps:
            break
        row = run.one_epoch(epoch, should_stop)
        run.evaluate_and_checkpoint(epoch, row)
    summary = run.summary(time.perf_counter() - started, resumed)
    emit({"kind": "end", **summary})
    return summary
