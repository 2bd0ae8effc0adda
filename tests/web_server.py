"""A real tactilab server on loopback in a background thread, for browser tests.

    with running_server(tmp_path) as server:
        page.goto(server.url + "/live")
        server.app.state.services ...

uvicorn serves ``create_app(...)`` on 127.0.0.1 and a free port; the app's lifespan (the
idle cell, the viser view when asked) runs as under ``tactilab serve``. ``realtime=False``:
dashboard recordings run as fast as the CPU allows.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import httpx
import uvicorn
from fastapi import FastAPI

from tactilab.app.server import create_app
from tactilab.app.settings import Settings


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class WebServer:
    url: str
    app: FastAPI
    data_dir: Path

    @property
    def token(self) -> str:
        return self.app.state.operator_token

    @property
    def services(self):
        return self.app.state.services

    def api(self, method: str, path: str, **kwargs) -> httpx.Response:
        """A call with the operator token (for test set-up; the pages use their meta tag)."""
        headers = {"Authorization": f"Bearer {self.token}", **kwargs.pop("headers", {})}
        return httpx.request(method, self.url + path, headers=headers, timeout=kwargs.pop("timeout", 30), **kwargs)


@contextlib.contextmanager
def running_server(
    data_dir: Path,
    viser: bool = False,
    idle_cell: bool = True,
    realtime: bool = False,
    startup_timeout_s: float = 60.0,
    **settings,
) -> Iterator[WebServer]:
    """Serve a fresh app on ``data_dir``; yields a :class:`WebServer` and shuts it down after.
    ``settings``: further :class:`Settings` fields (e.g. ``robot_backend="real"``)."""
    port = free_port()
    settings = Settings(
        data_dir=Path(data_dir),
        host="127.0.0.1",
        port=port,
        viser=viser,
        viser_port=free_port() if viser else 8080,
        idle_cell=idle_cell,
        operator_token=None,
        **settings,
    )
    app = create_app(settings, realtime=realtime)
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="tactilab-test-server", daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + startup_timeout_s
    while not server.started:
        if not thread.is_alive():
            raise RuntimeError("the test server exited during start-up")
        if time.monotonic() > deadline:
            server.should_exit = True
            raise RuntimeError(f"the test server did not start within {startup_timeout_s} s")
        time.sleep(0.05)
    try:
        yield WebServer(url=url, app=app, data_dir=Path(data_dir))
    finally:
        server.should_exit = True
        thread.join(30)
