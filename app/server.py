"""The FastAPI application: one router per resource, pages, static files, error mapping."""

from __future__ import annotations

import gc
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from tactilab.backend.demos.catalog import UnknownPoseLabel
from tactilab.backend.cell.hardware_link import HardwareUnavailable, SimulatorOnly
from tactilab.backend.demos.recorder import NoRecording
from tactilab.backend.cell.supervisor import ActivityConflict, EStopped
from tactilab.backend.study.lock import StudyRunning
from tactilab.app.routers import analysis, datasets, demos, jobs, pages, perturbations, policies, pose_recovery_status, robot, rosbag_import, stream, studies, trials
from tactilab.app.routers import campaign_resume, outcome_log
from tactilab.app.security import load_or_create_token
from tactilab.app.services import Services
from tactilab.app.settings import Settings
from tactilab.app.load_shed import LoadShedMiddleware
from tactilab.app.state_read import StateReadMiddleware
from tactilab.app.stop_path import StopPathMiddleware


def plotly_js_dir() -> Path:
    import plotly

    return Path(plotly.__file__).parent / "package_data"


def create_app(settings: Settings | None = None, services: Services | None = None, realtime: bool = True) -> FastAPI:
    """Build the app for ``settings`` (defaults from the environment); ``services`` to swap them in tests."""
    settings = settings or Settings.from_env()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.services.start()
        # Everything built so far lives as long as the server: keep it out of the collector's
        # full passes, which otherwise stall requests for tens of ms under load.
        gc.collect()
        gc.freeze()
        try:
            yield
        finally:
            app.state.services.close()

    app = FastAPI(title="tactilab", version="0.1.0", lifespan=lifespan,
                  description="Operator API for learning tactile skills: demos, training jobs, trials, analysis. "
                              "Mutating calls need `Authorization: Bearer <operator token>`.")
    app.state.settings = settings
    app.state.services = services or Services.build(settings, realtime=realtime)
    app.state.operator_token = load_or_create_token(settings.data_dir, settings.operator_token)

    @app.get("/api/health", tags=["robot"])
    def health() -> dict:
        return {"status": "ok", "robot_backend": settings.robot_backend}

    for module in (robot, datasets, rosbag_import, demos, jobs, policies, trials, campaign_resume, outcome_log, perturbations, analysis,
                   pose_recovery_status, studies, stream, pages):
        app.include_router(module.router)
    app.mount("/static/vendor", StaticFiles(directory=plotly_js_dir()), name="vendor")
    app.mount("/static", StaticFiles(directory=pages.FRONTEND_DIR / "static"), name="static")
    _add_error_handlers(app)
    app.add_middleware(LoadShedMiddleware, max_in_flight=settings.max_in_flight)
    app.add_middleware(StateReadMiddleware)
    app.add_middleware(StopPathMiddleware)  # outermost of ours: the e-stop passes nothing else
    return app


def _error(status: int, message: str, **extra) -> JSONResponse:
    return JSONResponse({"detail": message, **extra}, status_code=status)


def _add_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ActivityConflict)
    async def conflict(_r: Request, exc: ActivityConflict):
        return _error(409, str(exc), running=exc.running)

    @app.exception_handler(EStopped)
    async def estopped(_r: Request, exc: EStopped):
        return _error(409, str(exc))

    @app.exception_handler(HardwareUnavailable)
    async def hardware_unavailable(_r: Request, exc: HardwareUnavailable):
        return _error(503, str(exc))

    @app.exception_handler(SimulatorOnly)
    async def simulator_only(_r: Request, exc: SimulatorOnly):
        return _error(409, str(exc))

    @app.exception_handler(StudyRunning)
    async def study_running(_r: Request, exc: StudyRunning):
        return _error(409, str(exc))

    @app.exception_handler(NoRecording)
    async def no_recording(_r: Request, exc: NoRecording):
        return _error(409, str(exc))

    @app.exception_handler(UnknownPoseLabel)
    async def bad_pose(_r: Request, exc: UnknownPoseLabel):
        field = "coverage_mm" if "coverage" in str(exc) else "angle_deg"
        return JSONResponse({"detail": [{"loc": ["body", field], "msg": str(exc), "type": "value_error"}]}, status_code=422)

    @app.exception_handler(KeyError)
    async def not_found(_r: Request, exc: KeyError):
        return _error(404, exc.args[0] if exc.args else "not found")

    @app.exception_handler(ValueError)
    async def bad_value(_r: Request, exc: ValueError):
        return JSONResponse({"detail": [{"loc": ["body"], "msg": str(exc), "type": "value_error"}]}, status_code=422)

    @app.exception_handler(FileNotFoundError)
    async def missing_file(_r: Request, exc: FileNotFoundError):
        return _error(404, str(exc))
