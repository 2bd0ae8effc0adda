"""Draw the figures of docs/results.md from docs/results_data.json (or a study's own state file).

    pip install "matplotlib>=3.8"            # or: pip install -e ".[docs]"
    python docs/make_plots.py                 # writes docs/results_success.png, results_recipes.png,
                                              # results_time_to_policy.png, results_stage_minutes.png
    python docs/make_plots.py --study-json data/studies/thesis/study.json   # stage minutes of that study

Only matplotlib and the standard library: the figures can be redrawn without installing tactilab.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

DOCS = Path(__file__).resolve().parent
Z_95 = 1.959963984540054
"""Two-sided 95 % quantile of the standard normal distribution."""
LABELS = {
    "realsense+gelsight+evetac": "{RS, GS, ET}",
    "realsense+gelsight": "{RS, GS}",
    "realsense+evetac": "{RS, ET}",
    "gelsight+evetac": "{GS, ET}",
    "realsense": "{RS}",
}


def wilson_interval(successes: float, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` of a success rate, as fractions in [0, 1]."""
    if trials <= 0:
        raise ValueError("trials must be positive")
    rate = successes / trials
    denominator = 1.0 + z * z / trials
    centre = (rate + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(rate * (1.0 - rate) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def successes_of(entry: dict, trials: int) -> int:
    """Trials lit: the stored count, else the stored rate times ``trials`` rounded to a whole trial."""
    return int(entry["lit"]) if "lit" in entry else round(entry["success"] * trials)


def success_rows(data: dict) -> list[dict]:
    """Per combination: label, ours (k, n, rate, interval) and the thesis' rate and interval."""
    study, thesis = data["study"], data["thesis_real_robot"]
    n, n_thesis = study["trials_per_combination"], thesis["trials_per_combination"]
    rows = []
    for combo in study["combinations"]:
        k = successes_of(combo, n)
        # The thesis gives rounded rates only; its interval is taken at that rate.
        k_thesis = thesis["success"][combo["sensors"]] * n_thesis
        rows.append(
            {
                "sensors": combo["sensors"],
                "label": LABELS[combo["sensors"]],
                "k": k,
                "n": n,
                "rate": k / n,
                "ci": wilson_interval(k, n),
                "thesis_rate": k_thesis / n_thesis,
                "thesis_ci": wilson_interval(k_thesis, n_thesis),
                "n_thesis": n_thesis,
            }
        )
    return rows


def plot_grouped_bars(rows: list[dict], series: tuple, path: Path, title: str, width: float, annotate: str) -> None:
    """Grouped bars with Wilson 95 % whiskers: one bar per ``(key, ci_key, colour, name)`` of ``series``
    per row, the rate of ``annotate`` (a key of the first series) written above its bar."""
    fig, ax = plt.subplots(figsize=(8.0, 4.0), dpi=120)
    xs = range(len(rows))
    first_offset = -width * (len(series) - 1) / 2
    for index, (key, ci_key, colour, name) in enumerate(series):
        offset = first_offset + index * width
        heights = [100 * r[key] for r in rows]
        low = [100 * (r[key] - r[ci_key][0]) for r in rows]
        high = [100 * (r[ci_key][1] - r[key]) for r in rows]
        ax.bar([x + offset for x in xs], heights, width, yerr=[low, high], capsize=2, color=colour, label=name)
    ci_key = series[0][1]
    for x, r in zip(xs, rows):
        ax.annotate(f"{100 * r[annotate]:.1f} %", (x + first_offset, 100 * r[ci_key][1] + 1.5), ha="center", fontsize=7)
    ax.set_xticks(list(xs), [r["label"] for r in rows])
    ax.set_ylabel("success over 18 poses (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=7, frameon=False)
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_success(rows: list[dict], path: Path) -> None:
    """Our simulated thesis study beside the thesis' real robot."""
    series = (
        ("rate", "ci", "#4C72B0", f"tactilab simulator (n = {rows[0]['n']} each)"),
        ("thesis_rate", "thesis_ci", "#BBBBBB", f"thesis, real robot (n = {rows[0]['n_thesis']} each)"),
    )
    title = "Success per sensor combination, Wilson 95 % intervals"
    plot_grouped_bars(rows, series, path, title, width=0.38, annotate="rate")


def recipe_rows(data: dict) -> list[dict]:
    """Per combination: the fast plan pooled over its seeds, the full-stroke study where measured, the
    80-epoch thesis study, the real robot."""
    rows = success_rows(data)
    add_pooled_over_seeds(rows, data["fast_study"], "fast")
    if "full_stroke_study" in data:
        add_pooled_over_seeds(rows, data["full_stroke_study"], "full")
    return rows


def add_pooled_over_seeds(rows: list[dict], study: dict, prefix: str) -> None:
    """Adds ``<prefix>_k``, ``_n``, ``_rate`` and ``_ci`` to each row of :func:`success_rows`: the
    trials ``study`` lit per combination, summed over its seeds (``lit_by_seed``)."""
    by_sensors = {c["sensors"]: c for c in study["combinations"]}
    n = study["trials_per_combination"]
    for row in rows:
        k = sum(int(lit) for lit in by_sensors[row["sensors"]]["lit_by_seed"])
        row.update({f"{prefix}_k": k, f"{prefix}_n": n, f"{prefix}_rate": k / n, f"{prefix}_ci": wilson_interval(k, n)})


def plot_recipes(rows: list[dict], path: Path) -> None:
    """The fast recipe, the 80-epoch recipe, the full-stroke recipe where measured, and the thesis' real
    robot per combination."""
    series = (
        ("fast_rate", "fast_ci", "#DD8452", f"fast plan: cpu-fast, 20 epochs, 2 seeds (n = {rows[0]['fast_n']})"),
        ("rate", "ci", "#4C72B0", f"thesis plan: cpu, 80 epochs, 1 seed (n = {rows[0]['n']})"),
        ("thesis_rate", "thesis_ci", "#BBBBBB", f"thesis, real robot (n = {rows[0]['n_thesis']})"),
    )
    width, title = 0.27, "Two training recipes in the simulator beside the real robot, Wilson 95 % intervals"
    if "full_rate" in rows[0]:
        label = f"full-stroke demos, cpu, 48 epochs, 4 draws, 1 seed (n = {rows[0]['full_n']})"
        series = (("full_rate", "full_ci", "#55A868", label), *series)
        width, title = 0.21, "Three training recipes in the simulator beside the real robot, Wilson 95 % intervals"
    plot_grouped_bars(rows, series, path, title, width=width, annotate=series[0][0])


def plot_time_to_policy(data: dict, path: Path) -> None:
    """Full-sensor success against training minutes: one point per training run (seed), one marker per
    recipe, coloured by action head; hollow markers ran on the slower machine."""
    block = data["full_sensor_recipes"]
    fast = next(c for c in data["fast_study"]["combinations"] if c["slug"] == "RS-GS-ET")
    fast_runs = [
        {
            "recipe": "flow b32 20 ep ¹",
            "head": "flow",
            "train_minutes": minutes,
            "lit": lit,
            "trials": 360,
            "slower_machine": True,
        }
        for lit, minutes in zip(fast["lit_by_seed"], fast["train_minutes"])
    ]
    colours = {"flow": "#DD8452", "ddpm": "#4C72B0"}
    markers = iter("^oDsPvX*hp<>")
    recipe_marker: dict[str, str] = {}
    fig, ax = plt.subplots(figsize=(8.0, 4.2), dpi=120)
    for run in fast_runs + block["runs"]:
        k, n = int(run["lit"]), int(run["trials"])
        low, high = wilson_interval(k, n)
        rate = k / n
        recipe = run["recipe"]
        first = recipe not in recipe_marker
        if first:
            recipe_marker[recipe] = next(markers)
        marker = recipe_marker[recipe]
        colour = colours[run["head"]]
        ax.errorbar(
            run["train_minutes"],
            100 * rate,
            yerr=[[100 * (rate - low)], [100 * (high - rate)]],
            fmt=marker,
            color=colour,
            mfc="white" if run.get("slower_machine") else colour,
            capsize=2,
            markersize=6,
            label=recipe if first else None,
        )
    ax.axhline(60, color="#999999", lw=0.8, ls="--")
    ax.axvline(block["budget_train_minutes"], color="#999999", lw=0.8, ls=":")
    ax.set_xlabel(f"training minutes (datasets built), {block['machine_short']}; ¹ a 1.45× slower machine")
    ax.set_ylabel("success, 18 poses × 20 trials (%)")
    ax.set_ylim(0, 100)
    ax.set_xlim(0, None)
    ax.set_title("Full-sensor success against training time, one point per seed, Wilson 95 %")
    ax.legend(loc="upper left", fontsize=7, frameon=False)
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def stage_minutes_from_study(study_json: Path) -> dict[str, dict[str, float]]:
    """``{combination slug: {stage kind: minutes}}`` from a study's ``study.json`` (collection under ``all``)."""
    stages = json.loads(study_json.read_text())["stages"]
    minutes: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for key, stage in stages.items():
        if "minutes" not in stage:
            continue
        kind, _, rest = key.partition(":")
        combo = rest.split(":")[0] if rest else "all"
        minutes[combo][kind] += float(stage["minutes"])
    return {combo: dict(kinds) for combo, kinds in minutes.items()}


def plot_stage_minutes_of_study(minutes: dict[str, dict[str, float]], path: Path) -> None:
    """Stacked bars: minutes of each stage kind per combination, as the study recorded them."""
    kinds = sorted({kind for kinds in minutes.values() for kind in kinds})
    combos = list(minutes)
    fig, ax = plt.subplots(figsize=(7.5, 4.0), dpi=120)
    bottom = [0.0] * len(combos)
    for kind in kinds:
        values = [minutes[c].get(kind, 0.0) for c in combos]
        ax.bar(combos, values, bottom=bottom, label=kind)
        bottom = [b + v for b, v in zip(bottom, values)]
    ax.set_ylabel("minutes")
    ax.set_title(f"Stage minutes per combination (total {sum(bottom) / 60:.1f} h)")
    ax.legend(fontsize=8, frameon=False)
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_stage_minute_ranges(stage_minutes: dict, path: Path) -> None:
    """Range bars (lowest to highest of the five combinations) of the stage minutes that were kept."""
    ranges = stage_minutes["ranges_per_combination"]
    fig, ax = plt.subplots(figsize=(7.5, 2.6), dpi=120)
    for y, (low, high) in enumerate(ranges.values()):
        ax.barh(y, high - low, left=low, height=0.5, color="#4C72B0")
        ax.annotate(f"{low}–{high} min", (high + 1.5, y), va="center", fontsize=8)
    ax.set_yticks(range(len(ranges)), list(ranges))
    ax.set_xlabel("minutes per sensor combination (range over the five)")
    ax.set_xlim(0, 110)
    ax.set_title(f"Thesis study: stage minutes (whole study {stage_minutes['study_total_hours']} h, 2 cores)")
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DOCS / "results_data.json")
    parser.add_argument("--study-json", type=Path, help="a study's state file: plot its recorded stage minutes")
    parser.add_argument("--out", type=Path, default=DOCS)
    args = parser.parse_args()
    data = json.loads(args.data.read_text())
    rows = success_rows(data)
    plot_success(rows, args.out / "results_success.png")
    plot_recipes(recipe_rows(data), args.out / "results_recipes.png")
    plot_time_to_policy(data, args.out / "results_time_to_policy.png")
    if args.study_json is not None:
        plot_stage_minutes_of_study(stage_minutes_from_study(args.study_json), args.out / "results_stage_minutes.png")
    else:
        plot_stage_minute_ranges(data["study"]["stage_minutes"], args.out / "results_stage_minutes.png")
    for r in rows:
        lo, hi = r["ci"]
        tlo, thi = r["thesis_ci"]
        print(
            f"{r['label']:>14}  {r['k']:3d}/{r['n']}  {100 * r['rate']:5.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"
            f"   thesis {100 * r['thesis_rate']:5.1f} % [{100 * tlo:.1f}, {100 * thi:.1f}]"
        )


if __name__ == "__main__":
    main()
