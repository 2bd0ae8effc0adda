"""One training run in its steps: build (datasets, policy, optimiser, schedule, loader), resume
from ``latest.pt``, one epoch of optimiser steps, evaluate and checkpoint, and the summary.

:func:`tactilab.policy.train.trainer.train` drives a :class:`TrainingRun` through them; the
order of every random draw is the one a run has always had, so a resumed run reproduces an
uninterrupted one.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from tactilab.policy.train import runlog
from tactilab.policy.train.checkpoint import FORMAT, atomic_torch_save, capture_rng, load_checkpoint, restore_rng, seed_everything
from tactilab.policy.train.cpu_kernels import matmul_probe_rel_err
from tactilab.policy.train.distributed import EpochShardSampler, all_reduce_sums, barrier, broadcast_flag, derive_seed, gather
from tactilab.policy.train.evaluation import SUM_KEYS, eval_indices, evaluate_sums, executed_steps, finalize
from tactilab.policy.train.optim import EMA, cosine_with_warmup, effective_warmup, param_groups
from tactilab.policy.train.steps import LossModule, TrainingCancelled, build_policy, open_datasets, train_step


def _round(v, nd: int = 6):
    return None if v is None else float(f"{float(v):.{nd}g}")


class TrainingRun:
    """The state of one run between its steps (see the module docstring)."""

    def __init__(
        self,
        config,
        preset,
        device: torch.device,
        run_dir: Path,
        dist,
        demos,
        emit: Callable[[dict], None],
        pause_epoch: int | None = None,
    ):
        self.config, self.preset, self.device, self.run_dir, self.dist = config, preset, device, run_dir, dist
        self.emit = emit
        self.pause_epoch = pause_epoch
        self.use_cuda = device.type == "cuda"
        self._build_data(demos)
        self._build_model()
        self._build_loader()
        self.start_epoch, self.global_step = 0, 0
        self.best: dict = {"score": None, "epoch": None}
        self.rank_samples = 0
        self.last_row: dict | None = None

    # --- build ---------------------------------------------------------------------------
    def _build_data(self, demos) -> None:
        config, preset = self.config, self.preset
        seed_everything(config.seed)
        datasets, self.split_used, self.notes = open_datasets(config, preset, demos)
        self.datasets = datasets
        seq = datasets.train.config
        # The export reads these back, so a policy is run with the preprocessing it was trained on.
        self.data_spec = {
            "f_ds_hz": float(seq.f_ds_hz),
            "action_field": seq.action_field,
            "action_frame": "relative_position" if seq.relative_position else "absolute",
            "image_specs": {s: seq.image_specs[s].to_dict() for s in seq.sensors},
        }
        self.train_ds = datasets.train
        self.eval_ds = datasets.test if datasets.test is not None else self.train_ds
        self.eval_on = "test" if datasets.test is not None else "train"
        self.normalizers = self.train_ds.normalizers
        self.action_norm = self.normalizers.lowdim["action"]

    def _build_model(self) -> None:
        config, preset, dist = self.config, self.preset, self.dist
        seed_everything(config.seed)  # the same initial weights whatever the dataset build drew
        self.policy = build_policy(preset, config.sensors).to(self.device)
        self.ema = EMA(self.policy, preset.ema_decay)
        # betas (0.9, 0.95): Chi et al.'s transformer setting for Diffusion Policy.
        self.optimizer = torch.optim.AdamW(param_groups(self.policy, preset.weight_decay), lr=preset.lr, betas=(0.9, 0.95))
        self.loss_module: nn.Module = LossModule(self.policy)
        if dist.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.loss_module = DDP(self.loss_module, device_ids=[self.device.index] if self.use_cuda else None)
        self.params = [p for p in self.policy.parameters() if p.requires_grad]
        self.model_config = self.policy.config_dict()

    def _build_loader(self) -> None:
        from tactilab.policy.data.sequence_dataset import make_loader

        config, preset, dist = self.config, self.preset, self.dist
        self.batch_size = int(preset.batch_size)
        self.sampler = EpochShardSampler(len(self.train_ds), config.seed, dist.rank, dist.world_size)
        self.loader = make_loader(
            self.train_ds,
            batch_size=self.batch_size,
            shuffle=False,
            sampler=self.sampler,
            num_workers=config.num_workers,
            seed=config.seed,
            drop_last=self.sampler.per_rank >= self.batch_size,
            persistent_workers=False,  # workers reseeded every epoch (exact resume)
            pin_memory=self.use_cuda,
        )
        self.steps_per_epoch = len(self.loader)
        if self.steps_per_epoch == 0:
            raise ValueError("the train split has no batch")
        total = preset.epochs * self.steps_per_epoch
        if config.max_steps is not None:
            total = min(total, int(config.max_steps)) if config.epochs is not None else int(config.max_steps)
        self.total_steps = total
        self.n_epochs = math.ceil(total / self.steps_per_epoch)
        self.warmup = effective_warmup(preset.warmup_steps, total)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, cosine_with_warmup(self.warmup, total))
        self.noise_gen = torch.Generator(device=self.device).manual_seed(derive_seed(config.seed, "noise", dist.rank))
        self.exec_steps = executed_steps(preset.obs_horizon, preset.action_horizon, preset.pred_horizon)
        self.eval_idx = eval_indices(len(self.eval_ds), config.eval_max_samples)
        self.eval_idx_rank = self.eval_idx[dist.rank :: dist.world_size]

    # --- resume --------------------------------------------------------------------------
    def resume(self, wanted: bool) -> bool:
        """Continue from ``latest.pt`` when ``wanted`` and it exists; returns whether it did."""
        run_dir, dist = self.run_dir, self.dist
        if wanted and not (run_dir / "latest.pt").exists():
            self.notes.append("resume: no checkpoint yet (killed before the first epoch ended); starting from scratch")
            if dist.is_main:
                runlog.truncate_metrics(run_dir, 0)
            return False
        if not wanted:
            return False
        saved = runlog.read_json(run_dir / "config.json") or {}
        ids = ([d.id for d in self.datasets.train_demos], [d.id for d in self.datasets.test_demos])
        if "train_demo_ids" in saved and (saved["train_demo_ids"], saved.get("test_demo_ids", [])) != ids:
            raise ValueError(
                f"dataset {self.config.dataset!r} changed since the run started (its demos or split differ); "
                "it cannot be resumed exactly — start a new run"
            )
        ckpt = load_checkpoint(run_dir / "latest.pt", map_location=self.device)
        self._restore(ckpt)
        if dist.is_main:
            runlog.truncate_metrics(run_dir, self.start_epoch, ckpt.get("last_row"))
        return True

    def _restore(self, ckpt: dict) -> None:
        dist = self.dist
        self.policy.load_state_dict(ckpt["model"])
        self.ema.load_state_dict(ckpt["ema"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.start_epoch, self.global_step = int(ckpt["epoch"]), int(ckpt["global_step"])
        if int(ckpt.get("total_steps", self.total_steps)) != self.total_steps:
            self.notes.append(f"resume: the LR schedule now spans {self.total_steps} steps (was {ckpt.get('total_steps')})")
        self.best = dict(ckpt.get("best") or self.best)
        rng = ckpt.get("rng") or []
        if len(rng) == dist.world_size:
            restore_rng(rng[dist.rank], self.device, self.loader.generator, self.noise_gen)
        else:  # another world size: fresh, still deterministic streams
            self.notes.append(f"resumed with {dist.world_size} processes (checkpoint had {len(rng)}): RNG streams reseeded")
            seed_everything(derive_seed(self.config.seed, "resume", self.start_epoch, dist.rank))

    # --- bookkeeping ---------------------------------------------------------------------
    def write_config(self) -> None:
        """``config.json`` + ``normalizers.json`` of the run, and the ``start`` event."""
        config, dist = self.config, self.dist
        payload = {
            "train_config": config.to_dict(),
            "preset": self.preset.to_dict(),
            "sensors": list(config.sensors),
            "model_config": self.model_config,
            "split": self.split_used,
            "eval_on": self.eval_on,
            "train_demo_ids": [d.id for d in self.datasets.train_demos],
            "test_demo_ids": [d.id for d in self.datasets.test_demos],
            "train_samples": len(self.train_ds),
            "eval_samples": int(len(self.eval_idx)),
            "steps_per_epoch": self.steps_per_epoch,
            "total_steps": self.total_steps,
            "epochs": self.n_epochs,
            "warmup_steps": self.warmup,
            "world_size": dist.world_size,
            "device": str(self.device),
            "autocast": "bf16" if self.use_cuda else None,
            "cpu_kernels": None
            if self.use_cuda
            else {"mode": config.cpu_kernels, "matmul_probe_rel_err": matmul_probe_rel_err()},
            "notes": self.notes,
            "parameters": sum(p.numel() for p in self.policy.parameters()),
        }
        if dist.is_main:
            runlog.atomic_write_json(self.run_dir / "config.json", payload)
            runlog.atomic_write_json(self.run_dir / "normalizers.json", self.normalizers.to_dict())
        self.emit(
            {
                "kind": "start",
                "run_dir": str(self.run_dir),
                "start_epoch": self.start_epoch,
                **{
                    k: payload[k]
                    for k in ("epochs", "total_steps", "steps_per_epoch", "train_samples", "split", "notes", "device")
                },
            }
        )

    def status(self, state: str, message: str, epoch: int) -> None:
        if self.dist.is_main:
            runlog.write_status(
                self.run_dir,
                state,
                self.global_step / self.total_steps,
                message,
                epoch=epoch,
                epochs=self.n_epochs,
                step=self.global_step,
                total_steps=self.total_steps,
            )

    def move(self, batch: dict) -> dict:
        return {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}

    # --- one epoch -------------------------------------------------------------------------
    def one_epoch(self, epoch: int, should_stop: Callable[[], bool] | None) -> dict:
        """The optimiser steps of ``epoch``; returns its metrics row (train loss, lr, speed)."""
        config, dist = self.config, self.dist
        # Everything an epoch draws depends on (seed, epoch) or on restored state only.
        self.sampler.set_epoch(epoch)
        self.loader.generator.manual_seed(derive_seed(config.seed, "loader", epoch, dist.rank))
        self.train_ds.generator().manual_seed(derive_seed(config.seed, "augment", epoch, dist.rank))
        self.train_ds.train_mode(True)
        self.loss_module.train()
        t_epoch = time.perf_counter()
        loss_sum = torch.zeros((), dtype=torch.float64, device=self.device)
        n_samples = steps_this_epoch = 0
        for batch in self.loader:
            if self.global_step >= self.total_steps:
                break
            batch = self.move(batch)
            b = int(batch["action"].shape[0])
            loss = train_step(
                self.loss_module,
                batch,
                self.noise_gen,
                self.optimizer,
                self.scheduler,
                self.ema,
                self.policy,
                self.params,
                self.preset.grad_clip_norm,
                self.use_cuda,
            )
            self.global_step += 1
            steps_this_epoch += 1
            loss_sum += loss.detach().double() * b
            n_samples += b
            self.rank_samples += b
            self._after_step(epoch, loss, should_stop, steps_this_epoch == self.steps_per_epoch)
        epoch_s = time.perf_counter() - t_epoch
        sums = all_reduce_sums({"loss_sum": float(loss_sum), "n": float(n_samples)}, dist, self.device)
        return {
            "epoch": epoch + 1,
            "step": self.global_step,
            "train_loss": _round(sums["loss_sum"] / max(sums["n"], 1.0)),
            "lr": _round(self.scheduler.get_last_lr()[0]),
            "epoch_s": round(epoch_s, 3),
            "samples_per_s": round(sums["n"] / max(epoch_s, 1e-9), 2),
        }

    def _after_step(self, epoch: int, loss: torch.Tensor, should_stop, last_of_epoch: bool) -> None:
        """The step event and the cancel check (a collective in a distributed run: every 10th step on CUDA)."""
        dist, step = self.dist, self.global_step
        log_every = 10 if self.use_cuda else 1
        if step % log_every == 0 or last_of_epoch:
            self.emit(
                {
                    "kind": "step",
                    "epoch": epoch + 1,
                    "epochs": self.n_epochs,
                    "step": step,
                    "total_steps": self.total_steps,
                    "loss": float(loss.detach()),
                    "lr": self.scheduler.get_last_lr()[0],
                }
            )
        if dist.distributed and step % log_every:
            return
        stop = (self.run_dir / runlog.CANCEL_FILE).exists() or (should_stop is not None and should_stop())
        if broadcast_flag(stop, dist, self.device):
            raise TrainingCancelled(f"cancelled at step {step} (epoch {epoch + 1}); resume continues from epoch {epoch}")

    # --- evaluate and checkpoint -------------------------------------------------------------
    def evaluate_and_checkpoint(self, epoch: int, row: dict) -> None:
        """Evaluate the EMA policy when due, keep ``best.pt`` by its score, write ``latest.pt``,
        the metrics row and the status."""
        config = self.config
        last_epoch = epoch + 1 == self.n_epochs or self.global_step >= self.total_steps
        # The pause epoch is evaluated too: a screen compares candidates there.
        evaluated = (epoch + 1) % config.eval_every_epochs == 0 or last_epoch or epoch + 1 == self.pause_epoch
        t_eval = time.perf_counter()
        metrics = self._evaluate() if evaluated else finalize(dict.fromkeys(SUM_KEYS, 0.0))
        row.update({k: _round(v) for k, v in metrics.items()})
        row["eval_s"] = round(time.perf_counter() - t_eval, 3) if evaluated else None
        score = metrics["test_action_score"]
        is_best = evaluated and score is not None and (self.best["score"] is None or score < self.best["score"])
        row["best"] = bool(is_best)
        row["time"] = round(time.time(), 3)
        if is_best:
            self.best = {"score": float(score), "epoch": epoch + 1}
        self._checkpoint(epoch, row, is_best)
        self.status("running", f"epoch {epoch + 1}/{self.n_epochs} done, step {self.global_step}/{self.total_steps}", epoch + 1)
        self.emit({"kind": "epoch", "epochs": self.n_epochs, **row})
        self.last_row = row
        barrier(self.dist)

    def _evaluate(self) -> dict:
        self.ema.module.eval()
        ev = evaluate_sums(
            self.ema.module,
            self.eval_ds,
            self.eval_idx_rank,
            self.action_norm,
            self.exec_steps,
            self.batch_size,
            self.device,
            seed=derive_seed(self.config.seed, "eval", self.dist.rank),
            sampler=self.preset.inference_sampler,
            sample_steps=self.preset.inference_steps,
            to_device=self.move,
        )
        return finalize(all_reduce_sums(ev, self.dist, self.device))

    def _checkpoint(self, epoch: int, row: dict, is_best: bool) -> None:
        rng_states = gather(capture_rng(self.device, self.loader.generator, self.noise_gen), self.dist)
        if not self.dist.is_main:
            return
        config = self.config
        common = {
            "format": FORMAT,
            "model_config": self.model_config,
            "preset": self.preset.to_dict(),
            "sensors": list(config.sensors),
            "normalizers": self.normalizers.to_dict(),
            "train_config": config.to_dict(),
            "dataset": config.dataset,
            "data": self.data_spec,
            "epoch": epoch + 1,
            "global_step": self.global_step,
        }
        if is_best:
            atomic_torch_save(
                {**common, "kind": "best", "policy_state": self.ema.module.state_dict(), "metrics": row}, self.run_dir / "best.pt"
            )
        atomic_torch_save(
            {
                **common,
                "kind": "latest",
                "total_steps": self.total_steps,
                "model": self.policy.state_dict(),
                "ema": self.ema.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "rng": rng_states,
                "best": self.best,
                "last_row": row,
                "world_size": self.dist.world_size,
            },
            self.run_dir / "latest.pt",
        )
        runlog.append_metrics(self.run_dir, row)

    # --- the end -------------------------------------------------------------------------
    def summary(self, wall_s: float, resumed: bool) -> dict:
        """The run's summary (and the ``finished`` or ``paused`` status on rank 0; ``state`` says which)."""
        config, dist, run_dir = self.config, self.dist, self.run_dir
        rows = runlog.read_metrics(run_dir) if dist.is_main else []
        final_epoch = rows[-1]["epoch"] if rows else (self.last_row or {}).get("epoch", self.start_epoch)
        speeds = [r["samples_per_s"] for r in rows if r["epoch"] > self.start_epoch]
        summary = {
            "run_dir": str(run_dir),
            "dataset": config.dataset,
            "preset": self.preset.name,
            "sensors": list(config.sensors),
            "epochs": final_epoch,
            "steps": self.global_step,
            "resumed_from_epoch": self.start_epoch if resumed else None,
            "split": self.split_used,
            "eval_on": self.eval_on,
            "train_samples": len(self.train_ds),
            "device": str(self.device),
            "world_size": dist.world_size,
            "best_epoch": self.best["epoch"],
            "best_score": _round(self.best["score"]),
            "final": rows[-1] if rows else self.last_row,
            "samples_per_s": _round(np.mean(speeds) if rows and final_epoch > self.start_epoch else None),
            "wall_s": round(wall_s, 2),
            "best_path": str(run_dir / "best.pt"),
            "latest_path": str(run_dir / "latest.pt"),
            "notes": self.notes,
            "rank": dist.rank,
            "rank_samples": self.rank_samples,
            "param_checksum": float(sum(p.detach().double().abs().sum() for p in self.policy.parameters())),
        }
        paused = final_epoch < self.n_epochs and self.global_step < self.total_steps
        summary["state"] = "paused" if paused else "finished"
        if dist.is_main:
            runlog.write_status(
                run_dir,
                summary["state"],
                final_epoch / self.n_epochs if paused else 1.0,
                f"{summary['state']}: {runlog.counted(final_epoch, 'epoch')}, {runlog.counted(self.global_step, 'step')}, "
                f"best epoch {self.best['epoch']}" + ("; resume continues the same schedule" if paused else ""),
                epoch=final_epoch,
                epochs=self.n_epochs,
                step=self.global_step,
                total_steps=self.total_steps,
            )
        return summary
