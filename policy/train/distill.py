"""One-step students: a diffusion policy's DDIM sampler distilled into one flow (Euler) step.

The mean of four DDIM-10 draws is the best inference measured for the 48-epoch policies
(docs/results.md), and it costs 40 denoiser calls per chunk. A student that maps the same noise
to the same chunk in **one** call makes the four-draw mean cost four calls (one batched call).

How (distillation of the sampler's deterministic map, as rectified flow's "reflow" pairs noise
with the endpoint it leads to):

1. ``passes`` views of the teacher's train split, each with fresh image augmentation and EE-pose
   noise (the training views, so the student also sees observations off the demonstrations); for
   each sample the teacher's condition ``c`` (its encoders) and a noise chunk ``z ~ N(0, I)``;
2. the teacher's chunk ``x = DDIM_K(z | c)`` from that noise (``teacher_steps``, the teacher's own
   sampler by default);
3. the student — the teacher's weights under the flow head with one Euler step, its encoders frozen
   (they give the same ``c``) — regresses ``z + v(z, k=0 | c) → x`` (MSE in the normalised action
   space) with AdamW and a cosine schedule.

The student is written as a ``best.pt`` the exporter takes as it is (:func:`distill` returns its
path and how closely it follows the teacher on the held-out demos: ``student_vs_teacher_mm``, the
mean position distance of the executed steps for the same noise, and both policies' action error
against the demonstrations).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from tactilab.policy.train.checkpoint import FORMAT, atomic_torch_save, load_policy
from tactilab.policy.train.config import TrainConfig
from tactilab.policy.train.cpu_threads import cpu_threads, usable_cores
from tactilab.policy.train.evaluation import action_errors, eval_indices, evaluate_sums, executed_steps, finalize
from tactilab.policy.train.optim import cosine_with_warmup
from tactilab.policy.train.steps import open_datasets

MAX_PASSES = 64
MAX_EPOCHS = 1000


@dataclass(frozen=True)
class DistillConfig:
    """What one distillation does.

    ``teacher``: a run folder or its ``best.pt`` (a diffusion-head policy); ``out_dir``: where the
    student's ``best.pt`` goes; ``passes``: augmented views of the train split (noise pairs per sample);
    ``epochs``: passes of the student over all pairs; ``batch_size``, ``lr`` (AdamW peak, cosine to 0
    after 5 % warm-up); ``teacher_steps``: the teacher's DDIM steps (None: its preset's);
    ``eval_max_samples``: held-out samples the fidelity is measured on; ``seed``; ``num_threads``.
    """

    teacher: str
    out_dir: str
    passes: int = 8
    epochs: int = 30
    batch_size: int = 256
    lr: float = 3e-4
    teacher_steps: int | None = None
    eval_max_samples: int = 512
    seed: int = 0
    num_threads: int | None = None

    def __post_init__(self):
        for name, top in (("passes", MAX_PASSES), ("epochs", MAX_EPOCHS), ("batch_size", 4096), ("eval_max_samples", 10**6)):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or not 1 <= value <= top:
                raise ValueError(f"{name} must be an integer 1..{top}, got {value!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and 0 < self.lr <= 1):
            raise ValueError(f"lr must be in (0, 1], got {self.lr!r}")
        if self.num_threads is not None and (int(self.num_threads) != self.num_threads or not 1 <= self.num_threads <= 256):
            raise ValueError(f"num_threads must be an integer 1..256, got {self.num_threads!r}")
        if self.teacher_steps is not None and (
            int(self.teacher_steps) != self.teacher_steps or not 1 <= self.teacher_steps <= 1000
        ):
            raise ValueError(f"teacher_steps must be an integer 1..1000, got {self.teacher_steps!r}")


def student_of(teacher):
    """A one-step flow-head policy with the teacher's architecture and weights (to be fine-tuned)."""
    from tactilab.policy.model.policy import DiffusionPolicy

    preset = teacher.preset.replace(
        name=f"{teacher.preset.name}-onestep", head="flow", inference_sampler="flow", inference_steps=1
    )
    student = DiffusionPolicy(preset, teacher.sensors)
    student.load_state_dict(teacher.state_dict())
    return student


@torch.no_grad()
def _pairs(teacher, dataset, indices, batch_size: int, steps: int | None, gen: torch.Generator, train_views: bool):
    """(conditions, noise, teacher chunks) over ``indices`` of ``dataset``: float32 CPU tensors."""
    conds, zs, xs = [], [], []
    was_training = getattr(dataset, "train", False)
    (dataset.train_mode if train_views else dataset.eval_mode)()
    try:
        for i in range(0, len(indices), batch_size):
            batch = dataset.__getitems__([int(j) for j in indices[i : i + batch_size]])
            cond = teacher.condition(batch)
            z = torch.randn((cond.shape[0], teacher.pred_horizon, 7), generator=gen)
            x = teacher.sample_from_condition(cond, steps=steps, initial_noise=z, generator=gen)
            conds.append(cond)
            zs.append(z)
            xs.append(x)
    finally:
        dataset.train_mode(was_training)
    return torch.cat(conds), torch.cat(zs), torch.cat(xs)


def _student_chunk(student, z: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    """One Euler step from ``z`` at flow time 0 (the sampler's K = 1 step, before its clip)."""
    return z + student.denoiser(z, torch.zeros(z.shape[0], dtype=torch.long), cond)


def load_teacher(path) -> tuple:
    """``(policy, normalizers, checkpoint)`` of a run folder or ``best.pt`` (:func:`load_policy`);
    ValueError for a policy without the diffusion head (a flow head has no DDIM sampler to distil)."""
    teacher, normalizers, ckpt = load_policy(path)
    if teacher.preset.head != "ddpm":
        raise ValueError(f"the teacher must have the diffusion head (ddpm/ddim sampler), not {teacher.preset.head!r}")
    return teacher, normalizers, ckpt


def distill(
    config: DistillConfig, demos: Sequence, progress: Callable[[dict], None] | None = None, teacher: tuple | None = None
) -> dict:
    """Distil ``config.teacher`` into a one-step student; returns a summary (see the module docstring).

    ``demos``: the teacher dataset's recorded demos (the backend's ``demos_for``). ``progress(event)``:
    ``{"kind": "pairs", "pass", "passes"}`` and ``{"kind": "epoch", "epoch", "epochs", "loss"}``.
    ``teacher``: :func:`load_teacher` of ``config.teacher`` when the caller has it already (None: loaded here).
    ValueError: a teacher that is not a diffusion-head policy.
    """
    with cpu_threads(config.num_threads or usable_cores()):
        return _distill(config, demos, progress or (lambda event: None), teacher or load_teacher(config.teacher))


def _distill(config: DistillConfig, demos: Sequence, emit: Callable[[dict], None], loaded: tuple) -> dict:
    started = time.perf_counter()
    teacher, normalizers, ckpt = loaded
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    train_config = TrainConfig.from_dict(ckpt["train_config"])
    datasets, _, _ = open_datasets(train_config, teacher.preset, demos)
    train_ds, held_out = datasets.train, datasets.test if datasets.test is not None else datasets.train
    all_idx = np.arange(len(train_ds))
    parts = []
    for p in range(config.passes):
        parts.append(_pairs(teacher, train_ds, all_idx, config.batch_size, config.teacher_steps, gen, train_views=True))
        emit({"kind": "pairs", "pass": p + 1, "passes": config.passes})
    cond, z, x = (torch.cat(t) for t in zip(*parts))
    pairs_s = time.perf_counter() - started

    student = student_of(teacher)
    for module in student.encoders.values():  # the teacher's encoders give the stored conditions
        module.requires_grad_(False)
    params = [p for p in student.denoiser.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=1e-3)
    steps_per_epoch = math.ceil(len(z) / config.batch_size)
    total = steps_per_epoch * config.epochs
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, cosine_with_warmup(max(1, total // 20), total))
    student.train()
    losses = []
    for epoch in range(config.epochs):
        order = torch.randperm(len(z), generator=gen)
        total_loss = 0.0
        for i in range(0, len(order), config.batch_size):
            idx = order[i : i + config.batch_size]
            loss = F.mse_loss(_student_chunk(student, z[idx], cond[idx]), x[idx])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            optimizer.step()
            schedule.step()
            total_loss += float(loss.detach()) * len(idx)
        losses.append(total_loss / len(order))
        emit({"kind": "epoch", "epoch": epoch + 1, "epochs": config.epochs, "loss": round(losses[-1], 6)})
    student.eval()
    fidelity = _fidelity(teacher, student, held_out, normalizers, config, gen)
    out = _save(student, ckpt, config, fidelity, losses)
    return {
        "student": str(out),
        "teacher": str(config.teacher),
        "pairs": int(len(z)),
        "final_loss": round(losses[-1], 6),
        "first_loss": round(losses[0], 6),
        "pairs_s": round(pairs_s, 1),
        "wall_s": round(time.perf_counter() - started, 1),
        **fidelity,
        "config": asdict(config),
    }


@torch.no_grad()
def _fidelity(teacher, student, dataset, normalizers, config: DistillConfig, gen: torch.Generator) -> dict:
    """Student vs teacher on the same noise, and both against the demonstrations, on held-out samples."""
    idx = eval_indices(len(dataset), config.eval_max_samples)
    cond, z, x = _pairs(teacher, dataset, idx, config.batch_size, config.teacher_steps, gen, train_views=False)
    y = _student_chunk(student, z, cond).clamp(-1.0, 1.0)
    steps = executed_steps(teacher.obs_horizon, teacher.action_horizon, teacher.pred_horizon)
    inverse = normalizers.lowdim["action"].inverse
    gap = action_errors(inverse(y[:, steps].numpy()), inverse(x[:, steps].numpy()))
    seed = config.seed + 7
    own = {}
    for name, policy in (("teacher", teacher), ("student", student)):
        sums = evaluate_sums(
            policy, dataset, idx, normalizers.lowdim["action"], steps, config.batch_size, torch.device("cpu"), seed=seed
        )
        own[f"{name}_action_err_mm"] = round(float(finalize(sums)["test_action_err_mm"]), 3)
    return {
        "student_vs_teacher_mm": round(float(np.mean(gap["mm"])), 3),
        "student_vs_teacher_deg": round(float(np.mean(gap["deg"])), 3),
        **own,
        "eval_samples": int(len(idx)),
    }


def _save(student, ckpt: dict, config: DistillConfig, fidelity: dict, losses: list[float]) -> Path:
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "kind": "best",
        "policy_state": student.state_dict(),
        "model_config": student.config_dict(),
        "preset": student.preset.to_dict(),
        "sensors": list(student.sensors),
        "normalizers": ckpt["normalizers"],
        "train_config": ckpt["train_config"],
        "dataset": ckpt.get("dataset"),
        "data": ckpt.get("data"),
        "epoch": ckpt.get("epoch"),
        "global_step": ckpt.get("global_step"),
        "metrics": {**fidelity, "distill_loss": losses[-1]},
        "distilled_from": {"teacher": str(config.teacher), "config": asdict(config)},
    }
    path = out / "best.pt"
    atomic_torch_save(payload, path)
    return path
