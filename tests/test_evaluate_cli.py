"""``tactilab evaluate``: the evaluation protocol on one export and on an ensemble, and bad input refused."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tactilab.app.cli import main
from tactilab.backend.trials.protocol_eval import trial_jobs
from tactilab.policy.export.untrained import cached_export
from tactilab.robot.sim.cell import THESIS_POSES


@pytest.fixture(scope="module")
def two_exports(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    return str(cached_export(root, seed=0)[0]), str(cached_export(root, seed=1)[0])


def test_trial_jobs_are_the_study_seeds():
    jobs = trial_jobs(THESIS_POSES, 2)
    assert len(jobs) == 36 and jobs[0][2] == 0 and jobs[17][2] == 17 and jobs[18][2] == 1000
    assert (jobs[19][0], jobs[19][1]) == (THESIS_POSES[1].coverage_mm, THESIS_POSES[1].angle_deg)


def test_evaluate_runs_the_protocol_on_an_ensemble(two_exports):
    out = subprocess.run(
        [sys.executable, "-m", "tactilab.app.cli", "evaluate", *two_exports, "--trials-per-pose", "1", "--chunk-samples", "2"]
        + ["--time-limit", "0.4", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["ensemble"] and result["trials"] == 18 and sum(result["outcomes"].values()) == 18
    lo, hi = result["success_ci95"]
    assert 0.0 <= lo <= result["success_rate"] <= hi <= 1.0 and result["chunk_samples"] == 2
    assert result["median_inference_ms"] > 0 and result["cpu_model"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--trials-per-pose", "0"], "trials_per_pose must be an integer"),
        (["--noise-scale", "nan"], "noise_scale must be a number"),
        (["--latency-ms", "-5"], "--latency-ms must be within"),
        (["--chunk-samples", "2", "--noise-scale", "0"], "same chunk"),
        (["--workers", "99"], "workers must be an integer"),
        (["--precision", "int8"], "no int8 models exported"),
    ],
)
def test_evaluate_refuses_bad_input_before_any_trial(two_exports, capsys, extra, message):
    assert main(["evaluate", two_exports[0], *extra]) == 2
    assert message in capsys.readouterr().err


def test_evaluate_refuses_a_folder_that_is_not_an_export(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path)]) == 2
    assert "not a policy export folder" in capsys.readouterr().err


def test_evaluate_refuses_ensemble_members_that_differ(two_exports, tmp_path, capsys):
    """Members are built in the parent first, so a mismatch exits 2 instead of failing in every worker."""
    other = str(cached_export(tmp_path, sensors=("realsense", "gelsight"))[0])
    assert main(["evaluate", two_exports[0], other]) == 2
    assert "member 1" in capsys.readouterr().err


def test_evaluate_runs_the_int8_models(main_export, capsys):
    """``--precision int8`` builds every worker's policy on the quantised condition and denoiser."""
    export = str(main_export[0])
    args = ["evaluate", export, "--precision", "int8", "--trials-per-pose", "1", "--time-limit", "0.3", "--workers", "1"]
    assert main([*args, "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["precision"] == "int8" and result["trials"] == 18 and sum(result["outcomes"].values()) == 18
