"""PolicyEnsemble: several exports followed as one chunk (the mean of the members' chunks)."""

from __future__ import annotations

import numpy as np
import pytest

from tactilab.backend.trials.rollout import RolloutConfig, run_policy_trial
from tactilab.policy.export.untrained import SENSORS, cached_export, sim_home_pose
from tactilab.policy.runtime import OnnxPolicy
from tactilab.policy.runtime.inference_bench import RAW_SHAPES
from tactilab.policy.runtime.policy_ensemble import PolicyEnsemble, mean_pose_chunk
from tactilab.robot.sim.cell import MatchPose


@pytest.fixture(scope="module")
def two_exports(tmp_path_factory):
    root = tmp_path_factory.mktemp("ensemble")
    return cached_export(root, seed=0)[0], cached_export(root, seed=1)[0]


def test_mean_pose_chunk_averages_positions_and_aligned_quaternions():
    q = np.array([0.0, 0.0, np.sin(0.1), np.cos(0.1)])
    a = np.concatenate([[0.1, 0.2, 0.3], q])[None]
    b = np.concatenate([[0.3, 0.2, 0.1], -q])[None]  # the same rotation on the other hemisphere
    mean = mean_pose_chunk(np.stack([a, b]))
    np.testing.assert_allclose(mean[0, :3], [0.2, 0.2, 0.2])
    np.testing.assert_allclose(mean[0, 3:], q, atol=1e-12)


def test_an_ensemble_follows_the_mean_of_its_members_and_runs_a_trial(two_exports):
    first, second = two_exports
    ensemble = PolicyEnsemble.from_exports(two_exports, chunk_samples=2)
    alone = [OnnxPolicy(first, chunk_samples=2), OnnxPolicy(second, chunk_samples=2)]
    rng = np.random.default_rng(3)
    obs = {s: rng.integers(0, 256, RAW_SHAPES[s], dtype=np.uint8) for s in SENSORS}
    obs["ee_pose"] = sim_home_pose()
    ensemble.observe(obs)
    for m in alone:
        m.observe(obs)
    res = ensemble.infer(rng=5)
    gen = np.random.default_rng(5)  # the members draw from one generator in turn
    members = np.stack([m.infer(rng=gen).actions for m in alone])
    np.testing.assert_allclose(res.extra["member_actions"], members, atol=1e-6)
    np.testing.assert_allclose(res.actions, mean_pose_chunk(members), atol=1e-6)
    assert np.abs(members[0] - members[1]).max() > 1e-4  # two different policies
    rec = run_policy_trial(ensemble, MatchPose(14.0, 10.0), seed=2, config=RolloutConfig(time_limit_s=0.5, chunk_samples=2))
    assert rec.predicted.shape[1:] == (8, 7) and len(rec.predicted) >= 4


def test_an_ensemble_refuses_members_that_differ_or_too_few(two_exports):
    first, second = two_exports
    with pytest.raises(ValueError, match="2 to 8 policies, got 1"):
        PolicyEnsemble.from_exports([first])
    with pytest.raises(ValueError, match="member 1 .* chunk_samples 2"):
        PolicyEnsemble([OnnxPolicy(first), OnnxPolicy(second, chunk_samples=2)])
    with pytest.raises(ValueError, match="build it with chunk_samples=3"):
        run_policy_trial(PolicyEnsemble.from_exports(two_exports), MatchPose(14.0, 0.0), 1, config=RolloutConfig(chunk_samples=3))
