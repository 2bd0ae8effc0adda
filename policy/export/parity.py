"""The parity check of an export: onnxruntime's sampler against PyTorch's uncached training
path on the same random observations and noise (see :mod:`.onnx_export` for the gate)."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from tactilab.policy.data.preprocess import ImageSpec
from tactilab.policy.runtime.onnx_policy import OnnxPolicy

PARITY_BATCH = 2
"""Observations per parity run."""
PARITY_TOLERANCE = 1e-3
"""Max abs difference (normalised action units) of the fp32 chunk allowed against PyTorch."""


class ParityError(RuntimeError):
    """The fp32 ONNX policy differs from PyTorch by more than the tolerance; nothing was written."""

    def __init__(self, message: str, parity: dict):
        super().__init__(message)
        self.parity = parity
        diffs = [v.get("max_abs_diff", math.nan) for v in parity.values()]
        self.max_abs_diff = max((d if math.isfinite(d) else math.inf for d in diffs), default=math.nan)


def policy_shape(spec: ImageSpec) -> tuple[int, int, int]:
    """(C, H, W) of the images the policy sees for ``spec``."""
    return tuple(int(v) for v in spec.shape)


def parity_inputs(policy, normalizers, specs: Mapping[str, ImageSpec], seed: int):
    """Random uint8 frames (normalised as the runtime does) and poses, noise per sampler step."""
    rng = np.random.default_rng(seed)
    B, To = PARITY_BATCH, policy.obs_horizon
    images = {}
    for s in policy.sensors:
        C, H, W = policy_shape(specs[s])
        u8 = rng.integers(0, 256, size=(B, To, C, H, W), dtype=np.uint8)
        images[s] = normalizers.images[s].normalize(u8).astype(np.float32)
    pose = rng.uniform(-1.0, 1.0, size=(B, To, 7)).astype(np.float32)
    return images, pose, rng


def torch_reference(policy, images, pose, kind: str, steps: int, x_init: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The chunk of the uncached training path (``denoiser.forward`` each step)."""
    batch = {f"obs.{s}": torch.from_numpy(v) for s, v in images.items()}
    batch["obs.ee_pose"] = torch.from_numpy(pose)
    sched = policy.make_sampler(kind, steps)
    with torch.inference_mode():
        cond = policy.condition(batch)
        x = torch.from_numpy(x_init).clone()
        B = x.shape[0]
        for i, t in enumerate(sched.timesteps):
            eps = policy.denoiser(x, torch.full((B,), int(t), dtype=torch.long), cond)
            x = sched.step(eps, t, x, noise=torch.from_numpy(z[i]))
    return x.numpy()


def measure_parity(runtime: OnnxPolicy, policy, images, pose, samplers, rng, reference: dict | None) -> tuple[dict, dict]:
    """Max abs diff per sampler of ``runtime`` against the torch chunks (computed if ``reference`` is None)."""
    results, refs = {}, reference if reference is not None else {}
    B, Tp = PARITY_BATCH, policy.pred_horizon
    for kind, steps in samplers:
        key = f"{kind}-{steps}"
        if reference is None:
            x_init = rng.standard_normal((B, Tp, 7), dtype=np.float32)
            z = rng.standard_normal((steps, B, Tp, 7), dtype=np.float32)
            refs[key] = (x_init, z, torch_reference(policy, images, pose, kind, steps, x_init, z))
        x_init, z, ref = refs[key]
        t0 = time.perf_counter()
        try:
            got, _ = runtime.sample_normalized(images, pose, key, noise=x_init, step_noise=z)
        except Exception as exc:  # e.g. an fp16 kernel the CPU provider lacks
            results[key] = {"max_abs_diff": math.nan, "error": f"{type(exc).__name__}: {exc}"[:300]}
            continue
        diff = np.abs(got.astype(np.float64) - ref.astype(np.float64))
        results[key] = {
            "max_abs_diff": float(np.nanmax(diff)) if np.isfinite(got).all() else math.inf,
            "mean_abs_diff": float(np.mean(diff)) if np.isfinite(got).all() else math.inf,
            "ms": round((time.perf_counter() - t0) * 1e3, 2),
        }
    return results, refs


class ParityCheck:
    """onnxruntime against PyTorch on the same random observations and noise: the fp32 gate, and the
    measured (not gated) differences of the fp16 / int8 variants against the same reference chunks."""

    def __init__(self, policy, norms, specs: dict, sampler_list, seed: int):
        self.policy, self.sampler_list, self.seed = policy, sampler_list, seed
        self.images, self.pose, self.rng = parity_inputs(policy, norms, specs, seed)
        self.refs: dict | None = None

    def gate(self, folder: Path, tolerance: float = PARITY_TOLERANCE) -> dict:
        """The parity record; :class:`ParityError` when an fp32 chunk is off by more than ``tolerance``."""
        runtime = OnnxPolicy(folder, threads=2, batch=None)
        fp32, self.refs = measure_parity(runtime, self.policy, self.images, self.pose, self.sampler_list, self.rng, None)
        del runtime
        tol = float(tolerance)
        failed = {k: v for k, v in fp32.items() if not (v["max_abs_diff"] <= tol)}
        for v in fp32.values():
            v["passed"] = bool(v["max_abs_diff"] <= tol)
        if failed:
            worst = max(
                failed.items(), key=lambda kv: kv[1]["max_abs_diff"] if math.isfinite(kv[1]["max_abs_diff"]) else math.inf
            )
            why = f" ({worst[1]['error']})" if "error" in worst[1] else ""
            raise ParityError(
                f"parity check failed: max abs diff {worst[1]['max_abs_diff']:.3g} (sampler {worst[0]}) > tolerance "
                f"{tol:g} between onnxruntime and PyTorch{why}; nothing written",
                fp32,
            )
        return {
            "tolerance": tol,
            "units": "normalised action ([-1, 1])",
            "batch": PARITY_BATCH,
            "seed": self.seed,
            "provider": "CPUExecutionProvider",
            "reference": "PyTorch uncached path (condition + denoiser.forward each step)",
            "gated": ["fp32"],
            "passed": True,
            "fp32": fp32,
        }

    def measure(self, folder: Path, precision: str) -> dict:
        try:
            rt = OnnxPolicy(folder, threads=2, precision=precision, batch=None)
            result, _ = measure_parity(rt, self.policy, self.images, self.pose, self.sampler_list, self.rng, self.refs)
            return result
        except Exception as exc:  # fp16 kernels missing on the CPU provider, …
            return {"error": f"{type(exc).__name__}: {exc}"[:300]}
