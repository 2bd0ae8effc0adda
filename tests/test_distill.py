"""One-step students (``tactilab distill``): a real tiny teacher trained on recorded demos, distilled,
exported through the parity gate and run by the ONNX runtime with several draws."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_training import TINY

from tactilab.app.cli import main as cli_main
from tactilab.backend.demos.collection import collect
from tactilab.backend.storage.db import default_database_url, init_db
from tactilab.backend.training.demo_source import demos_for
from tactilab.policy.export import export_policy
from tactilab.policy.runtime.onnx_policy import OnnxPolicy
from tactilab.policy.train.checkpoint import load_policy
from tactilab.policy.train.distill import DistillConfig, distill, student_of
from tactilab.policy.train.trainer import TrainConfig, train


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    """A tiny DDPM-head teacher trained 3 epochs on 3 recorded simulated demos."""
    data_dir = tmp_path_factory.mktemp("distill") / "data"
    data_dir.mkdir()
    assert collect(data_dir, init_db(default_database_url(data_dir)), "tiny", "tiny", workers=2)["recorded"] == 3
    config = TrainConfig(
        dataset="tiny",
        preset="cpu",
        preset_overrides=dict(TINY),
        epochs=3,
        batch_size=32,
        eval_max_samples=32,
        data_dir=data_dir,
        run_dir=data_dir / "runs" / "teacher",
        device="cpu",
        num_threads=1,
    )
    train(config, demos=demos_for(config))
    return config


def test_the_student_starts_as_the_teacher_under_a_one_step_flow_head(teacher):
    policy, _, _ = load_policy(teacher.run_dir)
    student = student_of(policy)
    assert (student.preset.head, student.preset.inference_sampler, student.preset.inference_steps) == ("flow", "flow", 1)
    for name, tensor in policy.state_dict().items():
        assert torch.equal(student.state_dict()[name], tensor), name


def test_distilled_student_follows_the_teacher_exports_and_runs_with_four_draws(teacher, tmp_path):
    out = tmp_path / "student"
    config = DistillConfig(teacher=str(teacher.run_dir), out_dir=str(out), passes=2, epochs=40, batch_size=64, lr=2e-3)
    events = []
    summary = distill(config, demos_for(teacher), events.append)
    assert summary["final_loss"] < 0.5 * summary["first_loss"]  # it learns the teacher's map
    assert [e["pass"] for e in events if e["kind"] == "pairs"] == [1, 2]
    assert summary["pairs"] == 2 * 249 and summary["student_vs_teacher_mm"] > 0
    assert np.isfinite(summary["student_action_err_mm"]) and np.isfinite(summary["teacher_action_err_mm"])
    student, _, ckpt = load_policy(out)
    assert student.preset.head == "flow" and ckpt["distilled_from"]["teacher"] == str(teacher.run_dir)
    teacher_policy, _, _ = load_policy(teacher.run_dir)
    for name, tensor in teacher_policy.encoders.state_dict().items():  # frozen: the stored conditions stay valid
        assert torch.equal(student.encoders.state_dict()[name], tensor), name
    export_dir = tmp_path / "onnx"
    export_policy(out / "best.pt", out_dir=export_dir, exporter="torchscript")  # raises if parity fails
    manifest = json.loads((export_dir / "manifest.json").read_text())
    assert manifest["sampler"]["key"] == "flow-1" and manifest["parity"]["fp32"]["flow-1"]["passed"]
    from tactilab.backend.trials.rollout import RolloutConfig, run_policy_trial
    from tactilab.robot.sim.cell import MatchPose

    policy = OnnxPolicy(export_dir, threads=1, chunk_samples=4)
    rec = run_policy_trial(policy, MatchPose(14.0, 10.0), seed=3, config=RolloutConfig(time_limit_s=1.0, chunk_samples=4))
    assert rec.result is not None and np.isfinite(rec.executed).all()
    one = policy.infer(rng=0)
    assert one.sampler == "flow-1" and one.steps == 1 and np.isfinite(one.actions).all()


def test_distill_cli_refuses_bad_input_before_any_work(teacher, tmp_path, capsys):
    cases = [
        ([str(tmp_path / "missing"), "--out", str(tmp_path / "a")], "No such file"),
        ([str(teacher.run_dir), "--out", str(tmp_path / "b"), "--passes", "0"], "passes"),
        ([str(teacher.run_dir), "--out", str(tmp_path / "c"), "--lr", "nan"], "lr"),
        ([str(teacher.run_dir), "--out", str(teacher.run_dir)], "already holds"),
    ]
    for args, reason in cases:
        assert cli_main(["distill", *args]) == 2, args
        out = capsys.readouterr()
        assert reason in out.err and out.out == "", (args, out.err[-500:])
        assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()  # nothing written
