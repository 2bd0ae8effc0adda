"""The services one server process runs, built once at start-up and reached through ``Depends``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from fastapi import Request
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from tactilab.backend.demos.service import DemoService
from tactilab.backend.demos.catalog import recover_interrupted
from tactilab.backend.cell.hardware_link import HardwareLink
from tactilab.backend.cell.latch import LatchFile
from tactilab.backend.training.jobs import JobService
from tactilab.backend.training.policies import PolicyCache
from tactilab.backend.cell.supervisor import CellSupervisor
from tactilab.backend.storage.db import checkpoint_and_truncate, init_db
from tactilab.backend.study.service import StudyService
from tactilab.backend.trials.recovery import recover_interrupted_trials
from tactilab.backend.trials.service import TrialService
from tactilab.robot.registry import workcell_entry
from tactilab.app.settings import Settings


def hardware_link(settings: Settings) -> HardwareLink | None:
    """The link to the real cell of ``settings.robot_backend``; None for the simulator.

    ValueError for an unknown backend or a bad hardware description, before anything starts.
    """
    workcell_entry(settings.robot_backend)
    if settings.robot_backend == "sim":
        return None
    config = None
    if settings.robot_backend == "real":
        from tactilab.robot.drivers.real_cell import load_real_cell_config

        config = load_real_cell_config(settings.resolved_hardware_config)
    return HardwareLink(settings.robot_backend, config)


@dataclass
class Services:
    settings: Settings
    sessions: sessionmaker[Session]
    runtime: CellSupervisor
    demos: DemoService
    jobs: JobService
    trials: TrialService
    studies: StudyService
    live_view: object | None = None
    analysis_cache: dict = field(default_factory=dict)

    @classmethod
    def build(cls, settings: Settings, realtime: bool = True) -> "Services":
        """Open the database (recovering demos a dead process left ``recording``) and build everything.

        ``realtime``: demos run at wall-clock speed (tests pass False); dashboard trials always do.
        """
        data_dir = Path(settings.data_dir)
        data_dir.mkdir(parents=True, exist_ok=True)
        sessions = init_db(settings.resolved_database_url, background_checkpoint=True)
        recover_interrupted(sessions, data_dir)
        recover_interrupted_trials(sessions)
        runtime = CellSupervisor(idle_cell=settings.idle_cell, hardware=hardware_link(settings),
                                 latch_file=LatchFile.in_data_dir(data_dir))
        return cls(
            settings=settings,
            sessions=sessions,
            runtime=runtime,
            demos=DemoService(runtime, sessions, data_dir, realtime=realtime),
            jobs=JobService(sessions, data_dir, settings.database_url),
            trials=TrialService(runtime, sessions, data_dir, PolicyCache()),
            studies=StudyService(data_dir, settings.database_url),
        )

    def start(self) -> None:
        if self.settings.viser:
            from tactilab.backend.views.viser_view import LiveView

            from tactilab.backend.cell.hardware_link import HardwareSource
            from tactilab.backend.views.live_sources import CellSource

            view = self.live_view = LiveView(host=self.settings.host, port=self.settings.viser_port)
            view.start()

            def follow(source) -> None:
                if isinstance(source, HardwareSource):
                    view.follow_robot(source.cell.robot)
                elif isinstance(source, CellSource):
                    view.attach(source.cell)
                else:
                    view.detach()

            self.runtime.on_show = follow
            self.trials.view = view
            live = self.runtime.live
            if live is not None:
                follow(live)
        self.runtime.start()

    def close(self) -> None:
        self.runtime.close()
        if self.live_view is not None:
            self.live_view.stop()
        try:
            checkpoint_and_truncate(self.sessions)  # a clean shutdown leaves no WAL behind
        except OperationalError:  # the database went away (a removed data folder): nothing to shrink
            pass


def get_services(request: Request) -> Services:
    return request.app.state.services


async def get_runtime(request: Request) -> CellSupervisor:
    return request.app.state.services.runtime


def get_demos(request: Request) -> DemoService:
    return request.app.state.services.demos


def get_jobs(request: Request) -> JobService:
    return request.app.state.services.jobs


def get_trials(request: Request) -> TrialService:
    return request.app.state.services.trials


def get_sessions(request: Request) -> sessionmaker:
    return request.app.state.services.sessions
