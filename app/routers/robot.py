"""Robot: state, activity, e-stop."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from tactilab.backend.cell.supervisor import CellSupervisor
from tactilab.robot.registry import WORKCELLS, workcell_entry
from tactilab.app.security import require_operator
from tactilab.app.services import get_runtime

router = APIRouter(prefix="/api/robot", tags=["robot"])


@router.get("/state")
async def robot_state(runtime: CellSupervisor = Depends(get_runtime)) -> dict:
    """Robot state of the live cell (SI units), the running activity and the e-stop latch.

    ``async``: it only reads memory, so it skips the thread-pool hop (the hottest read of the pages).
    """
    return runtime.status()


@router.get("/backends")
def backends() -> dict:
    return {name: workcell_entry(name).description for name in WORKCELLS}


@router.post("/estop", dependencies=[Depends(require_operator)])
async def estop(runtime: CellSupervisor = Depends(get_runtime)) -> dict:
    """Stop motion now (the robot holds its pose) and end the running activity; latched, also across a restart.

    Served by ``app/stop_path.py`` ahead of everything else; this route documents it."""
    return runtime.estop("operator e-stop")


@router.post("/reset", dependencies=[Depends(require_operator)])
def reset(runtime: CellSupervisor = Depends(get_runtime)) -> dict:
    """Clear the e-stop latch."""
    return runtime.reset()
