"""The stop channel: ``POST /api/robot/estop`` on a loopback port of its own, served by one thread.

Why a second listener: the API's event loop serves every connection in turn. With 64
connections each holding a request, one loop cycle costs ~64 × 0.3 ms on a 2-core machine,
and an e-stop arriving on the API port waits about one cycle to be read and another for its
task — 30–50 ms however short the stop path behind it is (``app/stop_path.py``). Here a
thread of its own waits in ``select`` on nothing but the stop channel's sockets, so the
e-stop is read as soon as the thread holds the GIL, which ``serve`` hands over every
:data:`SWITCH_INTERVAL_S` at the latest.

The thread answers one route and nothing else; everything a client can send is bounded:

- ``POST /api/robot/estop``: ``Host`` must name a loopback address with this port (DNS
  rebinding), ``Origin``, when a browser sends one, the dashboard's origin (403 otherwise),
  then the operator token (401). Then :meth:`CellSupervisor.latch` — robot to ``STOPPED``,
  latch in memory, latch record written (one in-place write) — and only then the reply: 200 with the
  status JSON; the activity ends on a thread of its own afterwards.
- ``OPTIONS`` (the CORS preflight of the dashboard's ``fetch``): granted to the dashboard's
  origins only.
- a request head of at most :data:`MAX_HEAD_BYTES` (431 beyond), a body of at most
  :data:`MAX_BODY_BYTES` (413 beyond; an e-stop has none), no chunked bodies (400).
- at most :data:`MAX_CONNECTIONS` connections; one more evicts the least recently active
  one instead of being refused, so idle connections cannot lock the e-stop out. A head
  must arrive within :data:`HEAD_TIMEOUT_S`, a kept-alive connection idles at most
  :data:`IDLE_TIMEOUT_S`.

Replies are small and sent without blocking; a client that does not read them loses its
connection rather than holding the thread.
"""

from __future__ import annotations

import errno
import json
import logging
import secrets
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

from tactilab.app.security import host_names_loopback, origin_names_server
from tactilab.app.stop_path import ESTOP_PATH

log = logging.getLogger(__name__)

MAX_HEAD_BYTES = 8 * 1024
"""Largest request line + headers in bytes (browsers send ~1 KiB)."""
MAX_BODY_BYTES = 1024
"""Largest body read and discarded (an e-stop carries none; a client may send ``{}``)."""
MAX_CONNECTIONS = 16
"""Open connections at once (a few browser tabs and scripts); one more evicts the least recently active."""
HEAD_TIMEOUT_S = 5.0
"""Seconds from a request's first byte to the end of its head (slow-header clients are dropped)."""
IDLE_TIMEOUT_S = 60.0
"""Seconds a kept-alive connection may wait for its next request."""
PREFLIGHT_MAX_AGE_S = 7200
"""How long a browser may reuse a granted preflight (Chromium's cap), so a press costs one round trip."""
SWITCH_INTERVAL_S = 0.001
"""``sys.setswitchinterval`` of ``tactilab serve`` (Python's default 5 ms): how long the stop
thread waits at most for the GIL while the event loop runs Python code, once per blocking call
it makes (select, recv, the latch file, send)."""

_REASONS = {200: "OK", 204: "No Content", 400: "Bad Request", 401: "Unauthorized", 403: "Forbidden", 404: "Not Found"}
_REASONS |= {
    405: "Method Not Allowed",
    413: "Content Too Large",
    431: "Request Header Fields Too Large",
    500: "Internal Server Error",
}


@dataclass
class _Conn:
    sock: socket.socket
    buf: bytearray = field(default_factory=bytearray)
    last_active: float = field(default_factory=time.monotonic)
    head_started: float | None = None
    """When the first byte of the request now being read arrived (None between requests)."""


@dataclass
class _Request:
    method: str
    path: str
    headers: dict[str, str]
    body_length: int


class _Refused(Exception):
    """A request answered with ``status`` and the connection closed (malformed, oversized)."""

    def __init__(self, status: int, detail: str):
        super().__init__(detail)
        self.status = status


def parse_head(head: bytes) -> _Request:
    """Request line and headers (without the blank line) → :class:`_Request`; :class:`_Refused` if malformed."""
    try:
        lines = head.decode("latin-1").split("\r\n")
        method, target, version = lines[0].split(" ")
    except ValueError:
        raise _Refused(400, "malformed request line") from None
    if version not in ("HTTP/1.1", "HTTP/1.0"):
        raise _Refused(400, "HTTP/1.x only")
    headers: dict[str, str] = {}
    for line in lines[1:]:
        name, sep, value = line.partition(":")
        if not sep or not name or name != name.strip():
            raise _Refused(400, "malformed header line")
        headers.setdefault(name.lower(), value.strip())  # the first of repeated headers counts
    if "transfer-encoding" in headers:
        raise _Refused(400, "chunked bodies are not accepted here (an e-stop has no body)")
    try:
        length = int(headers.get("content-length", "0"))
    except ValueError:
        raise _Refused(400, "bad Content-Length") from None
    if length < 0:
        raise _Refused(400, "bad Content-Length")
    if length > MAX_BODY_BYTES:
        raise _Refused(413, f"an e-stop carries no body (at most {MAX_BODY_BYTES} bytes are read)")
    return _Request(method, target.split("?", 1)[0], headers, length)


def _response(status: int, payload: dict | None, headers: dict[str, str], close: bool) -> bytes:
    body = b"" if payload is None else json.dumps(payload, default=float).encode()
    lines = [f"HTTP/1.1 {status} {_REASONS.get(status, 'Error')}", f"Content-Length: {len(body)}", "Cache-Control: no-store"]
    if payload is not None:
        lines.append("Content-Type: application/json")
    lines += [f"{k}: {v}" for k, v in headers.items()]
    lines.append("Connection: close" if close else "Connection: keep-alive")
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body


class StopChannel:
    """The stop channel's listener thread (module docstring).

    ``runtime``: the :class:`CellSupervisor` to latch; ``token``: the operator token;
    ``settings``: for the Origin rule (trusted origins, the bound host); ``api_port``: the
    API's port, whose pages (the dashboard's origin) may send the e-stop here.
    """

    def __init__(self, runtime, token: str, settings, api_port: int | None, host: str = "127.0.0.1"):
        self.runtime = runtime
        self.token = token.encode()
        self.settings = settings
        self.api_port = api_port
        self.host = host
        self.port: int | None = None
        self.served = 0
        """E-stops latched through this channel since start (read by tests)."""
        self._listener: socket.socket | None = None
        self._selector = selectors.DefaultSelector()
        self._conns: dict[socket.socket, _Conn] = {}
        self._wake_r, self._wake_w = socket.socketpair()
        self._closing = False
        self._thread: threading.Thread | None = None
        self._to_end = None
        """The activity the last e-stop interrupted, ended once its reply is sent."""

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self, port: int = 0, fallback_to_any: bool = False) -> int:
        """Bind ``host:port`` (0: any free port; ``fallback_to_any``: any free port if ``port`` is taken),
        start the thread; returns the bound port."""
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        listener = socket.socket(family, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self.host, port))
        except OSError as exc:
            if not (fallback_to_any and exc.errno == errno.EADDRINUSE):
                listener.close()
                raise
            listener.bind((self.host, 0))
        listener.listen(64)
        listener.setblocking(False)
        self._listener = listener
        self.port = listener.getsockname()[1]
        self._selector.register(listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._run, name="stop-channel", daemon=True)
        self._thread.start()
        return self.port

    def close(self) -> None:
        """Stop the thread and close every socket."""
        self._closing = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(5.0)
        for sock in list(self._conns):
            self._drop(sock)
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._selector.close()

    # --- the thread --------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._closing:
            for key, _mask in self._selector.select(timeout=1.0):
                if key.data == "wake":
                    return
                try:
                    if key.data is None:
                        self._accept()
                    else:
                        self._readable(key.data)
                except Exception:  # the thread must outlive any one request: report it, drop that connection
                    log.exception("stop channel: request failed")
                    if key.data is not None:
                        self._drop(key.data.sock)
            self._sweep(time.monotonic())

    def _accept(self) -> None:
        while True:
            try:
                sock, _addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # out of file descriptors and the like: the listener stays, retry on the next event
                return
            if len(self._conns) >= MAX_CONNECTIONS:
                self._drop(min(self._conns.values(), key=lambda c: c.last_active).sock)
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = _Conn(sock)
            self._conns[sock] = conn
            self._selector.register(sock, selectors.EVENT_READ, conn)

    def _sweep(self, now: float) -> None:
        """Drop connections whose head is overdue or that idled too long."""
        for conn in list(self._conns.values()):
            overdue = conn.head_started is not None and now - conn.head_started > HEAD_TIMEOUT_S
            if overdue or now - conn.last_active > IDLE_TIMEOUT_S:
                self._drop(conn.sock)

    def _drop(self, sock: socket.socket) -> None:
        if self._conns.pop(sock, None) is not None:
            try:
                self._selector.unregister(sock)
            except (KeyError, ValueError):
                pass
        sock.close()

    def _readable(self, conn: _Conn) -> None:
        try:
            chunk = conn.sock.recv(MAX_HEAD_BYTES + MAX_BODY_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(conn.sock)
            return
        now = time.monotonic()
        conn.last_active = now
        if not conn.buf:
            conn.head_started = now
        conn.buf += chunk
        try:
            while self._next_request(conn):
                pass
        except _Refused as exc:
            self._send(conn, _response(exc.status, {"detail": str(exc)}, {}, close=True), close=True)

    def _next_request(self, conn: _Conn) -> bool:
        """Serve the request at the head of ``conn.buf`` if it is complete; True if one was served."""
        end = conn.buf.find(b"\r\n\r\n")
        if end < 0:
            if len(conn.buf) > MAX_HEAD_BYTES:
                raise _Refused(431, f"request head over {MAX_HEAD_BYTES} bytes")
            return False
        if end > MAX_HEAD_BYTES:
            raise _Refused(431, f"request head over {MAX_HEAD_BYTES} bytes")
        request = parse_head(bytes(conn.buf[:end]))
        total = end + 4 + request.body_length
        if len(conn.buf) < total:
            return False  # the (small) body is still coming
        del conn.buf[:total]
        conn.head_started = time.monotonic() if conn.buf else None
        close = request.headers.get("connection", "").lower() == "close"
        try:
            status, payload, headers = self.answer(request)
        except Exception as exc:  # e.g. a driver raising in estop(): say so, keep serving
            log.exception("stop channel: e-stop failed")
            status, payload, headers = 500, {"detail": f"e-stop failed: {type(exc).__name__}: {exc}"}, {}
        kept = self._send(conn, _response(status, payload, headers, close), close) and not close
        if status == 200:  # after the reply: ending a recording joins threads and writes the database
            self.runtime.end_activity_soon(self._to_end)
        return kept

    def _send(self, conn: _Conn, data: bytes, close: bool) -> bool:
        """Send a reply without blocking; a client whose buffer is full loses the connection. True if kept."""
        try:
            sent = conn.sock.send(data)
        except OSError:
            sent = -1
        if close or sent != len(data):
            self._drop(conn.sock)
            return False
        return True

    # --- the route ---------------------------------------------------------------------------
    def answer(self, request: _Request) -> tuple[int, dict | None, dict[str, str]]:
        """``(status, JSON payload, extra headers)`` of one request (module docstring)."""
        if request.path != ESTOP_PATH:
            return 404, {"detail": f"the stop channel serves {ESTOP_PATH} only"}, {}
        origin = request.headers.get("origin")
        if request.method == "OPTIONS":
            return self._preflight(origin, request.headers.get("access-control-request-method"))
        if request.method != "POST":
            return 405, {"detail": "POST the e-stop"}, {"Allow": "POST, OPTIONS"}
        if not host_names_loopback(request.headers.get("host", ""), self.port):
            return 403, {"detail": f"Host must name this machine's loopback address with port {self.port}"}, {}
        if not origin_names_server(origin, self.settings, self.api_port):
            return 403, {"detail": "cross-origin request refused: open the dashboard from this server"}, {}
        cors = {"Access-Control-Allow-Origin": origin, "Vary": "Origin"} if origin is not None else {}
        if not self._token_ok(request.headers.get("authorization", "")):
            detail = {"detail": "operator token required: Authorization: Bearer <token>"}
            return 401, detail, cors | {"WWW-Authenticate": "Bearer"}
        self._to_end = self.runtime.latch("operator e-stop")
        self.served += 1
        return 200, self.runtime.status(), cors

    def _preflight(self, origin: str | None, method: str | None) -> tuple[int, dict | None, dict[str, str]]:
        if origin is None or method != "POST" or not origin_names_server(origin, self.settings, self.api_port):
            return 403, {"detail": "preflight refused: only the dashboard may POST the e-stop here"}, {}
        return (
            204,
            None,
            {
                "Access-Control-Allow-Origin": origin,
                "Access-Control-Allow-Methods": "POST",
                "Access-Control-Allow-Headers": "authorization, content-type",
                "Access-Control-Max-Age": str(PREFLIGHT_MAX_AGE_S),
                "Vary": "Origin",
            },
        )

    def _token_ok(self, authorization: str) -> bool:
        scheme, _, token = authorization.partition(" ")
        return scheme.lower() == "bearer" and secrets.compare_digest(token.strip().encode(), self.token)


def stop_host(api_host: str) -> str:
    """Where the stop channel binds: the API's own address when it is a loopback one, else 127.0.0.1."""
    host = api_host.strip("[]").lower()
    if host == "localhost":
        return "127.0.0.1"
    try:
        import ipaddress

        return host if ipaddress.ip_address(host).is_loopback else "127.0.0.1"
    except ValueError:
        return "127.0.0.1"
