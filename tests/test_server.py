"""`tactilab serve` starts a real uvicorn server on loopback and answers its API."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import httpx


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_serve_starts_on_loopback_and_reports_health(tmp_path):
    port, viser_port = _free_port(), _free_port()
    env = {**os.environ, "TACTILAB_DATA_DIR": str(tmp_path / "data")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tactilab.app.cli", "serve", "--port", str(port), "--viser-port", str(viser_port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                response = httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1)
                break
            except httpx.TransportError:
                assert proc.poll() is None, proc.stdout.read()
                assert time.monotonic() < deadline, "server did not come up"
                time.sleep(0.2)
        health = response.json()
        assert {k: health[k] for k in ("status", "robot_backend")} == {"status": "ok", "robot_backend": "sim"}
        stop_port = health["stop_port"]  # the stop channel: port + 1 unless that was taken
        assert stop_port and stop_port not in (port, viser_port)
        backends = httpx.get(f"http://127.0.0.1:{port}/api/robot/backends", timeout=2).json()
        assert "sim" in backends
        page = httpx.get(f"http://127.0.0.1:{port}/", timeout=5, follow_redirects=True)
        assert page.status_code == 200 and 'name="tactilab-page" content="live"' in page.text
        assert f'name="tactilab-viser-port" content="{viser_port}"' in page.text  # the 3D view runs
        assert httpx.get(f"http://127.0.0.1:{viser_port}/", timeout=5).status_code == 200
        assert (tmp_path / "data" / "tactilab.db").is_file() and (tmp_path / "data" / "operator_token").is_file()
    finally:
        proc.terminate()
        output, _ = proc.communicate(timeout=10)
    assert f"dashboard http://127.0.0.1:{port}/live" in output
    assert f"127.0.0.1:{port}" in output
    assert f"e-stop channel http://127.0.0.1:{stop_port}/api/robot/estop" in output
