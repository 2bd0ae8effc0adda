"""The study's seed screen (``--screen-candidates``): real training runs, trials and report on the tiny plan."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from tactilab.app.cli_study import plan_from_args
from tactilab.backend.storage.db import default_database_url, init_db
from tactilab.backend.study.plan import STUDY_PLANS
from tactilab.backend.study.report import build_report
from tactilab.backend.study.runner import run_study
from tactilab.backend.study.screen import candidate_run_dir, candidate_seed, choose_candidate, screen_row
from tactilab.backend.study.service import StudyService
from tactilab.backend.study.stages import stage_keys
from tactilab.policy.train import runlog


def test_candidates_are_chosen_by_the_lowest_held_out_score():
    cands = [{"candidate": 0, "score": 20.6}, {"candidate": 1, "score": 18.8}, {"candidate": 2, "score": None}]
    assert choose_candidate(cands)["candidate"] == 1
    assert choose_candidate([{"candidate": 1, "score": 5.0}, {"candidate": 0, "score": 5.0}])["candidate"] == 0
    assert choose_candidate([{"candidate": 1, "score": None}, {"candidate": 0, "score": None}])["candidate"] == 0
    with pytest.raises(ValueError):
        choose_candidate([])
    # Candidate 0 is the seed an unscreened study trains, in the same folder.
    assert candidate_seed(1, 0) == 1 and candidate_seed(1, 2) == 2001
    assert candidate_run_dir("runs/RS", 0).name == "RS" and candidate_run_dir("runs/RS~s1", 1).name == "RS~s1~c1"


def test_screen_options_are_checked_before_anything_runs():
    tiny = STUDY_PLANS["tiny"]
    for bad in ({"screen_candidates": 0}, {"screen_candidates": 9}, {"screen_candidates": 1.5}, {"screen_epochs": 0}):
        with pytest.raises(ValueError, match="screen_"):
            dataclasses.replace(tiny, **bad)
    with pytest.raises(ValueError, match="below the training epochs"):
        dataclasses.replace(tiny, train_max_steps=None, train_epochs=12, screen_candidates=2, screen_epochs=12)
    from tactilab.app.cli import build_parser

    args = build_parser().parse_args(
        "study --plan fast --preset cpu --epochs 48 --screen-candidates 2 --eval-every 12 --no-latency-eval".split()
    )
    plan = plan_from_args(args)
    assert (plan.screen_candidates, plan.screen_epochs, plan.train_epochs) == (2, 12, 48)
    assert plan.latency_eval is False


def _camera_only_tiny_plan(**changes):
    """The tiny plan cut to the wrist camera, one pose, no robustness / latency / pose-recovery stages."""
    return dataclasses.replace(
        STUDY_PLANS["tiny"],
        combinations=(("realsense",),),
        eval_poses=STUDY_PLANS["tiny"].eval_poses[:1],
        perturbations=(),
        pose_recovery=False,
        latency_eval=False,
        preset_overrides={"n_layers": 1, "d_model": 64, "encoder_width": 4, "latent_dim": 16},
        **changes,
    )


def test_tiny_study_screens_two_seeds_and_trains_on_the_better(tmp_path):
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    sessions = init_db(default_database_url(data_dir))
    plan = _camera_only_tiny_plan(
        eval_trials_per_pose=2,
        train_max_steps=None,
        train_epochs=2,
        screen_candidates=2,
        screen_epochs=1,
        rollout_options={"precision": "int8"},  # the quantised export path rides along
    )
    state = run_study(data_dir, sessions, plan, "scr")
    stages = state["stages"]
    assert sorted(k for k, v in stages.items() if v["done"]) == sorted(stage_keys(plan))
    assert stage_keys(plan).index("screen:RS") < stage_keys(plan).index("train:RS")
    screen = stages["screen:RS"]
    cands = screen["candidates"]
    assert [c["seed"] for c in cands] == [0, 1000] and all(c["epoch"] == 1 and c["score"] > 0 for c in cands)
    best = min(cands, key=lambda c: c["score"])
    assert screen["chosen_seed"] == best["seed"] and screen["chosen_run_dir"] == best["run_dir"]
    other = next(c for c in cands if c is not best)
    # The loser stopped at the screen epoch, resumable; the chosen one went on to the end of its schedule.
    assert runlog.read_status(other["run_dir"])["state"] == "paused"
    assert [r["epoch"] for r in runlog.read_metrics(other["run_dir"])] == [1]
    assert runlog.read_status(best["run_dir"])["state"] == "finished"
    assert [r["epoch"] for r in runlog.read_metrics(best["run_dir"])] == [1, 2]
    assert screen_row(best["run_dir"], 1)["test_action_score"] == best["score"]
    assert stages["train:RS"]["seed"] == best["seed"] and stages["train:RS"]["epochs"] == 2
    assert stages["export:RS"]["export_dir"].startswith(best["run_dir"])
    manifest = json.loads((Path(stages["export:RS"]["export_dir"]) / "manifest.json").read_text())
    assert set(manifest["files"]) == {"fp32", "int8"} and manifest["parity"]["int8"]
    page = list(StudyService(data_dir).get("scr")["stages"])  # the Study page's order: the screen first
    assert page.index("screen:RS") < page.index("train:RS") < page.index("eval:RS")
    report = build_report(data_dir, sessions, plan, "scr", with_figures=False)
    assert report["trials_by_combo"] == {"realsense": 2}
    minutes = report["train_minutes"]["realsense"][0]
    assert minutes == pytest.approx(screen["minutes"] + stages["train:RS"]["minutes"], abs=0.011)
    assert json.loads(json.dumps(report, default=str))["plan"]["screen_candidates"] == 2


def test_a_study_resumed_with_int8_trials_adds_the_int8_models_to_its_export(tmp_path):
    """The export stage ran without int8 models; resumed with ``precision`` int8, the same folder gets them."""
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    sessions = init_db(default_database_url(data_dir))
    plan = _camera_only_tiny_plan(eval_trials_per_pose=1)
    export_dir = Path(run_study(data_dir, sessions, plan, "q8")["stages"]["export:RS"]["export_dir"])
    assert set(json.loads((export_dir / "manifest.json").read_text())["files"]) == {"fp32"}
    run_study(data_dir, sessions, dataclasses.replace(plan, rollout_options={"precision": "int8"}), "q8")
    assert set(json.loads((export_dir / "manifest.json").read_text())["files"]) == {"fp32", "int8"}
