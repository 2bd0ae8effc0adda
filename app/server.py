"""The FastAPI application: one router per resource, pages, static files, error mapping, input limits."""

from __future__ import annotations

import gc
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from tactilab.app.errors import install_error_handlers
from tactilab.app.limits import BodySizeLimit
from tactilab.app.load_shed import LoadShedMiddleware
from tactilab.app.responses import Health
from tactilab.app.routers import (
    analysis,
    campaign_resume,
    datasets,
    demos,
    jobs,
    outcome_log,
    pages,
    perturbations,
    policies,
    pose_recovery_status,
    robot,
    rosbag_import,
    stream,
    studies,
    trials,
)
from tactilab.app.security import load_or_create_token
from tactilab.app.services import Services
from tactilab.app.settings import Settings
from tactilab.app.state_read import StateReadMiddleware
from tactilab.app.stop_channel import StopChannel, stop_host
from tactilab.app.stop_path import ESTOP_PATH, StopPathMiddleware

ROUTERS = (
    robot,
    datasets,
    rosbag_import,
    demos,
    jobs,
    policies,
    trials,
    campaign_resume,
    outcome_log,
    perturbations,
    analysis,
    pose_recovery_status,
    studies,
    stream,
    pages,
)
DESCRIPTION = (
    "Operator API for learning tactile skills: demos, training jobs, trials, analysis. "
    "Mutating calls need `Authorization: Bearer <operator token>`."
)


def plotly_js_dir() -> Path:
    import plotly

    return Path(plotly.__file__).parent / "package_data"


def start_stop_channel(app: FastAPI) -> StopChannel:
    """The stop channel of ``app`` on its loopback port (:attr:`Settings.stop_port`), started."""
    settings = app.state.settings
    channel = StopChannel(app.state.services.runtime, app.state.operator_token, settings, settings.port, stop_host(settings.host))
    if settings.stop_port is not None:
        channel.start(settings.stop_port)
    else:  # the documented default port + 1, else any free one (the bound port is announced)
        channel.start(settings.port + 1 if 0 < settings.port < 65535 else 0, fallback_to_any=True)
    return channel


@asynccontextmanager
async def lifespan(app: FastAPI):
    # First: the e-stop is reachable while the rest starts (recovery, the idle cell).
    app.state.stop_channel = start_stop_channel(app)
    announce = getattr(app.state, "announce", None)
    if announce is not None:
        announce(f"tactilab: e-stop channel http://{app.state.stop_channel.host}:{app.state.stop_channel.port}{ESTOP_PATH}")
    app.state.services.start()
    # Everything built so far lives as long as the server: keep it out of the collector's
    # full passes, which otherwise stall requests for tens of ms under load.
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        app.state.services.close()
        app.state.stop_channel.close()


def create_app(settings: Settings | None = None, services: Services | None = None, realtime: bool = True) -> FastAPI:
    """Build the app for ``settings`` (defaults from the environment); ``services`` to swap them in tests."""
    settings = settings or Settings.from_env()
    app = FastAPI(title="tactilab", version="0.1.0", lifespan=lifespan, description=DESCRIPTION)
    app.state.settings = settings
    app.state.services = services or Services.build(settings, realtime=realtime)
    app.state.operator_token = load_or_create_token(settings.data_dir, settings.operator_token)

    app.state.stop_channel = None

    @app.get("/api/health", tags=["robot"], response_model=Health)
    def health() -> dict:
        """Liveness, the work-cell backend and the stop channel's port (``POST`` the e-stop there: ``app/stop_channel.py``)."""
        channel = app.state.stop_channel
        return {"status": "ok", "robot_backend": settings.robot_backend, "stop_port": channel.port if channel else None}

    for module in ROUTERS:
        app.include_router(module.router)
    app.mount("/static/vendor", StaticFiles(directory=plotly_js_dir()), name="vendor")
    app.mount("/static", StaticFiles(directory=pages.FRONTEND_DIR / "static"), name="static")
    install_error_handlers(app)
    # Added innermost first: the e-stop passes nothing (no body read, no queue), the hot state
    # read skips the routing, shedding comes before a body is counted.
    app.add_middleware(BodySizeLimit, max_body_bytes=settings.max_body_bytes)
    app.add_middleware(LoadShedMiddleware, max_in_flight=settings.max_in_flight)
    app.add_middleware(StateReadMiddleware)
    app.add_middleware(StopPathMiddleware)
    return app
