"""ONNX export of the diffusion policy: parity gate, refusal, manifest, CLI.

The main export (tiny untrained policy, all three sensors, the default dynamo exporter, fp16
and int8 variants) is made once per test session and shared with test_policy_runtime.py.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from tactilab.policy.data.preprocess import DEFAULT_IMAGE_SPECS
from tactilab.policy.export import ExportError, ParityError, export_policy, onnx_export
from tactilab.policy.export.untrained import SENSORS, sim_normalizers, tiny_policy, torch_threads


@pytest.fixture
def one_torch_thread():
    with torch_threads(1):
        yield


def test_export_parity_fp32_gated_fp16_int8_reported(main_export):
    out, manifest = main_export
    parity = manifest["parity"]
    assert parity["tolerance"] == pytest.approx(1e-3)
    assert parity["passed"] is True and parity["gated"] == ["fp32"]
    assert set(parity["fp32"]) == {"ddim-10", "ddpm-30"}
    for key, entry in parity["fp32"].items():
        assert entry["passed"] and 0.0 <= entry["max_abs_diff"] <= 1e-3, (key, entry)
    for precision in ("fp16", "int8"):
        for key, entry in parity[precision].items():
            assert math.isfinite(entry["max_abs_diff"]), (precision, key, entry)
            assert entry["max_abs_diff"] < 2.0  # measured, not gated: only sane (normalised actions)
    # what is on disk is what the manifest says
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["parity"] == json.loads(json.dumps(parity))


def test_manifest_contents(main_export):
    out, m = main_export
    policy = tiny_policy(SENSORS)
    p = policy.preset
    assert m["format"] == "tactilab.policy.onnx/1"
    assert m["preset"] == p.to_dict() and m["preset"]["name"] == "tiny"
    assert m["sensors"] == list(SENSORS)
    assert m["horizons"] == {"obs": 2, "pred": 10, "action": 8, "action_start": 1}
    assert m["sampler"] == {"name": "ddim", "steps": 10, "key": "ddim-10"}
    assert m["samplers"] == ["ddim-10", "ddpm-30"]
    assert m["f_ds_hz"] == 10.0
    for s in SENSORS:
        assert tuple(m["image_shapes"][s]) == DEFAULT_IMAGE_SPECS[s].shape
        assert m["image_specs"][s]["roi_hw"] == (
            None if DEFAULT_IMAGE_SPECS[s].roi_hw is None else list(DEFAULT_IMAGE_SPECS[s].roi_hw)
        )
    assert isinstance(m["opset"], int) and m["opset"] >= 17
    assert m["exporter"] == "dynamo"
    for precision in ("fp32", "fp16", "int8"):
        files = m["files"][precision]
        names = [*files["encoders"].values(), files["condition"], files["denoiser"]]
        assert set(files["encoders"]) == set(SENSORS)
        for name in names:
            assert (out / name).is_file(), name
    assert m["files"]["fp16"]["denoiser"] == "denoiser.fp16.onnx"
    assert m["files"]["int8"]["encoders"] == m["files"]["fp32"]["encoders"]  # encoders stay fp32 in int8
    import onnx

    from tactilab.policy.export.graphs import int8_excluded_nodes

    for part in ("condition", "denoiser"):  # the first and last products stay fp32, the others are quantised
        fp32 = onnx.load(str(out / m["files"]["fp32"][part]))
        kept = int8_excluded_nodes(fp32)
        products = [n.name for n in fp32.graph.node if n.op_type == "MatMul"]
        assert len(kept) == 2 and kept[0] in products and {products[0], products[-1]} == set(kept)
        quantised = onnx.load(str(out / m["files"]["int8"][part]))
        plain = {n.name for n in quantised.graph.node if n.op_type == "MatMul"}
        assert set(kept) <= plain and any(n.op_type == "MatMulInteger" for n in quantised.graph.node)
    # normalisation stats round-trip
    from tactilab.policy.data.normalize import Normalizers

    norms = Normalizers.from_dict(json.loads((out / m["normalizers"]).read_text()))
    ref = sim_normalizers(SENSORS)
    assert norms.to_dict() == ref.to_dict()
    # scheduler tables = the torch schedulers
    sched = json.loads((out / m["scheduler"]).read_text())
    base = policy.make_sampler("ddpm", p.train_timesteps)
    np.testing.assert_allclose(sched["alphas_cumprod"], base.alphas_cumprod.numpy(), rtol=0, atol=1e-15)
    assert sched["default"] == "ddim-10"
    for key, (kind, steps) in {"ddim-10": ("ddim", 10), "ddpm-30": ("ddpm", 30)}.items():
        ts = policy.make_sampler(kind, steps)
        assert sched["samplers"][key]["timesteps"] == ts.timesteps
        row = sched["samplers"][key]["coefficients"][3]
        ref_c = ts.step_coefficients(ts.timesteps[3])
        for k, v in ref_c.items():
            assert row[k] == pytest.approx(v, abs=1e-12)
    assert m["io"]["denoiser"]["inputs"] == {"noisy": "noisy_actions", "timestep": "timestep", "memory": "memory_obs"}
    assert m["num_parameters"] == policy.num_parameters()
    assert m["source"] == {"checkpoint": None}


def test_runtime_end_to_end_matches_torch_with_training_preprocessing(main_export, one_torch_thread):
    """Raw frames through OnnxPolicy vs the training-side tools (preprocess, normalisers,
    quaternion hemisphere, policy.sample, eq. 4.8) in torch: same actions."""
    from tactilab.policy.data.preprocess import preprocess_frames
    from tactilab.policy.data.sequence_dataset import canonicalize_quaternions
    from tactilab.policy.runtime import OnnxPolicy
    from tactilab.policy.runtime.inference_bench import RAW_SHAPES

    out, m = main_export
    policy = tiny_policy(SENSORS)
    norms = sim_normalizers(SENSORS)
    rt = OnnxPolicy(out)
    rng = np.random.default_rng(5)
    home = np.asarray(norms.lowdim["obs.ee_pose"].center)
    obs_seq = []
    for k in range(2):
        obs = {s: rng.integers(0, 256, RAW_SHAPES[s], dtype=np.uint8) for s in SENSORS}
        pose = home + rng.uniform(-0.003, 0.003, 7)
        pose[3:] *= -1.0 if k == 1 else 1.0  # the other hemisphere: canonicalised back
        obs["ee_pose"] = pose
        obs_seq.append(obs)
    for obs in obs_seq:
        rt.observe(obs)
    noise = rng.standard_normal((10, 7)).astype(np.float32)
    res = rt.infer(noise=noise)

    batch = {}
    for s in SENSORS:
        frames = preprocess_frames(np.stack([o[s] for o in obs_seq]), DEFAULT_IMAGE_SPECS[s])
        batch[f"obs.{s}"] = norms.images[s].normalize(torch.from_numpy(frames))[None].float()
    poses = canonicalize_quaternions(np.stack([o["ee_pose"] for o in obs_seq]), norms.quat_reference)
    batch["obs.ee_pose"] = torch.from_numpy(norms.lowdim["obs.ee_pose"].normalize(poses)).float()[None]
    chunk = policy.sample(batch, initial_noise=torch.from_numpy(noise)[None])[0].numpy()
    np.testing.assert_allclose(res.actions_normalized, chunk, atol=1e-3)
    ref = norms.lowdim["action"].unnormalize(chunk.astype(np.float64))[1:9]
    ref[:, 3:] /= np.linalg.norm(ref[:, 3:], axis=1, keepdims=True)
    np.testing.assert_allclose(res.actions, ref, atol=1e-4)  # metres / quaternion units
    with torch.inference_mode():
        lat = policy.modality_latents(batch)
    for s in SENSORS:
        np.testing.assert_allclose(res.latents[s], lat[s][0].numpy(), atol=1e-4)


def test_refuses_to_write_when_parity_fails(export_root, monkeypatch, one_torch_thread):
    out = export_root / "refusal"
    policy = tiny_policy(("evetac",), seed=3)
    norms = sim_normalizers(("evetac",))
    first = export_policy(policy, norms, out, exporter="torchscript")
    before = (out / "manifest.json").read_text()
    assert first["parity"]["passed"]

    monkeypatch.setattr(onnx_export, "PARITY_TOLERANCE", 0.0)
    fresh = export_root / "refusal-fresh"
    with pytest.raises(ParityError) as info:
        export_policy(policy, norms, fresh, exporter="torchscript")
    assert info.value.max_abs_diff > 0.0
    assert "parity check failed" in str(info.value) and "nothing written" in str(info.value)
    assert set(info.value.parity) == {"ddim-10", "ddpm-30"}
    assert not fresh.exists()
    with pytest.raises(ParityError):  # over an existing export: the old one stays as it was
        export_policy(policy, norms, out, exporter="torchscript")
    assert (out / "manifest.json").read_text() == before
    leftovers = [p.name for p in export_root.iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_export_input_errors(export_root, tmp_path, one_torch_thread):
    policy = tiny_policy(("gelsight",))
    with pytest.raises(ExportError, match="normalizers"):
        export_policy(policy, None, tmp_path / "x")
    with pytest.raises(ExportError, match="no image normaliser"):
        export_policy(policy, sim_normalizers(("evetac",)), tmp_path / "x")
    with pytest.raises(ExportError, match="checkpoint not found"):
        export_policy(tmp_path / "missing.pt", None, tmp_path / "x")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "keep.txt").write_text("user data")
    with pytest.raises(ExportError, match="holds no policy export"):
        export_policy(policy, sim_normalizers(("gelsight",)), junk, exporter="torchscript")
    assert (junk / "keep.txt").read_text() == "user data"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def _write_checkpoint(path: Path, sensors) -> None:
    from tactilab.policy.train.checkpoint import FORMAT, atomic_torch_save

    policy = tiny_policy(sensors, seed=1)
    atomic_torch_save(
        {
            "format": FORMAT,
            "kind": "best",
            "policy_state": policy.state_dict(),
            "model_config": policy.config_dict(),
            "preset": policy.preset.to_dict(),
            "sensors": list(sensors),
            "normalizers": sim_normalizers(sensors).to_dict(),
            "epoch": 3,
            "global_step": 42,
            "dataset": "unit",
        },
        path,
    )


def test_cli_export(tmp_path, capsys, one_torch_thread):
    from tactilab.app.cli_policy import main

    assert main(["export", str(tmp_path / "nope.pt"), "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: checkpoint not found: {tmp_path / 'nope.pt'}"]

    bad = tmp_path / "bad.pt"
    torch.save({"hello": 1}, bad)
    assert main(["export", str(bad), "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "not a tactilab policy checkpoint" in err[0]

    run = tmp_path / "run"
    run.mkdir()
    _write_checkpoint(run / "best.pt", ("gelsight", "evetac"))
    assert main(["export", str(run / "best.pt"), "--json", "--exporter", "torchscript", "--int8"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert Path(line["out_dir"]).resolve() == (run / "onnx").resolve()
    assert line["sensors"] == ["gelsight", "evetac"] and line["parity_passed"] is True
    assert set(line["parity_max_abs_diff"]) == {"fp32", "int8"}
    assert all(v <= 1e-3 for v in line["parity_max_abs_diff"]["fp32"].values())
    manifest = json.loads((run / "onnx" / "manifest.json").read_text())
    assert manifest["source"]["epoch"] == 3 and manifest["source"]["checkpoint"] == str((run / "best.pt").resolve())


def test_cli_export_parity_failure_exit_2(tmp_path, capsys, monkeypatch, one_torch_thread):
    from tactilab.app.cli_policy import main

    _write_checkpoint(tmp_path / "best.pt", ("evetac",))
    monkeypatch.setattr(onnx_export, "PARITY_TOLERANCE", 0.0)
    assert main(["export", str(tmp_path), "--exporter", "torchscript", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()  # progress lines, then the one-line reason
    assert [e for e in err if e.startswith("error")] == [err[-1]]
    assert err[-1].startswith("error: parity check failed: max abs diff") and "> tolerance 0" in err[-1]
    assert not (tmp_path / "o").exists()
    assert sorted(os.listdir(tmp_path)) == ["best.pt"]
