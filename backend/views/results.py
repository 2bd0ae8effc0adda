"""Results aggregated from the trial tallies: per sensor combination, per pose, per perturbation."""

from __future__ import annotations

from collections import defaultdict

from sqlalchemy.orm import sessionmaker

from tactilab.backend.analysis.intervals import rate_with_interval
from tactilab.backend.training.policies import list_policies
from tactilab.backend.trials.store import tallies
from tactilab.backend.views import figures


def results_by_combination(sessions: sessionmaker, policy_ids: set[int] | None = None) -> dict:
    """``{"combos": {key: {"policies", "records", "mean", "n", "successes", "ci95", "robustness"}}}`` from
    decided trials. ``mean``: the mean of the per-pose rates (the thesis' average); ``ci95``: the Wilson
    95 % interval of the pooled ``successes`` of ``n``; robustness entries carry ``rate``, ``n``, ``ci95``.

    Trials of policies with the same sensor combination are pooled; unperturbed trials make
    the success grid, perturbed ones the robustness rates (per type).
    """
    combo_of = {
        p.id: figures.combination_key(p.sensors) for p in list_policies(sessions) if policy_ids is None or p.id in policy_ids
    }
    combos: dict[str, dict] = defaultdict(lambda: {"policies": set(), "records": [], "robustness": {}})
    for row in tallies(sessions):
        key = combo_of.get(row["policy_id"])
        if key is None:
            continue
        entry = combos[key]
        entry["policies"].add(row["policy_id"])
        if row["perturbation"] is None:
            entry["records"].append(
                {"coverage_mm": row["coverage_mm"], "angle_deg": row["angle_deg"], "successes": row["successes"], "n": row["n"]}
            )
        else:
            r = entry["robustness"].setdefault(row["perturbation"], {"successes": 0, "n": 0})
            r["successes"] += row["successes"]
            r["n"] += row["n"]
    out = {}
    for key, entry in combos.items():
        marg = figures.marginals(entry["records"]) if entry["records"] else None
        pooled = rate_with_interval(sum(r["successes"] for r in entry["records"]), sum(r["n"] for r in entry["records"]))
        out[key] = {
            "policies": sorted(entry["policies"]),
            "label": figures.combination_label(key),
            "records": entry["records"],
            "grid": figures.success_grid(entry["records"]) if entry["records"] else None,
            "mean": marg["mean"] if marg else None,
            "n": pooled["n"],
            "successes": pooled["successes"],
            "ci95": pooled["ci95"],
            "robustness": {k: rate_with_interval(v["successes"], v["n"]) for k, v in entry["robustness"].items()},
        }
    return {"combos": out}


def results_figures(results: dict) -> dict:
    """The Results page's figures: Fig 6.1 bars, Fig 6.2 heatmaps, Fig 6.3 marginals, Table 6.1."""
    combos = results["combos"]
    with_trials = {k: v for k, v in combos.items() if v["records"]}
    return {
        "mean_success": figures.mean_success_bars(
            {k: {"successes": v["successes"], "n": v["n"]} for k, v in with_trials.items()}
        ),
        "heatmaps": {k: figures.success_heatmap(v["records"], sensors=k) for k, v in with_trials.items()},
        "marginals": figures.marginal_success_bars({k: v["records"] for k, v in with_trials.items()}) if with_trials else None,
        "robustness": figures.robustness_table(
            {k: {t: r for t, r in v["robustness"].items()} for k, v in combos.items() if v["robustness"]}
        ),
    }
