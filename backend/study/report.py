"""The study report: chapter 6 of the thesis from our data, beside the thesis's real-robot numbers."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from tactilab.backend.analysis.intervals import rate_with_interval
from tactilab.backend.analysis.strokes import stroke_profile
from tactilab.backend.storage.models import DatasetRow, DemoRow, DemoStatus, TrialRow
from tactilab.backend.study.explain import explain_ranking
from tactilab.backend.study.plan import StudyPlan
from tactilab.backend.study.stages import ComboStages
from tactilab.backend.study.statistics import above_by_intervals, seed_statistics
from tactilab.backend.trials.store import load_artifact
from tactilab.backend.views import figures, figures_analysis


def _trials(sessions: sessionmaker, study: str, stage: str) -> list[TrialRow]:
    with sessions() as session:
        return list(
            session.scalars(
                select(TrialRow).where(TrialRow.plan_key.like(f"study:{study}:{stage}:%"), TrialRow.status == "complete")
            )
        )


def _rows_cache(sessions: sessionmaker, study: str):
    """stage key → its complete trial rows, each stage read once per report."""
    cache: dict[str, list[TrialRow]] = {}

    def rows_of(stage: str) -> list[TrialRow]:
        if stage not in cache:
            cache[stage] = _trials(sessions, study, stage)
        return cache[stage]

    return rows_of


POLICY_MINUTES_TARGET = 20.0
"""Minutes from the built datasets to an evaluated full-sensor policy (train + export + 360 trials)."""
LATENCY_DROP_TARGET_POINTS = 5.0
"""A policy whose success at its own inference latency falls more than this (percentage points) is not working."""


def _ranking(values: dict[str, float | None]) -> list[str]:
    return [k for k, v in sorted(values.items(), key=lambda kv: -(kv[1] if kv[1] is not None else -1.0))]


def build_report(
    data_dir: Path, sessions: sessionmaker, plan: StudyPlan, name: str | None = None, with_figures: bool = True
) -> dict:
    """Report dict with the keys of the issue (``success_by_combo``, ``success_grid``, ``robustness``,
    ``eval_trials_per_hour``, ``stage_minutes``), the uncertainty of every rate (``success_ci95``,
    ``seeds``, ``success_by_seed``, ``success_seed_spread``, ``success_pooled``, ``success_at_latency``,
    ``train_minutes``: :func:`~.statistics.seed_statistics`; rates pool every seed's trials) plus the thesis numbers, how the evaluation
    trials ended per combination (``outcomes_by_combo``: why one combination beats another), λ
    and pose recovery. ``stage_minutes`` counts the time each stage ran, summed over the runs that
    worked on it (a stage resumed in a later session does not count the pause)."""
    name = name or plan.name
    folder = Path(data_dir) / "studies" / name
    state = json.loads((folder / "study.json").read_text()) if (folder / "study.json").exists() else {"stages": {}}
    stages = state["stages"]
    seeds = max(int(state.get("plan", {}).get("seeds", 1)), plan.seeds)
    if plan.dataset is None and state.get("plan", {}).get("dataset"):
        # The study trained on another study's demos (--demos-from): the report need not be told again.
        plan = replace(plan, dataset=state["plan"]["dataset"])
    rows_of = _rows_cache(sessions, name)
    combos = _per_combination(plan, seeds, stages, rows_of)
    success_by_combo, n_by_combo, outcomes = combos["success_by_combo"], combos["n_by_combo"], combos["outcomes"]
    eval_records, robustness, trials_per_hour = combos["eval_records"], combos["robustness"], combos["trials_per_hour"]
    full = figures.combination_key(plan.combinations[0])
    measured_rank = _ranking(success_by_combo)
    thesis_rank = _ranking({k: v for k, v in figures.THESIS_MEAN_SUCCESS.items() if k in success_by_combo})
    stats = seed_statistics(plan, seeds, stages, rows_of)
    report = {
        "study": name,
        "plan": plan.as_dict(),
        "success_by_combo": success_by_combo,
        "trials_by_combo": n_by_combo,
        **stats,
        "success_grid": combos["success_grid"],
        "outcomes_by_combo": outcomes,
        "robustness": robustness,
        "eval_trials_per_hour": round(float(np.median(trials_per_hour)), 1) if trials_per_hour else None,
        "stage_minutes": {k: v.get("minutes") for k, v in stages.items() if v.get("done")},
        "stages_done": sorted(k for k, v in stages.items() if v.get("done")),
        "thesis": {"success_by_combo": figures.THESIS_MEAN_SUCCESS, "robustness": figures.THESIS_ROBUSTNESS},
        "ranking": {
            "measured": measured_rank,
            "thesis": thesis_rank,
            "same_as_thesis": measured_rank == thesis_rank,
            "explanation": explain_ranking(
                measured_rank, success_by_combo, n_by_combo, outcomes, figures.THESIS_MEAN_SUCCESS, stats["success_by_seed"]
            ),
        },
        "targets": _targets(success_by_combo, full, stats),
        "pose_recovery": {
            figures.combination_key(s): _offdiag(stages.get(ComboStages.of(s).pose_recovery, {}).get("similarity"))
            for s in plan.combinations
        },
    }
    report["strokes"] = {
        "demos": _demo_strokes(sessions, plan.dataset_of(name)),
        **{
            k: stroke_profile((r.outcome, (r.events or {}).get("stroke")) for r in rows)
            for k, rows in combos["eval_rows"].items()
        },
    }
    report["responsiveness"] = _responsiveness(data_dir, sessions, combos["eval_rows"].get(full, []), with_figures)
    if with_figures:
        report["figures"] = _report_figures(plan, stages, stats, eval_records, outcomes, robustness)
    return report


def _per_combination(plan: StudyPlan, seeds: int, stages: dict, rows_of) -> dict:
    """Success, grid, outcomes and robustness of each combination's evaluation trials (every seed pooled)."""
    out = {
        k: {} for k in ("success_by_combo", "success_grid", "robustness", "n_by_combo", "outcomes", "eval_rows", "eval_records")
    }
    out["trials_per_hour"] = []
    for sensors in plan.combinations:
        key, stage = figures.combination_key(sensors), ComboStages.of(sensors)
        rows = [r for seed in range(seeds) for r in rows_of(ComboStages.of(sensors, seed).eval)]
        out["eval_rows"][key] = rows
        records = out["eval_records"][key] = [
            {"coverage_mm": r.coverage_class_mm, "angle_deg": r.angle_class_deg, "success": bool(r.success)} for r in rows
        ]
        out["n_by_combo"][key] = len(rows)
        out["outcomes"][key] = _outcome_counts(rows)
        if records:
            out["success_grid"][key] = figures.success_grid(records)["rates"]
            out["success_by_combo"][key] = figures.marginals(records)["mean"]
        out["robustness"][key] = {}
        for kind in plan.perturbations:
            rrows = rows_of(stage.robust(kind))
            wins = rate_with_interval(sum(bool(r.success) for r in rrows), len(rrows))
            out["robustness"][key][kind] = {"success_rate": wins["rate"], "n": wins["n"], "ci95": wins["ci95"]}
        rate = stages.get(stage.eval, {}).get("trials_per_hour")
        if rate:
            out["trials_per_hour"].append(rate)
    return out


def _targets(success_by_combo: dict, full: str, stats: dict) -> dict:
    """The study's pass/fail figures (None until what they need has run): a full-sensor policy at
    ≥ 60 % (mean of the seeds) within 20 minutes each; the seeds' mean ≥ 70 % with every seed ≥ 60 %;
    success at the policy's own latency within 5 points of zero latency; every tactile combination above
    vision alone by more than the intervals."""
    seed_rates, seed_minutes = stats["success_by_seed"].get(full) or [], stats["policy_minutes"].get(full) or []
    seeds_done = bool(seed_rates) and all(r is not None for r in seed_rates)
    fast = None
    if seeds_done and all(m is not None for m in seed_minutes):
        fast = sum(seed_rates) / len(seed_rates) >= 0.6 and max(seed_minutes) <= POLICY_MINUTES_TARGET
    drop = (stats["success_at_latency"].get(full) or {}).get("drop_points")
    return {
        "full_sensor_ge_0_6_within_20_min": fast,
        "full_sensor_success_ge_0_6": (success_by_combo.get(full) or 0.0) >= 0.6 if full in success_by_combo else None,
        "full_sensor_seed_mean_ge_0_7_each_ge_0_6": (
            sum(seed_rates) / len(seed_rates) >= 0.7 and min(seed_rates) >= 0.6 if seeds_done else None
        ),
        "latency_drop_le_5_points": None if drop is None else drop <= LATENCY_DROP_TARGET_POINTS,
        "tactile_beats_vision_only": above_by_intervals(stats["success_pooled"], "realsense"),
    }


def _report_figures(plan: StudyPlan, stages: dict, stats: dict, eval_records: dict, outcomes: dict, robustness: dict) -> dict:
    return {
        "mean_success": figures.mean_success_bars(
            {k: {"successes": v["successes"], "n": v["n"]} for k, v in stats["success_pooled"].items() if v["n"]}
        ),
        "heatmaps": {k: figures.success_heatmap(records, sensors=k) for k, records in eval_records.items() if records},
        "marginals": figures.marginal_success_bars({k: r for k, r in eval_records.items() if r})
        if any(eval_records.values())
        else None,
        "outcomes": figures.outcome_bars({k: v for k, v in outcomes.items() if v}) if any(outcomes.values()) else None,
        "robustness": figures.robustness_table(
            {k: {t: v["success_rate"] for t, v in r.items() if v["n"]} for k, r in robustness.items()}
        ),
        "pose_recovery": {
            figures.combination_key(s): figures_analysis.pose_similarity_heatmap(
                np.asarray(st["similarity"]), st["labels"], sensors=s
            )
            for s in plan.combinations
            if (st := stages.get(ComboStages.of(s).pose_recovery, {})).get("similarity")
        },
    }


def _demo_strokes(sessions: sessionmaker, dataset: str) -> dict:
    """Stroke profile of the dataset's complete demos: the demonstrator's strokes, to hold a policy's against."""
    with sessions() as session:
        demos = session.scalars(
            select(DemoRow).join(DatasetRow).where(DatasetRow.name == dataset, DemoRow.status == DemoStatus.COMPLETE.value)
        ).all()
        return stroke_profile((d.outcome, (d.events or {}).get("stroke")) for d in demos)


def _outcome_counts(rows: list[TrialRow]) -> dict[str, int]:
    """Trials per outcome; an operator's correction overrides the simulator's verdict."""
    counts: dict[str, int] = {}
    for r in rows:
        name = ("lit" if r.operator_outcome == "success" else r.operator_outcome) or r.outcome or "unknown"
        counts[name] = counts.get(name, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def _offdiag(similarity) -> dict | None:
    if not similarity:
        return None
    m = np.asarray(similarity, dtype=float)
    off = m[~np.eye(len(m), dtype=bool)]
    return {"mean_off_diagonal": round(float(off.mean()), 4), "min": round(float(off.min()), 4), "poses": len(m)}


def _responsiveness(data_dir: Path, sessions: sessionmaker, rows: list[TrialRow], with_figure: bool) -> dict | None:
    """λ per modality of the first successful full-sensor trial (Fig 6.4)."""
    from tactilab.policy.analysis import responsiveness_by_modality

    chosen = next((r for r in rows if r.success and r.artifact_path), None)
    if chosen is None:
        return None
    arrays = load_artifact(data_dir, sessions, chosen.id)
    latents = {k[len("latent_") :]: v for k, v in arrays.items() if k.startswith("latent_")}
    t, lam = responsiveness_by_modality(latents, arrays["t_s"])
    events = chosen.events or {}
    contact = events.get("first_contact_t_s")
    summary = {}
    for s, v in lam.items():
        v = np.asarray(v)
        before = v[t < contact] if contact is not None else v[:0]
        after = v[t >= contact] if contact is not None else v
        summary[s] = {
            "mean_before_contact": float(before.mean()) if len(before) else None,
            "mean_after_contact": float(after.mean()) if len(after) else None,
            "max": float(v.max()) if len(v) else None,
        }
    out = {"trial_id": chosen.id, "events": events, "by_modality": summary}
    if with_figure:
        out["figure"] = figures_analysis.responsiveness_figure(
            t, lam, events, title=f"Trial {chosen.id}: temporal responsiveness λ"
        )
    return out
