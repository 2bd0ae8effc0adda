"""Closed-loop policy trials in the simulated cell: recording, determinism, e-stop with stuck inference."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from tactilab.backend.cell.supervisor import ActivityConflict, CellSupervisor, EStopped
from tactilab.backend.trials.campaign import STANDARD_PERTURBATIONS, standard_perturbation
from tactilab.backend.trials.rollout import RolloutConfig, run_policy_trial
from tactilab.backend.views.live_sources import CellSource
from tactilab.policy.export.untrained import cached_export
from tactilab.policy.runtime import OnnxPolicy
from tactilab.robot.sim.cell import MatchPose
from tactilab.robot.sim.perturbation import Phase


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    return OnnxPolicy(cached_export(tmp_path_factory.mktemp("export"))[0])


def test_a_trial_records_every_inference_and_is_reproducible(policy):
    config = RolloutConfig(time_limit_s=1.5)
    a = run_policy_trial(policy, MatchPose(14.0, 10.0), seed=5, config=config)
    b = run_policy_trial(policy, MatchPose(14.0, 10.0), seed=5, config=config)
    n = len(a.t_s)
    assert n == 15 and np.allclose(np.diff(a.t_s), 0.1)  # f_ds = 10 Hz on the cell clock
    assert a.predicted.shape == (n, 8, 7) and a.executed.shape == (15, 7)
    latent = policy.manifest["latent_dim"]
    assert {s: v.shape for s, v in a.latents.items()} == {s: (n, latent) for s in ("realsense", "gelsight", "evetac")}
    assert set(a.timing_ms) >= {"encode", "denoise", "total"} and np.all(a.timing_ms["total"] > 0)
    # Same seed: same grasp error, same sampler noise, same path.
    assert np.array_equal(a.predicted, b.predicted) and np.array_equal(a.executed, b.executed)
    assert a.true_angle_deg == b.true_angle_deg and a.result.outcome == b.result.outcome
    c = run_policy_trial(policy, MatchPose(14.0, 10.0), seed=6, config=config)
    assert c.true_angle_deg != a.true_angle_deg
    arrays = a.arrays()
    assert arrays["predicted"].dtype == np.float32 and arrays["latent_gelsight"].shape[0] == n


def test_fixed_noise_samples_every_chunk_from_the_same_noise(policy):
    """``fixed_noise``: the same observation gives the same chunk at every inference of a trial;
    by default each inference draws fresh noise (a different chunk)."""
    from tactilab.backend.trials.rollout import cell_observation, inference_rng
    from tactilab.robot.sim.cell import SimWorkCell

    cell = SimWorkCell(None, MatchPose(14.0, 10.0), 2)
    obs = cell_observation(cell, policy.sensors)
    chunks = {}
    for fixed in (True, False):
        noise = inference_rng(7, RolloutConfig(fixed_noise=fixed))
        policy.reset()
        policy.observe(obs)
        chunks[fixed] = [policy.infer(rng=noise()).actions for _ in range(2)]
    assert np.array_equal(chunks[True][0], chunks[True][1])
    assert not np.array_equal(chunks[False][0], chunks[False][1])
    rec = run_policy_trial(policy, MatchPose(14.0, 10.0), seed=5, config=RolloutConfig(time_limit_s=0.5, fixed_noise=True))
    assert len(rec.t_s) == 5


def test_ensembling_blends_the_chunks_the_arm_follows(policy):
    """``ensemble_decay``: the robot follows the blend of overlapping chunks, not the newest alone;
    the first chunk (nothing to blend with) is followed as it is."""
    from tactilab.policy.runtime.ensemble import ChunkEnsemble

    targets = {}

    def trial(decay):
        seen = []
        rec = run_policy_trial(
            policy,
            MatchPose(14.0, 10.0),
            seed=5,
            config=RolloutConfig(time_limit_s=0.6, ensemble_decay=decay),
            on_progress=lambda cell, _last: seen.append(cell.robot.active_target.copy()),
        )
        targets[decay] = np.asarray(seen)
        return rec

    plain, blended = trial(None), trial(0.0)
    assert np.array_equal(plain.predicted[0], blended.predicted[0])  # same cell, same first observation and noise
    np.testing.assert_allclose(targets[None][:2], targets[0.0][:2])  # 0–0.05 s: the first chunk alone
    assert np.abs(targets[None][-1] - targets[0.0][-1]).max() > 1e-5
    # What the blended trial followed is the mean of its own recorded chunks (decay 0).
    ens = ChunkEnsemble(0.0)
    for k, chunk in enumerate(blended.predicted):
        ens.add(k, chunk)
    expected = ens.blend(len(blended.predicted) - 1)
    newest = blended.predicted[-1]
    assert not np.allclose(expected[:2, :3], newest[:2, :3])


class SlowPolicy:
    """The real ONNX policy whose inference hangs once (a stuck model / a busy CPU)."""

    def __init__(self, policy, hang_s: float, at_call: int):
        self.policy, self.hang_s, self.at_call, self.calls = policy, hang_s, at_call, 0
        self.hanging = threading.Event()

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def infer(self, *a, **kw):
        self.calls += 1
        if self.calls == self.at_call:
            self.hanging.set()
            time.sleep(self.hang_s)
        return self.policy.infer(*a, **kw)


def test_estop_while_inference_hangs_holds_the_robot_from_the_next_tick(policy):
    runtime = CellSupervisor(idle_cell=False)
    slow = SlowPolicy(policy, hang_s=1.0, at_call=5)
    stop = threading.Event()
    activity = runtime.claim("trial", "trial test", stop=stop.set)
    with pytest.raises(ActivityConflict):
        runtime.claim("recording")
    cells = []
    result = {}

    def run():
        result["rec"] = run_policy_trial(
            slow,
            MatchPose(7.0, 0.0),
            seed=1,
            config=RolloutConfig(time_limit_s=5.0),
            stop=stop.is_set,
            on_cell=lambda c: (cells.append(c), runtime.show_cell(c)),
        )
        runtime.release(activity)

    thread = threading.Thread(target=run)
    thread.start()
    assert slow.hanging.wait(30)
    cell = cells[0]
    tick_at_estop = cell.tick
    runtime.estop("test")  # while the policy is stuck inside infer()
    assert cell.robot.mode.value == "stopped"
    thread.join(30)
    rec = result["rec"]
    assert rec.stopped_early and cell.tick - tick_at_estop <= 1
    assert runtime.activity is None and runtime.status()["estop"]["latched"]
    with pytest.raises(EStopped):
        runtime.claim("trial")  # latched until reset
    runtime.reset()
    assert cell.robot.mode.value == "impedance"
    runtime.release(runtime.claim("trial"))


def test_live_source_serves_each_frame_once_as_jpeg():
    from tactilab.robot.sim.cell import SimWorkCell

    cell = SimWorkCell(grasp_error=False)
    for _ in range(120):
        cell.step()
    src = CellSource(cell)
    first = src.frame("gelsight")
    assert first is not None and first[1][:2] == b"\xff\xd8"
    assert src.frame("gelsight") is first  # cached: the same frame is not encoded twice
    for _ in range(60):
        cell.step()
    assert src.frame("gelsight")[0] > first[0]
    state = src.state()
    assert len(state["q_rad"]) == 7 and state["mode"] == "impedance" and state["lit"] is False


def test_standard_perturbations_happen_in_the_approach():
    for kind in STANDARD_PERTURBATIONS:
        p = standard_perturbation(kind, seed=3)
        assert p.kind.value == kind and p.phase is Phase.APPROACH and p.duration_s > 0
        assert standard_perturbation(kind, seed=3) == p  # reproducible per trial seed
    visual = [standard_perturbation("visual", s).duration_s for s in range(20)]
    assert 1.0 <= min(visual) and max(visual) <= 3.0  # RealSense blocked 1–3 s (SPEC §2)


@pytest.mark.parametrize("latency_s", [0.1, 0.25])
def test_chunks_in_flight_reach_the_robot_when_the_latency_is_an_inference_period_or_more(policy, latency_s):
    """Each chunk is commanded ``latency_s`` after its inference, also when the next inference
    comes first (f_ds = 10 Hz: a period of 0.1 s); none is replaced while still in flight."""
    config = RolloutConfig(time_limit_s=1.0, latency_s=latency_s)
    rec = run_policy_trial(policy, MatchPose(14.0, 10.0), seed=5, config=config)
    arriving = rec.t_s[rec.t_s + latency_s < 1.0 - 1e-9]
    assert len(rec.t_s) == 10 and len(rec.commanded_t_s) == len(arriving) > 0
    assert np.allclose(rec.commanded_t_s, arriving + latency_s)
    assert rec.summary()["chunks_commanded"] == len(arriving)
    still = run_policy_trial(policy, MatchPose(14.0, 10.0), seed=5, config=RolloutConfig(time_limit_s=1.0))
    assert np.allclose(still.commanded_t_s, still.t_s)
    # The late chunks move the arm differently from the chunks of the cell that waits for the policy.
    assert not np.allclose(rec.executed[-1], still.executed[-1], atol=1e-7)


def test_the_newest_arrived_chunk_supersedes_older_ones_in_flight():
    from tactilab.backend.trials.rollout import ChunksInFlight

    queue = ChunksInFlight()
    queue.send(100, np.full((3, 7), 1.0))
    queue.send(150, np.full((3, 7), 2.0))
    queue.send(200, np.full((3, 7), 3.0))
    assert queue.arrived(99) is None and len(queue) == 3
    assert queue.arrived(160)[0, 0] == 2.0 and len(queue) == 1
    assert queue.arrived(200)[0, 0] == 3.0 and queue.arrived(10_000) is None


def test_a_trial_with_several_chunk_samples_follows_their_mean(tmp_path_factory):
    """``chunk_samples``: the trial's policy draws that many chunks per inference and the arm follows
    their mean; a policy built for another count, or a count out of range, is refused before a trial runs."""
    export = cached_export(tmp_path_factory.mktemp("export_k"))[0]
    several = OnnxPolicy(export, chunk_samples=3)
    rec = run_policy_trial(several, MatchPose(14.0, 10.0), seed=5, config=RolloutConfig(time_limit_s=0.5, chunk_samples=3))
    assert rec.predicted.shape == (5, 8, 7)
    single = OnnxPolicy(export)
    one = run_policy_trial(single, MatchPose(14.0, 10.0), seed=5, config=RolloutConfig(time_limit_s=0.5))
    assert not np.allclose(one.predicted[0], rec.predicted[0])  # the mean of three draws is not the first draw
    with pytest.raises(ValueError, match="build it with chunk_samples"):
        run_policy_trial(single, MatchPose(14.0, 10.0), seed=5, config=RolloutConfig(chunk_samples=3))
    for bad in (0, 65, 1.5):
        with pytest.raises(ValueError, match="chunk_samples"):
            RolloutConfig(chunk_samples=bad)


def test_a_trial_at_noise_scale_zero_is_deterministic(tmp_path_factory):
    """``noise_scale`` 0: every inference of the trial is the deterministic chunk of its observation, so two
    trials of one seed are the same; a policy built with another scale is refused before a trial runs."""
    export = cached_export(tmp_path_factory.mktemp("export_s"))[0]
    config = RolloutConfig(time_limit_s=0.5, noise_scale=0.0)
    first = run_policy_trial(OnnxPolicy(export, noise_scale=0.0), MatchPose(14.0, 10.0), seed=5, config=config)
    again = run_policy_trial(OnnxPolicy(export, noise_scale=0.0), MatchPose(14.0, 10.0), seed=5, config=config)
    np.testing.assert_array_equal(first.predicted, again.predicted)
    noisy = run_policy_trial(OnnxPolicy(export), MatchPose(14.0, 10.0), seed=5, config=RolloutConfig(time_limit_s=0.5))
    assert not np.allclose(noisy.predicted[0], first.predicted[0])
    with pytest.raises(ValueError, match="build it with noise_scale=0.0"):
        run_policy_trial(OnnxPolicy(export), MatchPose(14.0, 10.0), seed=5, config=config)
    for bad in (-1.0, float("nan"), 5.0):
        with pytest.raises(ValueError, match="noise_scale"):
            RolloutConfig(noise_scale=bad)
    with pytest.raises(ValueError, match="same chunk"):
        RolloutConfig(chunk_samples=2, noise_scale=0.0)
    with pytest.raises(ValueError, match="precision must be one of"):
        RolloutConfig(precision="bf16")
    with pytest.raises(ValueError, match="build it with precision=int8"):
        run_policy_trial(OnnxPolicy(export), MatchPose(14.0, 10.0), seed=5, config=RolloutConfig(precision="int8"))


def test_a_policy_with_an_evetac_window_observes_the_merged_frames(tmp_path_factory):
    """The same weights with ``window_frames`` 1 and 10 in the manifest: the trial hands the second the
    merge of the last ten Evetac frames (its Evetac latents change), the other sensors' frames as the first."""
    import json
    import shutil

    export = cached_export(tmp_path_factory.mktemp("export_w"))[0]
    policies = {}
    for window in (1, 10):
        copy = tmp_path_factory.mktemp(f"export_w{window}") / "onnx"
        shutil.copytree(export, copy)
        manifest = json.loads((copy / "manifest.json").read_text())
        manifest["image_specs"]["evetac"]["window_frames"] = window
        (copy / "manifest.json").write_text(json.dumps(manifest))
        policies[window] = OnnxPolicy(copy, noise_scale=0.0)
    assert policies[10].frame_windows == {"realsense": 1, "gelsight": 1, "evetac": 10}
    assert policies[1].frame_windows["evetac"] == 1
    config = RolloutConfig(time_limit_s=0.5, noise_scale=0.0)
    a = run_policy_trial(policies[1], MatchPose(14.0, 10.0), seed=5, config=config)
    b = run_policy_trial(policies[10], MatchPose(14.0, 10.0), seed=5, config=config)
    # Step 0's observations are the same, so is its chunk and the arm's path to step 1; there the
    # Evetac window holds ten frames (from step 2 on the two arms move apart).
    np.testing.assert_array_equal(a.latents["gelsight"][:2], b.latents["gelsight"][:2])
    np.testing.assert_array_equal(a.latents["realsense"][:2], b.latents["realsense"][:2])
    assert not np.allclose(a.latents["evetac"][1], b.latents["evetac"][1])
