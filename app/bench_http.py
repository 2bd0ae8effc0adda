"""Minimal HTTP/1.1 clients for the benches: cheap enough that the load generator does not
steal the CPU the server is measured on (httpx costs several times more per request).

:class:`RawConnection` is one blocking keep-alive connection (timed e-stops, checks);
:class:`HttpPool` asyncio keep-alive connections opened on demand (``bench api``'s open-loop load);
:func:`flood` runs ``connections`` asyncio connections sending one request after another.
"""

from __future__ import annotations

import asyncio
import json
import socket
import time


def request_bytes(method: str, path: str, host: str, body: bytes = b"", headers: dict | None = None) -> bytes:
    lines = [f"{method} {path} HTTP/1.1", f"Host: {host}", f"Content-Length: {len(body)}"]
    lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + body


def _parse_head(head: bytes) -> tuple[int, int, dict]:
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {}
    for line in lines[1:]:
        name, _, value = line.partition(":")
        headers[name.strip().lower()] = value.strip()
    return status, int(headers.get("content-length", 0)), headers


class RawConnection:
    """One blocking keep-alive HTTP connection to ``127.0.0.1:port``."""

    def __init__(self, port: int, timeout_s: float = 30.0):
        self.host = f"127.0.0.1:{port}"
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._buf = b""

    def send(self, method: str, path: str, payload=None, headers: dict | None = None) -> None:
        body = b"" if payload is None else json.dumps(payload).encode()
        hdrs = dict(headers or {}) | ({"Content-Type": "application/json"} if payload is not None else {})
        self.sock.sendall(request_bytes(method, path, self.host, body, hdrs))

    def receive(self) -> tuple[int, dict | list | None, dict]:
        while b"\r\n\r\n" not in self._buf:
            self._recv()
        head, self._buf = self._buf.split(b"\r\n\r\n", 1)
        status, length, headers = _parse_head(head)
        while len(self._buf) < length:
            self._recv()
        body, self._buf = self._buf[:length], self._buf[length:]
        return status, (json.loads(body) if body else None), headers

    def call(self, method: str, path: str, payload=None, headers: dict | None = None):
        self.send(method, path, payload, headers)
        return self.receive()

    def _recv(self) -> None:
        chunk = self.sock.recv(1 << 16)
        if not chunk:
            raise ConnectionError("server closed the connection")
        self._buf += chunk

    def close(self) -> None:
        self.sock.close()


class HttpPool:
    """Keep-alive asyncio connections to ``127.0.0.1:port``; a request takes an idle one or opens
    another, so an open-loop load never waits for a connection of its own making."""

    def __init__(self, port: int):
        self.port = port
        self.host = f"127.0.0.1:{port}"
        self._idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
        self._all: list[asyncio.StreamWriter] = []

    async def call(self, method: str, path: str, payload=None, headers: dict | None = None) -> tuple[int, dict | list | None]:
        """One request; ``(status, decoded JSON body or None)``."""
        if self._idle:
            reader, writer = self._idle.pop()
        else:
            reader, writer = await asyncio.open_connection("127.0.0.1", self.port)
            writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._all.append(writer)
        body = b"" if payload is None else json.dumps(payload).encode()
        hdrs = dict(headers or {}) | ({"Content-Type": "application/json"} if payload is not None else {})
        writer.write(request_bytes(method, path, self.host, body, hdrs))
        head = await reader.readuntil(b"\r\n\r\n")
        status, length, reply_headers = _parse_head(head[:-4])
        data = await reader.readexactly(length)
        if reply_headers.get("connection", "").lower() == "close":
            writer.close()
        else:
            self._idle.append((reader, writer))
        return status, (json.loads(data) if data else None)

    async def warm(self, connections: int, path: str) -> None:
        """Open ``connections`` connections (with one ``GET path`` each) before anything is timed."""
        await asyncio.gather(*(self.call("GET", path) for _ in range(connections)))

    def close(self) -> None:
        for writer in self._all:
            writer.close()


async def _one_connection(port: int, request: bytes, until: float, latencies_ms: list, statuses: dict) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        while time.perf_counter() < until:
            t0 = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            status, length, _ = _parse_head(head[:-4])
            await reader.readexactly(length)
            latencies_ms.append((time.perf_counter() - t0) * 1e3)
            statuses[status] = statuses.get(status, 0) + 1
    finally:
        writer.close()


def flood(port: int, path: str, connections: int, duration_s: float) -> dict:
    """``connections`` connections sending ``GET path`` back to back for ``duration_s``; p50/p99 ms, statuses."""
    request = request_bytes("GET", path, f"127.0.0.1:{port}")
    latencies: list[float] = []
    statuses: dict[int, int] = {}

    async def main() -> None:
        until = time.perf_counter() + duration_s
        await asyncio.gather(
            *(_one_connection(port, request, until, latencies, statuses) for _ in range(connections)), return_exceptions=True
        )

    asyncio.run(main())
    latencies.sort()
    pick = (lambda q: round(latencies[min(len(latencies) - 1, int(q * len(latencies)))], 2)) if latencies else (lambda q: None)
    return {"requests": len(latencies), "p50_ms": pick(0.5), "p99_ms": pick(0.99), "statuses": statuses}
