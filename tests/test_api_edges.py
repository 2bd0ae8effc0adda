"""The API's edges against the real app (SQLite, simulated cell): bounded input, gone things, who gets in.

Each case is a request a tester or a hostile page would send; the reply must be the declared
4xx naming the field (never a 500, never an echo of the input) and nothing may be written.
"""

from __future__ import annotations

import json
import shutil
import time

import pytest
from fastapi.testclient import TestClient

from tactilab.app.server import create_app
from tactilab.app.settings import Settings
from tactilab.backend.storage.models import JobRow
from tactilab.policy.export.untrained import cached_export

TOKEN = "edge-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BASE = "http://127.0.0.1:8765"
"""TestClient's address: loopback with a port, as a browser on this machine would name the server."""
TOO_BIG = 2**63


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return cached_export(tmp_path_factory.mktemp("export"))[0]


def make_client(tmp_path, **settings) -> TestClient:
    app = create_app(Settings(data_dir=tmp_path, viser=False, idle_cell=False, operator_token=TOKEN, **settings), realtime=False)
    return TestClient(app, base_url=BASE, raise_server_exceptions=False)


@pytest.fixture
def client(tmp_path):
    with make_client(tmp_path) as c:
        yield c


def wait_idle(client, timeout_s=60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while client.get("/api/robot/state").json()["activity"] is not None:
        assert time.monotonic() < deadline, "still busy"
        time.sleep(0.1)


def fields_of(reply) -> set[str]:
    return {str(part) for item in reply.json()["detail"] for part in item["loc"]}


def test_integers_beyond_int64_are_422_in_paths_queries_and_bodies(client):
    gets = [
        f"/api/trials/{TOO_BIG}",
        f"/api/policies/{TOO_BIG}",
        f"/api/jobs/{TOO_BIG}",
        f"/api/demos/{TOO_BIG}",
        f"/api/jobs/{TOO_BIG}/metrics",
        f"/api/demos/{TOO_BIG}/timeline",
        f"/api/demos/1/frames/gelsight/{TOO_BIG}",
        f"/api/trials/{TOO_BIG}/perturbations",
        f"/api/analysis/responsiveness/{TOO_BIG}",
        f"/api/analysis/pose-recovery/{TOO_BIG}",
        f"/api/trials?policy_id={TOO_BIG}",
        f"/api/trials?offset={TOO_BIG}",
        f"/api/tallies?campaign_id={TOO_BIG}",
        f"/api/analysis/results?policy_ids=1,{TOO_BIG}",
    ]
    for path in gets:
        r = client.get(path)
        assert r.status_code == 422, (path, r.status_code, r.text)
    posts = [
        (f"/api/trials/{TOO_BIG}/outcome", {"outcome": "success"}, "trial_id"),
        ("/api/trials", {"policy_id": TOO_BIG, "coverage_mm": 14, "angle_deg": 0}, "policy_id"),
        ("/api/trials", {"policy_id": 1, "coverage_mm": 14, "angle_deg": 0, "seed": 2**64}, "seed"),
        ("/api/campaigns", {"policy_id": 1, "seed": 2**64}, "seed"),
        ("/api/jobs", {"dataset": "d", "sensors": ["gelsight"], "seed": 2**64}, "seed"),
        ("/api/demos", {"dataset": "d", "coverage_mm": 14, "angle_deg": 0, "seed": TOO_BIG}, "seed"),
    ]
    for path, body, field in posts:
        r = client.post(path, json=body, headers=AUTH)
        assert r.status_code == 422 and field in fields_of(r), (path, r.text)
    r = client.get("/api/analysis/results?policy_ids=1,%C2%B2")  # a superscript two is a digit to str.isdigit
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "policy_ids"]
    assert client.get("/api/trials").json() == [] and client.get("/api/jobs").json() == []


def test_non_finite_numbers_and_oversized_lists_are_refused(client):
    # json.dumps writes inf as Infinity; 1e309 in the text parses to inf as well.
    raw = '{"type": "force", "start": 1e309, "duration": 1.0}'
    r = client.post("/api/trials/1/perturbations", content=raw, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422 and "start" in fields_of(r), r.text
    r = client.post("/api/campaigns", json={"policy_id": 1, "poses": [{"coverage_mm": 14, "angle_deg": 0}] * 1001}, headers=AUTH)
    assert r.status_code == 422 and "poses" in fields_of(r)
    r = client.post(
        "/api/jobs",
        json={"dataset": "d", "sensors": ["gelsight"], "preset_overrides": {f"f{i}": 1 for i in range(100)}},
        headers=AUTH,
    )
    assert r.status_code == 422 and "preset_overrides" in fields_of(r)
    for overrides in ({"dropout": "abc"}, {"no_such_field": 1}, {"encoder_width": 1.5}):  # would fail in the job
        r = client.post("/api/jobs", json={"dataset": "d", "sensors": ["gelsight"], "preset_overrides": overrides}, headers=AUTH)
        assert r.status_code == 422, (overrides, r.text)


def test_a_422_quotes_only_an_excerpt_of_the_input(client):
    note = "x" * 100_000
    r = client.post("/api/trials/1/outcome", json={"outcome": "success", "note": note}, headers=AUTH)
    assert r.status_code == 422 and "note" in fields_of(r)
    assert len(r.content) < 2000, len(r.content)


def test_bodies_over_the_limit_are_413_before_parsing(tmp_path):
    with make_client(tmp_path) as client:  # the default limit, 1 MiB
        big = json.dumps({"outcome": "success", "note": "y" * (10 * 1024 * 1024)})
        r = client.post("/api/trials/1/outcome", content=big, headers={**AUTH, "Content-Type": "application/json"})
        assert r.status_code == 413 and len(r.content) < 200 and "1048576" in r.json()["detail"]
    with make_client(tmp_path, max_body_bytes=1000) as client:

        def chunks():  # no Content-Length: counted as it arrives
            for _ in range(10):
                yield b"[" + b"1," * 100

        r = client.post("/api/campaigns", content=chunks(), headers={**AUTH, "Content-Type": "application/json"})
        assert r.status_code == 413
        small = client.post("/api/trials/1/outcome", json={"outcome": "success"}, headers=AUTH)
        assert small.status_code == 404  # under the limit the request goes through


def test_unsafe_names_are_refused_and_each_policy_owns_its_export_folder(client, export_dir, tmp_path):
    r = client.post("/api/jobs", json={"dataset": "../../etc", "sensors": ["gelsight"]}, headers=AUTH)
    assert r.status_code == 422 and "dataset" in fields_of(r)
    assert client.get("/api/studies/..").status_code in (404, 422)
    first = client.post("/api/policies", json={"export_dir": str(export_dir), "name": "first"}, headers=AUTH)
    assert first.status_code == 201
    second = client.post("/api/policies", json={"export_dir": str(export_dir), "name": "second"}, headers=AUTH)
    assert second.status_code == 409 and "first" in second.json()["detail"]
    # An export job whose name would leave its folder, or whose folder a policy already uses.
    run_dir = tmp_path / "runs" / "r1"
    run_dir.mkdir(parents=True)
    (run_dir / "best.pt").write_bytes(b"checkpoint")
    with client.app.state.services.sessions() as session, session.begin():
        job = JobRow(kind="train", run_dir=str(run_dir), config={"dataset": "d", "sensors": ["gelsight"], "preset": "cpu"})
        session.add(job)
        session.flush()
        job_id = job.id
    r = client.post(f"/api/jobs/{job_id}/export", json={"name": "../../etc"}, headers=AUTH)
    assert r.status_code == 422 and "name" in fields_of(r)
    in_use = run_dir / "exports" / "live"
    shutil.copytree(export_dir, in_use)
    assert client.post("/api/policies", json={"export_dir": str(in_use), "name": "live"}, headers=AUTH).status_code == 201
    before = sorted(p.name for p in in_use.iterdir())
    r = client.post(f"/api/jobs/{job_id}/export", json={"name": "live"}, headers=AUTH)
    assert r.status_code == 409, r.text
    assert sorted(p.name for p in in_use.iterdir()) == before
    shutil.rmtree(run_dir)
    assert client.post(f"/api/jobs/{job_id}/resume", headers=AUTH).status_code == 410
    assert client.post(f"/api/jobs/{job_id}/cancel", headers=AUTH).status_code == 410


def test_a_discarded_demo_and_deleted_files_are_gone_not_500(client, export_dir, tmp_path):
    r = client.post("/api/demos", json={"dataset": "d1", "coverage_mm": 14, "angle_deg": 10, "seed": 3}, headers=AUTH)
    demo_id = r.json()["id"]
    wait_idle(client)
    assert client.get(f"/api/demos/{demo_id}/timeline").status_code == 200
    assert client.post(f"/api/demos/{demo_id}/discard", headers=AUTH).status_code == 200
    assert client.get(f"/api/demos/{demo_id}/timeline").status_code == 410
    assert client.get(f"/api/demos/{demo_id}/frames/gelsight/0").status_code == 410
    assert client.post(f"/api/demos/{demo_id}/replay", headers=AUTH).status_code == 410
    assert client.get("/api/demos/999/timeline").status_code == 404
    pid = client.post("/api/policies", json={"export_dir": str(export_dir), "name": "tiny"}, headers=AUTH).json()["id"]
    client.app.state.services.trials.policies.get(str(export_dir))
    tid = client.post("/api/trials", json={"policy_id": pid, "coverage_mm": 14, "angle_deg": 10, "seed": 1}, headers=AUTH).json()[
        "id"
    ]
    wait_idle(client, 120)
    trial = client.get(f"/api/trials/{tid}").json()
    assert trial["has_artifact"]
    for npz in (client.app.state.services.settings.data_dir / "trials").glob("*.npz"):
        npz.unlink()
    assert client.get(f"/api/analysis/responsiveness/{tid}").status_code == 410
    # A policy whose export folder was deleted after it was registered: refused before any row.
    doomed = tmp_path / "doomed-export"
    shutil.copytree(export_dir, doomed)
    gone_id = client.post("/api/policies", json={"export_dir": str(doomed), "name": "doomed"}, headers=AUTH).json()["id"]
    shutil.rmtree(doomed)
    pose = {"coverage_mm": 14, "angle_deg": 10}
    assert client.post("/api/trials", json={"policy_id": gone_id, **pose}, headers=AUTH).status_code == 410
    assert (
        client.post(
            "/api/campaigns", json={"policy_id": gone_id, "poses": [pose], "trials_per_pose": 1}, headers=AUTH
        ).status_code
        == 410
    )
    assert client.post(f"/api/analysis/pose-recovery/{gone_id}", headers=AUTH).status_code == 410
    assert len(client.get("/api/trials").json()) == 1 and client.get("/api/campaigns").json() == []


def test_internal_errors_are_500_not_client_errors(client):
    def broken() -> dict:
        return {}["missing"]  # a bug, not a missing resource

    client.app.add_api_route("/api/broken", broken)
    r = client.get("/api/broken")
    assert r.status_code == 500 and "missing" not in r.text


def test_token_only_for_this_servers_loopback_host_and_origin_checked(client):
    page = client.get("/live")
    assert 'name="tactilab-token"' in page.text
    for host in ("attacker.example:8765", "attacker.example", "127.0.0.1:9999", "localhost.attacker.example:8765"):
        assert 'name="tactilab-token"' not in client.get("/live", headers={"Host": host}).text, host
    assert 'name="tactilab-token"' in client.get("/live", headers={"Host": "localhost:8765"}).text
    reset = "/api/robot/reset"
    assert client.post(reset, headers={**AUTH, "Origin": "http://attacker.example"}).status_code == 403
    assert client.post(reset, headers={**AUTH, "Origin": "http://127.0.0.1:9999"}).status_code == 403
    assert client.post(reset, headers={**AUTH, "Origin": "null"}).status_code == 403
    assert client.post(reset, headers={**AUTH, "Origin": BASE}).status_code == 200
    assert client.post(reset, headers=AUTH).status_code == 200  # a script: no Origin, the token decides
    assert client.post(reset, headers={"Origin": BASE}).status_code == 401
    # The e-stop is answered ahead of every check but the token: a stop is never refused for its Origin.
    estop = "/api/robot/estop"
    assert client.post(estop, headers={**AUTH, "Origin": "http://attacker.example"}).status_code == 200
    assert client.post(estop, headers={"Origin": BASE}).status_code == 401
    assert client.post(reset, headers=AUTH).status_code == 200


def test_trusted_origins_setting_admits_another_origin(tmp_path):
    with make_client(tmp_path, trusted_origins=("http://cell-pc.lab:8000",)) as client:
        assert client.post("/api/robot/reset", headers={**AUTH, "Origin": "http://cell-pc.lab:8000"}).status_code == 200
        assert client.post("/api/robot/reset", headers={**AUTH, "Origin": "http://other.lab:8000"}).status_code == 403


def test_openapi_declares_a_typed_reply_and_the_errors_of_every_operation(client):
    spec = client.get("/openapi.json").json()
    untyped, undeclared = [], []
    for path, methods in spec["paths"].items():
        for method, op in methods.items():
            label = f"{method.upper()} {path}"
            success = next(v for k, v in op["responses"].items() if k.startswith("2"))
            content = success.get("content", {})
            schema = content.get("application/json", {}).get("schema")
            if schema in (None, {}) and not ({"image/jpeg", "text/event-stream"} & set(content)):
                untyped.append(label)
            if method == "post" and not {"401", "403", "413"} <= set(op["responses"]):
                undeclared.append(label)
            if "{" in path and not {"404", "422"} <= set(op["responses"]):
                undeclared.append(label)
    assert len(spec["paths"]) >= 35
    assert untyped == [] and undeclared == [], (untyped, undeclared)
