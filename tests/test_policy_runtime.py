"""The onnxruntime policy runtime: FIFO, sensor subsets, no torch, the async runner on the sim cell."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Mapping

import numpy as np
import pytest

from tactilab.policy.export.untrained import SENSORS, cached_export, sim_home_pose
from tactilab.policy.runtime import AsyncPolicyRunner, OnnxPolicy
from tactilab.policy.runtime.inference_bench import RAW_SHAPES


@pytest.fixture(scope="session")
def gelsight_export(export_root):
    return cached_export(export_root, ("gelsight",), exporter="torchscript", threads=1)


def _obs(rng, sensors=SENSORS) -> dict:
    obs = {s: rng.integers(0, 256, RAW_SHAPES[s], dtype=np.uint8) for s in sensors}
    pose = sim_home_pose() + rng.uniform(-0.002, 0.002, 7)
    obs["ee_pose"] = pose
    return obs


def test_fifo_pads_on_first_call_then_shifts(main_export):
    out, _ = main_export
    rt = OnnxPolicy(out)
    rng = np.random.default_rng(0)
    o1, o2, o3 = _obs(rng), _obs(rng), _obs(rng)
    with pytest.raises(RuntimeError, match="observe"):
        rt.infer()

    rt.observe(o1)
    frames1, pose1 = rt.fifo_inputs()
    for s in SENSORS:
        assert frames1[s].shape == (2, *rt.manifest["image_shapes"][s])
        np.testing.assert_array_equal(frames1[s][0], frames1[s][1])  # padded by repetition
    np.testing.assert_array_equal(pose1[0], pose1[1])
    r1 = rt.infer(rng=1)
    assert r1.encoded_frames == len(SENSORS)  # the padded frame is encoded once
    for s in SENSORS:
        assert r1.latents[s].shape == (2, 128)
        np.testing.assert_array_equal(r1.latents[s][0], r1.latents[s][1])

    rt.observe(o2)
    frames2, pose2 = rt.fifo_inputs()
    for s in SENSORS:
        np.testing.assert_array_equal(frames2[s][0], frames1[s][1])  # o1 moved to the oldest slot
        assert not np.array_equal(frames2[s][1], frames1[s][1])
    np.testing.assert_array_equal(pose2[0], pose1[1])
    r2 = rt.infer(rng=1)
    assert r2.encoded_frames == len(SENSORS)  # only the new frame per modality
    for s in SENSORS:
        np.testing.assert_array_equal(r2.latents[s][0], r1.latents[s][1])
        fresh = rt.encode(s, frames2[s][1:2])[0]
        np.testing.assert_allclose(r2.latents[s][1], fresh, atol=1e-5)

    rt.observe(o3)
    r3 = rt.infer(rng=1)
    for s in SENSORS:
        np.testing.assert_array_equal(r3.latents[s][0], r2.latents[s][1])
    # the uncached runtime sees the same encoder inputs and latents
    full = OnnxPolicy(out, cache_latents=False)
    for o in (o2, o3):
        full.observe(o)
    rf = full.infer(rng=1)
    assert rf.encoded_frames == 2 * len(SENSORS)
    for s in SENSORS:
        np.testing.assert_allclose(rf.latents[s], r3.latents[s], atol=1e-5)
    np.testing.assert_allclose(rf.actions, r3.actions, atol=1e-6)

    rt.reset()
    rt.observe(o3)
    frames, _ = rt.fifo_inputs()
    for s in SENSORS:
        np.testing.assert_array_equal(frames[s][0], frames[s][1])


def test_infer_result_chunk(main_export):
    out, m = main_export
    rt = OnnxPolicy(out)
    # a 2-thread budget: encoders 2, the small condition / denoiser 1 (memory-bound at batch 1)
    assert rt.threads == {"encoder": 2, "condition": 1, "denoiser": 1}
    assert OnnxPolicy(out, threads={"encoder": 1, "denoiser": 2}).threads == {"encoder": 1, "condition": 1, "denoiser": 2}
    rng = np.random.default_rng(1)
    rt.observe(_obs(rng))
    res = rt.infer(rng=7)
    assert res.actions.shape == (8, 7) and res.actions_normalized.shape == (10, 7)
    np.testing.assert_allclose(np.linalg.norm(res.actions[:, 3:], axis=1), 1.0, atol=1e-12)
    assert res.sampler == "ddim-10" and res.steps == 10
    assert set(res.timing_ms) >= {"observe", "encode", "denoise", "total"}
    assert res.timing_ms["total"] >= res.timing_ms["encode"] + res.timing_ms["denoise"]
    # near the sim start pose (the normalisers span ±5 mm around it)
    assert np.abs(res.actions[:, :3] - sim_home_pose()[:3]).max() < 0.0051
    # deterministic for a seed / given noise; the thesis sampler with given step noise too
    again = rt.infer(rng=7)
    np.testing.assert_array_equal(again.actions, res.actions)
    z = np.random.default_rng(3).standard_normal((31, 10, 7)).astype(np.float32)
    a = rt.infer(noise=z[0], step_noise=z[1:], sampler="ddpm-30")
    b = rt.infer(noise=z[0], step_noise=z[1:], sampler=("ddpm", 30))
    assert a.steps == 30
    np.testing.assert_array_equal(a.actions, b.actions)
    with pytest.raises(ValueError, match="not exported"):
        rt.infer(sampler="ddim-7")
    # int8 / fp16 variants load and run on the CPU provider
    for precision in ("int8", "fp16"):
        v = OnnxPolicy(out, precision=precision)
        v.observe(_obs(rng))
        assert v.infer(rng=0).actions.shape == (8, 7)


def test_chunk_samples_follow_the_mean_of_their_draws(main_export):
    """``chunk_samples`` S: one batched sampler run of S draws, averaged; each draw is what a one-draw
    policy gives for that noise (the thesis sampler with its step noise too)."""
    out, _ = main_export
    single, several = OnnxPolicy(out), OnnxPolicy(out, chunk_samples=3)
    obs = _obs(np.random.default_rng(4))
    single.observe(obs)
    several.observe(obs)
    z = np.random.default_rng(5).standard_normal((3, 10, 7)).astype(np.float32)
    draws = [single.infer(noise=z[i]).actions_normalized for i in range(3)]
    mean = several.infer(noise=z)
    np.testing.assert_allclose(mean.actions_normalized, np.mean(draws, axis=0), atol=1e-5)
    assert mean.actions.shape == (8, 7) and np.abs(np.std(draws, axis=0)).max() > 1e-3  # the draws differ
    steps = np.random.default_rng(6).standard_normal((30, 3, 10, 7)).astype(np.float32)
    draws = [single.infer(noise=z[i], step_noise=steps[:, i], sampler="ddpm-30").actions_normalized for i in range(3)]
    mean = several.infer(noise=z, step_noise=steps, sampler="ddpm-30")
    np.testing.assert_allclose(mean.actions_normalized, np.mean(draws, axis=0), atol=1e-5)
    for bad in (0, 65, 2.5, True):
        with pytest.raises(ValueError, match="chunk_samples"):
            OnnxPolicy(out, chunk_samples=bad)


def test_noise_scale_scales_the_sampler_noise(main_export):
    """``noise_scale`` s: the chunk of a draw from z is the one-draw chunk of s·z (DDIM and the stochastic
    thesis sampler); s = 0 is the deterministic chunk from zero noise, whatever the generator."""
    out, _ = main_export
    unit, half, zero = OnnxPolicy(out), OnnxPolicy(out, noise_scale=0.5), OnnxPolicy(out, noise_scale=0.0)
    obs = _obs(np.random.default_rng(8))
    for rt in (unit, half, zero):
        rt.observe(obs)
    z = np.random.default_rng(9).standard_normal((10, 7)).astype(np.float32)
    np.testing.assert_allclose(
        half.infer(rng=11).actions_normalized, unit.infer(noise=0.5 * z_of(11)).actions_normalized, atol=1e-5
    )
    steps = np.random.default_rng(11).standard_normal((31, 10, 7), dtype=np.float32)  # x_T, then 30 steps
    np.testing.assert_allclose(
        half.infer(rng=11, sampler="ddpm-30").actions_normalized,
        unit.infer(noise=0.5 * steps[0], step_noise=0.5 * steps[1:], sampler="ddpm-30").actions_normalized,
        atol=1e-5,
    )
    at_zero = zero.infer(rng=1).actions_normalized
    np.testing.assert_array_equal(zero.infer(rng=2).actions_normalized, at_zero)
    np.testing.assert_allclose(unit.infer(noise=np.zeros_like(z)).actions_normalized, at_zero, atol=1e-6)
    assert np.abs(unit.infer(noise=z).actions_normalized - at_zero).max() > 1e-3  # noise does move the chunk
    for bad in (-0.1, 4.5, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ValueError, match="noise_scale"):
            OnnxPolicy(out, noise_scale=bad)
    with pytest.raises(ValueError, match="same chunk 3 times"):
        OnnxPolicy(out, chunk_samples=3, noise_scale=0.0)


def z_of(seed: int) -> np.ndarray:
    """The (T_p, 7) initial noise an inference with ``rng=seed`` draws."""
    return np.random.default_rng(seed).standard_normal((1, 10, 7), dtype=np.float32)[0]


class _Recording(Mapping):
    """An observation that records which keys were read and refuses the forbidden ones."""

    def __init__(self, data: dict, forbidden=()):
        self._data, self._forbidden, self.read = data, set(forbidden), set()

    def __getitem__(self, key):
        self.read.add(key)
        if key in self._forbidden:
            raise AssertionError(f"policy read {key!r}, a sensor it does not use")
        return self._data[key]

    def __iter__(self):
        raise AssertionError("policy iterated over the observation")

    def __len__(self):
        return len(self._data)

    def __contains__(self, key):
        self.read.add(key)
        return key in self._data


def test_sensor_subset_never_reads_unused_sensors(gelsight_export):
    out, m = gelsight_export
    assert m["sensors"] == ["gelsight"]
    rt = OnnxPolicy(out)
    assert list(rt.encoders) == ["gelsight"]
    rng = np.random.default_rng(2)
    only = _obs(rng, ("gelsight",))
    rt.observe(only)  # no realsense / evetac keys at all
    full = _Recording(_obs(rng), forbidden=("realsense", "evetac"))
    rt.observe(full)
    assert full.read == {"gelsight", "ee_pose"}
    res = rt.infer(rng=0)
    assert set(res.latents) == {"gelsight"}
    with pytest.raises(KeyError, match="gelsight"):
        rt.observe({"ee_pose": sim_home_pose(), "evetac": only["gelsight"][..., 0]})

    # the async runner asks only the policy's sensors for frames
    class Sensor:
        def __init__(self, data, forbidden=False):
            self.data, self.forbidden, self.calls = data, forbidden, 0

        def latest(self):
            self.calls += 1
            assert not self.forbidden, "runner read an unused sensor"
            return self

    class Robot:
        def state(self):
            return type("S", (), {"ee_pose": sim_home_pose(), "target_pose": sim_home_pose()})()

        def command_trajectory(self, points, replace=True):
            self.points = points

    sources = {"gelsight": Sensor(only["gelsight"]), "realsense": Sensor(None, True), "evetac": Sensor(None, True)}
    robot = Robot()
    runner = AsyncPolicyRunner(rt, robot, sources=sources)
    assert runner.step_once()
    assert sources["gelsight"].calls == 1 and robot.points.shape[1] == 7


def test_runtime_imports_no_torch(main_export):
    out, _ = main_export
    script = f"""
import json, sys
import numpy as np
from tactilab.policy.runtime import AsyncPolicyRunner, OnnxPolicy
rt = OnnxPolicy({str(out)!r})
rng = np.random.default_rng(0)
shapes = {{"gelsight": (120, 160, 3), "evetac": (120, 160), "realsense": (240, 320, 3)}}
for _ in range(3):
    obs = {{s: rng.integers(0, 256, shp, dtype=np.uint8) for s, shp in shapes.items()}}
    obs["ee_pose"] = np.array({sim_home_pose().tolist()!r})
    rt.observe(obs)
    res = rt.infer(rng=rng)
print(json.dumps({{"torch": "torch" in sys.modules, "shape": list(res.actions.shape),
                  "mods": sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "torchvision", "onnxscript"))}}))
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result == {"torch": False, "shape": [8, 7], "mods": []}


class _FakeRobot:
    def __init__(self):
        self.target = sim_home_pose()
        self.calls: list[tuple[np.ndarray, bool]] = []

    def state(self):
        return type("S", (), {"ee_pose": self.target.copy(), "target_pose": self.target.copy()})()

    def command_trajectory(self, points, replace=True):
        self.calls.append((np.array(points), replace))


def test_async_runner_ticks_replaces_and_drops(main_export):
    out, _ = main_export
    rt = OnnxPolicy(out)
    robot = _FakeRobot()
    now = [0.0]
    rng = np.random.default_rng(4)
    frames = _obs(rng)
    seen = []
    runner = AsyncPolicyRunner(
        rt,
        robot,
        f_ds_hz=10,
        sources=lambda: frames,
        clock=lambda: now[0],
        latency_compensation=False,
        on_result=lambda res, pts: seen.append((res, pts)),
    )
    runner.start()
    try:
        deadline = time.monotonic() + 10
        while len(robot.calls) < 1 and time.monotonic() < deadline:
            time.sleep(0.001)
        assert len(robot.calls) == 1  # t = 0: first tick, then it waits for the clock
        time.sleep(0.05)
        assert len(robot.calls) == 1
        now[0] = 0.1
        while len(robot.calls) < 2 and time.monotonic() < deadline:
            time.sleep(0.001)
        now[0] = 0.45  # 0.2, 0.3, 0.4 are due at once: serve the latest, drop the others
        while len(robot.calls) < 3 and time.monotonic() < deadline:
            time.sleep(0.001)
        time.sleep(0.05)
    finally:
        stats = runner.stop()
    assert len(robot.calls) == 3 and stats["inferences"] == 3 and stats["dropped"] == 2
    assert stats["errors"] == 0 and not stats["running"]
    for (points, replace), (res, _pts) in zip(robot.calls, seen):
        assert replace is True
        assert points.shape == (8 * 100, 7)  # T_a actions × 100 ticks (10 Hz → 1 kHz) from the target
        np.testing.assert_array_equal(points[-1], res.actions[-1])
        np.testing.assert_array_equal(points[99], res.actions[0])
        step0 = np.linalg.norm(points[0, :3] - robot.target[:3])
        assert step0 <= np.linalg.norm(res.actions[0, :3] - robot.target[:3]) / 100 + 1e-9


def test_async_runner_drives_the_sim_cell(main_export):
    """~1 s of sim time, the cell stepped at 1 kHz paced to wall time (as the real control
    loop is), the runner inferring at 10 Hz on the cell's clock in its thread."""
    from tactilab.robot.interfaces import RobotMode
    from tactilab.robot.sim.cell import SimWorkCell

    out, _ = main_export
    cell = SimWorkCell(seed=1)
    home = cell.robot.ee_pose()
    rt = OnnxPolicy(out)
    runner = AsyncPolicyRunner(rt, cell.robot, sources=cell.sensors, clock=cell.time_s, rng=0)
    assert runner.f_ds_hz == 10.0
    gaps = []
    runner.start()
    try:
        t0 = time.perf_counter()
        last = t0
        while cell.tick < 1000:
            cell.step()
            now = time.perf_counter()
            gaps.append(now - last)
            last = now
            ahead = cell.tick / 1000.0 - (now - t0)
            if ahead > 0:
                time.sleep(ahead)
        wall = time.perf_counter() - t0
    finally:
        stats = runner.stop()
    assert cell.tick == 1000 and wall < 3.0
    assert stats["errors"] == 0, stats["last_error"]
    assert stats["inferences"] >= 5 and stats["chunks_sent"] == stats["inferences"]
    traj = cell.robot.trajectory.stats
    assert traj.pushed_chunks == stats["chunks_sent"]
    assert traj.published_points > 500  # the arm followed the policy's points most of the second
    assert traj.replaced_points > 0  # each new chunk replaced the rest of the previous one
    assert stats["max_clock_advance_s"] > 0.0  # the cell kept stepping while the policy inferred
    assert cell.robot.mode is RobotMode.IMPEDANCE
    assert np.abs(cell.robot.active_target[:3] - home[:3]).max() < 0.01


def test_relative_position_policy_adds_the_current_position_back(main_export, tmp_path):
    import shutil

    out, _ = main_export
    rel = tmp_path / "relative"
    shutil.copytree(out, rel)
    manifest = json.loads((rel / "manifest.json").read_text())
    assert manifest.get("action_frame", "absolute") == "absolute"
    manifest["action_frame"] = "relative_position"
    (rel / "manifest.json").write_text(json.dumps(manifest))
    absolute, relative = OnnxPolicy(out), OnnxPolicy(rel)
    obs = _obs(np.random.default_rng(4))
    absolute.observe(obs)
    relative.observe(obs)
    a, r = absolute.infer(rng=2), relative.infer(rng=2)
    np.testing.assert_allclose(r.actions[:, :3] - a.actions[:, :3], np.broadcast_to(obs["ee_pose"][:3], (8, 3)), atol=1e-9)
    np.testing.assert_array_equal(r.actions[:, 3:], a.actions[:, 3:])


def test_bench_of_an_export_times_every_sampler_and_the_averaged_draws(main_export):
    from tactilab.policy.runtime.inference_bench import CHUNK_SAMPLES, bench_export

    out, _ = main_export
    result = bench_export(out, repeats=2, threads=1)
    assert (
        set(result["hz_by_sampler"]) == set(OnnxPolicy(out).samplers)
        and result["hz"] == result["hz_by_sampler"][result["sampler"]]
    )
    assert set(result["hz_by_chunk_samples"]) == {str(k) for k in CHUNK_SAMPLES}
    assert all(v > 0 for v in result["hz_by_chunk_samples"].values()) and result["cpu_model"]
    # the export has int8 models (conftest), so their rates are timed in the same run
    assert set(result["hz_int8_by_chunk_samples"]) == {str(k) for k in CHUNK_SAMPLES}
    assert all(v > 0 for v in result["hz_int8_by_chunk_samples"].values()) and result["parity_int8_max_abs_diff"] > 0
    # the same draws in groups at once (threads=1 here: one group, still the option's own sessions)
    for key in ("hz_by_chunk_samples_draw_threads_1", "hz_int8_by_chunk_samples_draw_threads_1"):
        assert set(result[key]) == {str(k) for k in CHUNK_SAMPLES[1:]} and all(v > 0 for v in result[key].values())
