"""Who may do what: mutating calls need ``Authorization: Bearer <token>``; reads are open.

The bundled pages work without copying the token: a page carries it in a
``<meta name="tactilab-token">`` tag only when both the client and the ``Host`` header are this
machine's loopback address with this server's port. A page a browser fetched under another
name (DNS rebinding: ``attacker.example`` resolving to 127.0.0.1) gets no token.

A mutating request that carries an ``Origin`` header (every browser ``fetch`` does) must come
from this server's own origin, else 403: another site open in the operator's browser cannot
drive the robot even if it learned the token. Requests without ``Origin`` (scripts, curl) are
judged by the token alone. See ``docs/security.md``.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

TOKEN_FILE = "operator_token"
_bearer = HTTPBearer(auto_error=False, description="operator token (see <data_dir>/operator_token)")


def load_or_create_token(data_dir: Path, configured: str | None = None) -> str:
    """The configured token, else the one stored in ``data_dir`` (created, mode 0600, on first use)."""
    if configured:
        return configured
    path = Path(data_dir) / TOKEN_FILE
    if path.is_file():
        token = path.read_text().strip()
        if token:
            return token
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(24)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token


LOOPBACK_NAMES = ("localhost",)


def _is_loopback_name(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def is_loopback(request: Request) -> bool:
    """The client connects from this machine."""
    host = request.client.host if request.client else ""
    return _is_loopback_name(host) or host == "testclient"


def _split_host(value: str) -> tuple[str, int | None]:
    """``"127.0.0.1:8000"`` → ``("127.0.0.1", 8000)``; ``"[::1]:80"`` → ``("::1", 80)``; port None if absent or bad."""
    host, sep, port = value.rpartition(":")
    if not sep or host.endswith(":") or (host.startswith("[") and not host.endswith("]")):
        return value.strip("[]").lower(), None  # no port, or a bare IPv6 address
    try:
        return host.strip("[]").lower(), int(port)
    except ValueError:
        return host.strip("[]").lower(), None


def server_port(request: Request) -> int | None:
    """The port this connection reached (the server's own, also when it was started on port 0)."""
    server = request.scope.get("server")
    return int(server[1]) if server and server[1] is not None else None


def host_is_this_loopback_server(request: Request) -> bool:
    """The ``Host`` header names a loopback address with the port this server listens on."""
    host, port = _split_host(request.headers.get("host", ""))
    return _is_loopback_name(host) and port is not None and port == server_port(request)


def may_receive_token(request: Request) -> bool:
    """Pages carry the operator token only to a loopback client that asked this server by its loopback name."""
    return is_loopback(request) and host_is_this_loopback_server(request)


def origin_allowed(request: Request) -> bool:
    """No ``Origin`` (not a browser), or one naming this server: its loopback address, or a trusted origin."""
    return origin_names_server(request.headers.get("origin"), request.app.state.settings, server_port(request))


def origin_names_server(origin: str | None, settings, port: int | None) -> bool:
    """The rule of :func:`origin_allowed` on plain values (the stop channel has no ``Request``): ``origin``
    absent, in ``settings.trusted_origins``, or ``http(s)://`` + a loopback name or ``settings.host`` + ``port``."""
    if origin is None:
        return True
    scheme, sep, rest = origin.partition("://")
    if not sep or scheme not in ("http", "https"):
        return False
    if origin.rstrip("/") in settings.trusted_origins:
        return True
    host, origin_port = _split_host(rest.rstrip("/"))
    named_host = _is_loopback_name(host) or host == settings.host.lower()
    return named_host and origin_port is not None and origin_port == port


def host_names_loopback(host_header: str, port: int) -> bool:
    """A ``Host`` header naming a loopback address with ``port`` (what the stop channel accepts: DNS rebinding)."""
    host, host_port = _split_host(host_header)
    return _is_loopback_name(host) and host_port == port


def require_operator(request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
    """Dependency of every mutating route: 403 for a browser request from another origin, 401 without the token."""
    if not origin_allowed(request):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "cross-origin request refused: open the dashboard from this server")
    token = request.app.state.operator_token
    if credentials is None or not secrets.compare_digest(credentials.credentials, token):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "operator token required: Authorization: Bearer <token>",
            headers={"WWW-Authenticate": "Bearer"},
        )


def operator_only(*statuses: int) -> dict:
    """Keyword arguments of a mutating route: :func:`require_operator`, and its 401 / 403 and ``statuses`` in OpenAPI."""
    from tactilab.app.errors import error_responses

    return {"dependencies": [Depends(require_operator)], "responses": error_responses(401, 403, *statuses)}
