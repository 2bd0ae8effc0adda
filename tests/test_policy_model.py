"""Diffusion-policy model (tactilab.policy.model): sampler maths against closed forms,
shapes for every sensor combination, the cached inference path, sensor isolation,
checkpoint config, parameter counts, and a tiny model that overfits a tiny batch."""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping

import pytest
import torch

from tactilab.policy.model.denoiser import NoisePredictionTransformer
from tactilab.policy.model.policy import SENSORS, DiffusionPolicy
from tactilab.policy.model.presets import PRESETS, PolicyPreset, get_preset
from tactilab.policy.model.resnet import ResNet18, group_count
from tactilab.policy.model.schedulers import DDIMScheduler, DDPMScheduler, evenly_spaced_timesteps

T = 100
SHAPES = {"realsense": (3, 120, 120), "gelsight": (3, 108, 144), "evetac": (1, 108, 144)}
COMBOS = [c for n in (1, 2, 3) for c in itertools.combinations(SENSORS, n)]


def f_cos(u: float, s: float = 0.008) -> float:
    return math.cos((u + s) / (1 + s) * math.pi / 2) ** 2


def make_batch(B: int, sensors=SENSORS, shapes=SHAPES, To: int = 2, Tp: int = 10, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    b = {f"obs.{s}": torch.randn(B, To, *shapes[s], generator=g) for s in sensors}
    b["obs.ee_pose"] = torch.rand(B, To, 7, generator=g) * 2 - 1
    b["action"] = torch.rand(B, Tp, 7, generator=g) * 2 - 1
    return b


class RecordingBatch(Mapping):
    """A batch that records which keys are read."""

    def __init__(self, data):
        self.data, self.read = dict(data), set()

    def __getitem__(self, k):
        self.read.add(k)
        return self.data[k]

    def __iter__(self):
        return iter(self.data)

    def __len__(self):
        return len(self.data)


# --- schedulers -------------------------------------------------------------------------
def test_cosine_schedule_closed_form():
    s = DDPMScheduler(T, 1e-4, 0.2)
    ab = s.alphas_cumprod
    assert ab.shape == (T,) and s.betas.shape == (T,)
    assert float(s.betas.min()) >= 1e-4 - 1e-15 and float(s.betas.max()) <= 0.2 + 1e-15
    raw = [1 - f_cos((t + 1) / T) / f_cos(t / T) for t in range(T)]
    first_clipped = next(t for t in range(T) if raw[t] > 0.2)
    assert first_clipped == 91
    # below the clip the product telescopes: ᾱ_t = f((t+1)/T) / f(0)
    for t in (0, 1, 10, 49, 75, 90):
        assert float(ab[t]) == pytest.approx(f_cos((t + 1) / T) / f_cos(0), rel=1e-12)
    # clipped steps: β = 0.2 → ᾱ_t = ᾱ_90 · 0.8^(t − 90)
    for t in (91, 95, 99):
        assert float(ab[t]) == pytest.approx(float(ab[90]) * 0.8 ** (t - 90), rel=1e-12)
    assert float(ab[0]) == pytest.approx(0.99937, abs=1e-5)
    assert float(ab[-1]) < 3e-3  # x_{T-1} is almost pure noise
    assert torch.all(ab[1:] < ab[:-1])


def test_inference_timesteps_evenly_spaced():
    ts = evenly_spaced_timesteps(T, 30)
    assert len(ts) == len(set(ts)) == 30 and ts[0] == 99 and ts[-1] == 0
    assert max(a - b for a, b in zip(ts, ts[1:])) <= 4 and min(a - b for a, b in zip(ts, ts[1:])) >= 3
    assert evenly_spaced_timesteps(T, T) == list(range(T - 1, -1, -1))
    assert evenly_spaced_timesteps(T, 10) == [99, 88, 77, 66, 55, 44, 33, 22, 11, 0]
    with pytest.raises(ValueError):
        evenly_spaced_timesteps(T, 101)


def test_add_noise_closed_form():
    s = DDPMScheduler(T)
    g = torch.Generator().manual_seed(1)
    x0, eps = torch.randn(4, 10, 7, generator=g), torch.randn(4, 10, 7, generator=g)
    t = torch.tensor([0, 17, 60, 99])
    xt = s.add_noise(x0, eps, t)
    for i, ti in enumerate(t.tolist()):
        a = float(s.alphas_cumprod[ti])
        torch.testing.assert_close(xt[i], math.sqrt(a) * x0[i] + math.sqrt(1 - a) * eps[i])


def test_ddpm_step_is_the_posterior():
    g = torch.Generator().manual_seed(2)
    x0 = torch.rand(3, 10, 7, generator=g) * 1.6 - 0.8
    eps_true, eps_pred, z = (torch.randn(3, 10, 7, generator=g) for _ in range(3))
    # full schedule (K = T): eq. 3.17/3.18 and, unclipped, eq. 3.27
    s = DDPMScheduler(T, clip_sample=False)
    t = 50
    ab, ab_p = float(s.alphas_cumprod[t]), float(s.alphas_cumprod[t - 1])
    beta = float(s.betas[t])
    xt = s.add_noise(x0, eps_true, torch.full((3,), t))
    x0_hat = (xt - math.sqrt(1 - ab) * eps_pred) / math.sqrt(ab)
    mean = math.sqrt(ab_p) * beta / (1 - ab) * x0_hat + math.sqrt(1 - beta) * (1 - ab_p) / (1 - ab) * xt
    sigma = math.sqrt((1 - ab_p) / (1 - ab) * beta)
    out = s.step(eps_pred, t, xt, noise=z)
    torch.testing.assert_close(out, mean + sigma * z)
    eq_3_27 = (xt - beta / math.sqrt(1 - ab) * eps_pred) / math.sqrt(1 - beta)
    torch.testing.assert_close(s.step(eps_pred, t, xt, noise=torch.zeros_like(z)), eq_3_27)
    # 30 of 100 steps: the effective β between non-adjacent steps t → p
    s30 = DDPMScheduler(T, clip_sample=False, num_inference_steps=30)
    t, p = s30.timesteps[5], s30.timesteps[6]
    assert s30.prev_timestep(t) == p and t - p in (3, 4)
    ab, ab_p = float(s30.alphas_cumprod[t]), float(s30.alphas_cumprod[p])
    beta_eff = 1 - ab / ab_p
    xt = s30.add_noise(x0, eps_true, torch.full((3,), t))
    x0_hat = (xt - math.sqrt(1 - ab) * eps_pred) / math.sqrt(ab)
    mean = math.sqrt(ab_p) * beta_eff / (1 - ab) * x0_hat + math.sqrt(1 - beta_eff) * (1 - ab_p) / (1 - ab) * xt
    sigma = math.sqrt((1 - ab_p) / (1 - ab) * beta_eff)
    torch.testing.assert_close(s30.step(eps_pred, t, xt, noise=z), mean + sigma * z)
    # z from a generator is reproducible; the last step adds no noise and returns x̂_0
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    torch.testing.assert_close(s30.step(eps_pred, t, xt, generator=g1), s30.step(eps_pred, t, xt, generator=g2))
    x_last = s30.step(eps_pred, 0, xt, noise=z)
    ab0 = float(s30.alphas_cumprod[0])
    torch.testing.assert_close(x_last, (xt - math.sqrt(1 - ab0) * eps_pred) / math.sqrt(ab0))
    # clip_sample clamps x̂_0 to [-1, 1]
    sc = DDPMScheduler(T, clip_sample=True)
    assert sc.step(torch.full_like(xt, -50.0), 0, xt).abs().max() <= 1.0 + 1e-6


@pytest.mark.parametrize("steps", [T, 10])
def test_ddim_deterministic_and_exact_with_an_oracle(steps):
    g = torch.Generator().manual_seed(3)
    x0 = torch.rand(2, 10, 7, generator=g) * 2 - 1
    s = DDIMScheduler(T, num_inference_steps=steps)
    assert s.eta == 0.0
    x = torch.randn(2, 10, 7, generator=g)  # any start: the oracle knows x0

    def oracle(x_t, t):  # the exact noise of x_t w.r.t. x0
        a = float(s.alphas_cumprod[t])
        return (x_t - math.sqrt(a) * x0) / math.sqrt(1 - a)

    for t in s.timesteps:
        a = s.step(oracle(x, t), t, x, generator=torch.Generator().manual_seed(t))
        b = s.step(oracle(x, t), t, x, generator=torch.Generator().manual_seed(t + 1000))
        torch.testing.assert_close(a, b, rtol=0, atol=0)  # eta = 0: no randomness
        x = a
    torch.testing.assert_close(x, x0, rtol=0, atol=1e-5)
    # eta > 0 is stochastic
    s1 = DDIMScheduler(T, num_inference_steps=steps, eta=1.0)
    t = s1.timesteps[len(s1.timesteps) // 2]
    e = torch.randn(2, 10, 7, generator=g)
    assert not torch.allclose(s1.step(e, t, x, noise=torch.zeros_like(x)), s1.step(e, t, x, noise=torch.ones_like(x)))


# --- presets ----------------------------------------------------------------------------
def test_presets():
    th = get_preset("thesis")
    assert (th.encoder_width, th.image_scale, th.latent_dim) == (64, 1.0, 128)
    assert (th.n_layers, th.n_heads, th.d_model, th.causal_attn) == (8, 4, 512, True)
    assert (th.obs_horizon, th.pred_horizon, th.action_horizon) == (2, 10, 8)
    assert (th.train_timesteps, th.beta_start, th.beta_end) == (100, 1e-4, 0.2)
    assert (th.inference_sampler, th.inference_steps) == ("ddpm", 30)
    assert (th.epochs, th.batch_size, th.lr, th.warmup_steps) == (2000, 128, 1e-4, 500)
    cpu = get_preset("cpu")
    assert cpu.inference_sampler == "ddim" and cpu.image_scale == 0.5 and cpu.d_model == 256
    assert set(PRESETS) == {"thesis", "cpu", "cpu-flow", "cpu-light-flow", "cpu-fast"}
    fast = get_preset("cpu-fast")
    assert (fast.head, fast.encoder, fast.batch_size, fast.obs_horizon) == ("flow", "resnet18", 32, 2)
    assert (th.head, th.encoder, cpu.head, cpu.encoder) == ("ddpm", "resnet18", "ddpm", "resnet18")
    with pytest.raises(ValueError, match="cpu.*thesis"):
        get_preset("huge")
    with pytest.raises(ValueError):
        th.replace(d_model=510, n_heads=4 * 2 + 1)
    with pytest.raises(ValueError):
        th.replace(inference_sampler="euler")
    with pytest.raises(ValueError):
        PolicyPreset.from_dict({**th.to_dict(), "bogus": 1})
    assert PolicyPreset.from_dict(json.loads(json.dumps(th.to_dict()))) == th


def test_parameter_counts():
    th = DiffusionPolicy("thesis", SENSORS)
    cpu = DiffusionPolicy("cpu", SENSORS)
    n_th, n_cpu = th.num_parameters(), cpu.num_parameters()
    print(
        f"\nparameters: thesis {n_th / 1e6:.1f} M (encoders {th.num_parameters('encoders') / 1e6:.1f} M), "
        f"cpu {n_cpu / 1e6:.2f} M (encoders {cpu.num_parameters('encoders') / 1e6:.2f} M)"
    )
    assert 50e6 < n_th < 90e6
    assert 2e6 < n_cpu < 8e6
    # a ResNet18 at width 64 has torchvision's 11.18 M conv/norm parameters (+ the head)
    r = ResNet18(3, 128, 64)
    assert sum(p.numel() for n, p in r.named_parameters() if not n.startswith("fc.")) == 11_176_512


def test_resnet_groupnorm_and_shapes():
    assert [group_count(c) for c in (16, 32, 64, 128, 256, 512, 12)] == [4, 8, 16, 32, 32, 32, 3]
    r = ResNet18(1, 32, 8)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in r.modules())
    assert r(torch.randn(2, 1, 54, 72)).shape == (2, 32)
    with pytest.raises(ValueError):
        ResNet18(2, 32, 8)


# --- policy -----------------------------------------------------------------------------
@pytest.mark.parametrize("sensors", COMBOS, ids=lambda c: "+".join(c))
def test_shapes_for_every_sensor_combination(sensors):
    torch.manual_seed(0)
    pol = DiffusionPolicy("cpu", sensors[::-1])  # any order in, canonical order stored
    assert pol.sensors == tuple(s for s in SENSORS if s in sensors)
    b = RecordingBatch(make_batch(2, sensors))
    lat = pol.modality_latents(b)
    assert list(lat) == list(pol.sensors) and all(v.shape == (2, 2, 128) for v in lat.values())
    cond = pol.condition(b)
    assert cond.shape == (2, 2, 128 * len(sensors) + 7)
    torch.testing.assert_close(cond[..., -7:], b.data["obs.ee_pose"])
    for i, s in enumerate(pol.sensors):  # fixed concatenation order
        torch.testing.assert_close(cond[..., 128 * i : 128 * (i + 1)], lat[s])
    loss = pol.compute_loss(b, generator=torch.Generator().manual_seed(0))
    assert loss.dim() == 0 and torch.isfinite(loss)
    pol.eval()
    out = pol.sample(b, generator=torch.Generator().manual_seed(0), steps=2)
    assert out.shape == (2, 10, 7) and torch.isfinite(out).all()
    assert b.read == {*(f"obs.{s}" for s in sensors), "obs.ee_pose", "action"}


def test_gelsight_only_policy_ignores_other_sensors():
    pol = DiffusionPolicy("cpu", ("gelsight",)).eval()
    b = make_batch(2, ("gelsight",))  # no realsense / evetac keys at all
    assert not any(k in b for k in ("obs.realsense", "obs.evetac"))
    assert torch.isfinite(pol.compute_loss(b))
    out = pol.sample(b, sampler="ddpm", steps=3, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 10, 7)
    rec = RecordingBatch({**make_batch(2, SENSORS), **b})
    pol.sample(rec, steps=2)
    assert rec.read == {"obs.gelsight", "obs.ee_pose"}
    with pytest.raises(KeyError, match="obs.gelsight"):
        pol.condition({"obs.ee_pose": b["obs.ee_pose"]})


def test_invalid_sensor_combinations():
    for bad in ((), ("lidar",), ("gelsight", "gelsight")):
        with pytest.raises(ValueError):
            DiffusionPolicy("cpu", bad)


@pytest.mark.parametrize("causal,dropout", [(True, 0.1), (False, 0.0)])
def test_cached_inference_path_equals_forward(causal, dropout):
    torch.manual_seed(0)
    net = NoisePredictionTransformer(
        cond_dim=2 * 128 + 7, d_model=64, n_layers=3, n_heads=4, dropout=dropout, causal_attn=causal
    ).eval()
    g = torch.Generator().manual_seed(4)
    x, cond = torch.randn(5, 10, 7, generator=g), torch.randn(5, 2, 263, generator=g)
    t = torch.tensor([0, 3, 50, 98, 99])
    with torch.no_grad():
        full = net(x, t, cond)
        mem = net.encode_condition(cond)
        assert mem.shape == (5, 3, 2, 4, 2, 16)
        torch.testing.assert_close(net.denoise_step(x, t, mem), full, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(net.denoise_step(x, t, mem, time_kv=net.time_kv(t)), full, rtol=1e-5, atol=1e-5)
        # the observation part does not depend on the step: one memory serves every step
        torch.testing.assert_close(net.denoise_step(x, 7, mem), net(x, torch.full((5,), 7), cond), rtol=1e-5, atol=1e-5)
        # causal mask: changing the last action changes no earlier output
        x2 = x.clone()
        x2[:, -1] += 1.0
        diff = (net(x2, t, cond) - full).abs().amax(dim=(0, 2))
        if causal:
            assert diff[:-1].max() == 0 and diff[-1] > 0
        else:
            assert diff[0] > 0


def test_policy_sample_uses_the_cached_path_and_is_reproducible():
    torch.manual_seed(0)
    pol = DiffusionPolicy("cpu", ("realsense", "evetac")).eval()
    b = make_batch(2, pol.sensors)
    noise = torch.randn(2, 10, 7, generator=torch.Generator().manual_seed(9))
    # the reference: the plain DDIM loop on the full forward
    sched = pol.make_sampler("ddim", 4)
    with torch.no_grad():
        cond, x = pol.condition(b), noise.clone()
        for t in sched.timesteps:
            x = sched.step(pol.denoiser(x, torch.full((2,), t), cond), t, x)
    out = pol.sample(b, sampler="ddim", steps=4, initial_noise=noise)
    # The cached path sums in another order; four DDIM steps amplify float32 rounding (÷√ᾱ) to ~5e-5
    torch.testing.assert_close(out, x, rtol=1e-4, atol=2e-4)
    a = pol.sample(b, sampler="ddpm", steps=5, generator=torch.Generator().manual_seed(1))
    c = pol.sample(b, sampler="ddpm", steps=5, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, c, rtol=0, atol=0)
    l1 = pol.compute_loss(b, generator=torch.Generator().manual_seed(3))
    l2 = pol.compute_loss(b, generator=torch.Generator().manual_seed(3))
    assert l1.item() == l2.item()


def test_config_dict_round_trip():
    pol = DiffusionPolicy("cpu", ("evetac", "gelsight")).eval()
    cfg = json.loads(json.dumps(pol.config_dict()))
    assert cfg["sensors"] == ["gelsight", "evetac"] and cfg["preset"]["name"] == "cpu"
    pol2 = DiffusionPolicy.from_config_dict(cfg)
    pol2.load_state_dict(pol.state_dict())
    pol2.eval()
    b = make_batch(1, pol.sensors)
    noise = torch.randn(1, 10, 7)
    torch.testing.assert_close(pol2.sample(b, initial_noise=noise), pol.sample(b, initial_noise=noise))
    assert DiffusionPolicy.from_config_dict({"preset": "thesis", "sensors": ["realsense"]}).preset == PRESETS["thesis"]
    with pytest.raises(ValueError):
        DiffusionPolicy.from_config_dict({"sensors": ["realsense"]})


@pytest.fixture
def one_thread():
    """Tiny tensors: one intra-op thread is faster and immune to a busy second core."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def test_tiny_model_overfits_a_tiny_batch(one_thread):
    torch.manual_seed(0)
    tiny = PolicyPreset(
        name="tiny",
        encoder_width=8,
        image_scale=1.0,
        latent_dim=16,
        n_layers=2,
        n_heads=2,
        d_model=64,
        ffn_mult=2,
        dropout=0.0,
        inference_sampler="ddim",
        inference_steps=10,
    )
    sensors, shapes, B = ("gelsight", "evetac"), {"gelsight": (3, 16, 20), "evetac": (1, 16, 20)}, 8
    b = make_batch(B, sensors, shapes, seed=11)
    # smooth, distinct demonstrated action chunks in [-0.8, 0.8]
    tt = torch.linspace(0, 1, 10)[None, :, None]
    phase = torch.rand(B, 1, 7, generator=torch.Generator().manual_seed(12)) * 6.28
    b["action"] = 0.8 * torch.sin(phase + 2.0 * tt)
    # each step sees the 8 demos 4 times (different noise and diffusion steps)
    train = {k: v.repeat(4, *([1] * (v.dim() - 1))) for k, v in b.items()}
    pol = DiffusionPolicy(tiny, sensors)
    steps = 400
    opt = torch.optim.AdamW(pol.parameters(), lr=3e-3, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps, pct_start=0.1)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(steps):
        loss = pol.compute_loss(train, generator=g)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(pol.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(loss.item())
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    print(f"\ntiny overfit: loss {first:.3f} -> {last:.4f} ({first / last:.0f}x)")
    assert first / last >= 10
    pol.eval()
    spread = (b["action"] - b["action"].mean(dim=0)).abs().mean()
    for sampler, n in (("ddim", 10), ("ddpm", 30)):
        out = pol.sample(b, sampler=sampler, steps=n, generator=torch.Generator().manual_seed(1))
        err = (out - b["action"]).abs().mean()
        print(f"{sampler}-{n}: mean abs error {err:.3f} vs data spread {spread:.3f}")
        assert err < 0.3 * spread
    # the samples follow the observation: with the conditions shuffled they land on other demos
    perm = torch.roll(torch.arange(B), 1)
    shuffled = {k: (v[perm] if k.startswith("obs.") else v) for k, v in b.items()}
    out = pol.sample(shuffled, sampler="ddim", steps=10)
    assert (out - b["action"][perm]).abs().mean() < (out - b["action"]).abs().mean()


def test_noise_draws_average_the_head_loss_over_noisings_with_one_encoder_pass():
    torch.manual_seed(0)
    pol = DiffusionPolicy(get_preset("cpu").replace(noise_draws=3), ("realsense", "evetac"))
    b = make_batch(2, pol.sensors)
    seen = []
    pol.encoders["evetac"].register_forward_hook(lambda _m, inp, _out: seen.append(inp[0].shape[0]))
    loss = pol.compute_loss(b, generator=torch.Generator().manual_seed(5))
    assert seen == [2 * 2]  # B × T_o images, once: the three noisings share the encoders' pass
    # the same loss by hand: the condition repeated per draw, the draws taken in the same order
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        cond = pol.condition(b).repeat_interleave(3, 0)
        x0 = b["action"].repeat_interleave(3, 0)
        noise = torch.randn(x0.shape, generator=g)
        t = torch.randint(0, 100, (6,), generator=g)
        per_draw = (pol.denoiser(pol.noise_scheduler.add_noise(x0, noise, t), t, cond) - noise).pow(2).mean(dim=(1, 2))
    assert abs(loss.item() - per_draw.mean().item()) < 1e-5
    assert per_draw.std().item() > 0  # the draws differ: not one noising counted three times
    with pytest.raises(ValueError, match="noise_draws"):
        get_preset("cpu").replace(noise_draws=0)


def test_older_obs_no_grad_keeps_the_loss_and_trains_the_encoders_on_the_latest_step_only():
    torch.manual_seed(0)
    full = DiffusionPolicy(get_preset("cpu"), ("gelsight",))
    latest = DiffusionPolicy(get_preset("cpu").replace(older_obs_no_grad=True), ("gelsight",))
    latest.load_state_dict(full.state_dict())
    b = make_batch(3, full.sensors)
    seen = {"full": [], "latest": []}
    for name, pol in (("full", full), ("latest", latest)):
        pol.encoders["gelsight"].register_forward_hook(
            lambda _m, inp, _out, name=name: seen[name].append((inp[0].shape[0], torch.is_grad_enabled()))
        )
    losses = {}
    for name, pol in (("full", full), ("latest", latest)):
        losses[name] = pol.compute_loss(b, generator=torch.Generator().manual_seed(3))
        losses[name].backward()
    assert seen["full"] == [(6, True)]  # B × T_o images with gradient
    assert seen["latest"] == [(3, False), (3, True)]  # the older step without, the latest with
    assert abs(losses["full"].item() - losses["latest"].item()) < 1e-5  # the same condition
    full_grads = {k: p.grad for k, p in full.named_parameters()}
    latest_grads = {k: p.grad for k, p in latest.named_parameters()}
    for key, grad in full_grads.items():
        if key.startswith("denoiser."):  # downstream of the condition: the same gradient
            assert torch.allclose(grad, latest_grads[key], atol=1e-5), key
    enc_diff = sum((g - latest_grads[k]).abs().sum().item() for k, g in full_grads.items() if k.startswith("encoders."))
    assert enc_diff > 1e-4  # the older step's images no longer teach the encoder
    with torch.no_grad():  # inference encodes every step in one pass as before
        seen["latest"].clear()
        latest.condition(b)
    assert seen["latest"] == [(6, False)]
    with pytest.raises(ValueError, match="older_obs_no_grad must be a bool"):
        get_preset("cpu").replace(older_obs_no_grad=1)
