"""Parallel draws (``OnnxPolicy(draw_threads=N)``): the same chunks as one batched run, on several threads."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from tactilab.backend.trials.rollout import RolloutConfig, check_policy_options, run_policy_trial
from tactilab.policy.runtime.inference_bench import RAW_SHAPES, SENSORS
from tactilab.policy.runtime.onnx_policy import OnnxPolicy
from tactilab.policy.runtime.parallel_draws import DrawGroups, checked_draw_threads, split_draws
from tactilab.robot.sim.cell import MatchPose


def _obs(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    obs = {s: rng.integers(0, 256, RAW_SHAPES[s], dtype=np.uint8) for s in SENSORS}
    obs["ee_pose"] = np.array([0.45, 0.0, 0.56, 0.92, 0.0, 0.39, 0.0]) + rng.uniform(-0.002, 0.002, 7)
    return obs


def test_split_draws_covers_every_row_in_near_equal_groups():
    assert split_draws(4, 2) == [(0, 2), (2, 4)]
    assert split_draws(3, 2) == [(0, 2), (2, 3)]
    assert split_draws(2, 8) == [(0, 1), (1, 2)]  # never an empty group
    assert split_draws(5, 1) == [(0, 5)]
    for bad in (0, 9, 1.5, True, "2"):
        with pytest.raises(ValueError, match="draw_threads"):
            checked_draw_threads(bad)


def test_draw_groups_run_on_worker_threads_and_keep_row_order():
    seen = []

    def run_group(session, rows):
        seen.append((session, threading.current_thread().name))
        return np.arange(rows.start, rows.stop)[:, None] * np.ones((1, 3))

    groups = DrawGroups(lambda n: f"session-{n}", draws=5, threads=3)
    out = groups.run(run_group)
    groups.close()
    np.testing.assert_array_equal(out[:, 0], np.arange(5))
    assert sorted(s for s, _ in seen) == ["session-1", "session-2", "session-2"]
    assert sum(name.startswith("tactilab-draws") for _, name in seen) == 2  # the caller ran one group itself


@pytest.mark.parametrize("sampler", ["ddim-10", "ddpm-30"])
def test_parallel_draws_give_the_batched_chunk(main_export, sampler):
    """fp32: every group samples its rows of the same noise (drawn up front in the batched order, the
    stochastic sampler's step noise too), so the mean chunk is the batched one to float rounding."""
    out, _ = main_export
    batched, parallel = OnnxPolicy(out, chunk_samples=3), OnnxPolicy(out, chunk_samples=3, draw_threads=2)
    for rt in (batched, parallel):
        rt.observe(_obs(1))
    for seed in (0, 7):
        a = batched.infer(rng=seed, sampler=sampler).actions_normalized
        b = parallel.infer(rng=seed, sampler=sampler).actions_normalized
        np.testing.assert_allclose(b, a, atol=1e-5)
    assert np.abs(parallel.infer(rng=1, sampler=sampler).actions_normalized - a).max() > 1e-4  # noise still matters
    z = np.random.default_rng(2).standard_normal((31, 3, 10, 7)).astype(np.float32)
    np.testing.assert_allclose(
        parallel.infer(noise=z[0], step_noise=z[1:], sampler="ddpm-30").actions_normalized,
        batched.infer(noise=z[0], step_noise=z[1:], sampler="ddpm-30").actions_normalized,
        atol=1e-5,
    )
    assert parallel._denoiser_session is None  # infer() ran the groups' sessions only
    latents = parallel.infer(rng=0).latents
    pose = np.stack([e.pose for e in parallel._fifo])[None]
    memory = np.repeat(parallel.condition({s: v[None] for s, v in latents.items()}, pose), 3, axis=0)
    lazily = parallel.run_sampler(memory, sampler, rng=5)[0]  # opens the full-batch session now
    np.testing.assert_allclose(lazily, batched.run_sampler(memory, sampler, rng=5)[0], atol=1e-5)
    parallel.close()


def test_a_trial_asks_for_its_draw_threads(main_export):
    out, _ = main_export
    config = RolloutConfig(time_limit_s=0.3, chunk_samples=2, draw_threads=2)
    with pytest.raises(ValueError, match="build it with draw_threads=2"):
        check_policy_options(OnnxPolicy(out, chunk_samples=2), config)
    policy = OnnxPolicy(out, chunk_samples=2, draw_threads=2)
    rec = run_policy_trial(policy, MatchPose(14.0, 10.0), seed=3, config=config)
    assert len(rec.t_s) > 0 and rec.result is not None
    with pytest.raises(ValueError, match="draw_threads"):
        RolloutConfig(draw_threads=0)
