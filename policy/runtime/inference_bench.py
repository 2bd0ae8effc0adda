"""``tactilab bench inference``: policy inference speed through onnxruntime, side by side with torch.

:func:`bench_inference` builds randomly initialised policies (timing does not depend on
the weights) with all three sensors, exports them (:func:`tactilab.policy.export.export_policy`,
parity-checked, with the int8 variant) and times, at batch 1 with ``threads`` intra-op
threads per session:

- ``hz``: observation in → chunk out (``OnnxPolicy.observe`` + ``infer``: preprocessing,
  encoders, condition, the preset's default sampler, denormalisation), median over
  ``repeats`` fresh observations, steady state of the FIFO (each inference encodes the one
  new frame per modality; ``hz_uncached`` encodes all T_o frames every time);
- ``ms_encode`` (median encoder time per inference, steady state), ``ms_encode_all_frames``
  (T_o frames per modality), ``ms_per_denoise_step``, ``ms_condition``, ``ms_observe``;
- ``hz_ddpm30``: the thesis sampler (DDPM, 30 steps) on the same ``cpu`` model;
- ``hz_by_head``: Hz per action head and sampler / step count — the ``cpu`` preset's diffusion
  head (DDIM-10, DDPM-30) and the ``cpu-flow`` preset's flow head (1, 2, 4, 10 Euler steps),
  all timed interleaved in the same run; ``hz_flow``: the flow preset's default step count;
  ``cpu_model``: the processor the absolute figures were measured on;
- ``hz_by_chunk_samples``: the ``cpu`` preset's sampler with 1, 2, 3 and 4 chunks drawn per inference
  and averaged (``OnnxPolicy(chunk_samples=…)``: one batched denoiser run per step);
  ``hz_by_chunk_samples_draw_threads_N`` / ``hz_int8_by_chunk_samples_draw_threads_N``: the same draws
  sampled in N = ``threads`` groups at once (``OnnxPolicy(draw_threads=N)``, fp32 and int8);
- ``thesis_hz_ddpm30`` / ``thesis_hz_ddim10``: the same for the ``thesis`` preset;
- ``thread_plan``: the intra-op threads of each session under the ``threads`` budget (the
  condition / denoiser of the small ``cpu`` model get 1, see
  :data:`~.sessions.SMALL_DENOISER_WEIGHTS`); ``hz_all_sessions_2_threads``: ``hz``
  with every session at ``threads``; ``hz_threads1``: every session at 1;
- ``hz_int8``, ``thesis_hz_*_int8``: with the int8 condition / denoiser (dynamic
  quantisation; ``parity_int8_max_abs_diff`` says how far it moves the chunk — untrained
  weights, validate on a trained policy before using it);
- ``ort_speedup_vs_torch``: the same model, same sampler, same work (all T_o frames
  encoded; torch runs ``DiffusionPolicy.sample``: observation encoded once, the cached
  denoiser per step) in torch eager (``inference_mode``) against onnxruntime without the
  latent cache, both timed observation in → chunk out in this run. torch is timed with
  ``threads`` threads and with 1 (OpenMP threads collapse when the cores are busy) and the
  faster of the two is used, so the ratio is the conservative one.

All configurations of a preset are timed **interleaved** (round-robin blocks of a few
observations each), so a change of machine load during the run affects them alike; the
medians are over all their samples. This imports torch (to build and export the
policies); the runtime itself does not.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from tactilab.robot.machine import cpu_model

RAW_SHAPES = {"gelsight": (120, 160, 3), "evetac": (120, 160), "realsense": (240, 320, 3)}
"""Recorded frame shapes (SPEC §2): what the runtime's observe() takes."""
SENSORS = ("realsense", "gelsight", "evetac")
CHUNK_SAMPLES = (1, 2, 3, 4)
"""Chunks drawn per inference that the bench times (the default sampler, averaged draws)."""
HOME_POSE = np.array([0.45, 0.0, 0.56, 0.92, 0.0, 0.39, 0.0])


def synthetic_normalizers(sensors=SENSORS, center=HOME_POSE, half_range=(0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05)):
    """Plausible normalisers for an untrained policy: poses within ``half_range`` of ``center``,
    images mean 0.5 / std 0.25 per channel."""
    from tactilab.policy.data.normalize import ImageNormalizer, LowDimNormalizer, Normalizers

    c = np.asarray(center, dtype=float)
    h = np.asarray(half_range, dtype=float)
    q = c[3:7] / np.linalg.norm(c[3:7])
    channels = {"realsense": 3, "gelsight": 3, "evetac": 1}
    return Normalizers(
        lowdim={"obs.ee_pose": LowDimNormalizer(c - h, c + h), "action": LowDimNormalizer(c - h, c + h)},
        images={s: ImageNormalizer([0.5] * channels[s], [0.25] * channels[s]) for s in sensors},
        quat_reference=q.tolist(),
    )


def random_observations(n: int, sensors=SENSORS, seed: int = 0, center=HOME_POSE) -> list[dict]:
    """``n`` raw observations (uint8 frames of the recorded shapes + an EE pose near ``center``)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        obs = {s: rng.integers(0, 256, size=RAW_SHAPES[s], dtype=np.uint8) for s in sensors}
        pose = np.asarray(center, dtype=float) + rng.uniform(-0.01, 0.01, 7)
        pose[3:7] /= np.linalg.norm(pose[3:7])
        obs["ee_pose"] = pose
        out.append(obs)
    return out


def runtime_step(rt, sampler=None) -> Callable:
    """One timed observe + infer of ``rt``: ``obs → (ms, InferenceResult)``."""
    rng = np.random.default_rng(0)
    rt.reset()

    def step(obs):
        t0 = time.perf_counter()
        rt.observe(obs)
        res = rt.infer(rng=rng, sampler=sampler)
        return (time.perf_counter() - t0) * 1e3, res

    return step


def torch_step(policy, rt, sampler: str, steps: int, threads: int) -> Callable:
    """The torch eager pipeline, observation in → chunk out, with the runtime's numpy
    preprocessing (``rt.observe``), ``policy.sample`` and the runtime's postprocessing."""
    import torch

    gen = torch.Generator().manual_seed(0)
    rt.reset()

    def step(obs):
        old = torch.get_num_threads()
        torch.set_num_threads(int(threads))
        try:
            with torch.inference_mode():
                t0 = time.perf_counter()
                rt.observe(obs)
                frames, pose = rt.fifo_inputs()
                batch = {f"obs.{s}": torch.from_numpy(v[None]) for s, v in frames.items()}
                batch["obs.ee_pose"] = torch.from_numpy(pose[None])
                chunk = policy.sample(batch, generator=gen, sampler=sampler, steps=steps)
                rt.postprocess(chunk[0].numpy())
                return (time.perf_counter() - t0) * 1e3, None
        finally:
            torch.set_num_threads(old)

    return step


def interleaved(steps: dict[str, Callable], observations: list, block: int, warmup: int) -> dict[str, dict]:
    """Run every configuration over ``observations`` in round-robin blocks of ``block``;
    the first ``warmup`` calls of each are not counted. Returns medians per configuration."""
    samples = {k: [] for k in steps}
    parts = {k: {"encode": [], "condition": [], "denoise": [], "observe": []} for k in steps}
    nsteps = dict.fromkeys(steps, 0)
    for fn in steps.values():  # warm-up (first session runs allocate and page in the weights)
        for obs in observations[:warmup]:
            fn(obs)
    rest = observations[warmup:]
    for start in range(0, len(rest), block):
        for k, fn in steps.items():
            for obs in rest[start : start + block]:
                ms, res = fn(obs)
                samples[k].append(ms)
                if res is not None:
                    for p in parts[k]:
                        parts[k][p].append(res.timing_ms[p])
                    nsteps[k] = res.steps
    med = statistics.median
    out = {}
    for k in steps:
        row = {"ms": med(samples[k]), "n": len(samples[k])}
        if parts[k]["denoise"]:
            row.update({f"ms_{p}": med(v) for p, v in parts[k].items()})
            row["ms_per_denoise_step"] = row["ms_denoise"] / max(nsteps[k], 1)
            row["steps"] = nsteps[k]
        out[k] = row
    return out


def _export(preset: str, out: Path, seed: int, exporter: str, int8: bool = True):
    import torch

    from tactilab.policy.export import export_policy
    from tactilab.policy.model.policy import DiffusionPolicy

    torch.manual_seed(seed)
    policy = DiffusionPolicy(preset, SENSORS).eval()
    manifest = export_policy(policy, synthetic_normalizers(), out, exporter=exporter, int8=int8)
    return policy, manifest


def _r(v: float, nd: int = 3) -> float:
    return round(float(v), nd)


FLOW_STEPS = (1, 2, 4, 10)
"""Euler step counts of the flow head timed by the bench (all exported by default)."""


def _parallel_draw_steps(export_dir: Path, threads: int, int8: bool) -> dict[str, Callable]:
    """Timed steps of 2, 3 and 4 draws sampled in ``threads`` groups at once (fp32, and int8 if exported)."""
    from tactilab.policy.runtime.onnx_policy import OnnxPolicy

    steps = {}
    for precision in ("fp32", "int8") if int8 else ("fp32",):
        for k in CHUNK_SAMPLES[1:]:
            rt = OnnxPolicy(export_dir, threads=threads, chunk_samples=k, precision=precision, draw_threads=threads)
            steps[f"par-{precision}-{k}"] = runtime_step(rt)
    return steps


def _parallel_draw_figures(t: dict, threads: int, int8: bool) -> dict:
    """``hz_by_chunk_samples_draw_threads_N`` (and the int8 one) from the timings of :func:`_parallel_draw_steps`."""
    out = {
        f"hz_by_chunk_samples_draw_threads_{threads}": {str(k): _r(1e3 / t[f"par-fp32-{k}"]["ms"], 2) for k in CHUNK_SAMPLES[1:]}
    }
    if int8:
        out[f"hz_int8_by_chunk_samples_draw_threads_{threads}"] = {
            str(k): _r(1e3 / t[f"par-int8-{k}"]["ms"], 2) for k in CHUNK_SAMPLES[1:]
        }
    return out


def bench_inference(
    repeats: int = 30,
    thesis_repeats: int = 8,
    threads: int = 2,
    thesis: bool = True,
    seed: int = 0,
    exporter: str = "dynamo",
    work_dir: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """The figures of ``tactilab bench inference`` (see the module docstring). ``work_dir``:
    where the exports go (default: a temporary folder, removed afterwards)."""
    say = progress or (lambda msg: None)
    started = time.perf_counter()
    load_before = os.getloadavg()[0]
    tmp = tempfile.TemporaryDirectory(prefix="tactilab-bench-") if work_dir is None else None
    root = Path(tmp.name if tmp is not None else work_dir)
    try:
        observations = random_observations(repeats + 3, seed=seed)
        result = _bench_cpu_presets(root, observations, threads, seed, exporter, say)
        if thesis:
            result.update(_bench_thesis(root, observations[: thesis_repeats + 2], threads, seed, exporter, say))
        result["load_avg_1min"] = {"start": round(load_before, 2), "end": round(os.getloadavg()[0], 2)}
        result["cpu_count"] = os.cpu_count()
        result["cpu_model"] = cpu_model()
        result["wall_s"] = _r(time.perf_counter() - started, 1)
        return result
    finally:
        if tmp is not None:
            tmp.cleanup()


def _bench_cpu_presets(root: Path, observations: list, threads: int, seed: int, exporter: str, say) -> dict:
    """The ``cpu`` preset (diffusion head) and ``cpu-flow`` (flow head), timed interleaved in one run."""
    from tactilab.policy.runtime.onnx_policy import OnnxPolicy

    say("exporting the cpu preset")
    t0 = time.perf_counter()
    policy, manifest = _export("cpu", root / "cpu", seed, exporter)
    export_s = time.perf_counter() - t0
    say("exporting the cpu-flow preset")
    _, flow_manifest = _export("cpu-flow", root / "cpu-flow", seed, exporter, int8=False)
    default = manifest["sampler"]
    cpu, flow = root / "cpu", root / "cpu-flow"
    rt_full = OnnxPolicy(cpu, threads=threads, cache_latents=False)
    configs = {
        "main": runtime_step(OnnxPolicy(cpu, threads=threads)),
        "ddpm30": runtime_step(OnnxPolicy(cpu, threads=threads), sampler="ddpm-30"),
        "uncached": runtime_step(rt_full),
        "threads1": runtime_step(OnnxPolicy(cpu, threads=1)),
        "all_threads": runtime_step(OnnxPolicy(cpu, threads=dict.fromkeys(("encoder", "condition", "denoiser"), threads))),
        "int8": runtime_step(OnnxPolicy(cpu, threads=threads, precision="int8")),
        **{f"flow-{k}": runtime_step(OnnxPolicy(flow, threads=threads), sampler=f"flow-{k}") for k in FLOW_STEPS},
        **{f"draws-{k}": runtime_step(OnnxPolicy(cpu, threads=threads, chunk_samples=k)) for k in CHUNK_SAMPLES[1:]},
        **_parallel_draw_steps(cpu, threads, int8=True),
    }
    torch_rt = {n: OnnxPolicy(cpu, threads=threads, cache_latents=False) for n in sorted({int(threads), 1})}
    for n, rt in torch_rt.items():
        configs[f"torch_threads_{n}"] = torch_step(policy, rt, default["name"], default["steps"], n)
    say(f"timing the cpu presets ({', '.join(configs)}), interleaved")
    t = interleaved(configs, observations, block=5, warmup=3)
    result = _cpu_figures(t, manifest, default, threads, dict(rt_full.threads), export_s)
    hz = {k: _r(1e3 / t[f"flow-{k}"]["ms"], 2) for k in FLOW_STEPS}
    flow_default = flow_manifest["sampler"]
    result.update(
        {
            "hz_by_head": {
                "ddpm": {default["key"]: result["hz"], "ddpm-30": result["hz_ddpm30"]},
                "flow": {f"flow-{k}": v for k, v in hz.items()},
            },
            "hz_flow": hz[flow_default["steps"]] if flow_default["steps"] in hz else None,
            "hz_by_chunk_samples": {
                str(k): result["hz"] if k == 1 else _r(1e3 / t[f"draws-{k}"]["ms"], 2) for k in CHUNK_SAMPLES
            },
            **_parallel_draw_figures(t, threads, int8=True),
            "flow_sampler": flow_default["key"],
            "flow_ms_per_step": _r(t[f"flow-{FLOW_STEPS[-1]}"]["ms_per_denoise_step"]),
            "flow_parity_fp32_max_abs_diff": max(v["max_abs_diff"] for v in flow_manifest["parity"]["fp32"].values()),
        }
    )
    return result


def _cpu_figures(t: dict, manifest: dict, default: dict, threads: int, thread_plan: dict, export_s: float) -> dict:
    torch_ms = {k.removeprefix("torch_"): v["ms"] for k, v in t.items() if k.startswith("torch_")}
    main, full = t["main"], t["uncached"]
    return {
        "preset": "cpu",
        "sensors": list(SENSORS),
        "sampler": default["key"],
        "threads": int(threads),
        "thread_plan": thread_plan,
        "batch": 1,
        "samples": main["n"],
        "hz": _r(1e3 / main["ms"], 2),
        "ms_total": _r(main["ms"]),
        "ms_observe": _r(main["ms_observe"]),
        "ms_encode": _r(main["ms_encode"]),
        "ms_encode_all_frames": _r(full["ms_encode"]),
        "ms_condition": _r(main["ms_condition"]),
        "ms_per_denoise_step": _r(main["ms_per_denoise_step"]),
        "hz_uncached": _r(1e3 / full["ms"], 2),
        "hz_ddpm30": _r(1e3 / t["ddpm30"]["ms"], 2),
        "ms_per_denoise_step_ddpm30": _r(t["ddpm30"]["ms_per_denoise_step"]),
        "hz_threads1": _r(1e3 / t["threads1"]["ms"], 2),
        f"hz_all_sessions_{threads}_threads": _r(1e3 / t["all_threads"]["ms"], 2),
        "hz_int8": _r(1e3 / t["int8"]["ms"], 2),
        "ms_per_denoise_step_int8": _r(t["int8"]["ms_per_denoise_step"]),
        "parity_fp32_max_abs_diff": max(v["max_abs_diff"] for v in manifest["parity"]["fp32"].values()),
        "parity_int8_max_abs_diff": max(v["max_abs_diff"] for v in manifest["parity"]["int8"].values()),
        "torch_ms": {k: _r(v, 2) for k, v in torch_ms.items()},
        "ort_ms_same_work": _r(full["ms"]),
        "ort_speedup_vs_torch": _r(min(torch_ms.values()) / full["ms"], 2),
        "cpu_export_s": _r(export_s, 1),
        "num_parameters": manifest["num_parameters"],
    }


def _bench_thesis(root: Path, observations: list, threads: int, seed: int, exporter: str, say) -> dict:
    from tactilab.policy.runtime.onnx_policy import OnnxPolicy

    say("exporting the thesis preset")
    t0 = time.perf_counter()
    tpolicy, tmanifest = _export("thesis", root / "thesis", seed, exporter)
    export_s = time.perf_counter() - t0
    del tpolicy
    th = root / "thesis"
    configs = {
        "ddpm30": runtime_step(OnnxPolicy(th, threads=threads), sampler="ddpm-30"),
        "ddim10": runtime_step(OnnxPolicy(th, threads=threads), sampler="ddim-10"),
        "ddpm30_int8": runtime_step(OnnxPolicy(th, threads=threads, precision="int8"), sampler="ddpm-30"),
        "ddim10_int8": runtime_step(OnnxPolicy(th, threads=threads, precision="int8"), sampler="ddim-10"),
    }
    say("timing the thesis preset, interleaved")
    tt = interleaved(configs, observations, block=2, warmup=2)
    return {
        "thesis_export_s": _r(export_s, 1),
        "thesis_hz_ddpm30": _r(1e3 / tt["ddpm30"]["ms"], 2),
        "thesis_hz_ddim10": _r(1e3 / tt["ddim10"]["ms"], 2),
        "thesis_ms_encode": _r(tt["ddim10"]["ms_encode"], 2),
        "thesis_ms_per_denoise_step": _r(tt["ddim10"]["ms_per_denoise_step"], 2),
        "thesis_hz_ddpm30_int8": _r(1e3 / tt["ddpm30_int8"]["ms"], 2),
        "thesis_hz_ddim10_int8": _r(1e3 / tt["ddim10_int8"]["ms"], 2),
        "thesis_ms_per_denoise_step_int8": _r(tt["ddim10_int8"]["ms_per_denoise_step"], 2),
        "thesis_parity_fp32_max_abs_diff": max(v["max_abs_diff"] for v in tmanifest["parity"]["fp32"].values()),
        "thesis_parity_int8_max_abs_diff": max(v["max_abs_diff"] for v in tmanifest["parity"]["int8"].values()),
        "thesis_num_parameters": tmanifest["num_parameters"],
    }


def bench_export(export_dir: str | Path, repeats: int = 30, threads: int = 2, seed: int = 0) -> dict:
    """Hz at batch 1 of an existing export (e.g. a trained policy) for every sampler it has and
    1, 2, 3, 4 averaged draws (``hz_by_chunk_samples``; sampled in ``threads`` groups at once:
    ``hz_by_chunk_samples_draw_threads_N``), observation in → chunk out, timed interleaved;
    an export with int8 models (``tactilab export --int8``) adds ``hz_int8_by_chunk_samples`` (and ``…_draw_threads_N``),
    ``ms_per_denoise_step_int8`` and ``parity_int8_max_abs_diff``. Needs no torch."""
    from tactilab.policy.runtime.onnx_policy import OnnxPolicy

    started = time.perf_counter()
    load_before = os.getloadavg()[0]
    probe = OnnxPolicy(export_dir, threads=threads)
    observations = random_observations(repeats + 3, sensors=probe.sensors, seed=seed)
    configs = {key: runtime_step(OnnxPolicy(export_dir, threads=threads), sampler=key) for key in probe.samplers}
    draws = {f"draws-{k}": runtime_step(OnnxPolicy(export_dir, threads=threads, chunk_samples=k)) for k in CHUNK_SAMPLES[1:]}
    int8 = "int8" in probe.manifest["files"]
    if int8:  # the quantised condition + denoiser of `tactilab export --int8`, its own sampler
        for k in CHUNK_SAMPLES:
            draws[f"int8-{k}"] = runtime_step(OnnxPolicy(export_dir, threads=threads, chunk_samples=k, precision="int8"))
    draws.update(_parallel_draw_steps(Path(export_dir), threads, int8))
    t = interleaved({**configs, **draws}, observations, block=5, warmup=3)
    default = probe.default_sampler
    int8_figures = (
        {
            "hz_int8_by_chunk_samples": {str(k): _r(1e3 / t[f"int8-{k}"]["ms"], 2) for k in CHUNK_SAMPLES},
            "ms_per_denoise_step_int8": _r(t["int8-1"]["ms_per_denoise_step"]),
            "parity_int8_max_abs_diff": max(v["max_abs_diff"] for v in probe.manifest["parity"]["int8"].values()),
        }
        if int8
        else {}
    )
    return {
        "export_dir": str(export_dir),
        "preset": probe.manifest["preset"]["name"],
        "head": probe.manifest["preset"].get("head", "ddpm"),
        "encoder": probe.manifest["preset"].get("encoder", "resnet18"),
        "sensors": list(probe.sensors),
        "sampler": default,
        "threads": int(threads),
        "batch": 1,
        "hz": _r(1e3 / t[default]["ms"], 2),
        "hz_by_sampler": {k: _r(1e3 / t[k]["ms"], 2) for k in configs},
        "hz_by_chunk_samples": {str(k): _r(1e3 / t[default if k == 1 else f"draws-{k}"]["ms"], 2) for k in CHUNK_SAMPLES},
        **_parallel_draw_figures(t, threads, int8),
        "ms_encode": _r(t[default]["ms_encode"]),
        "ms_per_denoise_step": {k: _r(t[k]["ms_per_denoise_step"]) for k in configs},
        **int8_figures,
        "samples": t[default]["n"],
        "load_avg_1min": {"start": round(load_before, 2), "end": round(os.getloadavg()[0], 2)},
        "cpu_count": os.cpu_count(),
        "cpu_model": cpu_model(),
        "wall_s": _r(time.perf_counter() - started, 1),
    }
