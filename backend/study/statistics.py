"""The study's success figures with their uncertainty: per combination the pooled rate over
every training seed with its Wilson 95 % interval, the rate of each seed, their mean and
spread, success at the policy's own inference latency beside zero latency, the minutes
each training took, and the minutes from the datasets to an evaluated policy (train + export +
its 360 evaluation trials: the time a researcher waits for one result)."""

from __future__ import annotations

from typing import Callable

from tactilab.backend.analysis.intervals import rate_with_interval, seed_spread
from tactilab.backend.study.plan import StudyPlan
from tactilab.backend.study.stages import ComboStages
from tactilab.backend.views import figures

Rows = Callable[[str], list]
"""stage key → the stage's complete trial rows (``success`` attribute)."""


def _trial_index(row) -> str:
    """The job index a trial's plan key ends in (``study:<name>:<stage>:00042`` → ``00042``)."""
    return row.plan_key.rsplit(":", 1)[-1]


def _wins(rows) -> tuple[int, int]:
    return sum(bool(r.success) for r in rows), len(rows)


def seed_statistics(plan: StudyPlan, seeds: int, stages: dict, rows_of: Rows) -> dict:
    """Report keys ``seeds``, ``success_ci95``, ``success_by_seed``, ``success_seed_spread``,
    ``success_pooled``, ``success_at_latency``, ``train_minutes``, ``policy_minutes`` and ``train_machine``
    (per combination key)."""
    ci95, by_seed, spread, pooled, at_latency, minutes, policy_minutes, machine = {}, {}, {}, {}, {}, {}, {}, {}
    for sensors in plan.combinations:
        key = figures.combination_key(sensors)
        per_seed = [ComboStages.of(sensors, s) for s in range(seeds)]
        counts = [_wins(rows_of(k.eval)) for k in per_seed]
        wins, n = sum(c[0] for c in counts), sum(c[1] for c in counts)
        pooled[key] = rate_with_interval(wins, n)
        ci95[key] = pooled[key]["ci95"]
        by_seed[key] = [rate_with_interval(w, k)["rate"] for w, k in counts]
        spread[key] = seed_spread(by_seed[key])
        minutes[key] = [_train_minutes(k, stages) for k in per_seed]
        policy_minutes[key] = [_policy_minutes(k, stages) for k in per_seed]
        machine[key] = [_train_machine(stages.get(k.train, {})) for k in per_seed]
        at_latency[key] = _at_latency(per_seed[0], stages, rows_of)
    return {
        "seeds": seeds,
        "success_ci95": ci95,
        "success_by_seed": by_seed,
        "success_seed_spread": spread,
        "success_pooled": pooled,
        "success_at_latency": at_latency,
        "train_minutes": minutes,
        "policy_minutes": policy_minutes,
        "train_machine": machine,
    }


def _train_machine(stage: dict) -> dict | None:
    """Where one seed's training ran (``cpu``, ``threads``) and how fast the machine was then
    (``epoch_s_median``, s per epoch): None until the stage is done, or for a stage recorded before
    the fields existed."""
    if not stage.get("done") or "machine" not in stage:
        return None
    return {"cpu": stage["machine"], "threads": stage.get("threads"), "epoch_s_median": stage.get("epoch_s_median")}


def _minutes(stage_keys: list[str], stages: dict) -> float | None:
    """The stages' running minutes summed (None until all are done)."""
    parts = [stages.get(k, {}) for k in stage_keys]
    if not all(p.get("done") for p in parts):
        return None
    return round(sum(float(p.get("minutes") or 0.0) for p in parts), 2)


def _screen_keys(keys: ComboStages, stages: dict) -> list[str]:
    """The seed's screen stage when it has one: its candidates' epochs count as the policy's training."""
    return [keys.screen] if keys.screen in stages else []


def _train_minutes(keys: ComboStages, stages: dict) -> float | None:
    """Screen (if any) + train minutes of one seed's policy."""
    return _minutes(_screen_keys(keys, stages) + [keys.train], stages)


def _policy_minutes(keys: ComboStages, stages: dict) -> float | None:
    """Screen (if any) + train + export + evaluation minutes of one seed's policy (None until all are done)."""
    return _minutes(_screen_keys(keys, stages) + [keys.train, keys.export, keys.eval], stages)


def _at_latency(keys: ComboStages, stages: dict, rows_of: Rows) -> dict | None:
    """Seed-0 success at zero latency and at the policy's own measured latency, on the same trials
    (those the latency stage has finished)."""
    stage = stages.get(keys.eval_latency, {})
    late = rows_of(keys.eval_latency)
    if not late:
        return None
    # Same trials on both sides (index = pose and seed), also while the latency stage is still running.
    done = {_trial_index(r) for r in late}
    zero = rate_with_interval(*_wins([r for r in rows_of(keys.eval) if _trial_index(r) in done]))
    lagged = rate_with_interval(*_wins(late))
    drop = None if zero["rate"] is None or lagged["rate"] is None else round(zero["rate"] - lagged["rate"], 4)
    return {
        "latency_ms": stage.get("latency_ms"),
        "zero_latency": zero,
        "at_latency": lagged,
        "drop_points": None if drop is None else round(100 * drop, 2),
    }


def above_by_intervals(pooled: dict, baseline: str) -> bool | None:
    """Whether every combination of ``pooled`` (key → ``{"n", "ci95"}``, :func:`seed_statistics`) other
    than ``baseline`` lies above it by more than the intervals: its Wilson 95 % lower bound over the
    baseline's upper bound. None until the baseline and every other combination have trials."""
    base = pooled.get(baseline) or {}
    others = {k: v for k, v in pooled.items() if k != baseline}
    if not base.get("n") or not others or not all(v.get("n") for v in others.values()):
        return None
    return all(v["ci95"][0] > base["ci95"][1] for v in others.values())
