"""Test-split evaluation of a policy by the actions it *samples*, not only by its loss.

For each evaluated sample the (EMA) policy denoises an action chunk from noise
(``policy.sample``, the preset's inference sampler and step count), the chunk and the
demonstrated one are denormalised (eq. 4.8, ``normalizers.lowdim["action"].inverse``) and
compared over the ``T_a`` steps the runtime executes (:func:`executed_steps`):

- position: Euclidean distance of [x, y, z], in mm (``err_mm``; ``mse_mm`` is its square
  averaged, mm²);
- orientation: rotation angle between the two quaternions, ``2 acos |q̂₁·q̂₂|`` in degrees
  (both normalised first; q and −q are the same rotation).

``score = err_mm + err_deg`` (1 mm weighs like 1°) picks ``best.pt``. The noise of the
evaluation comes from a generator seeded the same way at every evaluation, so epochs are
compared on the same draws and evaluating never touches the training RNG streams.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch


def executed_steps(obs_horizon: int, action_horizon: int, pred_horizon: int) -> slice:
    """Steps of a predicted chunk the runtime executes.

    The chunk starts at the oldest observation step ``t - T_o + 1`` (eq. 4.4), so the
    current step t is index ``T_o - 1``; the runtime executes ``T_a`` steps from there
    (clipped to ``T_p``).
    """
    start = max(int(obs_horizon) - 1, 0)
    stop = min(start + int(action_horizon), int(pred_horizon))
    if stop <= start:
        raise ValueError(f"no executed steps for T_o={obs_horizon}, T_a={action_horizon}, T_p={pred_horizon}")
    return slice(start, stop)


def quaternion_angle_deg(q1, q2) -> np.ndarray:
    """Rotation angle (degrees) between quaternions ``(..., 4)`` [qx, qy, qz, qw] (any scale, any sign)."""
    a = np.asarray(q1, dtype=np.float64)
    b = np.asarray(q2, dtype=np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    dot = np.abs(np.sum(a * b, axis=-1))
    # 2·atan2(|q1 x q2 part|, |dot|) is better conditioned than acos near 0°.
    sin_half = np.sqrt(np.maximum(1.0 - np.minimum(dot, 1.0) ** 2, 0.0))
    return np.degrees(2.0 * np.arctan2(sin_half, dot))


def action_errors(pred_poses, true_poses) -> dict[str, np.ndarray]:
    """Per-step errors of denormalised poses ``(..., 7)`` [x, y, z (m), qx, qy, qz, qw]: ``mm``, ``deg``."""
    p = np.asarray(pred_poses, dtype=np.float64)
    t = np.asarray(true_poses, dtype=np.float64)
    mm = np.linalg.norm(p[..., :3] - t[..., :3], axis=-1) * 1000.0
    deg = quaternion_angle_deg(p[..., 3:7], t[..., 3:7])
    return {"mm": mm, "deg": deg}


def eval_indices(n: int, max_samples: int | None) -> np.ndarray:
    """At most ``max_samples`` sample indices spread evenly over a dataset of ``n`` (all if None)."""
    if max_samples is None or max_samples >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, int(max_samples)).round().astype(np.int64))


SUM_KEYS = ("loss_sum", "loss_n", "sq_mm_sum", "mm_sum", "deg_sum", "steps_n")


@torch.no_grad()
def evaluate_sums(
    policy,
    dataset,
    indices: Sequence[int],
    normalizer,
    steps: slice,
    batch_size: int,
    device: torch.device,
    seed: int,
    sampler: str | None = None,
    sample_steps: int | None = None,
    to_device=None,
) -> dict[str, float]:
    """Sums (see :data:`SUM_KEYS`) of test loss and sampled-action errors over ``indices``.

    Sums, so ranks of a distributed run can add theirs before :func:`finalize`.
    ``normalizer``: the action :class:`LowDimNormalizer`. ``to_device``: batch → batch on
    ``device`` (default: every tensor moved).
    """
    move = to_device or (lambda b: {k: v.to(device, non_blocking=True) for k, v in b.items()})
    gen_loss = torch.Generator(device=device).manual_seed(int(seed))
    gen_sample = torch.Generator(device=device).manual_seed(int(seed) + 1)
    sums = dict.fromkeys(SUM_KEYS, 0.0)
    indices = list(int(i) for i in indices)
    was_training = getattr(dataset, "train", False)
    if hasattr(dataset, "eval_mode"):
        dataset.eval_mode()
    try:
        for i in range(0, len(indices), batch_size):
            batch = move(dataset.__getitems__(indices[i : i + batch_size]))
            b = int(batch["action"].shape[0])
            loss = policy.compute_loss(batch, generator=gen_loss)
            sums["loss_sum"] += float(loss) * b
            sums["loss_n"] += b
            pred = policy.sample(batch, generator=gen_sample, sampler=sampler, steps=sample_steps)
            pred = normalizer.inverse(pred[:, steps].detach().float().cpu().numpy())
            true = normalizer.inverse(batch["action"][:, steps].detach().float().cpu().numpy())
            err = action_errors(pred, true)
            sums["sq_mm_sum"] += float(np.sum(err["mm"] ** 2))
            sums["mm_sum"] += float(np.sum(err["mm"]))
            sums["deg_sum"] += float(np.sum(err["deg"]))
            sums["steps_n"] += float(err["mm"].size)
    finally:
        if hasattr(dataset, "train_mode"):
            dataset.train_mode(was_training)
    return sums


def finalize(sums: dict[str, float]) -> dict[str, float | None]:
    """Means from :func:`evaluate_sums` sums: ``test_loss``, ``test_action_mse_mm``, ``_err_mm``, ``_err_deg``, ``_score``."""
    if sums["steps_n"] <= 0 or sums["loss_n"] <= 0:
        return {
            k: None for k in ("test_loss", "test_action_mse_mm", "test_action_err_mm", "test_action_err_deg", "test_action_score")
        }
    err_mm = sums["mm_sum"] / sums["steps_n"]
    err_deg = sums["deg_sum"] / sums["steps_n"]
    out = {
        "test_loss": sums["loss_sum"] / sums["loss_n"],
        "test_action_mse_mm": sums["sq_mm_sum"] / sums["steps_n"],
        "test_action_err_mm": err_mm,
        "test_action_err_deg": err_deg,
        "test_action_score": err_mm + err_deg,
    }
    if not all(math.isfinite(v) for v in out.values()):
        out = {k: (v if math.isfinite(v) else None) for k, v in out.items()}
    return out
