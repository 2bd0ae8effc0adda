"""The tiny study end to end, killed mid-campaign and resumed one combination at a time (real processes, SQLite, simulator)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from tactilab.backend.storage.db import default_database_url, init_db
from tactilab.backend.storage.models import TrialRow
from tactilab.backend.study.lock import StudyRunning
from tactilab.backend.study.plan import STUDY_PLANS
from tactilab.backend.study.report import build_report
from tactilab.backend.study.runner import recorded_demo_count
from tactilab.backend.study.service import StudyService
from tactilab.backend.study.stages import stage_keys
from tactilab.robot.machine import cpu_model


def study_cmd(data_dir, *extra):
    return [sys.executable, "-m", "tactilab.app.cli", "study", "--plan", "tiny", "--data-dir", str(data_dir), *extra]


def test_tiny_study_survives_sigkill_mid_campaign_and_fills_the_report(tmp_path):
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    state_path = data_dir / "studies" / "tiny" / "study.json"
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    proc = subprocess.Popen(
        study_cmd(data_dir), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    sessions = init_db(default_database_url(data_dir))
    deadline = time.monotonic() + 240
    killed_in = None
    studies, second_refused = StudyService(data_dir), False
    while time.monotonic() < deadline and proc.poll() is None:
        if state_path.exists():
            stages = json.loads(state_path.read_text())["stages"]
            if not second_refused and "collect" in stages:
                # one process per study: the dashboard sees the terminal's run, a second run is refused
                assert studies.get("tiny")["running"] and studies.get("tiny")["running_in"] == f"pid {proc.pid}"
                with pytest.raises(StudyRunning, match="already running"):
                    studies.start("tiny")
                second = subprocess.run(study_cmd(data_dir), env=env, capture_output=True, text=True, timeout=60)
                assert second.returncode == 3 and f"already running (pid {proc.pid})" in second.stderr
                second_refused = True
            with sessions() as session:
                running = session.query(TrialRow).filter_by(status="running").count()
            if "eval:GS-ET" in stages and running:
                os.killpg(proc.pid, signal.SIGKILL)  # the study and its trial workers
                killed_in = "eval:GS-ET"
                break
        time.sleep(0.05)
    proc.wait(30)
    assert killed_in, proc.stderr.read().decode()[-2000:]
    assert second_refused and not studies.get("tiny")["running"]  # the kernel dropped the dead run's lock
    before = json.loads(state_path.read_text())["stages"]
    assert before["collect"]["done"] and before["export:GS-ET"]["done"] and not before["eval:GS-ET"]["done"]

    bad = subprocess.run(study_cmd(data_dir, "--only", "GS"), env=env, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no combination GS" in bad.stderr and "GS-ET, RS" in bad.stderr

    res = subprocess.run(study_cmd(data_dir, "--json", "--only", "GS-ET"), env=env, capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    partial = json.loads(state_path.read_text())["stages"]
    assert partial["pose_recovery:GS-ET"]["done"] and not any(k.endswith(":RS") or ":RS:" in k for k in partial)

    # The rest, now with a second training seed per combination.
    res = subprocess.run(study_cmd(data_dir, "--json", "--seeds", "2"), env=env, capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    after = json.loads(state_path.read_text())["stages"]
    two_seeds = dataclasses.replace(STUDY_PLANS["tiny"], seeds=2)
    assert sorted(after) == sorted(stage_keys(two_seeds))  # the page's order names every stage the runner ran
    for key in ("collect", "train:GS-ET", "export:GS-ET"):  # finished stages are not redone
        assert after[key]["started_at"] == before[key]["started_at"] and after[key].get("resumed", 0) == 0, key
    assert after["eval:GS-ET"]["resumed"] == 1 and after["eval:GS-ET"]["trials"] == 4
    # the pause between the kill and the resume is not running time
    assert 0 < after["eval:GS-ET"]["minutes"] < after["eval:GS-ET"]["wall_minutes"]
    with sessions() as session:
        keys = [r.plan_key for r in session.query(TrialRow).filter(TrialRow.status == "complete")]
        interrupted = session.query(TrialRow).filter_by(status="failed").count()
    # every trial once, no duplicates: per combination 4 evaluation trials per seed, 4 at the policy's latency, 3 × 2 perturbed
    assert len(keys) == len(set(keys)) == 2 * (2 * 4 + 4 + 3 * 2)
    assert interrupted >= 1  # the trials in flight at the kill

    report = build_report(data_dir, sessions, STUDY_PLANS["tiny"])  # the seed count comes from the study's state
    assert set(report["success_by_combo"]) == {"gelsight+evetac", "realsense"}
    assert report["seeds"] == 2 and report["trials_by_combo"] == {"gelsight+evetac": 8, "realsense": 8}
    for combo in ("gelsight+evetac", "realsense"):
        pooled = report["success_pooled"][combo]
        assert pooled["n"] == 8 and report["success_ci95"][combo] == pooled["ci95"]
        assert 0.0 <= pooled["ci95"][0] <= pooled["rate"] <= pooled["ci95"][1] <= 1.0
        assert len(report["success_by_seed"][combo]) == 2 and report["success_seed_spread"][combo]["seeds"] == 2
        assert len(report["train_minutes"][combo]) == 2 and all(m > 0 for m in report["train_minutes"][combo])
        minutes = report["policy_minutes"][combo]  # train + export + its evaluation, per seed
        assert len(minutes) == 2 and all(m >= t for m, t in zip(minutes, report["train_minutes"][combo]))
        machines = report["train_machine"][combo]  # the figures name the machine they ran on
        assert len(machines) == 2 and all(
            m["cpu"] == cpu_model() and m["threads"] >= 1 and m["epoch_s_median"] > 0 for m in machines
        )
        latency = report["success_at_latency"][combo]
        assert latency["latency_ms"] > 0 and latency["at_latency"]["n"] == latency["zero_latency"]["n"] == 4
    assert all("n=" in e["text"] for e in report["ranking"]["explanation"])
    assert all(len(g) == 3 and len(g[0]) == 6 for g in report["success_grid"].values())
    assert all(report["robustness"][c][k]["n"] == 2 for c in report["robustness"] for k in ("force", "visual", "tactile"))
    assert report["eval_trials_per_hour"] > 0 and report["stage_minutes"]["collect"] > 0
    assert {"mean_success", "heatmaps", "marginals", "outcomes", "robustness", "pose_recovery"} <= set(report["figures"])
    assert {k: sum(v.values()) for k, v in report["outcomes_by_combo"].items()} == report["trials_by_combo"]
    assert report["pose_recovery"]["gelsight+evetac"]["poses"] == 18
    assert report["targets"]["full_sensor_ge_0_6_within_20_min"] in (True, False)
    first = "gelsight+evetac"  # the plan's first combination stands for the full sensor set
    rates = report["success_by_seed"][first]
    assert report["targets"]["full_sensor_seed_mean_ge_0_7_each_ge_0_6"] == (sum(rates) / 2 >= 0.7 and min(rates) >= 0.6)
    assert report["targets"]["latency_drop_le_5_points"] == (report["success_at_latency"][first]["drop_points"] <= 5.0)
    with sessions() as session:  # every simulated trial says how its stroke met the strip (the weak-strike diagnosis)
        strokes = [r.events.get("stroke") for r in session.query(TrialRow).filter(TrialRow.status == "complete")]
    assert strokes and all(s is not None and "heat_fraction" in s for s in strokes)
    assert set(report["strokes"]) == {"demos", "gelsight+evetac", "realsense"}
    assert report["strokes"]["demos"]["n"] == 3 and report["strokes"]["realsense"]["n"] == 8
    assert recorded_demo_count(sessions, "study-tiny") == 3  # what `--demos-from tiny` trains another study on
    missing = subprocess.run(
        study_cmd(data_dir, "--name", "other", "--demos-from", "nope"), env=env, capture_output=True, text=True
    )
    assert missing.returncode == 2 and "'study-nope' has no recorded demos" in missing.stderr
    assert not (data_dir / "studies" / "other").exists()  # refused before anything was written
    printed = subprocess.run(
        study_cmd(data_dir, "--json")[:3] + ["study", "report", "--plan", "tiny", "--data-dir", str(data_dir), "--json"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    last = json.loads(printed.stdout.strip().splitlines()[-1])
    assert {
        "success_by_combo",
        "success_grid",
        "robustness",
        "eval_trials_per_hour",
        "stage_minutes",
        "success_ci95",
        "seeds",
        "success_by_seed",
        "success_at_latency",
        "train_minutes",
        "policy_minutes",
        "train_machine",
    } <= set(last)


def test_stage_minutes_count_running_time_only(tmp_path):
    from tactilab.backend.study.runner import StudyState

    state = StudyState(tmp_path, STUDY_PLANS["tiny"])
    state.begin("eval:X")
    with state.running("eval:X", heartbeat_s=0.05):
        time.sleep(0.3)
    saved = json.loads(state.path.read_text())["stages"]["eval:X"]
    assert 0.25 <= saved["active_s"] <= 0.5  # on disk already: a kill now would keep it
    time.sleep(0.5)  # stopped, e.g. between two sessions
    with state.running("eval:X", heartbeat_s=0.05):
        time.sleep(0.3)
    state.finish("eval:X", trials=3)
    stage = json.loads(state.path.read_text())["stages"]["eval:X"]
    assert 0.5 <= stage["active_s"] <= 0.9 and stage["minutes"] == round(stage["active_s"] / 60.0, 3)
    assert stage["wall_minutes"] * 60 >= stage["active_s"] + 0.45 and stage["trials"] == 3


def test_fast_plan_is_the_thesis_protocol_with_the_fast_recipe():
    from typing import get_args

    from tactilab.app.cli_study import PLAN_NAMES
    from tactilab.app.schemas import StudyStart
    from tactilab.policy.model.presets import get_preset

    assert set(PLAN_NAMES) == set(STUDY_PLANS) == set(get_args(StudyStart.model_fields["plan"].annotation))
    thesis, fast = STUDY_PLANS["thesis"], STUDY_PLANS["fast"]
    same = ("collection_plan", "combinations", "eval_poses", "eval_trials_per_pose", "robustness_trials", "trial_time_limit_s")
    assert all(getattr(fast, k) == getattr(thesis, k) for k in same)
    assert {k: fast.train_options[k] for k in thesis.train_options} == thesis.train_options
    assert (fast.preset, fast.seeds, fast.exporter, fast.train_epochs) == ("cpu-fast", 2, "torchscript", None)
    assert get_preset(fast.preset).head == "flow"


def test_study_set_changes_preset_fields_and_refuses_bad_ones_before_running():
    from tactilab.app.cli import build_parser
    from tactilab.app.cli_study import plan_from_args

    parser = build_parser()
    args = parser.parse_args(["study", "--plan", "fast", "--set", "noise_draws=4", "--encoder", "light", "--head", "ddpm"])
    plan = plan_from_args(args)
    assert plan.train_overrides() == {"noise_draws": 4, "encoder": "light", "head": "ddpm"}
    bad_values = (
        ("noise_draws=0", "noise_draws"),
        (f"noise_draws={2**63}", "noise_draws must be <= 64"),
        ("lr=NaN", "lr must be finite"),
        ("grad_clip_norm=Infinity", "grad_clip_norm must be finite"),
        ("no_such_field=1", "unknown preset field"),
    )
    for bad, message in bad_values:
        with pytest.raises(ValueError, match=message):
            plan_from_args(parser.parse_args(["study", "--plan", "fast", "--set", bad]))
    collecting = plan_from_args(parser.parse_args(["study", "--plan", "fast", "--collect", "thesis-jostled-full-stroke"]))
    assert (
        collecting.collection_plan == "thesis-jostled-full-stroke"
        and collecting.as_dict()["collection_plan"] == collecting.collection_plan
    )
    with pytest.raises(ValueError, match="unknown collection plan 'thesis-nope'; known plans: .*thesis-jostled-full-stroke"):
        plan_from_args(parser.parse_args(["study", "--plan", "fast", "--collect", "thesis-nope"]))
    averaging = plan_from_args(parser.parse_args(["study", "--plan", "fast", "--chunk-samples", "4"]))
    assert averaging.rollout_options == {"chunk_samples": 4} and averaging.as_dict()["rollout_options"] == {"chunk_samples": 4}
    for bad in ("0", "65", str(2**63)):
        with pytest.raises(ValueError, match="chunk_samples must be an integer"):
            plan_from_args(parser.parse_args(["study", "--plan", "fast", "--chunk-samples", bad]))
    centred = plan_from_args(parser.parse_args(["study", "--plan", "fast", "--noise-scale", "0"]))
    assert centred.as_dict()["rollout_options"] == {"noise_scale": 0.0}
    for bad in ("nan", "-0.5", "inf"):
        with pytest.raises(ValueError, match="noise_scale must be a number"):
            plan_from_args(parser.parse_args(["study", "--plan", "fast", "--noise-scale", bad]))
    with pytest.raises(ValueError, match="same chunk"):
        plan_from_args(parser.parse_args(["study", "--plan", "fast", "--noise-scale", "0", "--chunk-samples", "2"]))
    quantised = plan_from_args(parser.parse_args(["study", "--plan", "fast", "--precision", "int8", "--chunk-samples", "4"]))
    assert quantised.as_dict()["rollout_options"] == {"chunk_samples": 4, "precision": "int8"}
    with pytest.raises(ValueError, match="precision must be one of"):
        dataclasses.replace(STUDY_PLANS["fast"], rollout_options={"precision": "bf16"})
    assert STUDY_PLANS["fast"].latency_eval
    no_latency = plan_from_args(parser.parse_args(["study", "--plan", "fast", "--no-latency-eval"]))
    assert no_latency.latency_eval is False and no_latency.as_dict()["latency_eval"] is False
    with pytest.raises(ValueError, match="rollout_options: .*no_such_option"):
        dataclasses.replace(STUDY_PLANS["fast"], rollout_options={"no_such_option": 1})
