"""``tactilab doctor`` on this machine (no robot, no cameras): the simulator usable, every real device
unavailable with a one-line reason naming the device and what to do."""

from __future__ import annotations

import json
import subprocess
import sys


def test_doctor_reports_sim_usable_and_real_devices_with_their_reason(tmp_path):
    toml = tmp_path / "hardware.toml"
    toml.write_text('[panda]\nrobot_ip = "127.0.0.1"\n')  # loopback: nothing listens on FCI's port here
    out = subprocess.run(
        [sys.executable, "-m", "tactilab.app.cli", "doctor", "--hardware-config", str(toml)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    report = json.loads(lines[-1])
    assert report["backends"]["sim"]["usable"] is True
    assert report["backends"]["real"]["usable"] is False
    devices = report["devices"]
    assert set(devices) == {"panda", "gelsight", "evetac", "realsense"}
    names = {"panda": "Franka Panda", "gelsight": "GelSight Mini", "evetac": "Evetac", "realsense": "RealSense"}
    for key, entry in devices.items():
        assert entry["usable"] is False, (key, entry)
        assert entry["detail"].startswith(names[key] + ":") and " — " in entry["detail"] and "\n" not in entry["detail"]
    assert (
        "cannot connect to 127.0.0.1" in devices["panda"]["detail"]
        or "pip install 'tactilab[panda]'" in devices["panda"]["detail"]
    )
    assert "no DVXplorer camera found" in devices["evetac"]["detail"] or "tactilab[evetac]" in devices["evetac"]["detail"]
    assert (
        "pip install 'tactilab[realsense]'" in devices["realsense"]["detail"]
        or "no RealSense camera connected" in devices["realsense"]["detail"]
    )
    assert "video" in devices["gelsight"]["detail"]
    # The human-readable table comes first, one line per backend and device.
    text = "\n".join(lines[:-1])
    for word in ("sim", "real", "panda", "gelsight", "evetac", "realsense"):
        assert f"  {word} " in text
    assert text.count("unavailable") >= 5


def test_doctor_refuses_a_bad_hardware_description(tmp_path):
    toml = tmp_path / "hardware.toml"
    toml.write_text("[gelsigth]\n")
    out = subprocess.run(
        [sys.executable, "-m", "tactilab.app.cli", "doctor", "--hardware-config", str(toml)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "unknown table(s) gelsigth" in out.stdout


def test_the_example_hardware_description_loads_and_doctor_reads_it():
    from pathlib import Path

    from tactilab.robot.drivers.real_cell import load_real_cell_config

    example = Path(__file__).resolve().parents[1] / "examples" / "hardware.toml"
    config = load_real_cell_config(example)
    assert config.panda.robot_ip == "172.16.0.2" and config.evetac.window_ms == 10.0
    assert (config.realsense.width_px, config.realsense.height_px, config.realsense.fps) == (640, 480, 30)
    out = subprocess.run(
        [sys.executable, "-m", "tactilab.app.cli", "doctor", "--json", "--hardware-config", str(example)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["hardware_config"] == str(example) and set(report["devices"]) == {"panda", "gelsight", "evetac", "realsense"}
