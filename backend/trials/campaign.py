"""Campaigns: many simulated trials of one policy in worker processes.

Workers are spawned processes (not forked: the server has threads and onnxruntime
sessions); each loads the policy once and takes trials from a queue, runs them as fast as
the CPU allows (:func:`~.rollout.run_policy_trial`), writes the trial's arrays and sends
back its summary — the parent alone writes the database (one writer). Worker 0 also sends
a live feed (robot state + JPEG frames, ≤ ``FEED_HZ``, dropped when the parent lags) so the
dashboard can watch a campaign. A shared flag stops every worker's robot within one control
tick (e-stop); a second one cancels after the trial in flight.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from tactilab.backend.trials.rollout import RolloutConfig, trial_policy
from tactilab.robot.sim.cell import MatchPose
from tactilab.robot.sim.perturbation import Perturbation, PerturbationKind, Phase

FEED_HZ = 30.0

STANDARD_PERTURBATIONS = {
    # SPEC §2 / thesis §5.4.2: only during the approach, before the first contact.
    "force": dict(duration_s=0.4, magnitude=10.0, after_s=(1.0, 2.5)),  # a push on the EE along its y axis
    "visual": dict(duration_s=(1.0, 3.0), magnitude=0.0, after_s=(0.5, 1.5)),  # RealSense blocked 1–3 s
    "tactile": dict(duration_s=0.3, magnitude=0.6, after_s=(1.0, 2.5)),  # a quick touch on the match tip
}
"""Perturbation of each type in a robustness campaign; tuples are uniform ranges drawn per trial."""


def standard_perturbation(kind: str, seed: int) -> Perturbation:
    """The robustness-test perturbation of ``kind`` for the trial with ``seed``."""
    spec = STANDARD_PERTURBATIONS[kind]
    rng = np.random.default_rng([seed, 0x9E27])

    def draw(v):
        return float(rng.uniform(*v)) if isinstance(v, tuple) else float(v)

    return Perturbation(
        PerturbationKind(kind),
        duration_s=draw(spec["duration_s"]),
        magnitude=draw(spec["magnitude"]),
        phase=Phase.APPROACH,
        after_s=draw(spec["after_s"]),
    )


def _worker(
    index: int, parent_pid: int, export_dir: str, data_dir: str, rollout: dict, jobs, results, feed, estop_flag, cancel_flag
) -> None:
    import os

    from tactilab.robot.processes import exit_with_parent

    exit_with_parent(parent_pid)
    os.nice(19)  # batch work: the operator API and the e-stop keep the CPU when they need it (p99 67 → 20 ms)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from tactilab.backend.trials.rollout import run_policy_trial
    from tactilab.backend.trials.store import save_artifact
    from tactilab.backend.views.live_sources import cell_state, encode_jpeg

    config = RolloutConfig(**rollout)
    policy = trial_policy([export_dir], config)
    last_feed = [0.0]

    def publish(cell, _last) -> None:
        now = time.perf_counter()
        if now - last_feed[0] < 1.0 / FEED_HZ:
            return
        last_feed[0] = now
        frames = {}
        for name, sensor in cell.sensors.items():
            f = sensor.latest()
            if f is not None:
                frames[name] = (f.index + 1_000_000 * cell.seed, encode_jpeg(f.data))
        try:
            feed.put_nowait((index, cell_state(cell), frames))
        except queue.Full:
            pass

    while True:
        job = jobs.get()
        if job is None:
            return
        trial_id, coverage, angle, seed, kind = job
        if cancel_flag.value:
            results.put(("skipped", trial_id, None, None))
            continue
        perturbations = [standard_perturbation(kind, seed)] if kind else []
        try:
            rec = run_policy_trial(
                policy,
                MatchPose(coverage, angle),
                seed,
                perturbations,
                config,
                stop=lambda: bool(estop_flag.value),
                on_progress=publish if feed is not None else None,
            )
            rel = save_artifact(Path(data_dir), trial_id, rec.arrays())
            results.put(("done", trial_id, rec.summary(), rel))
        except Exception as exc:  # reported, the worker goes on with the next trial
            results.put(("failed", trial_id, f"{type(exc).__name__}: {exc}", None))


class CampaignWorkers:
    """A pool of trial workers for one policy; :meth:`submit` trials, :meth:`results` as they finish."""

    def __init__(
        self,
        export_dir: str,
        data_dir: str | Path,
        workers: int = 2,
        rollout: RolloutConfig | None = None,
        live_feed: bool = True,
    ):
        ctx = mp.get_context("spawn")
        self.jobs = ctx.Queue()
        self.results_queue = ctx.Queue()
        self.feed = ctx.Queue(maxsize=4) if live_feed else None
        self.estop_flag = ctx.RawValue("b", 0)
        self.cancel_flag = ctx.RawValue("b", 0)
        rollout = rollout or RolloutConfig()
        self.procs = []
        for i in range(max(1, workers)):
            feed_cfg = asdict(rollout) | ({"step_block_s": 0.02} if i == 0 and live_feed else {})
            p = ctx.Process(
                target=_worker,
                name=f"trial-worker-{i}",
                daemon=True,
                args=(
                    i,
                    os.getpid(),
                    str(export_dir),
                    str(data_dir),
                    feed_cfg,
                    self.jobs,
                    self.results_queue,
                    self.feed if i == 0 else None,
                    self.estop_flag,
                    self.cancel_flag,
                ),
            )
            p.start()
            self.procs.append(p)
        self.pending = 0

    def submit(self, trial_id: int, coverage_mm: float, angle_deg: float, seed: int, perturbation: str | None) -> None:
        self.jobs.put((trial_id, coverage_mm, angle_deg, seed, perturbation))
        self.pending += 1

    def next_result(self, timeout_s: float = 0.2):
        """``(state, trial_id, summary | message, artifact)`` or None on timeout."""
        try:
            item = self.results_queue.get(timeout=timeout_s)
        except queue.Empty:
            if not any(p.is_alive() for p in self.procs) and self.pending:
                raise RuntimeError("every trial worker died") from None
            return None
        self.pending -= 1
        return item

    def record_results(self, sessions, poll=None, on_result=None, timeout_s: float = 0.5) -> None:
        """Store every submitted trial's result as it arrives, until none is pending.

        ``poll()`` runs between waits (cancel / e-stop checks, the live feed);
        ``on_result(state, row)`` after each stored result (``row``: the finished trial's
        dict, None for a failed or skipped one). The parent is the database's one writer.
        """
        from tactilab.backend.trials import store

        while self.pending:
            if poll is not None:
                poll()
            item = self.next_result(timeout_s)
            if item is None:
                continue
            state, trial_id, payload, artifact = item
            row = None
            if state == "done":
                row = store.finish_trial(sessions, trial_id, payload, artifact)
            else:
                store.fail_trial(sessions, trial_id, payload if state == "failed" else "cancelled before it ran")
            if on_result is not None:
                on_result(state, row)

    def next_feed(self):
        if self.feed is None:
            return None
        try:
            return self.feed.get_nowait()
        except queue.Empty:
            return None

    def terminate(self) -> None:
        """End every worker now (SIGTERM), without waiting for the trial in flight."""
        for p in self.procs:
            if p.is_alive():
                p.terminate()
        for p in self.procs:
            p.join(2.0)
            if p.is_alive():
                p.kill()

    def close(self, timeout_s: float = 10.0) -> None:
        for _ in self.procs:
            self.jobs.put(None)
        deadline = time.monotonic() + timeout_s
        for p in self.procs:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.terminate()
                p.join(2.0)
