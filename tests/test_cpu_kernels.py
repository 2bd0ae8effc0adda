"""The training step's CPU kernels (``TrainConfig.cpu_kernels``): oneDNN products and plain attention
give the loss and gradients of torch's default kernels, the settings are restored, bad values refused."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers.tiny_preset import TINY_NETWORK

from tactilab.policy.train.cpu_kernels import CPU_KERNELS, cpu_kernels, matmul_probe_rel_err
from tactilab.policy.train.cpu_threads import cpu_threads


def _settings() -> tuple:
    return (torch.backends.mkldnn.matmul.fp32_precision, torch.backends.cuda.flash_sdp_enabled())


def _loss_and_grads(bench, batch, seed: int) -> tuple[float, torch.Tensor]:
    bench.policy.zero_grad(set_to_none=True)
    loss = bench.loss_module(batch, torch.Generator().manual_seed(seed))
    loss.backward()
    grads = torch.cat([p.grad.flatten() for p in bench.params if p.grad is not None])
    return float(loss.detach()), grads


def test_onednn_kernels_give_the_default_loss_and_gradients_and_restore_the_settings():
    from tactilab.policy.model.presets import get_preset
    from tactilab.policy.train.train_bench import _PresetBench

    tiny = get_preset("cpu").replace(**TINY_NETWORK)
    before = _settings()
    with cpu_threads(2):
        bench = _PresetBench(tiny, ("realsense", "evetac"), 8, 1, 2.0, "cpu", 0)
        batch = next(bench._batches)
        loss_default, grads_default = _loss_and_grads(bench, batch, seed=3)
        with cpu_kernels("onednn") as mode:
            assert mode == "onednn"
            assert _settings() == ("bf16", False)  # products routed to oneDNN, fused attention off
            probe = matmul_probe_rel_err()
            loss_onednn, grads_onednn = _loss_and_grads(bench, batch, seed=3)
    assert _settings() == before
    # fp32 here (measured < 1e-6); where the CPU would round to bfloat16 the probe says so (~4e-3)
    assert 0.0 <= probe < 1e-2
    assert loss_onednn == pytest.approx(loss_default, rel=1e-3)
    rel = (grads_onednn - grads_default).norm() / grads_default.norm()
    assert float(rel) < 1e-2
    with pytest.raises(RuntimeError):
        with cpu_kernels("onednn"):
            raise RuntimeError("training failed")
    assert _settings() == before
    with cpu_kernels("default"):
        assert _settings() == before


def test_bad_cpu_kernels_are_refused_before_anything_runs():
    from tactilab.app.cli_study import plan_from_args
    from tactilab.backend.study.plan import STUDY_PLANS
    from tactilab.policy.train.config import TrainConfig

    assert CPU_KERNELS == ("default", "onednn")
    with pytest.raises(ValueError, match="cpu_kernels must be one of"):
        TrainConfig(dataset="d", cpu_kernels="fast")
    with pytest.raises(ValueError, match="cpu_kernels must be one of"):
        with cpu_kernels("mkl"):
            pass
    with pytest.raises(ValueError, match="cpu_kernels must be one of"):
        dataclasses.replace(STUDY_PLANS["fast"], train_options={"cpu_kernels": "fast"})
    with pytest.raises(ValueError, match=r"unknown TrainConfig field\(s\) \['colour'\]"):
        dataclasses.replace(STUDY_PLANS["fast"], train_options={"colour": 3})
    from tactilab.app.cli import build_parser

    args = build_parser().parse_args("study --plan fast --eval-every 12 --cpu-kernels onednn".split())
    plan = plan_from_args(args)
    assert plan.train_options["cpu_kernels"] == "onednn" and plan.train_options["eval_every_epochs"] == 12
    assert plan.train_options["trim_after_contact_s"] == STUDY_PLANS["fast"].train_options["trim_after_contact_s"]
