"""Robot: state, activity, e-stop."""

from __future__ import annotations

from fastapi import APIRouter

from tactilab.app.responses import RobotStatus
from tactilab.app.security import operator_only
from tactilab.app.services import RuntimeDep
from tactilab.robot.registry import WORKCELLS, workcell_entry

router = APIRouter(prefix="/api/robot", tags=["robot"])


@router.get("/state", response_model=RobotStatus)
async def robot_state(runtime: RuntimeDep) -> dict:
    """Robot state of the live cell (SI units), the running activity and the e-stop latch.

    ``async``: it only reads memory, so it skips the thread-pool hop (the hottest read of the pages).
    """
    return runtime.status()


@router.get("/backends", response_model=dict[str, str])
def backends() -> dict:
    """Work-cell backends this build knows, with a one-line description each."""
    return {name: workcell_entry(name).description for name in WORKCELLS}


@router.post("/estop", response_model=RobotStatus, **operator_only(413))
async def estop(runtime: RuntimeDep) -> dict:
    """Stop motion now (the robot holds its pose) and end the running activity; latched, also across a restart.

    Served by ``app/stop_path.py`` ahead of everything else; this route documents it."""
    return runtime.estop("operator e-stop")


@router.post("/reset", response_model=RobotStatus, **operator_only(413))
def reset(runtime: RuntimeDep) -> dict:
    """Clear the e-stop latch."""
    return runtime.reset()
