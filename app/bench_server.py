"""A real ``tactilab serve`` in its own process (own session: a SIGKILL takes its trial workers
with it) for the benches and the fault tests."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_up(base: str, timeout_s: float = 60.0, proc: subprocess.Popen | None = None) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(
                f"server exited with {proc.returncode}: {proc.stderr.read().decode()[-2000:] if proc.stderr else ''}"
            )
        try:
            if httpx.get(f"{base}/api/health", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError("server did not come up")


class ServerProcess:
    """``tactilab serve --no-viser`` on a free loopback port with ``data_dir`` and ``token``."""

    def __init__(self, data_dir: Path, token: str = "bench-token", port: int | None = None, extra_env: dict | None = None):
        self.data_dir = Path(data_dir)
        self.token = token
        self.port = port or free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.headers = {"Authorization": f"Bearer {token}"}
        self.env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", **(extra_env or {})}
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 60.0) -> "ServerProcess":
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tactilab.app.cli",
                "serve",
                "--port",
                str(self.port),
                "--data-dir",
                str(self.data_dir),
                "--token",
                self.token,
                "--no-viser",
            ],
            env=self.env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        wait_up(self.base, timeout_s, self.proc)
        return self

    def kill9(self) -> None:
        """SIGKILL the server and every process of its session (its trial workers), as a crash would."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(30)

    def stop(self, timeout_s: float = 15.0) -> None:
        """A clean shutdown (SIGTERM), SIGKILL if it does not end in ``timeout_s``."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill9()

    def __enter__(self) -> "ServerProcess":
        return self.start()

    def __exit__(self, *_exc) -> None:
        self.stop()


def register_policy(server: ServerProcess, export_dir: str, name: str = "bench") -> int:
    import httpx

    r = httpx.post(f"{server.base}/api/policies", json={"export_dir": str(export_dir), "name": name}, headers=server.headers)
    r.raise_for_status()
    return r.json()["id"]
