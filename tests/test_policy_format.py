"""The ONNX policy as a documented format: the manifest's format fields, old manifests still read,
and examples/standalone_policy.py (numpy + onnxruntime only) matching OnnxPolicy to 1e-4."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tactilab.policy.export.untrained import SENSORS, sim_home_pose
from tactilab.policy.runtime import OnnxPolicy
from tactilab.policy.runtime.inference_bench import RAW_SHAPES
from tactilab.policy.runtime.manifest_format import CONVENTIONS, INTERPOLATIONS, POLICY_FORMAT_VERSION

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "standalone_policy.py"


def _standalone():
    spec = importlib.util.spec_from_file_location("standalone_policy", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _observations(seed: int, n: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        obs = {s: rng.integers(0, 256, RAW_SHAPES[s], dtype=np.uint8) for s in SENSORS}
        pose = sim_home_pose() + rng.uniform(-0.002, 0.002, 7)
        pose[3:7] *= -1 if rng.random() < 0.5 else 1  # either sign of the same rotation
        obs["ee_pose"] = pose
        out.append(obs)
    return out


def _reference_actions(export_dir: Path, observations: list[dict], sampler: str, noise, step_noise) -> np.ndarray:
    policy = OnnxPolicy(export_dir, threads=1)
    for obs in observations:
        policy.observe(obs)
    return policy.infer(noise=noise, step_noise=step_noise, sampler=sampler).actions


def test_manifest_states_its_format_with_names(main_export):
    out, manifest = main_export
    assert manifest["format_version"] == POLICY_FORMAT_VERSION == 2
    assert manifest["conventions"] == CONVENTIONS
    for sensor in SENSORS:
        assert manifest["image_specs"][sensor]["interpolation"] == "INTER_AREA"
    written = json.loads((out / "manifest.json").read_text())
    assert written["image_specs"] == manifest["image_specs"] and written["format_version"] == 2


@pytest.mark.parametrize("sampler", ["ddim-10", "ddpm-30"])
def test_standalone_example_matches_onnx_policy(main_export, sampler):
    out, manifest = main_export
    T_o, T_p = manifest["horizons"]["obs"], manifest["horizons"]["pred"]
    observations = _observations(seed=3, n=T_o + 1)  # the FIFO holds the last T_o
    rng = np.random.default_rng(7)
    noise = rng.standard_normal((T_p, 7)).astype(np.float32)
    steps = int(sampler.split("-")[1])
    step_noise = rng.standard_normal((steps, T_p, 7)).astype(np.float32)
    expected = _reference_actions(out, observations, sampler, noise, step_noise)

    policy = _standalone().StandalonePolicy(out)
    window = observations[-T_o:]
    frames = {s: [o[s] for o in window] for s in SENSORS}
    got = policy.act(frames, [o["ee_pose"] for o in window], sampler, noise=noise, step_noise=step_noise)
    assert got.shape == expected.shape == (manifest["horizons"]["action"], 7)
    assert np.max(np.abs(got - expected)) <= 1e-4


def test_an_old_manifest_with_opencv_flags_still_reads(main_export, tmp_path):
    out, manifest = main_export
    old = tmp_path / "format1"
    shutil.copytree(out, old)
    legacy = json.loads((old / "manifest.json").read_text())
    for key in ("format_version", "conventions"):
        legacy.pop(key)
    for spec in legacy["image_specs"].values():
        spec["interpolation"] = INTERPOLATIONS[spec["interpolation"]]  # format 1 wrote OpenCV's integer
    (old / "manifest.json").write_text(json.dumps(legacy))
    observations = _observations(seed=5, n=2)
    noise = np.random.default_rng(1).standard_normal((manifest["horizons"]["pred"], 7)).astype(np.float32)
    np.testing.assert_array_equal(
        _reference_actions(old, observations, "ddim-10", noise, None),
        _reference_actions(out, observations, "ddim-10", noise, None),
    )
    frames = {s: [o[s] for o in observations] for s in SENSORS}
    standalone = _standalone().StandalonePolicy(old).act(frames, [o["ee_pose"] for o in observations], "ddim-10", noise=noise)
    assert standalone.shape == (manifest["horizons"]["action"], 7)


def test_standalone_example_imports_neither_tactilab_torch_nor_opencv(main_export):
    out, _ = main_export
    probe = (
        "import runpy, sys, json; sys.argv = ['standalone_policy.py', sys.argv[1]]; "
        f"runpy.run_path({str(EXAMPLE)!r}, run_name='__main__'); "
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules} & {'tactilab', 'torch', 'cv2'})))"
    )
    proc = subprocess.run([sys.executable, "-c", probe, str(out)], capture_output=True, text=True, timeout=120, cwd="/")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert json.loads(lines[-1]) == []
    result = json.loads(lines[-2])
    assert result["sampler"] == "ddim-10" and len(result["actions"]) > 0 and len(result["actions"][0]) == 7
