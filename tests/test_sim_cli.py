"""The ``tactilab`` command line, run for real in a subprocess (as a user or the CI would).

Each ``--json`` command must print exactly one JSON object on its last stdout line.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
from conftest import DEMO_POSE, DEMO_SEED

from tactilab.robot.sim.cell import SimCellConfig
from tactilab.robot.sim.outcome import Outcome
from tactilab.robot.sim.sim_bench import run_demo

DEMO_ARGS = ["sim", "run", "--coverage", "14", "--angle", "10", "--seed", str(DEMO_SEED)]
CONSOLE_SCRIPT = Path(sys.executable).with_name("tactilab")


def run_cli(*args: str, cwd: Path, entry: list[str] | None = None) -> subprocess.CompletedProcess:
    """Run the CLI in a fresh interpreter from an unrelated directory (so the installed package is used)."""
    command = (entry or [sys.executable, "-m", "tactilab.app.cli"]) + list(args)
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=180)


def last_json(stdout: str) -> dict:
    lines = stdout.strip().splitlines()
    assert lines, "no stdout"
    return json.loads(lines[-1])


def test_sim_run_json_prints_outcome_and_event_times(tmp_path, fast_config):
    """``sim run --json`` ends with one JSON line: outcome, ordered event times, phases, equal to an in-process run."""
    proc = run_cli(*DEMO_ARGS, "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    payload = last_json(proc.stdout)
    assert payload["outcome"] in {o.value for o in Outcome}
    assert payload["outcome"] == "lit" and payload["success"] is True
    assert 0.0 < payload["first_contact_t_s"] < payload["ignition_t_s"] < payload["end_t_s"]
    assert payload["seed"] == DEMO_SEED and payload["pose_label"] == {"coverage_mm": 14.0, "angle_deg": 10.0}
    assert [name for name, _ in payload["phases"]][0] == "transfer" and payload["phases"][-1][0] == "done"
    assert set(payload["safety"]) >= {"workspace_clamps", "step_clamps", "force_stops", "stopped", "stop_reason"}
    assert "snapshots" not in payload
    # The CLI is the same simulation as the library: same seed, same result.
    cell, _, _ = run_demo(DEMO_POSE, DEMO_SEED, fast_config)
    expected = cell.result().as_dict()
    stroke = expected.pop("stroke")
    assert {key: payload[key] for key in expected} == pytest.approx(expected)
    assert payload["stroke"] == pytest.approx(stroke) and stroke["heat_fraction"] >= 1.0  # lit: the work was reached
    assert payload["true_pose"]["coverage_mm"] == pytest.approx(cell.true_coverage_m * 1e3, abs=1e-3)


def test_sim_run_snapshot_writes_loadable_pngs(tmp_path):
    """``--snapshot DIR`` (human output) writes 3 sensors × 2 moments + 2 side-by-side PNGs at the sensors' shapes."""
    out = tmp_path / "snap"
    proc = run_cli(*DEMO_ARGS, "--snapshot", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0].startswith("outcome: lit") and any(line.startswith("snapshots:") for line in lines)
    payload = last_json(proc.stdout)

    config = SimCellConfig()
    shapes = {
        "gelsight": (config.gelsight.height_px, config.gelsight.width_px, 3),
        "evetac": (config.evetac.height_px, config.evetac.width_px),
        "realsense": (config.realsense.height_px, config.realsense.width_px, 3),
    }
    expected = {f"{moment}_{name}.png" for moment in ("first_contact", "mid_strike") for name in (*shapes, "all")}
    assert {p.name for p in out.iterdir()} == expected
    assert {Path(p).name for p in payload["snapshots"]} == expected
    for moment in ("first_contact", "mid_strike"):
        for name, shape in shapes.items():
            image = cv2.imread(str(out / f"{moment}_{name}.png"), cv2.IMREAD_UNCHANGED)
            assert image is not None and image.shape == shape and image.dtype.name == "uint8", (moment, name)
            assert image.std() > 0, (moment, name)  # not a blank picture
            if name == "evetac":
                assert set(map(int, (image.ravel()))) <= {0, 127, 255}
        tiles = cv2.imread(str(out / f"{moment}_all.png"), cv2.IMREAD_UNCHANGED)
        assert tiles is not None and tiles.ndim == 3 and tiles.shape[0] == 240 and tiles.shape[1] > 3 * 240


@pytest.mark.parametrize("option, value", [("--coverage", "-3"), ("--angle", "90")])
def test_sim_run_rejects_bad_input(tmp_path, option, value):
    """Out-of-range input exits non-zero with a message naming the option, not a traceback."""
    proc = run_cli("sim", "run", option, value, "--json", cwd=tmp_path)
    assert proc.returncode != 0
    assert option in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stdout.strip() == ""


def test_bench_sim_json_keys_via_console_script(tmp_path):
    """``tactilab bench sim --json`` (the installed console script) reports positive speed figures.

    Only presence and sign are checked here: speed targets belong to benchmarks, not tests."""
    assert CONSOLE_SCRIPT.exists(), "the 'tactilab' console script is not installed next to the interpreter"
    proc = run_cli("bench", "sim", "--json", "--repeats", "1", cwd=tmp_path, entry=[str(CONSOLE_SCRIPT)])
    assert proc.returncode == 0, proc.stderr
    payload = last_json(proc.stdout)
    for key in ("rtf", "rtf_physics_only", "ms_per_frame_gelsight", "ms_per_frame_evetac", "ms_per_frame_realsense"):
        value = payload[key]
        assert isinstance(value, (int, float)) and not isinstance(value, bool), key
        assert math.isfinite(value) and value > 0, key
    assert payload["repeats"] == 1
