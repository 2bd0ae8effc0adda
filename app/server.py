"""The FastAPI application. For now: health and the work-cell registry; the
dashboard pages, recording, training and trials arrive with their issues."""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.responses import HTMLResponse

from ..robot.registry import WORKCELLS, workcell_entry
from .settings import Settings

PLACEHOLDER_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>tactilab</title></head>
<body><h1>tactilab</h1><p>The dashboard is not built yet. The API is at <a href="/docs">/docs</a>.</p></body></html>"""


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app for ``settings`` (defaults from the environment)."""
    settings = settings or Settings.from_env()
    app = FastAPI(title="tactilab", version="0.1.0", description="Operator API for tactile skill learning.")
    app.state.settings = settings

    @app.get("/api/health")
    def health() -> dict:
        return {"status": "ok", "robot_backend": settings.robot_backend}

    @app.get("/api/robot/backends")
    def backends() -> dict:
        return {name: workcell_entry(name).description for name in WORKCELLS}

    @app.get("/", response_class=HTMLResponse)
    def index() -> str:
        return PLACEHOLDER_PAGE

    return app
