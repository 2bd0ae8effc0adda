"""The operator token: mutating calls need ``Authorization: Bearer <token>``; reads are open.

The bundled pages work without copying the token: pages served to a loopback client carry
it in a ``<meta name="tactilab-token">`` tag (the server binds 127.0.0.1 unless told
otherwise, so only programs on this machine see it).
"""

from __future__ import annotations

import ipaddress
import os
import secrets
from pathlib import Path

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


def is_loopback(request: Request) -> bool:
    host = request.client.host if request.client else ""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host in ("localhost", "testclient")


def require_operator(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    """Dependency of every mutating route: 401 without the right bearer token."""
    token = request.app.state.operator_token
    if credentials is None or not secrets.compare_digest(credentials.credentials, token):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "operator token required: Authorization: Bearer <token>",
                            headers={"WWW-Authenticate": "Bearer"})
