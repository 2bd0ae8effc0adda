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
    port = _free_port()
    env = {**os.environ, "TACTILAB_DATA_DIR": str(tmp_path / "data")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tactilab.app.cli", "serve", "--port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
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
        assert response.json() == {"status": "ok", "robot_backend": "sim"}
        backends = httpx.get(f"http://127.0.0.1:{port}/api/robot/backends", timeout=2).json()
        assert "sim" in backends
        assert "not built yet" in httpx.get(f"http://127.0.0.1:{port}/", timeout=2).text
        assert (tmp_path / "data").is_dir()
    finally:
        proc.terminate()
        output, _ = proc.communicate(timeout=10)
    assert "dashboard not built yet" in output
    assert f"127.0.0.1:{port}" in output
