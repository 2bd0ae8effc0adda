"""The dashboard on robot backend ``real``: record, run a trial and see the sensors, with no other change.

The real work cell (robot/drivers/real_cell.py) is built from a hardware description file,
exactly as a lab would, and served by the real FastAPI app. What stands in for hardware:

* GelSight Mini: a PNG image sequence read through OpenCV's VideoCapture (the driver's file source);
* Evetac: an aedat4 event recording written and read by dv-processing (the driver's file source);
* RealSense and the Franka Panda: no software device exists, so the library boundary is faked
  (``pyrealsense2`` and ``panda_py`` modules from tests/hardware_fakes.py in ``sys.modules``);
  the FCI command port is a real listening socket on 127.0.0.1.

Everything between those boundaries — drivers, cell clock, recorder, episode store, policy
runtime, trial loop, SQLite, routers — is the production code.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

pytest.importorskip("dv_processing")

from hardware_fakes import FakePanda, free_port, hardware_boundary  # noqa: E402

from tactilab.app.server import create_app  # noqa: E402
from tactilab.app.settings import Settings  # noqa: E402
from tactilab.policy.episodes.writer import EpisodeReader  # noqa: E402
from tactilab.policy.export.untrained import cached_export  # noqa: E402
from tactilab.robot.drivers import panda_connect  # noqa: E402

TOKEN = "hw-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return cached_export(tmp_path_factory.mktemp("export"))[0]


@pytest.fixture
def hardware(tmp_path):
    with hardware_boundary(tmp_path) as toml:
        yield toml


@pytest.fixture
def client(tmp_path, hardware):
    settings = Settings(
        data_dir=tmp_path / "data", robot_backend="real", hardware_config=hardware, viser=False, operator_token=TOKEN
    )
    with TestClient(create_app(settings)) as c:
        yield c


def wait_for(condition, timeout_s: float = 10.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_record_a_kinesthetic_demo_run_a_trial_and_log_its_outcome(client, export_dir):
    state = client.get("/api/robot/state").json()
    assert state["hardware"] == {"backend": "real", "connected": True, "error": None}
    assert state["robot"]["mode"] == "impedance" and state["robot"]["lit"] is None
    panda = FakePanda.instances[-1]

    # The sensors stream to the dashboard as they do in the simulator.
    for sensor in ("gelsight", "evetac", "realsense"):
        with client.websocket_connect(f"/api/stream/sensors/{sensor}") as ws:
            jpeg = ws.receive_bytes()
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
        assert image.shape[:2] == {"gelsight": (120, 160), "evetac": (120, 160), "realsense": (480, 640)}[sensor]

    # A kinesthetic demonstration: teaching mode while recording, the operator labels it at stop.
    r = client.post("/api/demos", json={"dataset": "lab", "coverage_mm": 14, "angle_deg": 10}, headers=AUTH)
    assert r.status_code == 202, r.text
    demo_id = r.json()["id"]
    wait_for(lambda: "teaching_mode(True)" in panda.log, what="teaching mode")
    time.sleep(1.5)
    r = client.post("/api/demos/stop", json={"outcome": "lit"}, headers=AUTH)
    assert r.status_code == 200, r.text
    demo = r.json()
    assert demo["status"] == "complete" and demo["outcome"] == "lit"
    assert panda.log[-2:] == ["teaching_mode(False)", "start_controller"]  # back under impedance
    reader = EpisodeReader(client.app.state.services.demos.episode_path(demo_id))
    duration = float(reader.timestamps("proprio")[-1])
    assert duration > 1.3
    rates = {s: len(reader.timestamps(s)) / duration for s in ("proprio", "gelsight", "evetac", "realsense")}
    assert rates["proprio"] >= 600 and 14 <= rates["gelsight"] <= 20 and 85 <= rates["evetac"] <= 105
    assert 24 <= rates["realsense"] <= 33, rates
    assert reader.read("realsense", "frames", np.array([0])).shape == (1, 480, 640, 3)
    assert reader.attrs["robot_backend"] == "real"

    # A trial on the hardware: the policy's chunks reach the robot's controller.
    r = client.post("/api/policies", json={"export_dir": str(export_dir), "name": "tiny"}, headers=AUTH)
    policy_id = r.json()["id"]
    r = client.post("/api/trials", json={"policy_id": policy_id, "coverage_mm": 14, "angle_deg": 10}, headers=AUTH)
    assert r.status_code == 202, r.text
    trial_id = r.json()["id"]
    controller = panda.controllers[-1]
    before = len(controller.calls)
    wait_for(lambda: client.get("/api/robot/state").json()["activity"]["progress"].get("trial_id") == trial_id)
    time.sleep(1.5)
    assert client.post("/api/trials/stop", headers=AUTH).status_code == 200
    wait_for(lambda: client.get("/api/robot/state").json()["activity"] is None, what="trial end")
    trial = client.get(f"/api/trials/{trial_id}").json()
    assert trial["status"] == "complete" and trial["outcome"] == "unlabelled" and trial["success"] is None
    assert trial["timing"]["inferences"] >= 3
    assert len(controller.calls) - before > 500  # ~1 kHz set_control while the trial ran
    r = client.post(
        f"/api/trials/{trial_id}/outcome", json={"outcome": "success", "note": "lit on the first stroke"}, headers=AUTH
    )
    assert r.status_code == 200 and r.json()["success"] is True
    tallies = [t for t in client.get("/api/tallies").json() if t["policy_id"] == policy_id]
    assert [(t["coverage_mm"], t["angle_deg"], t["n"], t["successes"]) for t in tallies] == [(14, 10, 1, 1)]

    # Campaigns are the simulator's; on hardware the answer is a clear 409.
    r = client.post("/api/campaigns", json={"policy_id": policy_id, "trials_per_pose": 1}, headers=AUTH)
    assert r.status_code == 409 and "simulator" in r.json()["detail"]


def test_estop_during_a_hardware_trial_stops_the_controller(client, export_dir):
    panda = FakePanda.instances[-1]
    policy_id = client.post("/api/policies", json={"export_dir": str(export_dir), "name": "tiny"}, headers=AUTH).json()["id"]
    trial_id = client.post("/api/trials", json={"policy_id": policy_id, "coverage_mm": 7, "angle_deg": 0}, headers=AUTH).json()[
        "id"
    ]
    time.sleep(0.8)
    state = client.post("/api/robot/estop", headers=AUTH).json()
    assert state["estop"]["latched"] and "stop_controller" in panda.log
    wait_for(lambda: client.get("/api/robot/state").json()["activity"] is None, what="trial end")
    assert client.get(f"/api/trials/{trial_id}").json()["status"] == "stopped"
    assert client.get("/api/robot/state").json()["robot"]["mode"] == "stopped"
    r = client.post("/api/demos", json={"dataset": "lab", "coverage_mm": 14, "angle_deg": 10}, headers=AUTH)
    assert r.status_code == 409  # latched until reset
    client.post("/api/robot/reset", headers=AUTH)
    assert client.get("/api/robot/state").json()["robot"]["mode"] == "impedance"


def test_unreachable_robot_is_one_line_and_nothing_is_written(tmp_path, hardware, monkeypatch):
    monkeypatch.setattr(panda_connect, "FCI_COMMAND_PORT", free_port())  # nothing listens there
    settings = Settings(
        data_dir=tmp_path / "data", robot_backend="real", hardware_config=hardware, viser=False, operator_token=TOKEN
    )
    with TestClient(create_app(settings)) as client:
        hw = client.get("/api/robot/state").json()["hardware"]
        assert hw["connected"] is False
        assert hw["error"].startswith("Franka Panda: cannot connect to 127.0.0.1") and "\n" not in hw["error"]
        r = client.post("/api/demos", json={"dataset": "lab", "coverage_mm": 14, "angle_deg": 10}, headers=AUTH)
        assert r.status_code == 503 and r.json()["detail"] == hw["error"]
        assert client.get("/api/demos").json() == []
        assert client.get("/api/robot/state").json()["activity"] is None


def test_bad_hardware_description_fails_at_start_naming_the_key(tmp_path):
    toml = tmp_path / "hardware.toml"
    toml.write_text('[panda]\nrobot_ipp = "172.16.0.2"\n')
    with pytest.raises(ValueError, match="robot_ipp"):
        create_app(Settings(data_dir=tmp_path, robot_backend="real", hardware_config=toml, viser=False))
    with pytest.raises(ValueError, match="unknown robot backend 'rael'"):
        create_app(Settings(data_dir=tmp_path, robot_backend="rael", viser=False))
