"""Faults on a real server process: kill -9 mid-campaign and restart (interrupted, resumed), the
e-stop latch across a restart, an e-stop at the start of a big campaign, concurrent verdicts
with load shedding."""

from __future__ import annotations

import asyncio
import time

import httpx
import pytest
from fastapi.testclient import TestClient

from tactilab.app.bench_server import ServerProcess, register_policy
from tactilab.app.faults_restart import kill_mid_campaign, post_outcomes, running_rows, wait_for
from tactilab.app.server import create_app
from tactilab.app.settings import Settings
from tactilab.backend.cell.latch import LatchFile
from tactilab.policy.export.untrained import cached_export

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
TWO_POSES = [{"coverage_mm": 7, "angle_deg": 0}, {"coverage_mm": 21, "angle_deg": 30}]


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return str(cached_export(tmp_path_factory.mktemp("export"))[0])


def campaign_trials(server: ServerProcess, campaign_id: int) -> list[dict]:
    return httpx.get(f"{server.base}/api/trials", params={"campaign_id": campaign_id}).json()


def campaign(server: ServerProcess, campaign_id: int) -> dict:
    return next(c for c in httpx.get(f"{server.base}/api/campaigns").json() if c["id"] == campaign_id)


def test_kill9_mid_campaign_interrupts_it_resume_runs_only_missing_trials_and_the_latch_survives(tmp_path, export_dir):
    server = ServerProcess(tmp_path / "data", TOKEN).start()
    try:
        policy_id = register_policy(server, export_dir)
        cid = kill_mid_campaign(server, policy_id, trials_per_pose=1)  # the 18 thesis poses once
        server.start()
        assert running_rows(server) == {"campaigns": 0, "trials": 0, "recordings": 0}
        before = campaign_trials(server, cid)
        kept = {t["id"] for t in before if t["status"] == "complete"}
        assert kept and {t["status"] for t in before} == {"complete", "interrupted"}
        info = campaign(server, cid)
        assert info["state"] == "interrupted" and info["resumable"] and info["trials_complete"] == len(kept)

        r = httpx.post(f"{server.base}/api/campaigns/{cid}/resume", headers=server.headers)
        assert r.status_code == 202 and r.json()["missing"] == 18 - len(kept)
        wait_for(lambda: len(campaign_trials(server, cid)) > len(before), 30, "the resumed campaign's first trial")
        httpx.post(f"{server.base}/api/campaigns/cancel", headers=server.headers)  # the first slots are enough to see
        wait_for(lambda: campaign(server, cid)["state"] != "running", 30, "the resumed campaign to end")
        after = campaign_trials(server, cid)
        assert {t["id"] for t in after if t["status"] == "complete"} >= kept  # finished trials are kept
        new = [t for t in after if t["id"] not in {b["id"] for b in before}]
        kept_slots = {(t["coverage_mm"], t["angle_deg"], t["seed"]) for t in before if t["status"] == "complete"}
        assert new and not {(t["coverage_mm"], t["angle_deg"], t["seed"]) for t in new} & kept_slots  # only missing slots ran
        assert campaign(server, cid)["state"] == "cancelled"

        done = next(t for t in after if t["status"] == "complete")
        url = f"{server.base}/api/trials/{done['id']}/perturbations"
        r = httpx.post(url, headers=server.headers, json={"type": "force", "duration": 0.2, "magnitude": 5})
        assert r.status_code == 422 and "start" in r.text and "ended" in r.text  # a finished trial has no "now"
        r = httpx.post(url, headers=server.headers, json={"type": "force", "start": 0.5, "duration": 0.2, "magnitude": 5})
        assert r.status_code == 201 and r.json()["start_s"] == 0.5

        assert httpx.post(f"{server.base}/api/robot/estop").status_code == 401  # the stop path checks the token too
        assert httpx.post(f"{server.base}/api/robot/estop", headers=server.headers).json()["estop"]["latched"]
        server.kill9()
        server.start()
        estop = httpx.get(f"{server.base}/api/robot/state").json()["estop"]
        assert estop["latched"] and estop["restored"] and "before a restart" in estop["reason"]
        assert httpx.post(f"{server.base}/api/campaigns/{cid}/resume", headers=server.headers).status_code == 409
        assert httpx.post(f"{server.base}/api/robot/reset", headers=server.headers).json()["estop"]["latched"] is False
        assert not LatchFile.in_data_dir(tmp_path / "data").read()  # reset is persisted too
    finally:
        server.stop()
    wal = tmp_path / "data" / "tactilab.db-wal"
    assert not wal.exists() or wal.stat().st_size == 0  # a clean shutdown truncates the WAL


def test_estop_at_the_start_of_a_big_campaign_ends_it_and_limits_are_refused(tmp_path, export_dir):
    app = create_app(Settings(data_dir=tmp_path, viser=False, idle_cell=False, operator_token=TOKEN), realtime=False)
    with TestClient(app) as client:
        pid = client.post("/api/policies", json={"export_dir": export_dir, "name": "tiny"}, headers=AUTH).json()["id"]
        r = client.post("/api/campaigns", headers=AUTH, json={"policy_id": pid, "poses": TWO_POSES * 501, "trials_per_pose": 1})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "poses"] and "at most 1000" in r.text
        r = client.post("/api/campaigns", headers=AUTH, json={"policy_id": pid, "poses": TWO_POSES * 100, "trials_per_pose": 600})
        assert r.status_code == 422 and "poses × trials_per_pose: at most 100000" in r.text
        assert client.get("/api/campaigns").json() == []  # refused before anything was written
        r = client.post("/api/campaigns", headers=AUTH, json={"policy_id": pid, "trials_per_pose": 200, "workers": 2})
        assert r.status_code == 202
        cid = r.json()["id"]
        time.sleep(0.05)
        t0 = time.monotonic()
        assert client.post("/api/robot/estop", headers=AUTH).json()["estop"]["latched"]
        while client.get("/api/robot/state").json()["activity"] is not None:
            assert time.monotonic() - t0 < 10, "the campaign did not end after the e-stop"
            time.sleep(0.005)
        trials = client.get("/api/trials", params={"campaign_id": cid, "limit": 5000}).json()
        assert len(trials) <= 4 and all(t["status"] != "running" for t in trials)  # 3,600 planned, a window created
        info = client.get("/api/campaigns").json()[0]
        assert info["state"] == "stopped" and info["trials_planned"] == 3600 and info["resumable"]
        assert client.post(f"/api/campaigns/{cid}/resume", headers=AUTH).status_code == 409  # still latched


def test_every_acknowledged_verdict_is_in_the_outcome_log_and_overload_is_shed(tmp_path, export_dir):
    from tactilab.backend.storage.db import default_database_url, init_db
    from tactilab.backend.storage.models import PolicyRow
    from tactilab.backend.trials import store

    data = tmp_path / "data"
    data.mkdir()
    sessions = init_db(default_database_url(data))
    with sessions() as session, session.begin():
        session.add(PolicyRow(name="tiny", sensors=["gelsight"], preset="tiny", export_dir=export_dir))
    trial_ids = [store.create_trial(sessions, 1, 14.0, 0.0, seed) for seed in range(5)]
    for tid in trial_ids:
        store.fail_trial(sessions, tid, "made by the test")
    server = ServerProcess(data, TOKEN, extra_env={"TACTILAB_MAX_IN_FLIGHT": "4"}).start()
    try:
        result = asyncio.run(post_outcomes(server, trial_ids, posts=300, concurrency=64))
        assert result["lost_outcomes"] == 0 and result["outcome_posts_acknowledged"] == 300
        assert result["effective_outcome_not_latest"] == 0
        assert result["outcome_posts_shed_and_retried"] > 0  # 64 at once against a limit of 4: answered 503, not queued
        log = httpx.get(f"{server.base}/api/trials/{trial_ids[0]}/outcomes").json()
        assert len(log) == 60 and {"at", "outcome", "note", "source"} <= set(log[0])
        assert httpx.get(f"{server.base}/api/trials/999999/outcomes").status_code == 404
    finally:
        server.stop()
