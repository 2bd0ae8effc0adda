"""The stop channel (``app/stop_channel.py``) on real servers: uvicorn in a thread for the request
rules, a ``tactilab serve`` process for the latch across ``kill -9``."""

from __future__ import annotations

import socket
import time

import httpx
import pytest
from web_server import running_server

from tactilab.app.bench_http import RawConnection
from tactilab.app.bench_server import ServerProcess
from tactilab.app.stop_channel import MAX_CONNECTIONS, MAX_HEAD_BYTES
from tactilab.backend.cell.latch import LatchFile


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("stop") / "data", idle_cell=False) as s:
        yield s


@pytest.fixture(autouse=True)
def released(server):
    server.services.runtime.reset()
    yield
    server.services.runtime.reset()


def stop_port(server) -> int:
    return httpx.get(server.url + "/api/health").json()["stop_port"]


def raw(port: int, head: str, body: bytes = b"") -> tuple[int, dict, bytes]:
    """Send one request as written (no header added); status, headers, body of the reply."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(head.encode("latin-1") + b"\r\n\r\n" + body)
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
        head_bytes, _, rest = data.partition(b"\r\n\r\n")
        lines = head_bytes.decode("latin-1").split("\r\n")
        headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
        while len(rest) < int(headers.get("content-length", 0)):
            rest += sock.recv(65536)
        return int(lines[0].split()[1]), headers, rest


def estop_head(port: int, token: str | None, *extra: str, host: str | None = None) -> str:
    lines = ["POST /api/robot/estop HTTP/1.1", f"Host: {host or f'127.0.0.1:{port}'}", "Content-Length: 0"]
    if token is not None:
        lines.append(f"Authorization: Bearer {token}")
    return "\r\n".join([*lines, *extra])


def test_health_and_pages_name_the_stop_port(server):
    port = stop_port(server)
    assert port and port != int(server.url.rsplit(":", 1)[1])
    assert f'<meta name="tactilab-stop-port" content="{port}">' in httpx.get(server.url + "/live").text


def test_estop_on_the_stop_channel_latches_in_memory_and_on_disk(server):
    port = stop_port(server)
    conn = RawConnection(port)
    status, body, headers = conn.call("POST", "/api/robot/estop", headers={"Authorization": f"Bearer {server.token}"})
    assert status == 200 and body["estop"]["latched"] and body["estop"]["reason"] == "operator e-stop"
    assert headers["connection"] == "keep-alive" and "access-control-allow-origin" not in headers
    assert server.services.runtime.estopped
    assert LatchFile.in_data_dir(server.data_dir).read()["reason"] == "operator e-stop"
    assert httpx.get(server.url + "/api/robot/state").json()["estop"]["latched"]
    # the same connection serves the next e-stop (kept alive), a body of {} is read and ignored
    status, body, _ = conn.call("POST", "/api/robot/estop", {}, headers={"Authorization": f"Bearer {server.token}"})
    assert status == 200 and body["estop"]["count"] >= 2
    conn.close()


@pytest.mark.parametrize("token", [None, "wrong-token"])
def test_without_the_operator_token_401_and_nothing_latched(server, token):
    status, headers, body = raw(stop_port(server), estop_head(stop_port(server), token))
    assert status == 401 and headers["www-authenticate"] == "Bearer" and b"operator token" in body
    assert not server.services.runtime.estopped


def test_a_foreign_origin_is_refused_the_dashboards_origin_is_granted(server):
    port = stop_port(server)
    status, _, body = raw(port, estop_head(port, server.token, "Origin: http://attacker.example"))
    assert status == 403 and b"cross-origin" in body and not server.services.runtime.estopped
    status, _, _ = raw(port, estop_head(port, server.token, "Origin: null"))
    assert status == 403 and not server.services.runtime.estopped
    preflight = "\r\n".join(
        ["OPTIONS /api/robot/estop HTTP/1.1", f"Host: 127.0.0.1:{port}", "Access-Control-Request-Method: POST"]
    )
    status, _, _ = raw(port, preflight + "\r\nOrigin: http://attacker.example")
    assert status == 403

    status, headers, _ = raw(port, preflight + f"\r\nOrigin: {server.url}\r\nAccess-Control-Request-Headers: authorization")
    assert status == 204 and headers["access-control-allow-origin"] == server.url
    assert "authorization" in headers["access-control-allow-headers"] and headers["access-control-allow-methods"] == "POST"
    status, headers, _ = raw(port, estop_head(port, server.token, f"Origin: {server.url}"))
    assert status == 200 and headers["access-control-allow-origin"] == server.url and server.services.runtime.estopped


def test_a_host_that_is_not_this_loopback_port_is_refused(server):
    port = stop_port(server)
    for host in ("attacker.example", f"attacker.example:{port}", "127.0.0.1:1"):
        status, _, body = raw(port, estop_head(port, server.token, host=host))
        assert status == 403 and b"Host" in body, host
    assert not server.services.runtime.estopped
    assert raw(port, estop_head(port, server.token, host=f"localhost:{port}"))[0] == 200


def test_oversized_head_or_body_and_malformed_requests_are_refused_and_closed(server):
    port = stop_port(server)
    status, headers, _ = raw(port, estop_head(port, server.token, "X-Pad: " + "a" * MAX_HEAD_BYTES))
    assert status == 431 and headers["connection"] == "close"
    head = estop_head(port, server.token).replace("Content-Length: 0", "Content-Length: 5000")
    assert raw(port, head, b"x" * 5000)[0] == 413
    head = estop_head(port, server.token).replace("Content-Length: 0", "Transfer-Encoding: chunked")
    assert raw(port, head, b"0\r\n\r\n")[0] == 400
    assert raw(port, "GARBAGE")[0] == 400
    assert not server.services.runtime.estopped
    assert raw(port, f"GET /api/robot/estop HTTP/1.1\r\nHost: 127.0.0.1:{port}")[0] == 405
    assert raw(port, f"POST /api/robot/reset HTTP/1.1\r\nHost: 127.0.0.1:{port}")[0] == 404  # an e-stop only
    # a head that never ends is dropped without ever blocking the channel
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(b"POST /api/robot/estop HTTP/1.1\r\n" + b"X: " + b"y" * (MAX_HEAD_BYTES + 10))
        assert b"431" in sock.recv(65536).split(b"\r\n")[0]


def test_idle_connections_cannot_lock_the_estop_out(server):
    port = stop_port(server)
    idle = [socket.create_connection(("127.0.0.1", port), timeout=10) for _ in range(MAX_CONNECTIONS + 4)]
    try:
        time.sleep(0.2)
        status, _, _ = raw(port, estop_head(port, server.token))
        assert status == 200 and server.services.runtime.estopped
    finally:
        for sock in idle:
            sock.close()


def test_estop_on_the_stop_channel_survives_kill9_and_restart(tmp_path):
    server = ServerProcess(tmp_path / "data", "test-token").start()
    try:
        port = httpx.get(f"{server.base}/api/health").json()["stop_port"]
        assert port == server.port + 1 or port  # port + 1 unless it was taken
        conn = RawConnection(port)
        status, body, _ = conn.call("POST", "/api/robot/estop", headers=server.headers)
        assert status == 200 and body["estop"]["latched"]
        conn.close()
        server.kill9()
        server.start()
        estop = httpx.get(f"{server.base}/api/robot/state").json()["estop"]
        assert estop["latched"] and estop["restored"] and "before a restart" in estop["reason"]
        r = httpx.post(f"{server.base}/api/robot/reset", headers=server.headers)
        assert r.json()["estop"]["latched"] is False
    finally:
        server.stop()


def test_bench_faults_flood_times_the_stop_channel_and_the_api_port(tmp_path):
    from tactilab.app.faults_bench import measure_flood

    with ServerProcess(tmp_path / "data", "test-token") as server:
        out = measure_flood(server, connections=8, flood_s=2.0, estops=3)
        assert httpx.get(f"{server.base}/api/robot/state").json()["estop"]["latched"] is False  # each one reset
    assert out["estop_p99_ms_flood"] > 0 and out["estop_p99_ms_flood_api_port"] > 0
    assert out["flood_requests"] > 0 and set(out["flood_statuses"]) == {200}


def test_a_failing_estop_is_answered_500_and_the_channel_keeps_serving(server):
    from tactilab.backend.views.live_sources import LiveSource

    class BrokenDriver(LiveSource):
        def state(self):
            return None

        def estop(self, reason):
            raise RuntimeError("driver gone")

    port = stop_port(server)
    server.services.runtime.show(BrokenDriver())
    try:
        status, _, body = raw(port, estop_head(port, server.token))
        assert status == 500 and b"driver gone" in body
        assert server.services.runtime.estopped  # the driver failed, the latch holds all the same
    finally:
        server.services.runtime.show(None)
    assert raw(port, estop_head(port, server.token))[0] == 200 and server.services.runtime.estopped
