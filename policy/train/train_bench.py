"""Training throughput (figure ``samples_per_s`` of ``tactilab bench train``).

A synthetic in-memory dataset of recording shapes (as :mod:`tactilab.policy.data.loader_bench`:
all streams at their recording rates, frames through the same preprocessing), the full
training step of :mod:`.trainer` — augmenting loader batch, ε-loss forward, backward,
gradient clipping, AdamW, LR schedule, EMA update — for a preset (default ``cpu``) with all
three sensors at the preset's batch size, in one process with ``num_threads`` torch threads.
``samples_per_s`` is ``batch / median step time`` over ``steps`` timed steps after
``warmup_steps`` untimed ones (the median keeps a step slowed by another process on a
shared machine out; ``samples_per_s_mean`` is the plain ratio); ``fetch_share`` is the part
of the time spent getting batches. ``epoch_s_thesis_train`` / ``train_min_thesis`` extrapolate to the 84-demo train
split (``thesis_train_samples`` samples) and the preset's epochs.

Run: ``python -m tactilab.policy.train.train_bench --json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from tactilab.policy.train.cpu_threads import cpu_threads

THESIS_TRAIN_SAMPLES = 84 * 80
"""~84 train demos × ~8 s at 10 Hz (the thesis split of the thesis dataset)."""


def bench_train(
    preset="cpu",
    steps: int = 20,
    warmup_steps: int = 3,
    sensors: tuple[str, ...] = ("realsense", "gelsight", "evetac"),
    batch_size: int | None = None,
    n_episodes: int = 8,
    episode_s: float = 8.0,
    num_threads: int = 2,
    device: str = "cpu",
    seed: int = 0,
) -> dict:
    """Training samples per second of ``preset`` (a name or a ``PolicyPreset``; see the module docstring)."""
    from tactilab.policy.data.loader_bench import _LazyEpisodes
    from tactilab.policy.data.sequence_dataset import SequenceConfig, SequenceDataset, make_loader
    from tactilab.policy.model.policy import DiffusionPolicy
    from tactilab.policy.model.presets import get_preset
    from tactilab.policy.train.checkpoint import seed_everything
    from tactilab.policy.train.optim import EMA, cosine_with_warmup, param_groups
    from tactilab.policy.train.trainer import _LossModule, train_step

    p = get_preset(preset)
    bs = int(batch_size or p.batch_size)
    dev = torch.device(device)
    with cpu_threads(num_threads):
        seed_everything(seed)
        t0 = time.perf_counter()
        ds = SequenceDataset(
            _LazyEpisodes(n_episodes, episode_s, seed),
            SequenceConfig(sensors=tuple(sensors), obs_horizon=p.obs_horizon, pred_horizon=p.pred_horizon),
            train=True,
            seed=seed,
        )
        build_s = time.perf_counter() - t0
        policy = DiffusionPolicy(p, tuple(sensors)).to(dev)
        ema = EMA(policy, p.ema_decay)
        opt = torch.optim.AdamW(param_groups(policy, p.weight_decay), lr=p.lr, betas=(0.9, 0.95))
        sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine_with_warmup(p.warmup_steps, 10_000))
        loss_module = _LossModule(policy).train()
        params = [q for q in policy.parameters() if q.requires_grad]
        gen = torch.Generator(device=dev).manual_seed(seed)
        loader = make_loader(ds, batch_size=bs, shuffle=True, seed=seed, drop_last=True)

        def batches():
            while True:
                yield from loader

        it = batches()
        bf16 = dev.type == "cuda"

        def step() -> float:
            tf = time.perf_counter()
            batch = {k: v.to(dev) for k, v in next(it).items()}
            fetch = time.perf_counter() - tf
            train_step(loss_module, batch, gen, opt, sched, ema, policy, params, p.grad_clip_norm, bf16)
            return fetch

        for _ in range(warmup_steps):
            step()
        if bf16:
            torch.cuda.synchronize()
        fetch_s, step_s = 0.0, []
        t = time.perf_counter()
        for _ in range(steps):
            ts = time.perf_counter()
            fetch_s += step()
            if bf16:
                torch.cuda.synchronize()
            step_s.append(time.perf_counter() - ts)
        wall = time.perf_counter() - t
        median_s = statistics.median(step_s)
        sps = bs / median_s
        return {
            "samples_per_s": round(sps, 2),
            "samples_per_s_mean": round(steps * bs / wall, 2),
            "ms_per_step": round(1000 * median_s, 1),
            "fetch_share": round(fetch_s / wall, 3),
            "preset": p.name,
            "sensors": list(sensors),
            "batch_size": bs,
            "steps": steps,
            "num_threads": num_threads,
            "device": str(dev),
            "parameters": policy.num_parameters(),
            "dataset_samples": len(ds),
            "build_s": round(build_s, 2),
            "thesis_train_samples": THESIS_TRAIN_SAMPLES,
            "epoch_s_thesis_train": round(THESIS_TRAIN_SAMPLES / sps, 1),
            "train_min_thesis": round(p.epochs * THESIS_TRAIN_SAMPLES / sps / 60, 1),
            "epochs": p.epochs,
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    a = ap.parse_args(argv)
    r = bench_train(a.preset, steps=a.steps, num_threads=a.threads, device=a.device)
    if not a.json:
        print(f"samples_per_s {r['samples_per_s']} ({r['ms_per_step']} ms/step, batch {r['batch_size']}, {r['num_threads']} threads)")
    print(json.dumps(r))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
