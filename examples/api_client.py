"""Drive the dashboard's REST API from another program: record a demo, run a trial, log the outcome.

    python examples/api_client.py [--data-dir DIR]

Starts ``tactilab serve`` on a free loopback port (its own data folder, no 3D view), then
uses only HTTP — what a lab script that logs outcomes or perturbations would do.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_idle(api: httpx.Client) -> None:
    while api.get("/api/robot/state").json()["activity"] is not None:
        time.sleep(0.2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=None)
    args = parser.parse_args()
    data_dir = args.data_dir or tempfile.mkdtemp(prefix="tactilab-api-")
    from tactilab.policy.export.untrained import cached_export

    export_dir = cached_export(f"{data_dir}/export")[0]
    port, token = free_port(), "example-token"
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tactilab.app.cli",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            data_dir,
            "--token",
            token,
            "--no-viser",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        api = httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {token}"}, timeout=30)
        for _ in range(300):
            try:
                api.get("/api/health")
                break
            except httpx.TransportError:
                time.sleep(0.1)
        demo = api.post("/api/demos", json={"dataset": "example", "coverage_mm": 14, "angle_deg": 10}).json()
        wait_idle(api)
        demo_id = demo["id"]
        print(f"demo {demo_id}: {api.get(f'/api/demos/{demo_id}').json()['outcome']}")
        print("grid row 14 mm:", api.get("/api/datasets/example").json()["counts_grid"]["14"])
        policy = api.post("/api/policies", json={"export_dir": str(export_dir), "name": "tiny"}).json()
        trial = api.post("/api/trials", json={"policy_id": policy["id"], "coverage_mm": 14, "angle_deg": 10, "seed": 3}).json()
        trial_id = trial["id"]
        api.post(f"/api/trials/{trial_id}/perturbations", json={"type": "visual", "duration": 1.0})
        wait_idle(api)
        print(f"trial {trial_id}: automatic outcome {api.get(f'/api/trials/{trial_id}').json()['outcome']}")
        api.post(f"/api/trials/{trial_id}/outcome", json={"outcome": "weak_strike", "note": "logged by a script"})
        print("tallies:", api.get("/api/tallies").json())
    finally:
        server.terminate()
        server.wait(20)


if __name__ == "__main__":
    main()
