"""Learning-rate schedule and the exponential moving average (EMA) of the weights.

- :func:`cosine_with_warmup`: LR factor per optimiser step — linear warm-up from 0 to 1 over
  ``warmup_steps``, then half a cosine from 1 to ``min_factor`` at ``total_steps`` (the
  Diffusion Policy schedule). Used through ``torch.optim.lr_scheduler.LambdaLR`` (stepped
  once per optimiser step), so its state is saved with the checkpoint.
- :class:`EMA`: a shadow copy of the policy updated after every optimiser step,
  ``θ_ema ← d θ_ema + (1 − d) θ`` with ``d = min(decay, (1 + n) / (10 + n))`` after n
  updates (the usual warm-up: early on the average follows the weights closely instead of
  dragging the random initialisation along). Buffers are copied. The EMA policy is the one
  evaluated, saved as ``best.pt`` and exported.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn


def effective_warmup(warmup_steps: int, total_steps: int) -> int:
    """The preset's warm-up, at most a tenth of a (short, overridden) run."""
    return max(0, min(int(warmup_steps), int(total_steps) // 10))


def cosine_with_warmup(warmup_steps: int, total_steps: int, min_factor: float = 0.0):
    """``step -> factor`` (LambdaLR): linear 0 → 1 over ``warmup_steps``, cosine 1 → ``min_factor``."""
    warmup_steps = int(warmup_steps)
    total_steps = max(int(total_steps), 1)

    def factor(step: int) -> float:
        if warmup_steps > 0 and step < warmup_steps:
            return (step + 1) / warmup_steps
        span = max(total_steps - warmup_steps, 1)
        progress = min(max((step - warmup_steps) / span, 0.0), 1.0)
        return min_factor + (1.0 - min_factor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: weight decay on weight matrices / kernels, none on biases, norms, embeddings' 1-d params."""
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (decay if p.ndim >= 2 else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": float(weight_decay)}]
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0})
    return groups


class EMA:
    """EMA of a module's parameters in a separate copy (``.module``, kept in eval mode)."""

    def __init__(self, model: nn.Module, decay: float):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"ema decay must be in [0, 1), got {decay}")
        self.decay = float(decay)
        self.module = copy.deepcopy(model).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self.updates = 0

    def current_decay(self) -> float:
        n = self.updates
        return min(self.decay, (1.0 + n) / (10.0 + n))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.current_decay()
        ema_p = [p for p in self.module.parameters()]
        src_p = [p.detach() for p in model.parameters()]
        if len(ema_p) != len(src_p):
            raise ValueError("EMA: model and shadow have different parameters")
        floats = [(e, s) for e, s in zip(ema_p, src_p) if e.is_floating_point()]
        if floats:
            torch._foreach_lerp_([e for e, _ in floats], [s.to(e.dtype) for e, s in floats], 1.0 - d)
        for e, s in zip(self.module.buffers(), model.buffers()):
            e.copy_(s)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"module": self.module.state_dict(), "updates": self.updates, "decay": self.decay}

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state["module"])
        self.updates = int(state["updates"])
        self.decay = float(state.get("decay", self.decay))
