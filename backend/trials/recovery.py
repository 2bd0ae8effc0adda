"""Start-up recovery of trials and campaigns: nothing stays ``running`` without a live owner.

A process that dies (``kill -9``, a power cut) leaves its rows ``running``. When the server
starts, every such row whose owner process is gone becomes ``interrupted``: its own state,
not ``failed`` (nothing went wrong with the trial; it was cut off). A campaign keeps its
finished trials and can be resumed (:meth:`TrialService.resume_campaign` runs only the
missing ones). Rows owned by a process that still runs (a study in a terminal, another
server on the same database) are left alone.
"""

from __future__ import annotations

import os

from sqlalchemy import select, update
from sqlalchemy.orm import sessionmaker

from tactilab.backend.storage.models import CampaignRow, TrialRow
from tactilab.robot.processes import pid_alive

INTERRUPTED = "interrupted"


def owner_gone(pid: int | None) -> bool:
    """True when ``pid`` can no longer be running the row: no pid (written before owners were
    recorded), a dead process, or this very process (it is starting: an earlier one had its pid)."""
    return pid is None or pid == os.getpid() or not pid_alive(pid)


def recover_interrupted_trials(sessions: sessionmaker) -> dict[str, list[int]]:
    """Mark trials and campaigns whose owner died ``interrupted``; returns their ids."""
    recovered: dict[str, list[int]] = {"trials": [], "campaigns": []}
    with sessions() as session, session.begin():
        for table, key, state_column in ((TrialRow, "trials", TrialRow.status), (CampaignRow, "campaigns", CampaignRow.state)):
            rows = session.execute(select(table.id, table.owner_pid).where(state_column == "running")).all()
            dead = [row_id for row_id, pid in rows if owner_gone(pid)]
            for start in range(0, len(dead), 500):  # SQLite caps the parameters of one statement
                chunk = dead[start : start + 500]
                session.execute(
                    update(table).where(table.id.in_(chunk)).values({state_column.key: INTERRUPTED, "owner_pid": None})
                )
            recovered[key] = dead
    return recovered
