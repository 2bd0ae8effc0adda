"""The thesis evaluation protocol on exported policies, without a study or a database.

18 match poses × N trials with grasp error and the study's trial seeds (``1000·k + pose index``,
so a policy evaluated here meets the trials its study evaluation met), run in a pool of worker
processes on the simulated cell. The policy is one export, or several followed as one
:class:`~tactilab.policy.runtime.policy_ensemble.PolicyEnsemble`; how each inference draws its chunk
(``chunk_samples``, ``noise_scale``) and the simulated latency come from the :class:`RolloutConfig`.
What ``tactilab evaluate`` runs: the way to compare inference options on trained policies.
"""

from __future__ import annotations

import collections
import dataclasses
import multiprocessing
import statistics
import time
from pathlib import Path
from typing import Callable, Sequence

from tactilab.backend.analysis.intervals import wilson_interval
from tactilab.backend.trials.rollout import RolloutConfig, run_policy_trial, trial_policy
from tactilab.policy.runtime.policy_ensemble import MAX_MEMBERS
from tactilab.robot.sim.cell import THESIS_POSES, MatchPose

MAX_TRIALS_PER_POSE = 200
MAX_WORKERS = 16

_policy = None  # the worker process's policy and rollout config (built once per worker)
_rollout: RolloutConfig | None = None


def trial_jobs(poses: Sequence[MatchPose], trials_per_pose: int) -> list[tuple[float, float, int]]:
    """``(coverage_mm, angle_deg, seed)`` of every trial, in the study's order and seeds."""
    return [(p.coverage_mm, p.angle_deg, 1000 * k + i) for k in range(trials_per_pose) for i, p in enumerate(poses)]


def check_evaluation(
    export_dirs: Sequence[str | Path], trials_per_pose: int, workers: int, rollout: RolloutConfig | None = None
) -> list[str]:
    """The export folders as strings, after every check that can fail before a trial runs (ValueError).

    The policy is built once here, as the workers will build it: a folder that is not an export, or
    ensemble members that differ, fail now instead of in a worker's initializer (where the pool would
    start replacement workers that fail again)."""
    dirs = [str(d) for d in export_dirs]
    if not 1 <= len(dirs) <= MAX_MEMBERS:
        raise ValueError(f"evaluate 1 policy or an ensemble of up to {MAX_MEMBERS}, got {len(dirs)}")
    for name, value, top in (("trials_per_pose", trials_per_pose, MAX_TRIALS_PER_POSE), ("workers", workers, MAX_WORKERS)):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= top:
            raise ValueError(f"{name} must be an integer in [1, {top}], got {value!r}")
    trial_policy(dirs, rollout or RolloutConfig())
    return dirs


def _init_worker(export_dirs: list[str], rollout: dict) -> None:
    global _policy, _rollout
    _rollout = RolloutConfig(**rollout)
    _policy = trial_policy(export_dirs, _rollout)


def _run_one(job: tuple[float, float, int]) -> tuple[str, float | None]:
    coverage, angle, seed = job
    rec = run_policy_trial(_policy, MatchPose(coverage, angle), seed, config=_rollout)
    return rec.result.outcome.value, rec.summary()["median_timing_ms"].get("total")


def evaluate_exports(
    export_dirs: Sequence[str | Path],
    trials_per_pose: int = 20,
    rollout: RolloutConfig | None = None,
    workers: int = 2,
    poses: Sequence[MatchPose] = THESIS_POSES,
    on_progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Check (:func:`check_evaluation`), then run the protocol (:func:`run_evaluation`)."""
    rollout = rollout or RolloutConfig()
    dirs = check_evaluation(export_dirs, trials_per_pose, workers, rollout)
    return run_evaluation(dirs, trials_per_pose, rollout, workers, poses, on_progress)


def run_evaluation(
    dirs: list[str],
    trials_per_pose: int,
    rollout: RolloutConfig,
    workers: int,
    poses: Sequence[MatchPose] = THESIS_POSES,
    on_progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Run the protocol on ``dirs`` as :func:`check_evaluation` returned them; returns ``trials``, ``lit``,
    ``success_rate``, ``success_ci95`` (Wilson, fractions), ``outcomes`` (outcome → count),
    ``median_inference_ms`` (median over trials of each trial's median observe + infer), ``wall_min``
    and the options that ran. ``on_progress(done, total)`` after each trial."""
    from tactilab.robot.machine import cpu_model

    options = dataclasses.asdict(rollout)
    jobs = trial_jobs(poses, trials_per_pose)
    started = time.perf_counter()
    results = []
    ctx = multiprocessing.get_context("spawn")  # no forked onnxruntime / torch thread pools
    with ctx.Pool(min(workers, len(jobs)), initializer=_init_worker, initargs=(dirs, options)) as pool:
        for outcome in pool.imap(_run_one, jobs, chunksize=2):
            results.append(outcome)
            if on_progress is not None:
                on_progress(len(results), len(jobs))
    wall_s = time.perf_counter() - started
    counts = collections.Counter(outcome for outcome, _ in results)
    lit, n = counts.get("lit", 0), len(results)
    ci = wilson_interval(lit, n)
    timings = [ms for _, ms in results if ms is not None]
    return {
        "policies": dirs,
        "ensemble": len(dirs) > 1,
        "trials": n,
        "lit": lit,
        "success_rate": lit / n,
        "success_ci95": list(ci),
        "outcomes": dict(counts.most_common()),
        "trials_per_pose": trials_per_pose,
        "poses": len(poses),
        "chunk_samples": rollout.chunk_samples,
        "noise_scale": rollout.noise_scale,
        "precision": rollout.precision,
        "draw_threads": rollout.draw_threads,
        "latency_s": rollout.latency_s,
        "grasp_error": rollout.grasp_error,
        "median_inference_ms": round(statistics.median(timings), 3) if timings else None,
        "wall_min": round(wall_s / 60.0, 2),
        "workers": min(workers, len(jobs)),
        "cpu_model": cpu_model(),
    }
