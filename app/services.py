"""The services one server process runs, built once at start-up and reached through ``Depends``.

Routers name what they need by type — ``trials: TrialsDep`` — and never touch the database:
each service owns its sessions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from fastapi import Depends
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker
from starlette.requests import HTTPConnection

from tactilab.app.settings import Settings
from tactilab.backend.analysis.service import AnalysisService
from tactilab.backend.cell.hardware_link import HardwareLink
from tactilab.backend.cell.latch import LatchFile
from tactilab.backend.cell.supervisor import CellSupervisor
from tactilab.backend.demos.catalog import recover_interrupted
from tactilab.backend.demos.datasets import DatasetService
from tactilab.backend.demos.replay import DemoReplay
from tactilab.backend.demos.service import DemoService
from tactilab.backend.storage.db import checkpoint_and_truncate, init_db
from tactilab.backend.study.service import StudyService
from tactilab.backend.training.jobs import JobService
from tactilab.backend.training.policies import PolicyCache, PolicyRegistry
from tactilab.backend.trials.records import TrialRecords
from tactilab.backend.trials.recovery import recover_interrupted_trials
from tactilab.backend.trials.service import TrialService
from tactilab.robot.registry import workcell_entry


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
    datasets: DatasetService
    policies: PolicyRegistry
    records: TrialRecords
    analysis: AnalysisService
    replay: DemoReplay
    live_view: object | None = None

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
        runtime = CellSupervisor(
            idle_cell=settings.idle_cell, hardware=hardware_link(settings), latch_file=LatchFile.in_data_dir(data_dir)
        )
        demos = DemoService(runtime, sessions, data_dir, realtime=realtime)
        return cls(
            settings=settings,
            sessions=sessions,
            runtime=runtime,
            demos=demos,
            jobs=JobService(sessions, data_dir, settings.database_url),
            trials=TrialService(runtime, sessions, data_dir, PolicyCache()),
            studies=StudyService(data_dir, settings.database_url, sessions),
            datasets=DatasetService(sessions),
            policies=PolicyRegistry(sessions),
            records=TrialRecords(sessions, data_dir),
            analysis=AnalysisService(sessions, data_dir),
            replay=DemoReplay(demos),
        )

    def start(self) -> None:
        if self.settings.viser:
            from tactilab.backend.cell.hardware_link import HardwareSource
            from tactilab.backend.views.live_sources import CellSource
            from tactilab.backend.views.viser_view import LiveView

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


# HTTPConnection: the same getters serve HTTP routes and WebSockets.
def get_services(request: HTTPConnection) -> Services:
    return request.app.state.services


async def get_runtime(request: HTTPConnection) -> CellSupervisor:
    return request.app.state.services.runtime


def get_demos(request: HTTPConnection) -> DemoService:
    return request.app.state.services.demos


def get_replay(request: HTTPConnection) -> DemoReplay:
    return request.app.state.services.replay


def get_jobs(request: HTTPConnection) -> JobService:
    return request.app.state.services.jobs


def get_trials(request: HTTPConnection) -> TrialService:
    return request.app.state.services.trials


def get_records(request: HTTPConnection) -> TrialRecords:
    return request.app.state.services.records


def get_datasets(request: HTTPConnection) -> DatasetService:
    return request.app.state.services.datasets


def get_policies(request: HTTPConnection) -> PolicyRegistry:
    return request.app.state.services.policies


def get_analysis(request: HTTPConnection) -> AnalysisService:
    return request.app.state.services.analysis


def get_studies(request: HTTPConnection) -> StudyService:
    return request.app.state.services.studies


def get_live_view(request: HTTPConnection) -> object | None:
    return request.app.state.services.live_view


ServicesDep = Annotated[Services, Depends(get_services)]
RuntimeDep = Annotated[CellSupervisor, Depends(get_runtime)]
DemosDep = Annotated[DemoService, Depends(get_demos)]
ReplayDep = Annotated[DemoReplay, Depends(get_replay)]
JobsDep = Annotated[JobService, Depends(get_jobs)]
TrialsDep = Annotated[TrialService, Depends(get_trials)]
RecordsDep = Annotated[TrialRecords, Depends(get_records)]
DatasetsDep = Annotated[DatasetService, Depends(get_datasets)]
PoliciesDep = Annotated[PolicyRegistry, Depends(get_policies)]
AnalysisDep = Annotated[AnalysisService, Depends(get_analysis)]
StudiesDep = Annotated[StudyService, Depends(get_studies)]
LiveViewDep = Annotated[object | None, Depends(get_live_view)]
