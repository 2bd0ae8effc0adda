"""Work cells by name: a plain dict from backend name to (config class, factory).

The simulator is registered exactly like real hardware will be; the backend
setting ``robot backend = sim`` picks the entry. Real drivers add their own
entry: ``real`` is :mod:`tactilab.robot.drivers.real_cell`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from tactilab.robot.interfaces import WorkCell


@dataclass(frozen=True)
class WorkCellEntry:
    """How to build one kind of work cell."""

    config_type: type
    factory: Callable[..., WorkCell]
    description: str


def _sim_entry() -> WorkCellEntry:
    from tactilab.robot.sim.cell import SimCellConfig, SimWorkCell

    return WorkCellEntry(SimCellConfig, SimWorkCell, "simulated Panda + GelSight + Evetac + RealSense (pinocchio)")


def _real_entry() -> WorkCellEntry:
    from tactilab.robot.drivers.real_cell import RealCellConfig, RealWorkCell

    return WorkCellEntry(
        RealCellConfig,
        RealWorkCell,
        "Franka Panda (panda-python) + GelSight Mini (OpenCV) + Evetac (dv-processing) + RealSense (pyrealsense2)",
    )


WORKCELLS: dict[str, Callable[[], WorkCellEntry]] = {
    "sim": _sim_entry,
    "real": _real_entry,
}
"""Backend name → entry. Entries are built on first use so that a backend's
heavy (or missing) dependencies are only imported when it is selected."""


def workcell_entry(name: str) -> WorkCellEntry:
    """The registry entry for ``name``; ValueError listing the known names otherwise."""
    try:
        return WORKCELLS[name]()
    except KeyError:
        raise ValueError(f"unknown robot backend {name!r}; known: {', '.join(sorted(WORKCELLS))}") from None


def build_workcell(name: str, config: Any = None, **kwargs) -> WorkCell:
    """Build the work cell ``name`` from its config dataclass (default config when None)."""
    entry = workcell_entry(name)
    if config is not None and not isinstance(config, entry.config_type):
        raise TypeError(f"backend {name!r} expects a {entry.config_type.__name__}, got {type(config).__name__}")
    return entry.factory(config if config is not None else entry.config_type(), **kwargs)
