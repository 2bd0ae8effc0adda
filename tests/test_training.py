"""Training jobs of the diffusion policy on a real recorded tiny dataset (issue 4, "Training jobs").

A tiny variant of the ``cpu`` preset (``TINY``: 4-channel ResNets on quarter-size images,
one 32-wide decoder layer, 20 diffusion steps) keeps every run to about a second per epoch;
everything else — datasets from the database, DiffusionPolicy, AdamW, schedule, EMA,
checkpoints, metrics, the CLI, torchrun — is the real thing.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers.tiny_preset import TINY_NETWORK

from tactilab.app.cli_train import main as cli_train_main
from tactilab.backend.demos.collection import collect
from tactilab.backend.storage.db import default_database_url, init_db
from tactilab.backend.training.demo_source import demos_for
from tactilab.policy.train import runlog
from tactilab.policy.train.checkpoint import load_checkpoint, load_policy
from tactilab.policy.train.evaluation import (
    action_errors,
    eval_indices,
    evaluate_sums,
    executed_steps,
    finalize,
    quaternion_angle_deg,
)
from tactilab.policy.train.optim import EMA, cosine_with_warmup
from tactilab.policy.train.trainer import TrainConfig, derive_seed, open_datasets, train

TINY = {**TINY_NETWORK, "warmup_steps": 2, "lr": 1e-3}
EPOCHS = 5
BATCH = 32
EVAL_SAMPLES = 48
REPO = Path(__file__).resolve().parents[1]


def tiny_cli_args(data_dir: Path, run_dir: Path, epochs: int = EPOCHS, sensors: str = "realsense,gelsight,evetac") -> list[str]:
    args = [
        "--dataset",
        "tiny",
        "--data-dir",
        str(data_dir),
        "--run-dir",
        str(run_dir),
        "--epochs",
        str(epochs),
        "--batch-size",
        str(BATCH),
        "--eval-samples",
        str(EVAL_SAMPLES),
        "--device",
        "cpu",
        "--threads",
        "1",
        "--sensors",
        sensors,
        "--json",
    ]
    for k, v in TINY.items():
        args += ["--set", f"{k}={v}"]
    return args


def tiny_config(data_dir: Path, run_dir: Path, epochs: int = EPOCHS, sensors=("realsense", "gelsight", "evetac")) -> TrainConfig:
    # One thread: on a shared 2-core machine two spinning OpenMP threads slow down ~10x
    # as soon as another process competes for the cores.
    return TrainConfig(
        dataset="tiny",
        preset="cpu",
        preset_overrides=dict(TINY),
        epochs=epochs,
        batch_size=BATCH,
        eval_max_samples=EVAL_SAMPLES,
        data_dir=data_dir,
        run_dir=run_dir,
        device="cpu",
        sensors=tuple(sensors),
        num_threads=1,
    )


def subprocess_env() -> dict:
    env = dict(os.environ)
    env.pop("TACTILAB_DATA_DIR", None)
    env.pop("TACTILAB_DATABASE_URL", None)
    return env


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    """A recorded dataset ``tiny``: 3 real simulated demos (~250 samples at 10 Hz)."""
    data_dir = tmp_path_factory.mktemp("train") / "data"
    data_dir.mkdir()
    summary = collect(data_dir, init_db(default_database_url(data_dir)), "tiny", "tiny", workers=2)
    assert summary["recorded"] == 3
    return data_dir


@pytest.fixture(scope="module")
def uninterrupted(tiny_data, tmp_path_factory):
    """An in-process run of EPOCHS epochs; records what the run folder held at each epoch event."""
    run_dir = tmp_path_factory.mktemp("runs") / "uninterrupted"
    seen = []

    def progress(event):
        if event["kind"] == "epoch":
            seen.append(
                (
                    event["epoch"],
                    [r["epoch"] for r in runlog.read_metrics(run_dir)],
                    runlog.read_status(run_dir),
                    load_checkpoint(run_dir / "latest.pt")["epoch"],
                )
            )

    config = tiny_config(tiny_data, run_dir)
    summary = train(config, progress, demos=demos_for(config))
    return run_dir, summary, seen


def test_error_maths_schedule_and_ema():
    # 90° about z, 180° about x (q and −q alike), unnormalised input.
    qz90 = [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]
    assert quaternion_angle_deg([0, 0, 0, 1], qz90) == pytest.approx(90.0)
    assert quaternion_angle_deg([0, 0, 0, 2], [0, 0, 0, -1]) == pytest.approx(0.0, abs=1e-6)
    assert quaternion_angle_deg([0, 0, 0, 1], [1, 0, 0, 0]) == pytest.approx(180.0)
    err = action_errors([[0.003, 0.004, 0.0, 0, 0, 0, 1]], [[0.0, 0.0, 0.0, *qz90]])
    assert err["mm"][0] == pytest.approx(5.0) and err["deg"][0] == pytest.approx(90.0)
    # The runtime executes T_a steps from the current step (index T_o - 1 of the chunk).
    assert executed_steps(2, 8, 10) == slice(1, 9)
    assert list(eval_indices(10, 4)) == [0, 3, 6, 9] and len(eval_indices(5, None)) == 5
    f = cosine_with_warmup(4, 20)
    assert [f(s) for s in range(4)] == pytest.approx([0.25, 0.5, 0.75, 1.0])
    assert f(12) == pytest.approx(0.5) and f(20) == pytest.approx(0.0)
    lin = torch.nn.Linear(2, 1)
    ema = EMA(lin, decay=0.9)
    with torch.no_grad():
        lin.weight.add_(1.0)
    before = ema.module.weight.clone()
    ema.update(lin)  # first update: d = min(0.9, 1/10)
    assert torch.allclose(ema.module.weight, 0.1 * before + 0.9 * lin.weight)


def test_metrics_status_and_checkpoint_are_written_every_epoch(uninterrupted):
    run_dir, summary, seen = uninterrupted
    assert summary["epochs"] == EPOCHS and summary["split"] == "none" and summary["eval_on"] == "train"
    assert [epoch for epoch, *_ in seen] == list(range(1, EPOCHS + 1))
    for epoch, rows, status, ckpt_epoch in seen:  # readable by a dashboard while the job runs
        assert rows == list(range(1, epoch + 1)) and ckpt_epoch == epoch
        assert status["state"] == "running" and status["pid"] == os.getpid()
        assert status["progress"] == pytest.approx(epoch / EPOCHS)
    rows = runlog.read_metrics(run_dir)
    keys = {
        "epoch",
        "step",
        "train_loss",
        "test_loss",
        "test_action_mse_mm",
        "test_action_err_deg",
        "lr",
        "epoch_s",
        "samples_per_s",
    }
    assert all(keys <= set(r) and all(r[k] is not None for k in keys) for r in rows)
    assert rows[-1]["step"] == summary["steps"] == EPOCHS * 7  # 249 samples, batch 32, drop_last
    assert rows[-1]["train_loss"] < rows[0]["train_loss"]
    assert runlog.read_status(run_dir)["state"] == "finished"
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["preset"]["d_model"] == 32 and cfg["train_config"]["dataset"] == "tiny"
    # what the products computed in, measured by the run itself (fp32 on torch's default kernels)
    assert cfg["cpu_kernels"]["mode"] == "default" and 0 <= cfg["cpu_kernels"]["matmul_probe_rel_err"] < 1e-5
    assert json.loads((run_dir / "normalizers.json").read_text())["lowdim"]["action"]["kind"] == "minmax"


def test_best_checkpoint_is_chosen_by_sampled_action_error(uninterrupted):
    run_dir, summary, _ = uninterrupted
    rows = runlog.read_metrics(run_dir)
    scores = [r["test_action_score"] for r in rows]
    best_epoch = int(np.argmin(scores)) + 1
    assert summary["best_epoch"] == best_epoch and [r["epoch"] for r in rows if r["best"]][-1] == best_epoch
    for r in rows:  # the score is position + orientation error of sampled actions
        assert r["test_action_score"] == pytest.approx(r["test_action_err_mm"] + r["test_action_err_deg"], rel=1e-4)
        assert r["test_action_mse_mm"] >= r["test_action_err_mm"] ** 2 * (1 - 1e-4)
    policy, normalizers, ckpt = load_policy(run_dir / "best.pt")
    assert ckpt["kind"] == "best" and ckpt["epoch"] == best_epoch
    # Sampling the saved EMA policy again on the same samples with the same noise gives the
    # recorded error: best.pt holds exactly the policy the choice was made on.
    config = TrainConfig.from_dict(ckpt["train_config"])
    datasets, _, _ = open_datasets(config, policy.preset, demos_for(config))
    ds = datasets.train
    sums = evaluate_sums(
        policy,
        ds,
        eval_indices(len(ds), EVAL_SAMPLES),
        normalizers.lowdim["action"],
        executed_steps(policy.obs_horizon, policy.action_horizon, policy.pred_horizon),
        BATCH,
        torch.device("cpu"),
        seed=derive_seed(0, "eval", 0),
    )
    again = finalize(sums)
    row = rows[best_epoch - 1]
    assert again["test_action_err_mm"] == pytest.approx(row["test_action_err_mm"], rel=1e-4)
    assert again["test_action_err_deg"] == pytest.approx(row["test_action_err_deg"], rel=1e-4)
    # latest.pt holds the final EMA weights, which differ from the best epoch's unless it is the last.
    latest = load_checkpoint(run_dir / "latest.pt")
    assert latest["epoch"] == EPOCHS and latest["best"]["epoch"] == best_epoch


def test_resume_after_sigkill_gives_the_uninterrupted_losses(tiny_data, uninterrupted, tmp_path):
    reference_dir, _, _ = uninterrupted
    run_dir = tmp_path / "killed"
    cmd = [sys.executable, "-m", "tactilab.app.cli_train", *tiny_cli_args(tiny_data, run_dir)]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not (run_dir / "latest.pt").exists():
            assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
            assert time.monotonic() < deadline, "no checkpoint within 60 s"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)  # mid-training: epoch 1 is saved, epoch 2 runs
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    done = [r["epoch"] for r in runlog.read_metrics(run_dir)]
    killed_at = load_checkpoint(run_dir / "latest.pt")["epoch"]
    assert 1 <= killed_at < EPOCHS and done in ([], list(range(1, killed_at + 1)))
    status = runlog.read_status(run_dir)
    assert status["state"] == "failed" and status["stale"]  # the dashboard sees the dead job

    res = subprocess.run(
        [sys.executable, "-m", "tactilab.app.cli_train", "--resume", str(run_dir), "--json"],
        cwd=tmp_path,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["state"] == "finished" and summary["epochs"] == EPOCHS and summary["resumed_from_epoch"] == killed_at
    rows = runlog.read_metrics(run_dir)
    assert [r["epoch"] for r in rows] == list(range(1, EPOCHS + 1))  # no duplicated, no missing epoch
    reference = runlog.read_metrics(reference_dir)
    for got, want in zip(rows, reference):
        assert got["step"] == want["step"]
        for key in ("train_loss", "test_loss", "test_action_err_mm", "test_action_err_deg", "lr"):
            assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-9), (got["epoch"], key)
    assert runlog.read_status(run_dir)["state"] == "finished"
    latest = load_checkpoint(run_dir / "latest.pt")
    ref_latest = load_checkpoint(reference_dir / "latest.pt")
    for name, tensor in ref_latest["ema"]["module"].items():
        assert torch.allclose(latest["ema"]["module"][name], tensor, rtol=1e-5, atol=1e-7), name


def test_a_run_paused_at_an_epoch_resumes_into_the_uninterrupted_run(tiny_data, uninterrupted, tmp_path):
    """``until_epoch`` (the study's seed screen) stops after that epoch with the full run's schedule."""
    reference_dir, _, _ = uninterrupted
    config = tiny_config(tiny_data, tmp_path / "paused")
    paused = train(config, demos=demos_for(config), until_epoch=2)
    assert paused["state"] == "paused" and paused["epochs"] == 2 and paused["steps"] == 2 * 7
    status = runlog.read_status(config.run_dir)
    assert status["state"] == "paused" and status["progress"] == pytest.approx(2 / EPOCHS)
    again = train(config, demos=demos_for(config), resume=True, until_epoch=2)  # already there: nothing more runs
    assert again["state"] == "paused" and again["steps"] == 2 * 7
    final = train(config, demos=demos_for(config), resume=True)
    assert final["state"] == "finished" and final["epochs"] == EPOCHS
    reference = runlog.read_metrics(reference_dir)
    for got, want in zip(runlog.read_metrics(config.run_dir), reference, strict=True):
        for key in ("train_loss", "test_action_err_mm", "lr"):
            assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-9), (got["epoch"], key)
    with pytest.raises(ValueError, match="until_epoch"):
        train(config, demos=demos_for(config), resume=True, until_epoch=0)


def test_two_gloo_processes_through_torchrun(tiny_data, tmp_path):
    run_dir = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        "-m",
        "tactilab.backend.training.torchrun_worker",
        *tiny_cli_args(tiny_data, run_dir, epochs=1, sensors="evetac"),
    ]
    res = subprocess.run(cmd, cwd=tmp_path, env=subprocess_env(), capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr[-3000:]
    lines = [json.loads(line) for line in res.stdout.splitlines() if line.startswith("{")]
    ranks = {d["ddp_rank"]: d for d in lines if "ddp_rank" in d}
    assert sorted(ranks) == [0, 1]
    assert all(d["world_size"] == 2 and d["backend"] == "gloo" for d in ranks.values())
    # 249 samples dealt out to 2 ranks (125 each), batch 32 → 3 steps each, in lock step.
    assert ranks[0]["steps"] == ranks[1]["steps"] == 3 and ranks[0]["rank_samples"] == ranks[1]["rank_samples"] == 96
    assert ranks[0]["param_checksum"] == pytest.approx(ranks[1]["param_checksum"], rel=1e-9)  # DDP kept them equal
    summary = lines[-1]
    assert summary["state"] == "finished" and summary["world_size"] == 2 and summary["epochs"] == 1
    ckpt = load_checkpoint(run_dir / "latest.pt")
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2 and ckpt["epoch"] == 1
    # What the export needs to preprocess live frames as in training travels with the weights.
    assert ckpt["data"]["f_ds_hz"] == 10.0 and ckpt["data"]["action_field"] == "target_pose"
    assert list(ckpt["data"]["image_specs"]) == ["evetac"] and ckpt["data"]["image_specs"]["evetac"]["channels"] == 1
    assert (run_dir / "best.pt").exists()
    assert [r["epoch"] for r in runlog.read_metrics(run_dir)] == [1]  # one writer
    assert sorted(p.name for p in run_dir.iterdir()) == sorted(
        ["best.pt", "config.json", "latest.pt", "metrics.jsonl", "normalizers.json", "status.json"]
    )


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--dataset", "tiny", "--sensors", "gelsight,lidar"], "unknown sensor 'lidar'"),
        (["--dataset", "tiny", "--preset", "huge"], "unknown preset 'huge'"),
        (["--dataset", "nope"], "dataset 'nope' not found"),
        (["--dataset", "tiny", "--set", "colour=3"], "unknown preset field(s) ['colour']"),
        (["--resume", "NOWHERE"], "not a training run folder"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(tiny_data, tmp_path, capsys, extra, message):
    extra = [str(tmp_path / "NOWHERE") if a == "NOWHERE" else a for a in extra]
    code = cli_train_main(
        [*extra, "--data-dir", str(tiny_data), "--run-dir", str(tmp_path / "run")] if "--resume" not in extra else extra
    )
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.count("\n") == 0 and err.startswith("error: ") and message in err, err
    assert not (tmp_path / "run").exists()


def test_background_job_can_be_cancelled_and_resumed(tiny_data, tmp_path):
    from tactilab.backend.training.worker import start_job
    from tactilab.policy.train.config import resume_config

    config = tiny_config(tiny_data, tmp_path / "job", epochs=3, sensors=("evetac",))
    job = start_job(config, env=subprocess_env())
    try:
        deadline = time.monotonic() + 60
        while not job.metrics():
            assert job.running(), (job.run_dir / "train.log").read_text()[-2000:]
            assert time.monotonic() < deadline
            time.sleep(0.05)
        job.cancel()
        assert job.wait(60) == 130
    finally:
        if job.running():
            job.process.kill()
    status = job.status()
    assert status["state"] == "cancelled" and status["progress"] < 1.0
    again = start_job(resume_config(job.run_dir), resume=True, env=subprocess_env())
    assert again.wait(120) == 0, (job.run_dir / "train.log").read_text()[-2000:]
    assert again.status()["state"] == "finished"
    assert [r["epoch"] for r in again.metrics()] == [1, 2, 3]


def test_bench_train_reports_samples_per_s():
    from tactilab.policy.model.presets import get_preset
    from tactilab.policy.train.train_bench import bench_train

    tiny = get_preset("cpu").replace(**TINY, batch_size=8)
    light = tiny.replace(name="tiny-light-flow", encoder="light", head="flow")
    r = bench_train(
        tiny,
        steps=2,
        warmup_steps=1,
        sensors=("evetac",),
        n_episodes=1,
        episode_s=2.0,
        num_threads=1,
        compare=(light,),
        kernels=("onednn",),
    )
    assert r["samples_per_s"] > 0 and r["batch_size"] == 8 and r["sensors"] == ["evetac"]
    assert 0.0 <= r["fetch_share"] <= 1.0 and r["steps"] == 2
    other = r["presets"]["tiny-light-flow"]  # timed in the same run, interleaved
    assert other["head"] == "flow" and other["encoder"] == "light" and other["steps"] == 2
    assert r["speedup"]["tiny-light-flow"] == round(other["samples_per_s"] / r["samples_per_s"], 2)
    onednn = r["kernels"]["onednn"]  # the same preset on the other kernels, interleaved too
    assert onednn["preset"] == r["preset"] and onednn["cpu_kernels"] == "onednn" and r["cpu_kernels"] == "default"
    assert r["speedup_kernels"]["onednn"] == round(onednn["samples_per_s"] / r["samples_per_s"], 2)


def test_cpu_threads_turns_onednn_off_on_one_thread_and_restores_both():
    from tactilab.policy.train.cpu_threads import cpu_threads

    before = (torch.get_num_threads(), torch.backends.mkldnn.enabled)
    with cpu_threads(1) as n:
        assert n == 1 and torch.get_num_threads() == 1 and not torch.backends.mkldnn.enabled
        # a backward pass on one thread, the case that corrupted the heap with oneDNN on
        conv = torch.nn.Conv2d(3, 4, 3)
        conv(torch.randn(2, 3, 16, 16)).square().mean().backward()
        assert conv.weight.grad is not None and torch.isfinite(conv.weight.grad).all()
    assert (torch.get_num_threads(), torch.backends.mkldnn.enabled) == before
    with cpu_threads(2) as n:
        assert n == 2 and torch.backends.mkldnn.enabled == before[1]
    with pytest.raises(RuntimeError):
        with cpu_threads(1):
            raise RuntimeError("training failed")
    assert (torch.get_num_threads(), torch.backends.mkldnn.enabled) == before
