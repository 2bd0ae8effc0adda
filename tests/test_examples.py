"""Every example in examples/ runs and prints what its docstring promises."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]


def test_sim_demo_example_lights_the_match_and_writes_snapshots(tmp_path):
    out = tmp_path / "snaps"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples/sim_demo.py"), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert "outcome: lit" in proc.stdout
    written = sorted(p.name for p in out.glob("*.png"))
    assert "mid_strike_all.png" in written and "first_contact_gelsight.png" in written
    gelsight = cv2.imread(str(out / "mid_strike_gelsight.png"))
    assert gelsight is not None and gelsight.shape == (120, 160, 3)


def test_record_and_sample_example_prints_batch_shapes(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples/record_and_sample.py"), "--data-dir", str(tmp_path / "d")],
        capture_output=True,
        text=True,
        timeout=240,
        check=True,
    )
    assert "recorded 3 demos" in proc.stdout
    assert "obs.realsense" in proc.stdout and "(8, 2, 3, 120, 120)" in proc.stdout
    assert "action" in proc.stdout and "(8, 10, 7)" in proc.stdout


def test_run_trial_example_runs_the_closed_loop(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples/run_trial.py"), "--time-limit", "2", "--chunk-samples", "2"],
        capture_output=True,
        text=True,
        timeout=240,
        check=True,
    )
    assert "outcome: " in proc.stdout and "inferences: 20" in proc.stdout
    assert "predicted chunks (20, 8, 7)" in proc.stdout and "evetac (20, " in proc.stdout


def test_evaluate_ensemble_example_runs_the_protocol_three_times():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples/evaluate_ensemble.py"), "--time-limit", "0.3"],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    lines = proc.stdout.strip().splitlines()
    assert [line.split(":")[0] for line in lines] == ["policy 1", "policy 2", "ensemble"]
    assert all(" of 18 (Wilson 95 % " in line for line in lines)


def test_api_client_example_records_runs_and_logs(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples/api_client.py"), "--data-dir", str(tmp_path / "d")],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    assert "grid row 14 mm: {'-20': 0, '-10': 0, '0': 0, '10': 1" in proc.stdout
    assert "'successes': 0" in proc.stdout and "'n': 1" in proc.stdout
