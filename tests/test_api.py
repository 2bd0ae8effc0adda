"""REST API against the real SQLite, the simulated cell and a tiny exported ONNX policy."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tactilab.app.server import create_app
from tactilab.app.settings import Settings
from tactilab.backend.storage.models import TrialRow
from tactilab.policy.export.untrained import cached_export

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return cached_export(tmp_path_factory.mktemp("export"))[0]


@pytest.fixture
def client(tmp_path):
    app = create_app(Settings(data_dir=tmp_path, viser=False, idle_cell=False, operator_token=TOKEN), realtime=False)
    with TestClient(app) as c:
        yield c


def wait_idle(client, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if client.get("/api/robot/state").json()["activity"] is None:
            return
        time.sleep(0.1)
    raise AssertionError("still busy")


def register(client, export_dir) -> int:
    r = client.post("/api/policies", json={"export_dir": str(export_dir), "name": "tiny"}, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_mutations_need_the_token_reads_do_not(client):
    assert client.get("/api/robot/state").status_code == 200
    assert client.get("/api/trials").status_code == 200
    for path, body in [
        ("/api/robot/estop", None),
        ("/api/demos", {"dataset": "d", "coverage_mm": 14, "angle_deg": 0}),
        ("/api/trials/1/outcome", {"outcome": "success"}),
        ("/api/jobs", {"dataset": "d", "sensors": ["gelsight"]}),
    ]:
        assert client.post(path, json=body).status_code == 401, path
        assert client.post(path, json=body, headers={"Authorization": "Bearer wrong"}).status_code == 401, path
    assert client.get("/api/demos").json() == []  # nothing was written


def test_bad_input_is_422_naming_the_field_and_writes_nothing(client, export_dir):
    cases = [
        ("/api/demos", {"dataset": "d", "coverage_mm": 15, "angle_deg": 0}, "coverage_mm"),
        ("/api/demos", {"dataset": "d", "coverage_mm": 14, "angle_deg": 5}, "angle_deg"),
        ("/api/demos", {"dataset": "bad name!", "coverage_mm": 14, "angle_deg": 0}, "dataset"),
        ("/api/jobs", {"dataset": "d", "sensors": []}, "sensors"),
        ("/api/jobs", {"dataset": "d", "sensors": ["lidar"]}, "sensors"),
        ("/api/trials", {"policy_id": 1, "coverage_mm": 14, "angle_deg": 0, "seed": -1}, "seed"),
        ("/api/trials/1/outcome", {"outcome": "great"}, "outcome"),
        ("/api/trials/1/perturbations", {"type": "sound", "duration": 1.0}, "type"),
        ("/api/trials/1/perturbations", {"type": "force", "duration": -1.0}, "duration"),
        ("/api/campaigns", {"policy_id": 1, "trials_per_pose": 0}, "trials_per_pose"),
    ]
    for path, body, field in cases:
        r = client.post(path, json=body, headers=AUTH)
        assert r.status_code == 422, (path, body, r.text)
        assert any(field in d["loc"] for d in r.json()["detail"]), (field, r.json())
    assert client.get("/api/demos").json() == [] and client.get("/api/trials").json() == []


def test_unknown_ids_are_404(client):
    assert client.get("/api/trials/99").status_code == 404
    assert client.get("/api/policies/99").status_code == 404
    assert client.get("/api/jobs/99").status_code == 404
    assert client.get("/api/datasets/nope").status_code == 404
    assert client.post("/api/trials/99/outcome", json={"outcome": "success"}, headers=AUTH).status_code == 404
    assert client.post("/api/trials", json={"policy_id": 99, "coverage_mm": 14, "angle_deg": 0}, headers=AUTH).status_code == 404
    assert client.get("/api/trials").json() == []


def test_record_a_demo_then_conflict_is_409(client):
    r = client.post("/api/demos", json={"dataset": "d1", "coverage_mm": 7, "angle_deg": 20, "seed": 4}, headers=AUTH)
    assert r.status_code == 202, r.text
    demo_id = r.json()["id"]
    busy = client.post("/api/demos", json={"dataset": "d1", "coverage_mm": 7, "angle_deg": 20}, headers=AUTH)
    if busy.status_code == 409:  # the demo may already be over on a fast machine
        assert busy.json()["running"]["kind"] == "recording"
    wait_idle(client)
    demo = client.get(f"/api/demos/{demo_id}").json()
    assert demo["status"] == "complete" and demo["outcome"] in ("lit", "broken", "weak_strike", "missed_strip")
    grid = client.get("/api/datasets/d1").json()["counts_grid"]
    assert grid["7"]["20"] >= 1 and grid["14"]["0"] == 0
    timeline = client.get(f"/api/demos/{demo_id}/timeline").json()
    assert (
        len(timeline["streams"]["gelsight"]) == demo["frame_counts"]["gelsight"] and len(timeline["joint_path"]["q_rad"][0]) == 7
    )
    frame = client.get(f"/api/demos/{demo_id}/frames/realsense/3")
    assert frame.status_code == 200 and frame.content[:2] == b"\xff\xd8"
    assert client.get(f"/api/demos/{demo_id}/frames/realsense/999999").status_code == 404
    r = client.post(f"/api/demos/{demo_id}/discard", headers=AUTH)
    assert r.status_code == 200 and r.json()["status"] == "discarded"
    assert client.get("/api/datasets/d1").json()["counts_grid"]["7"]["20"] == 0


def test_trial_outcome_perturbation_and_tallies(client, export_dir):
    pid = register(client, export_dir)
    r = client.post(
        "/api/trials",
        headers=AUTH,
        json={
            "policy_id": pid,
            "coverage_mm": 14,
            "angle_deg": 10,
            "seed": 2,
            "perturbations": [{"type": "visual", "start": 0.5, "duration": 1.0}],
        },
    )
    assert r.status_code == 202, r.text
    tid = r.json()["id"]
    conflict = client.post("/api/trials", headers=AUTH, json={"policy_id": pid, "coverage_mm": 14, "angle_deg": 10})
    assert conflict.status_code in (202, 409)
    wait_idle(client, 120)
    trial = client.get(f"/api/trials/{tid}").json()
    assert trial["status"] == "complete" and trial["outcome"] is not None and trial["has_artifact"]
    assert trial["timing"]["inferences"] > 0 and trial["timing"]["median_ms"]["total"] > 0
    assert [p["kind"] for p in trial["perturbations"]] == ["visual"] and trial["perturbations"][0]["applied"]
    # Logging from another program: the outcome and a perturbation after the fact.
    r = client.post(f"/api/trials/{tid}/outcome", json={"outcome": "success", "note": "lit on 2nd stroke"}, headers=AUTH)
    assert r.status_code == 200 and r.json()["success"] is True
    r = client.post(
        f"/api/trials/{tid}/perturbations", json={"type": "force", "start": 1.0, "duration": 0.3, "magnitude": 5}, headers=AUTH
    )
    assert r.status_code == 201 and r.json()["applied"] is False
    assert len(client.get(f"/api/trials/{tid}/perturbations").json()) == 2
    tallies = client.get("/api/tallies").json()
    assert tallies == [
        {
            "policy_id": pid,
            "perturbation": None,
            "coverage_mm": 14.0,
            "angle_deg": 10.0,
            "n": 1,
            "successes": 1,
            "rate": 1.0,
            "ci95": [0.2065, 1.0],
        }
    ]  # Wilson 95 % of 1 of 1
    results = client.get("/api/analysis/results").json()
    grid = results["combos"]["realsense+gelsight+evetac"]["grid"]
    assert grid["rates"][1][3] == 1.0  # Middle coverage, +10°
    lam = client.get(f"/api/analysis/responsiveness/{tid}").json()
    assert set(lam["lambda"]) == {"realsense", "gelsight", "evetac"} and len(lam["t_s"]) == trial["timing"]["inferences"]


def test_estop_holds_the_robot_within_one_tick_and_blocks_new_activities(client, export_dir):
    pid = register(client, export_dir)
    services = client.app.state.services
    services.trials.policies.get(str(export_dir))  # loaded, so the trial starts at once
    r = client.post("/api/trials", headers=AUTH, json={"policy_id": pid, "coverage_mm": 21, "angle_deg": 0, "seed": 1})
    tid = r.json()["id"]
    deadline = time.monotonic() + 30
    while (services.runtime.live is None or services.runtime.live.cell.time_s() < 0.5) and time.monotonic() < deadline:
        time.sleep(0.01)
    cell = services.runtime.live.cell
    r = client.post("/api/robot/estop", headers=AUTH)
    assert r.status_code == 200 and r.json()["estop"]["latched"]
    stopped_at = cell.tick
    wait_idle(client)
    assert cell.robot.mode.value == "stopped"
    assert cell.tick - stopped_at <= 1  # the trial ended within one control tick
    held = cell.robot.active_target.copy()
    for _ in range(50):
        cell.step()
    assert np.allclose(cell.robot.active_target, held)  # the target holds
    assert client.get(f"/api/trials/{tid}").json()["status"] == "stopped"
    assert client.post("/api/trials", headers=AUTH, json={"policy_id": pid, "coverage_mm": 21, "angle_deg": 0}).status_code == 409
    assert client.post("/api/robot/reset", headers=AUTH).json()["estop"]["latched"] is False


def test_campaign_runs_in_workers_and_fills_tallies(client, export_dir):
    pid = register(client, export_dir)
    r = client.post(
        "/api/campaigns",
        headers=AUTH,
        json={
            "policy_id": pid,
            "poses": [{"coverage_mm": 7, "angle_deg": 0}, {"coverage_mm": 21, "angle_deg": 30}],
            "trials_per_pose": 2,
            "workers": 2,
            "perturbation": "force",
        },
    )
    assert r.status_code == 202, r.text
    cid = r.json()["id"]
    assert client.post("/api/demos", json={"dataset": "d", "coverage_mm": 14, "angle_deg": 0}, headers=AUTH).status_code == 409
    wait_idle(client, 600)  # 4 trials in nice-19 workers: slow only when the machine is loaded
    campaigns = client.get("/api/campaigns").json()
    assert campaigns[0]["id"] == cid and campaigns[0]["state"] == "complete" and campaigns[0]["trials_done"] == 4
    trials = client.get(f"/api/trials?campaign_id={cid}").json()
    assert len(trials) == 4 and all(t["status"] == "complete" and t["perturbation_kind"] == "force" for t in trials)
    with client.app.state.services.sessions() as session:
        rows = session.query(TrialRow).filter_by(campaign_id=cid).all()
        assert all(r.perturbations and r.perturbations[0].kind == "force" for r in rows)
    tallies = client.get(f"/api/tallies?campaign_id={cid}").json()
    assert sum(t["n"] for t in tallies) == 4 and {t["perturbation"] for t in tallies} == {"force"}
