"""Seed screening: try several training seeds for a few epochs, keep the one that fits best.

Training runs of one recipe part early: in the 48-epoch full-stroke study the seeds whose held-out
action error was higher at epoch 12 stayed higher to the end, and lit 52–62 % of the trials where
the others lit 74–78 % (docs/results.md). A screen trains each of N candidate seeds for
``screen_epochs`` epochs **of the full schedule** (:func:`~tactilab.policy.train.trainer.train` with
``until_epoch``), compares their EMA policies on the held-out demos with the score that keeps
``best.pt`` (action error mm + deg), and lets only the lowest go on: because the schedule and every
random draw are the full run's, the chosen candidate ends exactly where its uninterrupted run would.
No trial runs before the choice, so the closed-loop evaluation stays untouched by it. Cost: (N − 1) ×
``screen_epochs`` extra epochs per policy, counted in the report's ``train_minutes``.
"""

from __future__ import annotations

from pathlib import Path

from tactilab.policy.train import runlog

CANDIDATE_SEED_STRIDE = 1000
"""Candidate j of study seed s trains with seed ``s + 1000·j``: candidate 0 is the seed an unscreened
study uses, and the candidates of different study seeds never coincide (seeds ≤ 16)."""


def candidate_seed(seed: int, candidate: int) -> int:
    """The training seed of candidate ``candidate`` of study seed ``seed``."""
    return int(seed) + CANDIDATE_SEED_STRIDE * int(candidate)


def candidate_run_dir(run_dir: Path, candidate: int) -> Path:
    """Candidate 0 trains in the seed's own run folder, candidate j ≥ 1 beside it in ``<folder>~c<j>``."""
    run_dir = Path(run_dir)
    return run_dir if candidate == 0 else run_dir.with_name(f"{run_dir.name}~c{candidate}")


def choose_candidate(candidates: list[dict]) -> dict:
    """The candidate with the lowest held-out ``score`` (ties and missing scores: the lower index).

    ``candidates``: dicts with ``candidate`` (index) and ``score`` (float or None); ValueError if empty.
    """
    if not candidates:
        raise ValueError("no candidates to choose from")
    scored = [c for c in candidates if c.get("score") is not None]
    if not scored:
        return min(candidates, key=lambda c: c["candidate"])
    return min(scored, key=lambda c: (float(c["score"]), c["candidate"]))


def screen_row(run_dir: Path, screen_epoch: int) -> dict:
    """The metrics row a candidate is judged by: its evaluated row at ``screen_epoch`` (also when the run
    went further before, e.g. an unscreened study screened later), else its last evaluated row before
    it; ``{}`` when it has none."""
    evaluated = [r for r in runlog.read_metrics(run_dir) if r.get("test_action_score") is not None]
    before = [r for r in evaluated if r["epoch"] <= screen_epoch]
    return before[-1] if before else {}
