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
split (``thesis_train_samples`` samples) and the preset's epochs. ``tactilab bench train`` times the
``cpu`` preset and, interleaved in the same run, ``cpu-flow``, ``cpu-light-flow`` and ``cpu-fast`` (the flow
head, then also the light modality stems; the fast recipe's batch of 32): ``presets`` and ``speedup``
(samples per second; ``train_min_thesis`` is the time of each preset's own epochs), and ``cpu`` on
oneDNN's kernels (``TrainConfig.cpu_kernels`` "onednn"): ``kernels`` and ``speedup_kernels``.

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


def _endless(loader):
    """The loader's batches, epoch after epoch."""
    while True:
        yield from loader


class _PresetBench:
    """One preset's training step on the synthetic dataset, ready to be timed."""

    def __init__(
        self, preset, sensors, batch_size, n_episodes: int, episode_s: float, device: str, seed: int, kernels: str = "default"
    ):
        from tactilab.policy.data.loader_bench import _LazyEpisodes
        from tactilab.policy.data.sequence_dataset import SequenceConfig, SequenceDataset, make_loader
        from tactilab.policy.model.policy import DiffusionPolicy
        from tactilab.policy.model.presets import get_preset
        from tactilab.policy.train.checkpoint import seed_everything
        from tactilab.policy.train.optim import EMA, cosine_with_warmup, param_groups
        from tactilab.policy.train.steps import LossModule

        p = self.preset = get_preset(preset)
        self.sensors, self.bs, self.dev = tuple(sensors), int(batch_size or p.batch_size), torch.device(device)
        seed_everything(seed)
        t0 = time.perf_counter()
        self.ds = SequenceDataset(
            _LazyEpisodes(n_episodes, episode_s, seed),
            SequenceConfig(sensors=self.sensors, obs_horizon=p.obs_horizon, pred_horizon=p.pred_horizon),
            train=True,
            seed=seed,
        )
        self.build_s = time.perf_counter() - t0
        self.policy = DiffusionPolicy(p, self.sensors).to(self.dev)
        self.ema = EMA(self.policy, p.ema_decay)
        self.opt = torch.optim.AdamW(param_groups(self.policy, p.weight_decay), lr=p.lr, betas=(0.9, 0.95))
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, cosine_with_warmup(p.warmup_steps, 10_000))
        self.loss_module = LossModule(self.policy).train()
        self.params = [q for q in self.policy.parameters() if q.requires_grad]
        self.gen = torch.Generator(device=self.dev).manual_seed(seed)
        loader = make_loader(self.ds, batch_size=self.bs, shuffle=True, seed=seed, drop_last=True)
        self._batches = _endless(loader)
        self.bf16 = self.dev.type == "cuda"
        self.kernels = kernels if self.dev.type == "cpu" else "default"
        self.step_s: list[float] = []
        self.fetch_s = 0.0

    def step(self, timed: bool = True) -> None:
        """One full training step (fetch, loss, backward, clip, AdamW, LR, EMA); recorded when ``timed``."""
        from tactilab.policy.train.cpu_kernels import cpu_kernels
        from tactilab.policy.train.steps import train_step

        ts = time.perf_counter()
        batch = {k: v.to(self.dev) for k, v in next(self._batches).items()}
        fetch = time.perf_counter() - ts
        with cpu_kernels(self.kernels):
            train_step(
                self.loss_module,
                batch,
                self.gen,
                self.opt,
                self.sched,
                self.ema,
                self.policy,
                self.params,
                self.preset.grad_clip_norm,
                self.bf16,
            )
        if self.bf16:
            torch.cuda.synchronize()
        if timed:
            self.step_s.append(time.perf_counter() - ts)
            self.fetch_s += fetch

    def figures(self, num_threads: int) -> dict:
        p, steps = self.preset, len(self.step_s)
        median_s = statistics.median(self.step_s)
        sps = self.bs / median_s
        wall = sum(self.step_s)
        return {
            "samples_per_s": round(sps, 2),
            "samples_per_s_mean": round(steps * self.bs / wall, 2),
            "ms_per_step": round(1000 * median_s, 1),
            "fetch_share": round(self.fetch_s / wall, 3),
            "preset": p.name,
            "head": p.head,
            "encoder": p.encoder,
            "cpu_kernels": self.kernels,
            "sensors": list(self.sensors),
            "batch_size": self.bs,
            "steps": steps,
            "num_threads": num_threads,
            "device": str(self.dev),
            "parameters": self.policy.num_parameters(),
            "encoder_parameters": self.policy.num_parameters("encoders"),
            "dataset_samples": len(self.ds),
            "build_s": round(self.build_s, 2),
            "thesis_train_samples": THESIS_TRAIN_SAMPLES,
            "epoch_s_thesis_train": round(THESIS_TRAIN_SAMPLES / sps, 1),
            "train_min_thesis": round(p.epochs * THESIS_TRAIN_SAMPLES / sps / 60, 1),
            "epochs": p.epochs,
        }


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
    compare: tuple = (),
    block: int = 2,
    kernels: tuple[str, ...] = (),
) -> dict:
    """Training samples per second of ``preset`` (a name or a ``PolicyPreset``; see the module docstring).

    ``compare``: further presets timed in the same run, interleaved with ``preset`` in blocks of
    ``block`` steps (a change of machine load hits them alike); their figures are under
    ``presets`` and ``speedup`` (samples/s relative to ``preset``).
    """
    from tactilab.policy.model.presets import get_preset

    with cpu_threads(num_threads):
        benches = [_PresetBench(p, sensors, batch_size, n_episodes, episode_s, device, seed) for p in (preset, *compare)]
        benches += [_PresetBench(preset, sensors, batch_size, n_episodes, episode_s, device, seed, mode) for mode in kernels]
        for b in benches:
            for _ in range(warmup_steps):
                b.step(timed=False)
        for start in range(0, steps, block):
            for b in benches:
                for _ in range(min(block, steps - start)):
                    b.step()
        base, *others = [b.figures(num_threads) for b in benches]
    by_kernels, others = others[len(compare) :], others[: len(compare)]
    if by_kernels:
        base["kernels"] = {f["cpu_kernels"]: f for f in by_kernels}
        base["speedup_kernels"] = {f["cpu_kernels"]: round(f["samples_per_s"] / base["samples_per_s"], 2) for f in by_kernels}
    if others:
        base["presets"] = {get_preset(p).name: f for p, f in zip(compare, others)}
        base["speedup"] = {f["preset"]: round(f["samples_per_s"] / base["samples_per_s"], 2) for f in others}
    return base


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument(
        "--compare", default="cpu-flow,cpu-light-flow,cpu-fast", help="presets timed beside --preset (comma-separated)"
    )
    ap.add_argument("--kernels", default="onednn", help="CPU kernel modes of --preset timed beside it (comma-separated)")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    a = ap.parse_args(argv)
    r = bench_train(
        a.preset,
        steps=a.steps,
        num_threads=a.threads,
        device=a.device,
        compare=tuple(x for x in a.compare.split(",") if x),
        kernels=tuple(x for x in a.kernels.split(",") if x),
    )
    if not a.json:
        print(
            f"samples_per_s {r['samples_per_s']} ({r['ms_per_step']} ms/step, batch {r['batch_size']}, {r['num_threads']} threads)"
        )
    print(json.dumps(r))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
