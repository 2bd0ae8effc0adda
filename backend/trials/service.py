"""The trial runner service: one trial live (in this process, real time) or a campaign (workers).

Both claim the robot runtime, so nothing else runs meanwhile (409). Every trial is a row
before it starts (``running``) and is finished with its outcome and arrays; a trial cut
short by e-stop or cancel is stored as ``stopped`` and counts in no tally. A campaign's
trials are created as they are scheduled (:mod:`.campaign_run`); an interrupted, cancelled
or stopped campaign can be resumed, running only its missing trials.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy.orm import sessionmaker

from tactilab.backend.cell.hardware_link import SimulatorOnly
from tactilab.backend.cell.supervisor import CellSupervisor
from tactilab.backend.demos.catalog import validate_pose_label
from tactilab.backend.errors import Conflict, Invalid
from tactilab.backend.training.policies import PolicyCache, get_policy, require_export
from tactilab.backend.trials import store
from tactilab.backend.trials.campaign import STANDARD_PERTURBATIONS
from tactilab.backend.trials.campaign_run import CampaignRun, campaign_pose_list, check_campaign_limits, missing_slots, plan_slots
from tactilab.backend.trials.hardware_rollout import run_policy_trial_on_cell
from tactilab.backend.trials.rollout import RolloutConfig, run_policy_trial
from tactilab.robot.sim.cell import THESIS_POSES, MatchPose
from tactilab.robot.sim.perturbation import Perturbation, PerturbationKind


@dataclass(frozen=True)
class TrialRequest:
    policy_id: int
    coverage_mm: float
    angle_deg: float
    seed: int | None = None
    perturbations: tuple[Perturbation, ...] = ()


@dataclass(frozen=True)
class CampaignRequest:
    policy_id: int
    poses: tuple[MatchPose, ...] = THESIS_POSES
    trials_per_pose: int = 20
    perturbation: str | None = None
    """None, or a kind of :data:`STANDARD_PERTURBATIONS` applied in every trial's approach."""
    seed: int = 0
    workers: int = 2
    name: str = ""


@dataclass
class _Live:
    trial_id: int
    cell: object = None
    stop: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None
    done: threading.Event = field(default_factory=threading.Event)
    pending: list = field(default_factory=list)
    """Perturbations requested before the cell existed; added to it as soon as it does."""


class TrialService:
    def __init__(
        self,
        runtime: CellSupervisor,
        sessions: sessionmaker,
        data_dir: Path,
        policies: PolicyCache | None = None,
        rollout: RolloutConfig | None = None,
    ):
        self.runtime = runtime
        self.sessions = sessions
        self.data_dir = Path(data_dir)
        self.policies = policies or PolicyCache()
        self.rollout = rollout or RolloutConfig()
        self._live: _Live | None = None
        self._campaign: CampaignRun | None = None
        self._lock = threading.Lock()
        self.view = None
        """The 3D view (``set_predicted``) that shows each new chunk of a live trial."""

    # --- one live trial -----------------------------------------------------------------------
    def start_trial(self, request: TrialRequest, realtime: bool = True) -> int:
        """Start a trial in the background; returns its id (409 / 404 / 422 raised before any row)."""
        validate_pose_label(request.coverage_mm, request.angle_deg)
        info = get_policy(self.sessions, request.policy_id)
        policy = self.policies.get(info.export_dir)
        live = _Live(trial_id=-1)
        activity = self.runtime.claim("trial", "trial (starting)", stop=live.stop.set)
        try:
            seed = request.seed if request.seed is not None else int(time.time() * 1000) % 1_000_000
            live.trial_id = store.create_trial(self.sessions, request.policy_id, request.coverage_mm, request.angle_deg, seed)
        except BaseException:
            self.runtime.release(activity)
            raise
        activity.ref = f"trial {live.trial_id}"

        def on_cell(cell) -> None:
            with self._lock:
                live.cell = cell
                for p in live.pending:
                    cell.perturbations.add(p)
                live.pending.clear()
            self.runtime.show_cell(cell)

        shown = [None]

        def on_progress(cell, last) -> None:
            activity.progress.update(t_s=cell.time_s(), trial_id=live.trial_id)
            if self.view is not None and last is not None and last is not shown[0]:
                shown[0] = last
                self.view.set_predicted(last.actions[:, :3])

        def stopped() -> bool:  # the latch itself, not only the activity's stop: that one is set a moment later
            return live.stop.is_set() or self.runtime.estopped

        def run() -> None:
            try:
                pose = MatchPose(request.coverage_mm, request.angle_deg)
                if self.runtime.on_hardware:
                    rec = run_policy_trial_on_cell(
                        policy, self.runtime.hardware_cell(), pose, seed, self.rollout, stop=stopped, on_progress=on_progress
                    )
                else:
                    rec = run_policy_trial(
                        policy,
                        pose,
                        seed,
                        request.perturbations,
                        self.rollout,
                        stop=stopped,
                        on_cell=on_cell,
                        on_progress=on_progress,
                        realtime=realtime,
                    )
                rel = store.save_artifact(self.data_dir, live.trial_id, rec.arrays())
                store.finish_trial(self.sessions, live.trial_id, rec.summary(), rel)
            except Exception as exc:
                store.fail_trial(self.sessions, live.trial_id, f"{type(exc).__name__}: {exc}")
            finally:
                with self._lock:
                    self._live = None
                live.done.set()
                self.runtime.release(activity)

        with self._lock:
            self._live = live
        live.thread = threading.Thread(target=run, name=f"trial-{live.trial_id}", daemon=True)
        live.thread.start()
        return live.trial_id

    def wait_trial(self, trial_id: int, timeout_s: float | None = None) -> dict:
        with self._lock:
            live = self._live
        if live is not None and live.trial_id == trial_id:
            live.done.wait(timeout_s)
        return store.get_trial(self.sessions, trial_id)

    def stop_trial(self) -> None:
        with self._lock:
            live = self._live
        if live is not None:
            live.stop.set()

    def apply_perturbation(
        self, trial_id: int, kind: str, start_s: float | None, duration_s: float, magnitude: float, source: str = "api"
    ) -> dict:
        """Log a perturbation; on the live simulated trial it is also applied (from ``start_s``, default now).

        On hardware the operator performs the perturbation; it is logged (``applied`` False: the
        software did not apply it) at the given time, default now on the trial's clock. A trial
        that is not running has no "now": a perturbation logged on it needs its ``start_s``, at
        most the trial's end (ValueError naming ``start`` otherwise)."""
        trial = store.get_trial(self.sessions, trial_id)  # 404 first
        if kind not in store.PERTURBATION_KINDS:
            raise Invalid(f"type must be one of {', '.join(store.PERTURBATION_KINDS)}, got {kind!r}", field="type")
        with self._lock:
            live = self._live if self._live is not None and self._live.trial_id == trial_id else None
        if live is None:
            start_s = _after_the_fact_start(trial, start_s)
            return store.log_perturbation(self.sessions, trial_id, kind, start_s, duration_s, magnitude, source=source)
        if self.runtime.on_hardware:
            activity = self.runtime.activity or {}
            now = float(activity.get("progress", {}).get("t_s", 0.0))
            return store.log_perturbation(
                self.sessions, trial_id, kind, now if start_s is None else start_s, duration_s, magnitude, source=source
            )
        with self._lock:
            cell = live.cell
            now = cell.time_s() if cell is not None else 0.0
            start_s = now if start_s is None else max(start_s, now)
            p = Perturbation(PerturbationKind(kind), duration_s=duration_s, magnitude=magnitude, at_s=start_s)
            if cell is not None:
                cell.perturbations.add(p)
            else:  # the trial is still building its cell
                live.pending.append(p)
        return store.log_perturbation(self.sessions, trial_id, kind, start_s, duration_s, magnitude, source=source, applied=True)

    # --- campaigns ----------------------------------------------------------------------------
    def start_campaign(self, request: CampaignRequest) -> int:
        """Run policy × poses × N trials in worker processes; returns the campaign id."""
        if self.runtime.on_hardware:
            raise SimulatorOnly("campaigns run in the simulator; on hardware run trials one at a time (POST /api/trials)")
        check_campaign_limits(len(request.poses), request.trials_per_pose)
        for pose in request.poses:
            validate_pose_label(pose.coverage_mm, pose.angle_deg)
        if request.perturbation is not None and request.perturbation not in STANDARD_PERTURBATIONS:
            raise Invalid(
                f"perturbation must be one of {', '.join(STANDARD_PERTURBATIONS)}, got {request.perturbation!r}",
                field="perturbation",
            )
        if request.trials_per_pose < 1:
            raise Invalid("trials_per_pose must be >= 1", field="trials_per_pose")
        info = require_export(get_policy(self.sessions, request.policy_id))
        cancel = threading.Event()
        activity = self.runtime.claim("campaign", "campaign (starting)", stop=cancel.set)
        try:
            plan = {
                "poses": campaign_pose_list(request.poses),
                "trials_per_pose": request.trials_per_pose,
                "perturbation": request.perturbation,
                "seed": request.seed,
                "workers": request.workers,
            }
            campaign_id = store.create_campaign(self.sessions, request.policy_id, plan, request.name)
        except BaseException:
            self.runtime.release(activity)
            raise
        slots = plan_slots(plan["poses"], request.trials_per_pose, request.seed)
        return self._launch(
            CampaignRun(
                self.runtime,
                self.sessions,
                self.data_dir,
                self.rollout,
                info.export_dir,
                request.policy_id,
                campaign_id,
                request.perturbation,
                slots,
                request.workers,
                activity,
                cancel=cancel,
            )
        )

    def resume_campaign(self, campaign_id: int, workers: int | None = None) -> dict:
        """Run the missing trials of a campaign that is not running (interrupted, cancelled, stopped, failed).

        Returns ``{"id", "missing"}``; NotFound for an unknown campaign, Conflict when it is
        running or already complete."""
        campaign = store.get_campaign(self.sessions, campaign_id)
        if campaign["state"] in ("running", "complete"):
            raise Conflict(f"campaign {campaign_id} is {campaign['state']}; only a campaign that did not finish can be resumed")
        plan = campaign["plan"]
        slots = missing_slots(self.sessions, campaign_id, plan_slots(plan["poses"], plan["trials_per_pose"], plan["seed"]))
        info = require_export(get_policy(self.sessions, campaign["policy_id"]))
        cancel = threading.Event()
        activity = self.runtime.claim("campaign", f"campaign {campaign_id}", stop=cancel.set)
        store.set_campaign_state(self.sessions, campaign_id, "running")
        self._launch(
            CampaignRun(
                self.runtime,
                self.sessions,
                self.data_dir,
                self.rollout,
                info.export_dir,
                campaign["policy_id"],
                campaign_id,
                plan.get("perturbation"),
                slots,
                workers or int(plan.get("workers", 2)),
                activity,
                cancel=cancel,
            )
        )
        return {"id": campaign_id, "missing": len(slots)}

    def _launch(self, run: CampaignRun) -> int:
        run.activity.ref = f"campaign {run.campaign_id}"
        run.activity.progress.update(campaign_id=run.campaign_id, total=run.total, finished=0, successes=0)

        def forget() -> None:
            with self._lock:
                if self._campaign is run:
                    self._campaign = None

        with self._lock:
            self._campaign = run
        threading.Thread(target=run.run, args=(forget,), name=f"campaign-{run.campaign_id}", daemon=True).start()
        return run.campaign_id

    def wait_campaign(self, timeout_s: float | None = None) -> dict | None:
        with self._lock:
            run = self._campaign
        if run is None:
            return None
        run.done.wait(timeout_s)
        return run.summary()

    def cancel_campaign(self) -> None:
        with self._lock:
            run = self._campaign
        if run is not None:
            run.cancel.set()


def _after_the_fact_start(trial: dict, start_s: float | None) -> float:
    """The start of a perturbation logged on a trial that is not running: given, and within the trial."""
    end_s = (trial.get("events") or {}).get("end_t_s")
    if start_s is None:
        ended = f"ended at {end_s:.2f} s" if end_s is not None else f"is {trial['status']}"
        raise Invalid(
            f"start: trial {trial['id']} {ended}; give the time the perturbation began (s on the trial's clock)", field="start"
        )
    if end_s is not None and start_s > end_s:
        raise Invalid(f"start: {start_s:g} s is after trial {trial['id']} ended ({end_s:.2f} s)", field="start")
    return start_s
