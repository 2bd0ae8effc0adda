"""The flow-matching head: its maths, a loss that falls on a tiny dataset, ONNX parity of every
exported step count (with the light modality stems), and a closed-loop trial in the simulated
cell through the same runtime."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tactilab.policy.export.untrained import torch_threads
from tactilab.policy.model.flow import FlowMatchingScheduler, flow_timesteps
from tactilab.policy.model.policy import DiffusionPolicy
from tactilab.policy.model.presets import PolicyPreset, get_preset


def test_flow_path_target_and_euler_steps():
    sched = FlowMatchingScheduler(100, clip_sample=False, num_inference_steps=4)
    assert sched.timesteps == [0, 25, 50, 75] and flow_timesteps(100, 1) == [0]
    with pytest.raises(ValueError, match="divide"):
        flow_timesteps(100, 3)
    g = torch.Generator().manual_seed(0)
    a, eps = torch.rand(3, 10, 7, generator=g) * 2 - 1, torch.randn(3, 10, 7, generator=g)
    x = sched.add_noise(a, eps, torch.tensor([0, 50, 99]))
    torch.testing.assert_close(x[0], eps[0])
    torch.testing.assert_close(x[1], 0.5 * eps[1] + 0.5 * a[1])
    torch.testing.assert_close(x[2], 0.01 * eps[2] + 0.99 * a[2])
    # With the true (constant) velocity any number of Euler steps lands on the action exactly.
    v = sched.training_target(a, eps)
    for k in (1, 2, 4, 10):
        sched.set_timesteps(k)
        x = eps.clone()
        for t in sched.timesteps:
            x = sched.step(v, t, x)
        torch.testing.assert_close(x, a)
    sched.set_timesteps(4)
    assert sched.step_coefficients(50) == {"dt": 0.25, "last": 0.0} and sched.step_coefficients(75)["last"] == 1.0


def test_flow_preset_and_head_switch():
    flow = get_preset("cpu").replace(head="flow")
    assert (flow.inference_sampler, flow.inference_steps) == ("flow", 4)
    assert get_preset("cpu-flow").head == "flow"
    with pytest.raises(ValueError, match="inference_sampler"):
        get_preset("cpu").replace(head="flow", inference_sampler="ddim")
    with pytest.raises(ValueError, match="divide"):
        get_preset("cpu-flow").replace(inference_steps=3)
    with pytest.raises(ValueError, match="head"):
        get_preset("cpu").replace(head="gan")


def test_flow_loss_falls_and_few_steps_sample_the_demonstrated_chunk():
    with torch_threads(1):
        torch.manual_seed(0)
        tiny = PolicyPreset(
            name="tiny-flow",
            encoder_width=8,
            latent_dim=16,
            n_layers=2,
            n_heads=2,
            d_model=64,
            ffn_mult=2,
            dropout=0.0,
            head="flow",
            inference_sampler="flow",
            inference_steps=4,
        )
        sensors, B = ("gelsight", "evetac"), 8
        g = torch.Generator().manual_seed(11)
        batch = {
            "obs.gelsight": torch.randn(B, 2, 3, 8, 10, generator=g),
            "obs.evetac": torch.randn(B, 2, 1, 8, 10, generator=g),
            "obs.ee_pose": torch.rand(B, 2, 7, generator=g) * 2 - 1,
        }
        phase = torch.rand(B, 1, 7, generator=g) * 6.28
        batch["action"] = 0.8 * torch.sin(phase + 2.0 * torch.linspace(0, 1, 10)[None, :, None])
        pol = DiffusionPolicy(tiny, sensors)
        steps = 400
        opt = torch.optim.AdamW(pol.parameters(), lr=1e-2, weight_decay=0.0)
        lr = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-2, total_steps=steps, pct_start=0.1)
        gen, losses = torch.Generator().manual_seed(0), []
        for _ in range(steps):
            loss = pol.compute_loss(batch, generator=gen)
            opt.zero_grad()
            loss.backward()
            opt.step()
            lr.step()
            losses.append(loss.item())
        first, last = np.mean(losses[:20]), np.mean(losses[-20:])
        assert first / last >= 5, (first, last)
        pol.eval()
        spread = (batch["action"] - batch["action"].mean(dim=0)).abs().mean()
        errors = {
            k: float((pol.sample(batch, steps=k, generator=torch.Generator().manual_seed(1)) - batch["action"]).abs().mean())
            for k in (1, 4, 10)
        }
        # a few Euler steps land near each demo's own chunk; one step (the straight-line guess from noise) less so
        assert errors[4] < 0.3 * spread and errors[10] < 0.3 * spread and errors[1] < 0.6 * spread, (errors, float(spread))


@pytest.fixture(scope="module")
def flow_export(tmp_path_factory):
    """A tiny policy with the flow head and the light modality stems (with keypoint pooling on GelSight and
    RealSense, plain on Evetac), exported once."""
    from tactilab.policy.export.onnx_export import export_policy
    from tactilab.policy.export.untrained import TINY, sim_normalizers, tiny_policy

    preset = TINY.replace(name="tiny-light-flow", encoder="light-keypoints", head="flow")
    out = tmp_path_factory.mktemp("flow") / "light-flow"
    with torch_threads(1):
        return out, export_policy(tiny_policy(preset=preset), sim_normalizers(), out, exporter="torchscript")


def test_light_stems_cost_a_fraction_of_the_resnets():
    full = DiffusionPolicy(get_preset("cpu"), ("realsense", "gelsight", "evetac"))
    light = DiffusionPolicy(get_preset("cpu-light-flow"), ("realsense", "gelsight", "evetac"))
    assert light.num_parameters("encoders") < full.num_parameters("encoders") / 10
    assert light.num_parameters("denoiser") == full.num_parameters("denoiser")  # same transformer and condition


def test_keypoint_pooling_finds_where_a_channel_fires():
    from tactilab.policy.model.stems import KEYPOINT_STEM_SPECS, SpatialSoftmax

    x = torch.zeros(2, 2, 5, 7)
    x[0, 0, 4, 6] = x[0, 1, 0, 0] = x[1, 0, 2, 3] = 60.0  # corners and the centre; channel (1, 1) flat
    points = SpatialSoftmax()(x).reshape(2, 2, 2)
    assert torch.allclose(points[0], torch.tensor([[1.0, 1.0], [-1.0, -1.0]]), atol=1e-4)
    assert torch.allclose(points[1], torch.zeros(2, 2), atol=1e-4)  # centre peak; a flat channel averages to the centre
    assert [name for name, spec in KEYPOINT_STEM_SPECS.items() if spec.keypoints] == ["gelsight", "realsense"]


def test_flow_export_passes_the_parity_gate_for_every_step_count(flow_export):
    export_dir, manifest = flow_export
    assert manifest["preset"]["head"] == "flow" and manifest["preset"]["encoder"] == "light-keypoints"
    assert manifest["sampler"]["key"] == "flow-4"
    assert manifest["samplers"] == ["flow-4", "flow-1", "flow-2", "flow-10"]
    fp32 = manifest["parity"]["fp32"]
    assert set(fp32) == set(manifest["samplers"]) and all(v["passed"] and v["max_abs_diff"] <= 1e-3 for v in fp32.values())


def test_flow_policy_runs_a_closed_loop_trial(flow_export):
    from tactilab.backend.trials.rollout import RolloutConfig, run_policy_trial
    from tactilab.policy.runtime import OnnxPolicy
    from tactilab.robot.sim.cell import MatchPose

    policy = OnnxPolicy(flow_export[0], threads=1)
    rec = run_policy_trial(policy, MatchPose(14.0, 10.0), seed=3, config=RolloutConfig(time_limit_s=1.0))
    assert len(rec.t_s) == 10 and rec.predicted.shape == (10, 8, 7) and len(rec.commanded_t_s) == 10
    assert rec.result is not None and np.isfinite(rec.executed).all()
    one = policy.infer(rng=0, sampler="flow-1")
    assert one.sampler == "flow-1" and one.steps == 1 and np.isfinite(one.actions).all()


def test_standalone_example_runs_the_flow_head_like_onnx_policy(flow_export):
    from test_policy_format import _observations, _reference_actions, _standalone

    export_dir, manifest = flow_export
    T_o, T_p = manifest["horizons"]["obs"], manifest["horizons"]["pred"]
    observations = _observations(seed=4, n=T_o + 1)
    noise = np.random.default_rng(8).standard_normal((T_p, 7)).astype(np.float32)
    expected = _reference_actions(export_dir, observations, "flow-4", noise, None)
    window = observations[-T_o:]
    frames = {s: [o[s] for o in window] for s in manifest["sensors"]}
    got = _standalone().StandalonePolicy(export_dir).act(frames, [o["ee_pose"] for o in window], "flow-4", noise=noise)
    assert got.shape == expected.shape and np.max(np.abs(got - expected)) <= 1e-4
