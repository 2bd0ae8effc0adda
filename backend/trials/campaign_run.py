"""One campaign run in the server: trials created as they are scheduled, stopped at once.

The plan (poses × trials per pose) is a list of numbered slots; slot ``j`` always has the
same pose and seed, and its trial carries ``plan_key = "campaign:<id>:<j>"``, so a resumed
campaign knows which slots are still missing. Only a small window of trials exists ahead
of the workers (:data:`WINDOW_PER_WORKER` each): a campaign of any size starts at once, and
a cancel or an e-stop ends it within a poll (20 ms): the workers, whose robots already hold
(shared e-stop flag), are ended rather than waited for, and the trials not run to their end
are marked (``cancelled`` / ``stopped``) with the campaign's state in one transaction.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import select, update
from sqlalchemy.orm import sessionmaker

from tactilab.backend.cell.supervisor import Activity, CellSupervisor
from tactilab.backend.errors import Invalid
from tactilab.backend.storage.models import CampaignRow, TrialRow
from tactilab.backend.trials import store
from tactilab.backend.trials.campaign import CampaignWorkers
from tactilab.backend.trials.rollout import RolloutConfig
from tactilab.backend.views.live_sources import FeedSource
from tactilab.robot.sim.cell import MatchPose

WINDOW_PER_WORKER = 2
"""Trials created and queued ahead, per worker: enough that no worker waits for the next row."""
MAX_CAMPAIGN_POSES = 1000
MAX_TRIALS_PER_POSE = 1000
MAX_CAMPAIGN_TRIALS = 100_000
"""Limits of one campaign (poses, trials per pose, both together); beyond them the request is refused."""


@dataclass(frozen=True)
class Slot:
    index: int
    coverage_mm: float
    angle_deg: float
    seed: int


def plan_slots(poses: list[list[float]], trials_per_pose: int, seed: int) -> list[Slot]:
    """Every slot of a plan, in the order they run (all poses once, then again …)."""
    return [
        Slot(k * len(poses) + i, float(c), float(a), seed + 1000 * k + i)
        for k in range(trials_per_pose)
        for i, (c, a) in enumerate(poses)
    ]


def slot_key(campaign_id: int, index: int) -> str:
    return f"campaign:{campaign_id}:{index}"


def missing_slots(sessions: sessionmaker, campaign_id: int, slots: list[Slot]) -> list[Slot]:
    """The slots without a ``complete`` trial (what a resume runs)."""
    with sessions() as session:
        done = set(
            session.scalars(select(TrialRow.plan_key).where(TrialRow.campaign_id == campaign_id, TrialRow.status == "complete"))
        )
    return [s for s in slots if slot_key(campaign_id, s.index) not in done]


def check_campaign_limits(poses: int, trials_per_pose: int) -> None:
    """ValueError naming the limit a campaign request exceeds."""
    if trials_per_pose < 1:
        raise Invalid("trials_per_pose must be >= 1", field="trials_per_pose")
    if poses > MAX_CAMPAIGN_POSES:
        raise Invalid(f"poses: at most {MAX_CAMPAIGN_POSES} per campaign, got {poses}", field="poses")
    if trials_per_pose > MAX_TRIALS_PER_POSE:
        raise Invalid(f"trials_per_pose: at most {MAX_TRIALS_PER_POSE}, got {trials_per_pose}", field="trials_per_pose")
    if poses * trials_per_pose > MAX_CAMPAIGN_TRIALS:
        raise Invalid(
            f"poses × trials_per_pose: at most {MAX_CAMPAIGN_TRIALS} trials per campaign, got {poses * trials_per_pose}",
            field="trials_per_pose",
        )


@dataclass
class CampaignRun:
    """The thread body of one campaign (new or resumed) and the state the API reads."""

    runtime: CellSupervisor
    sessions: sessionmaker
    data_dir: Path
    rollout: RolloutConfig
    export_dir: str
    policy_id: int
    campaign_id: int
    perturbation: str | None
    slots: list[Slot]
    workers: int
    activity: Activity
    cancel: threading.Event = field(default_factory=threading.Event)
    done: threading.Event = field(default_factory=threading.Event)
    finished: int = 0
    successes: int = 0
    final: str | None = None
    _next: int = 0
    _pool: CampaignWorkers | None = None
    _queued: dict = field(default_factory=dict)

    @property
    def total(self) -> int:
        return len(self.slots)

    def summary(self) -> dict:
        return {
            "id": self.campaign_id,
            "total": self.total,
            "finished": self.finished,
            "successes": self.successes,
            "final": self.final,
        }

    def run(self, on_end) -> None:
        """Run every slot; ``on_end()`` after the campaign's state is stored and the robot given back."""
        feed = FeedSource()
        final = "complete"
        try:
            self._pool = CampaignWorkers(self.export_dir, self.data_dir, min(self.workers, max(1, self.total)), self.rollout)
            feed.estop_flag = self._pool.estop_flag
            self.runtime.show(feed)
            self._schedule()
            final = self._record(feed)
        except Exception as exc:
            final = f"failed: {type(exc).__name__}: {exc}"
        finally:
            self._end(final)
            on_end()

    def _stopping(self) -> str | None:
        if self.runtime.estopped:
            return "stopped"
        if self.cancel.is_set():
            return "cancelled"
        return None

    def _schedule(self) -> None:
        """Create and queue trials until the window is full (none once stopping)."""
        window = WINDOW_PER_WORKER * len(self._pool.procs)
        while self._next < len(self.slots) and self._pool.pending < window and self._stopping() is None:
            slot = self.slots[self._next]
            tid = store.create_trial(
                self.sessions,
                self.policy_id,
                slot.coverage_mm,
                slot.angle_deg,
                slot.seed,
                self.campaign_id,
                self.perturbation,
                plan_key=slot_key(self.campaign_id, slot.index),
            )
            self._pool.submit(tid, slot.coverage_mm, slot.angle_deg, slot.seed, self.perturbation)
            self._queued[tid] = slot
            self._next += 1

    def _record(self, feed: FeedSource) -> str:
        """Store results as they arrive; returns the campaign's final state."""
        pool = self._pool
        while pool.pending or self._next < len(self.slots):
            stopping = self._stopping()
            if stopping is not None:
                if stopping == "stopped":
                    pool.estop_flag.value = 1
                pool.cancel_flag.value = 1
                return stopping
            item = pool.next_feed()
            if item is not None:
                feed.update(item[1], item[2])
            self._store(pool.next_result(0.02))
            self._schedule()
        return "complete"

    def _store(self, item) -> None:
        if item is None:
            return
        state, trial_id, payload, artifact = item
        self._queued.pop(trial_id, None)
        row = None
        if state == "done":
            row = store.finish_trial(self.sessions, trial_id, payload, artifact)
        elif state == "skipped":
            store.fail_trial(self.sessions, trial_id, "cancelled before it ran", status="cancelled")
        else:
            store.fail_trial(self.sessions, trial_id, payload)
        if state != "skipped":
            self.finished += 1
        self.successes += bool(row and row["success"])
        self.activity.progress.update(finished=self.finished, successes=self.successes)

    def _end(self, final: str) -> None:
        """End the workers, store what never ran and the campaign's state (one transaction), give the robot back."""
        if self._pool is not None:
            if final == "complete":
                self._pool.close()
            else:  # the robots hold (e-stop flag) or no trial is wanted any more: do not wait for them
                self._pool.terminate()
        self.runtime.show(None)
        unrun = list(self._queued)
        status = "stopped" if final == "stopped" else "cancelled" if final == "cancelled" else "interrupted"
        with self.sessions() as session, session.begin():
            for start in range(0, len(unrun), 500):
                session.execute(
                    update(TrialRow)
                    .where(TrialRow.id.in_(unrun[start : start + 500]), TrialRow.status == "running")
                    .values(status=status, owner_pid=None)
                )
            session.execute(
                update(CampaignRow).where(CampaignRow.id == self.campaign_id).values(state=final.split(":")[0], owner_pid=None)
            )
        self.final = final
        self.runtime.release(self.activity)
        self.done.set()


def campaign_pose_list(poses: tuple[MatchPose, ...]) -> list[list[float]]:
    return [[p.coverage_mm, p.angle_deg] for p in poses]
