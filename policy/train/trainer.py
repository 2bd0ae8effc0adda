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

import math
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from tactilab.policy.data.recorded import RecordedDemo
from tactilab.policy.train import runlog
from tactilab.policy.train.checkpoint import FORMAT, atomic_torch_save, capture_rng, load_checkpoint, restore_rng, seed_everything
from tactilab.policy.train.config import TrainConfig
from tactilab.policy.train.cpu_threads import cpu_threads, usable_cores
from tactilab.policy.train.distributed import DistContext, EpochShardSampler, all_reduce_sums, barrier, broadcast_flag, derive_seed, gather
from tactilab.policy.train.evaluation import SUM_KEYS, eval_indices, evaluate_sums, executed_steps, finalize
from tactilab.policy.train.optim import EMA, cosine_with_warmup, effective_warmup, param_groups

__all__ = ["train", "train_step", "open_datasets", "image_specs_for", "build_policy", "TrainConfig",
           "TrainingCancelled", "DistContext", "derive_seed"]


class TrainingCancelled(Exception):
    """Raised inside :func:`train` when ``<run_dir>/CANCEL`` appears or ``should_stop()`` is true."""


class _LossModule(nn.Module):
    """``forward(batch, generator) = policy.compute_loss(...)``, so DDP sees a forward."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, batch, generator=None):
        return self.policy.compute_loss(batch, generator=generator)


def train_step(loss_module, batch, noise_gen, optimizer, scheduler, ema, policy, params, clip_norm, bf16: bool) -> torch.Tensor:
    """One optimiser step: loss (bf16 autocast on CUDA), backward, clip, AdamW, LR step, EMA update."""
    with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=bf16):
        loss = loss_module(batch, noise_gen)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if clip_norm:
        torch.nn.utils.clip_grad_norm_(params, clip_norm)
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    if ema is not None:
        ema.update(policy)
    return loss.detach()


def resolve_device(name: str, dist: DistContext) -> torch.device:
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' asked for but no CUDA device is available")
        index = dist.local_rank % max(torch.cuda.device_count(), 1)
        torch.cuda.set_device(index)
        return torch.device("cuda", index)
    return torch.device("cpu")


def build_policy(preset, sensors: Sequence[str]) -> nn.Module:
    """``DiffusionPolicy(preset, sensors)`` (a module-level hook so tests can substitute)."""
    from tactilab.policy.model.policy import DiffusionPolicy

    return DiffusionPolicy(preset, tuple(sensors))


def image_specs_for(config: TrainConfig) -> dict:
    """The preprocessing of every modality for this run: the defaults with the run's RealSense ROI."""
    import dataclasses

    from tactilab.policy.data.preprocess import DEFAULT_IMAGE_SPECS

    specs = dict(DEFAULT_IMAGE_SPECS)
    roi = config.realsense_roi
    if roi is not None:
        values = tuple(int(v) for v in roi)
        if len(values) not in (2, 4) or values[0] <= 0 or values[1] <= 0:
            raise ValueError(f"realsense_roi must be (height, width) or (height, width, dy, dx) px, got {roi!r}")
        offset = values[2:] if len(values) == 4 else (0, 0)
        specs["realsense"] = dataclasses.replace(specs["realsense"], roi_hw=values[:2], roi_offset=offset)
    return specs


def open_datasets(config: TrainConfig, preset, demos: Sequence[RecordedDemo]):
    """``(RecordedDatasets, split_used, notes)`` of the run over ``demos`` (KeyError: none)."""
    from tactilab.policy.data.recorded import build_datasets
    from tactilab.policy.data.sequence_dataset import SequenceConfig

    seq = SequenceConfig(
        sensors=tuple(config.sensors), obs_horizon=preset.obs_horizon, pred_horizon=preset.pred_horizon,
        action_field=config.action_field, relative_position=bool(config.relative_actions),
        trim_after_contact_s=config.trim_after_contact_s, image_specs=image_specs_for(config),
        ee_pose_noise_m=float(config.ee_pose_noise_m),
    )
    notes: list[str] = []
    split = config.split
    if split == "auto":
        try:
            datasets = build_datasets(demos, seq, split="thesis", seed=config.seed)
            return datasets, "thesis", notes
        except ValueError as exc:
            notes.append(f"no thesis split ({exc}); every demo trains, evaluation on the train demos without augmentation")
            split = "none"
    datasets = build_datasets(demos, seq, split=split, seed=config.seed)
    if datasets.test is None and not notes:
        notes.append("no test split; evaluation on the train demos without augmentation")
    return datasets, split, notes


def _round(v, nd: int = 6):
    return None if v is None else float(f"{float(v):.{nd}g}")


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
    """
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
    with threads:
        return _train_in_run_dir(config, preset, device, progress, resume, should_stop, dist, demos)


def _train_in_run_dir(config, preset, device, progress, resume, should_stop, dist, demos) -> dict:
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
        return _train(config, preset, device, run_dir, progress, resume, should_stop, dist, started, demos)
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


def _train(config, preset, device, run_dir, progress, resume, should_stop, dist, started, demos) -> dict:
    emit = progress if (progress is not None and dist.is_main) else (lambda event: None)
    use_cuda = device.type == "cuda"
    seed_everything(config.seed)
    datasets, split_used, notes = open_datasets(config, preset, demos)
    seq = datasets.train.config
    # The export reads these back, so a policy is run with the preprocessing it was trained on.
    data_spec = {"f_ds_hz": float(seq.f_ds_hz), "action_field": seq.action_field,
                 "action_frame": "relative_position" if seq.relative_position else "absolute",
                 "image_specs": {s: seq.image_specs[s].to_dict() for s in seq.sensors}}
    train_ds = datasets.train
    eval_ds = datasets.test if datasets.test is not None else train_ds
    eval_on = "test" if datasets.test is not None else "train"
    normalizers = train_ds.normalizers
    action_norm = normalizers.lowdim["action"]

    # --- model, optimiser, schedule, EMA ---------------------------------------------
    seed_everything(config.seed)  # the same initial weights whatever the dataset build drew
    policy = build_policy(preset, config.sensors).to(device)
    ema = EMA(policy, preset.ema_decay)
    # betas (0.9, 0.95): Chi et al.'s transformer setting for Diffusion Policy.
    optimizer = torch.optim.AdamW(param_groups(policy, preset.weight_decay), lr=preset.lr, betas=(0.9, 0.95))
    loss_module: nn.Module = _LossModule(policy)
    if dist.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        loss_module = DDP(loss_module, device_ids=[device.index] if use_cuda else None)

    from tactilab.policy.data.sequence_dataset import make_loader

    batch_size = int(preset.batch_size)
    sampler = EpochShardSampler(len(train_ds), config.seed, dist.rank, dist.world_size)
    drop_last = sampler.per_rank >= batch_size
    loader = make_loader(
        train_ds,
        batch_size=batch_size,
        shuffle=False,
        sampler=sampler,
        num_workers=config.num_workers,
        seed=config.seed,
        drop_last=drop_last,
        persistent_workers=False,  # workers reseeded every epoch (exact resume)
        pin_memory=use_cuda,
    )
    steps_per_epoch = len(loader)
    if steps_per_epoch == 0:
        raise ValueError("the train split has no batch")
    total_steps = preset.epochs * steps_per_epoch
    if config.max_steps is not None:
        total_steps = min(total_steps, int(config.max_steps)) if config.epochs is not None else int(config.max_steps)
    n_epochs = math.ceil(total_steps / steps_per_epoch)
    warmup = effective_warmup(preset.warmup_steps, total_steps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, cosine_with_warmup(warmup, total_steps))
    noise_gen = torch.Generator(device=device).manual_seed(derive_seed(config.seed, "noise", dist.rank))
    exec_steps = executed_steps(preset.obs_horizon, preset.action_horizon, preset.pred_horizon)
    eval_idx = eval_indices(len(eval_ds), config.eval_max_samples)
    eval_idx_rank = eval_idx[dist.rank :: dist.world_size]
    model_config = policy.config_dict()

    start_epoch, global_step = 0, 0
    best = {"score": None, "epoch": None}
    if resume and not (run_dir / "latest.pt").exists():
        notes.append("resume: no checkpoint yet (killed before the first epoch ended); starting from scratch")
        resume = False
        if dist.is_main:
            runlog.truncate_metrics(run_dir, 0)
    if resume:
        saved = runlog.read_json(run_dir / "config.json") or {}
        ids = ([d.id for d in datasets.train_demos], [d.id for d in datasets.test_demos])
        if "train_demo_ids" in saved and (saved["train_demo_ids"], saved.get("test_demo_ids", [])) != ids:
            raise ValueError(
                f"dataset {config.dataset!r} changed since the run started (its demos or split differ); "
                "it cannot be resumed exactly — start a new run"
            )
        ckpt = load_checkpoint(run_dir / "latest.pt", map_location=device)
        policy.load_state_dict(ckpt["model"])
        ema.load_state_dict(ckpt["ema"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        start_epoch, global_step = int(ckpt["epoch"]), int(ckpt["global_step"])
        if int(ckpt.get("total_steps", total_steps)) != total_steps:
            notes.append(f"resume: the LR schedule now spans {total_steps} steps (was {ckpt.get('total_steps')})")
        best = dict(ckpt.get("best") or best)
        rng = ckpt.get("rng") or []
        if len(rng) == dist.world_size:
            restore_rng(rng[dist.rank], device, loader.generator, noise_gen)
        else:  # another world size: fresh, still deterministic streams
            notes.append(f"resumed with {dist.world_size} processes (checkpoint had {len(rng)}): RNG streams reseeded")
            seed_everything(derive_seed(config.seed, "resume", start_epoch, dist.rank))
        if dist.is_main:
            runlog.truncate_metrics(run_dir, start_epoch, ckpt.get("last_row"))
        del ckpt

    config_payload = {
        "train_config": config.to_dict(),
        "preset": preset.to_dict(),
        "sensors": list(config.sensors),
        "model_config": model_config,
        "split": split_used,
        "eval_on": eval_on,
        "train_demo_ids": [d.id for d in datasets.train_demos],
        "test_demo_ids": [d.id for d in datasets.test_demos],
        "train_samples": len(train_ds),
        "eval_samples": int(len(eval_idx)),
        "steps_per_epoch": steps_per_epoch,
        "total_steps": total_steps,
        "epochs": n_epochs,
        "warmup_steps": warmup,
        "world_size": dist.world_size,
        "device": str(device),
        "autocast": "bf16" if use_cuda else None,
        "notes": notes,
        "parameters": sum(p.numel() for p in policy.parameters()),
    }
    if dist.is_main:
        runlog.atomic_write_json(run_dir / "config.json", config_payload)
        runlog.atomic_write_json(run_dir / "normalizers.json", normalizers.to_dict())
    emit({"kind": "start", "run_dir": str(run_dir), "start_epoch": start_epoch, **{k: config_payload[k] for k in ("epochs", "total_steps", "steps_per_epoch", "train_samples", "split", "notes", "device")}})

    def status(state: str, message: str, epoch: int) -> None:
        if dist.is_main:
            runlog.write_status(run_dir, state, global_step / total_steps, message, epoch=epoch, epochs=n_epochs, step=global_step, total_steps=total_steps)

    first = f"starting epoch {start_epoch + 1}/{n_epochs}" if start_epoch < n_epochs else f"epoch {start_epoch}/{n_epochs} done"
    status("running", f"{first}, step {global_step}/{total_steps}", start_epoch)
    cancel_file = run_dir / runlog.CANCEL_FILE

    def move(batch: dict) -> dict:
        return {k: v.to(device, non_blocking=True) for k, v in batch.items()}

    log_every = 10 if use_cuda else 1
    rank_samples = 0
    last_row = None
    params = [p for p in policy.parameters() if p.requires_grad]
    for epoch in range(start_epoch, n_epochs):
        if global_step >= total_steps:
            break
        # Everything an epoch draws depends on (seed, epoch) or on restored state only.
        sampler.set_epoch(epoch)
        loader.generator.manual_seed(derive_seed(config.seed, "loader", epoch, dist.rank))
        train_ds.generator().manual_seed(derive_seed(config.seed, "augment", epoch, dist.rank))
        train_ds.train_mode(True)
        loss_module.train()
        t_epoch = time.perf_counter()
        loss_sum = torch.zeros((), dtype=torch.float64, device=device)
        n_samples = 0
        steps_this_epoch = 0
        for batch in loader:
            if global_step >= total_steps:
                break
            batch = move(batch)
            b = int(batch["action"].shape[0])
            loss = train_step(loss_module, batch, noise_gen, optimizer, scheduler, ema, policy, params, preset.grad_clip_norm, use_cuda)
            global_step += 1
            steps_this_epoch += 1
            loss_sum += loss.detach().double() * b
            n_samples += b
            rank_samples += b
            if global_step % log_every == 0 or steps_this_epoch == steps_per_epoch:
                emit({"kind": "step", "epoch": epoch + 1, "epochs": n_epochs, "step": global_step, "total_steps": total_steps, "loss": float(loss.detach()), "lr": scheduler.get_last_lr()[0]})
            if dist.distributed and global_step % log_every:
                continue  # the cancel check is a collective: every log_every steps on CUDA
            stop = cancel_file.exists() or (should_stop is not None and should_stop())
            if broadcast_flag(stop, dist, device):
                raise TrainingCancelled(f"cancelled at step {global_step} (epoch {epoch + 1}); resume continues from epoch {epoch}")
        epoch_s = time.perf_counter() - t_epoch
        sums = all_reduce_sums({"loss_sum": float(loss_sum), "n": float(n_samples)}, dist, device)
        train_loss = sums["loss_sum"] / max(sums["n"], 1.0)
        row = {
            "epoch": epoch + 1,
            "step": global_step,
            "train_loss": _round(train_loss),
            "lr": _round(scheduler.get_last_lr()[0]),
            "epoch_s": round(epoch_s, 3),
            "samples_per_s": round(sums["n"] / max(epoch_s, 1e-9), 2),
        }
        last_epoch = epoch + 1 == n_epochs or global_step >= total_steps
        evaluated = (epoch + 1) % config.eval_every_epochs == 0 or last_epoch
        t_eval = time.perf_counter()
        if evaluated:
            ema.module.eval()
            ev = evaluate_sums(
                ema.module, eval_ds, eval_idx_rank, action_norm, exec_steps, batch_size, device,
                seed=derive_seed(config.seed, "eval", dist.rank),
                sampler=preset.inference_sampler, sample_steps=preset.inference_steps, to_device=move,
            )
            metrics = finalize(all_reduce_sums(ev, dist, device))
        else:
            metrics = finalize(dict.fromkeys(SUM_KEYS, 0.0))
        row.update({k: _round(v) for k, v in metrics.items()})
        row["eval_s"] = round(time.perf_counter() - t_eval, 3) if evaluated else None
        score = metrics["test_action_score"]
        is_best = evaluated and score is not None and (best["score"] is None or score < best["score"])
        row["best"] = bool(is_best)
        row["time"] = round(time.time(), 3)
        if is_best:
            best = {"score": float(score), "epoch": epoch + 1}
        rng_states = gather(capture_rng(device, loader.generator, noise_gen), dist)
        if dist.is_main:
            common = {
                "format": FORMAT,
                "model_config": model_config,
                "preset": preset.to_dict(),
                "sensors": list(config.sensors),
                "normalizers": normalizers.to_dict(),
                "train_config": config.to_dict(),
                "dataset": config.dataset,
                "data": data_spec,
                "epoch": epoch + 1,
                "global_step": global_step,
            }
            if is_best:
                atomic_torch_save({**common, "kind": "best", "policy_state": ema.module.state_dict(), "metrics": row}, run_dir / "best.pt")
            atomic_torch_save(
                {
                    **common,
                    "kind": "latest",
                    "total_steps": total_steps,
                    "model": policy.state_dict(),
                    "ema": ema.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(),
                    "rng": rng_states,
                    "best": best,
                    "last_row": row,
                    "world_size": dist.world_size,
                },
                run_dir / "latest.pt",
            )
            runlog.append_metrics(run_dir, row)
        status("running", f"epoch {epoch + 1}/{n_epochs} done, step {global_step}/{total_steps}", epoch + 1)
        emit({"kind": "epoch", "epochs": n_epochs, **row})
        last_row = row
        barrier(dist)

    wall_s = time.perf_counter() - started
    rows = runlog.read_metrics(run_dir) if dist.is_main else []
    final_epoch = rows[-1]["epoch"] if rows else (last_row or {}).get("epoch", start_epoch)
    summary = {
        "run_dir": str(run_dir),
        "dataset": config.dataset,
        "preset": preset.name,
        "sensors": list(config.sensors),
        "epochs": final_epoch,
        "steps": global_step,
        "resumed_from_epoch": start_epoch if resume else None,
        "split": split_used,
        "eval_on": eval_on,
        "train_samples": len(train_ds),
        "device": str(device),
        "world_size": dist.world_size,
        "best_epoch": best["epoch"],
        "best_score": _round(best["score"]),
        "final": rows[-1] if rows else last_row,
        "samples_per_s": _round(np.mean([r["samples_per_s"] for r in rows if r["epoch"] > start_epoch]) if rows and final_epoch > start_epoch else None),
        "wall_s": round(wall_s, 2),
        "best_path": str(run_dir / "best.pt"),
        "latest_path": str(run_dir / "latest.pt"),
        "notes": notes,
        "rank": dist.rank,
        "rank_samples": rank_samples,
        "param_checksum": float(sum(p.detach().double().abs().sum() for p in policy.parameters())),
    }
    if dist.is_main:
        runlog.write_status(run_dir, "finished", 1.0, f"finished: {runlog.counted(final_epoch, 'epoch')}, {runlog.counted(global_step, 'step')}, best epoch {best['epoch']}", epoch=final_epoch, epochs=n_epochs, step=global_step, total_steps=total_steps)
    emit({"kind": "end", **summary})
    return summary
