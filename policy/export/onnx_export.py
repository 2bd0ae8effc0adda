"""ONNX export of a trained diffusion policy, gated by a parity check against PyTorch.

:func:`export_policy` writes into one folder (read by :class:`tactilab.policy.runtime.OnnxPolicy`)::

    encoder_<sensor>.onnx   image (N, C, H, W) normalised float32 → latent (N, latent_dim)
    condition.onnx          latent_<sensor> (B, T_o, latent_dim) …, ee_pose (B, T_o, 7)
                            → memory_obs (B, n_layers, 2, n_heads, T_o, d_head): the cross-attention
                            keys / values of the observation tokens (once per inference)
    denoiser.onnx           noisy_actions (B, T_p, 7), timestep (B,) int64, memory_obs
                            → noise_pred (B, T_p, 7): one reverse step; the time token's
                            keys / values of all T train steps are a table in the graph
                            (they depend on the step only), gathered by ``timestep``
    *.fp16.onnx             with ``fp16=True``: fp16 weights and activations, float32 I/O
                            (for GPU execution providers; the CPU provider is no faster)
    *.int8.onnx             with ``int8=True``: dynamic int8 quantisation (onnxruntime) of
                            the MatMul / Gemm weights of the condition and denoiser graphs
                            but each graph's first and last product (``graphs.int8_excluded_nodes``;
                            the encoders stay fp32: ConvInteger is slower than fp32 Conv
                            on the CPU provider). Not the fp32 policy: evaluate it closed loop.
    normalizers.json        ``Normalizers.to_dict()`` of the policy's train split
    scheduler.json          β, α, ᾱ tables and, for every exported sampler, its timesteps
                            and step coefficients (``step_coefficients`` of
                            :mod:`tactilab.policy.model.schedulers`)
    manifest.json           preset, sensors, horizons, samplers, image specs / shapes,
                            file names and I/O names, opset, parity results, source

Parity, before anything reaches ``out_dir``: the graphs are written to a temporary folder
next to it, loaded in onnxruntime (CPU) and run through the runtime's sampler on a batch
of 2 random observations; PyTorch runs the **uncached training path**
(``policy.condition`` + ``denoiser.forward`` every step + the scheduler's ``step``) on the
same observations with the same initial noise and the same per-step noise. For every
exported sampler the max abs difference of the denoised chunk (normalised units) must be
≤ :data:`PARITY_TOLERANCE` (1e-3) for fp32, else :class:`ParityError` (with the measured
values) is raised and the temporary folder removed; fp16 / int8 differences are measured
the same way and recorded, not gated. On success the folder is renamed into place (a
previous export there is replaced).

The graphs as torch modules and their writing are in :mod:`.graphs`, the measurement in
:mod:`.parity`; this module plans the export and gates it.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch

from tactilab.policy.data.preprocess import DEFAULT_IMAGE_SPECS, ImageSpec
from tactilab.policy.export.graphs import CONDITIONS, DenoiserGraph, EncoderGraph, export_graph, opset_of, to_fp16, to_int8
from tactilab.policy.export.parity import PARITY_BATCH, PARITY_TOLERANCE, ParityCheck, policy_shape
from tactilab.policy.model.presets import HEAD_SAMPLERS
from tactilab.policy.runtime.manifest_format import format_fields
from tactilab.policy.runtime.samplers import step_coefficient_row
from tactilab.policy.runtime.sessions import MANIFEST_FILE, MANIFEST_FORMAT

EXTRA_SAMPLERS = {"ddpm": (("ddpm", 30), ("ddim", 10)), "flow": (("flow", 1), ("flow", 2), ("flow", 4), ("flow", 10))}
"""Exported besides the preset's own sampler, per action head: the thesis sampler (DDPM 30) and DDIM 10
for the diffusion head; 1, 2, 4 and 10 Euler steps for the flow head (the step count is chosen at inference)."""
EXPORTERS = ("dynamo", "torchscript")
NORMALIZERS_FILE = "normalizers.json"
SCHEDULER_FILE = "scheduler.json"

ENC_IN, ENC_OUT = "image", "latent"
COND_POSE, COND_OUT = "ee_pose", "memory_obs"
DEN_NOISY, DEN_T, DEN_MEM, DEN_OUT = "noisy_actions", "timestep", "memory_obs", "noise_pred"


class ExportError(ValueError):
    """Bad input to the exporter (missing checkpoint, normalisers, folder in the way …)."""


def _sampler_list(policy, samplers) -> list[tuple[str, int]]:
    p = policy.preset
    default = (p.inference_sampler, int(p.inference_steps))
    wanted = [default, *(EXTRA_SAMPLERS[p.head] if samplers is None else samplers)]
    out: list[tuple[str, int]] = []
    for item in wanted:
        if isinstance(item, str):
            kind, _, steps = item.partition("-")
            item = (kind, int(steps) if steps else p.inference_steps)
        kind, steps = str(item[0]), min(int(item[1]), p.train_timesteps)
        allowed = HEAD_SAMPLERS[p.head]
        if kind not in allowed:
            raise ExportError(f"sampler {kind!r} cannot sample the {p.head} head; choose {' or '.join(allowed)}")
        if kind == "flow" and p.train_timesteps % steps:
            raise ExportError(f"flow steps must divide the {p.train_timesteps} train steps, got {steps}")
        if (kind, steps) not in out:
            out.append((kind, steps))
    return out


def _scheduler_json(policy, samplers: list[tuple[str, int]]) -> dict:
    from tactilab.policy.model.schedulers import make_scheduler

    p = policy.preset
    base = policy.make_sampler("ddpm", p.train_timesteps)
    table: dict[str, Any] = {
        "train_timesteps": int(p.train_timesteps),
        "beta_start": p.beta_start,
        "beta_end": p.beta_end,
        "schedule": "cosine",
        "clip_sample": bool(p.clip_sample),
        "betas": base.betas.tolist(),
        "alphas": base.alphas.tolist(),
        "alphas_cumprod": base.alphas_cumprod.tolist(),
        "default": f"{samplers[0][0]}-{samplers[0][1]}",
        "samplers": {},
    }
    for kind, steps in samplers:
        sched = make_scheduler(kind, p, steps)
        rows = []
        for t in sched.timesteps:
            prev = sched.prev_timestep(t)
            rows.append(step_coefficient_row(t, prev, sched.step_coefficients(t)))
        entry = {"kind": kind, "steps": int(steps), "timesteps": [int(t) for t in sched.timesteps], "coefficients": rows}
        if kind == "flow":
            entry["update"] = "euler"  # x += dt * v per step, clipped to [-1, 1] after the last when clip_sample
        if kind == "ddim":
            entry["eta"] = float(sched.eta)
        table["samplers"][f"{kind}-{steps}"] = entry
    return table


def _normalizers(policy, normalizers):
    from tactilab.policy.data.normalize import Normalizers

    if normalizers is None:
        raise ExportError("normalizers: required when exporting a policy object (they come with a checkpoint)")
    if isinstance(normalizers, (str, Path)):
        normalizers = json.loads(Path(normalizers).read_text())
    if isinstance(normalizers, Mapping):
        normalizers = Normalizers.from_dict(dict(normalizers))
    if not isinstance(normalizers, Normalizers):
        raise ExportError(f"normalizers: expected Normalizers, a dict or a JSON path, got {type(normalizers).__name__}")
    for key in ("obs.ee_pose", "action"):
        if key not in normalizers.lowdim:
            raise ExportError(f"normalizers: no low-dim normaliser for {key!r}")
    for s in policy.sensors:
        if s not in normalizers.images:
            raise ExportError(f"normalizers: no image normaliser for {s!r}")
    return normalizers


def _load_source(checkpoint_or_policy, normalizers):
    from tactilab.policy.model.policy import DiffusionPolicy

    if isinstance(checkpoint_or_policy, DiffusionPolicy):
        return checkpoint_or_policy, _normalizers(checkpoint_or_policy, normalizers), {"checkpoint": None}
    if not isinstance(checkpoint_or_policy, (str, os.PathLike)):
        raise ExportError(f"expected a checkpoint path or a DiffusionPolicy, got {type(checkpoint_or_policy).__name__}")
    path = Path(checkpoint_or_policy)
    if path.is_dir():
        path = path / "best.pt" if (path / "best.pt").exists() else path / "latest.pt"
    if not path.is_file():
        raise ExportError(f"checkpoint not found: {checkpoint_or_policy}")
    from tactilab.policy.train.checkpoint import load_policy

    try:
        policy, norms, ckpt = load_policy(path)
    except ExportError:
        raise
    except Exception as exc:  # a foreign file, a torn one, a mismatched state dict
        raise ExportError(f"{path}: cannot load a policy checkpoint ({type(exc).__name__}: {exc})") from None
    if normalizers is not None:
        norms = normalizers
    source = {
        "checkpoint": str(path.resolve()),
        "kind": ckpt.get("kind"),
        "epoch": ckpt.get("epoch"),
        "global_step": ckpt.get("global_step"),
        "dataset": ckpt.get("dataset"),
        "data": ckpt.get("data"),
    }
    return policy, _normalizers(policy, norms), source


def _variant_files(files: dict, suffix: str, encoders_too: bool) -> dict:
    def name(f: str) -> str:
        return f[: -len(".onnx")] + f".{suffix}.onnx"

    return {
        "encoders": {s: (name(f) if encoders_too else f) for s, f in files["encoders"].items()},
        "condition": name(files["condition"]),
        "denoiser": name(files["denoiser"]),
    }


def _replace_dir(tmp: Path, out: Path) -> None:
    """Move ``tmp`` to ``out``; an existing export (or empty folder) there is replaced."""
    if out.exists():
        if not out.is_dir():
            raise ExportError(f"{out}: exists and is not a folder")
        if any(out.iterdir()) and not (out / MANIFEST_FILE).exists():
            raise ExportError(f"{out}: exists, is not empty and holds no policy export; choose another --out")
        old = out.with_name(f".{out.name}.old-{os.getpid()}-{int(time.time() * 1e3)}")
        os.replace(out, old)
        try:
            os.replace(tmp, out)
        except BaseException:
            os.replace(old, out)
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def _write_json(path: Path, payload: dict) -> None:
    path.write_text(json.dumps(payload, indent=1, default=float) + "\n")


# --- the exporter ----------------------------------------------------------------------------
def export_policy(
    checkpoint_or_policy,
    normalizers=None,
    out_dir: str | Path | None = None,
    fp16: bool = False,
    int8: bool = False,
    *,
    samplers: Sequence | None = None,
    image_specs: Mapping[str, ImageSpec] | None = None,
    f_ds_hz: float | None = None,
    exporter: str = "dynamo",
    opset: int | None = None,
    parity_seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Export a policy (a checkpoint path / run folder, or a ``DiffusionPolicy``) to ``out_dir``.

    ``normalizers``: ``Normalizers`` (or its dict / a JSON path) — required with a policy
    object, taken from the checkpoint otherwise. ``out_dir``: default ``<run folder>/onnx``
    for a checkpoint. ``fp16`` / ``int8``: also write those variants (parity measured, not
    gated). ``samplers``: extra samplers besides the preset's (default DDPM-30 and DDIM-10;
    items ``("ddpm", 30)`` or ``"ddpm-30"``). ``image_specs``: the preprocessing the policy
    was trained with (default :data:`DEFAULT_IMAGE_SPECS`); ``f_ds_hz``: its policy rate
    (default 10 Hz). ``exporter``: ``"dynamo"`` (``torch.onnx.export(dynamo=True)``, the
    default) or ``"torchscript"`` (the legacy exporter: 3–4× faster to export, deprecated
    by torch). Returns the manifest; raises :class:`ParityError` (nothing written) when
    the fp32 chunk differs from PyTorch by more than :data:`PARITY_TOLERANCE`.
    """
    say = progress or (lambda msg: None)
    if exporter not in EXPORTERS:
        raise ExportError(f"exporter must be one of {EXPORTERS}, got {exporter!r}")
    started = time.perf_counter()
    policy, norms, source = _load_source(checkpoint_or_policy, normalizers)
    out = _output_dir(out_dir, source)
    specs, f_ds_hz = _specs_and_rate(policy, norms, source, image_specs, f_ds_hz)
    sampler_list = _sampler_list(policy, samplers)

    was_training = policy.training
    device = policy.device
    policy.to("cpu").eval()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        files = _export_graphs(policy, specs, tmp, exporter, opset, parity_seed, say)
        _write_json(tmp / NORMALIZERS_FILE, norms.to_dict())
        _write_json(tmp / SCHEDULER_FILE, _scheduler_json(policy, sampler_list))
        manifest = _manifest(policy, specs, files, sampler_list, source, f_ds_hz, exporter, tmp)
        manifest.update(format_fields(manifest["image_specs"]))
        _write_json(tmp / MANIFEST_FILE, manifest)
        say("parity check (fp32)")
        check = ParityCheck(policy, norms, specs, sampler_list, parity_seed)
        parity = check.gate(tmp, PARITY_TOLERANCE)
        _write_variants(tmp, files, manifest, fp16, int8, say)
        _write_json(tmp / MANIFEST_FILE, manifest)
        for precision in ("fp16", "int8"):
            if precision in manifest["files"]:
                say(f"parity check ({precision}, measured)")
                parity[precision] = check.measure(tmp, precision)
        manifest["parity"] = parity
        manifest["export_s"] = round(time.perf_counter() - started, 2)
        manifest["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        _write_json(tmp / MANIFEST_FILE, manifest)
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        policy.to(device)
        policy.train(was_training)
    manifest["out_dir"] = str(out)
    return manifest


def _output_dir(out_dir, source: dict) -> Path:
    if out_dir is None:
        if source["checkpoint"] is None:
            raise ExportError("out_dir: required when exporting a policy object")
        out_dir = Path(source["checkpoint"]).parent / "onnx"
    out = Path(out_dir).expanduser().absolute()
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MANIFEST_FILE).exists())):
        raise ExportError(f"{out}: exists, is not empty and holds no policy export; choose another --out")
    return out


def _specs_and_rate(policy, norms, source: dict, image_specs, f_ds_hz) -> tuple[dict, float | None]:
    """The image specs and policy rate the policy was trained with (the checkpoint's, unless given)."""
    trained = source.get("data") or {}  # what the checkpoint says the policy was trained on
    if image_specs is None and trained.get("image_specs"):
        from tactilab.policy.runtime.normalize import image_spec_from_dict

        image_specs = {s: image_spec_from_dict(s, d) for s, d in trained["image_specs"].items()}
    if f_ds_hz is None and trained.get("f_ds_hz"):
        f_ds_hz = float(trained["f_ds_hz"])
    specs = dict(DEFAULT_IMAGE_SPECS if image_specs is None else image_specs)
    for s in policy.sensors:
        if s not in specs:
            raise ExportError(f"image_specs: no ImageSpec for sensor {s!r}")
        if specs[s].channels != norms.images[s].channels:
            raise ExportError(f"{s}: image normaliser has {norms.images[s].channels} channels, the spec {specs[s].channels}")
    return specs, f_ds_hz


def _export_graphs(policy, specs: dict, tmp: Path, exporter: str, opset: int | None, seed: int, say) -> dict:
    """Trace and write the encoder of every sensor, the condition and the denoiser step graphs."""
    p = policy.preset
    B, To, Tp = PARITY_BATCH, p.obs_horizon, p.pred_horizon
    files = {"encoders": {}, "condition": "condition.onnx", "denoiser": "denoiser.onnx"}
    gen = torch.Generator().manual_seed(seed)
    for s in policy.sensors:
        say(f"exporting encoder_{s}")
        files["encoders"][s] = f"encoder_{s}.onnx"
        x = torch.randn((B, *policy_shape(specs[s])), generator=gen)
        export_graph(
            EncoderGraph(policy.encoders[s]),
            (x,),
            tmp / files["encoders"][s],
            [ENC_IN],
            [ENC_OUT],
            {ENC_IN: "n"},
            exporter,
            opset,
        )
    say("exporting condition")
    cond_names = [f"latent_{s}" for s in policy.sensors] + [COND_POSE]
    cond_args = tuple(torch.randn((B, To, p.latent_dim), generator=gen) for _ in policy.sensors) + (
        torch.rand((B, To, 7), generator=gen) * 2 - 1,
    )
    export_graph(
        CONDITIONS[len(policy.sensors)](policy.denoiser),
        cond_args,
        tmp / files["condition"],
        cond_names,
        [COND_OUT],
        {n: "batch" for n in cond_names},
        exporter,
        opset,
    )
    say("exporting denoiser")
    with torch.no_grad():
        memory = policy.denoiser.encode_condition(torch.cat(list(cond_args), dim=-1))
    den_args = (torch.randn((B, Tp, 7), generator=gen), torch.tensor([p.train_timesteps - 1, 0]), memory)
    export_graph(
        DenoiserGraph(policy.denoiser, p.train_timesteps),
        den_args,
        tmp / files["denoiser"],
        [DEN_NOISY, DEN_T, DEN_MEM],
        [DEN_OUT],
        {DEN_NOISY: "batch", DEN_T: "batch", DEN_MEM: "batch"},
        exporter,
        opset,
    )
    return files


def _head_section(preset) -> dict:
    """What the denoiser's output means and how the runtime turns it into a chunk (see docs/flow-head.md)."""
    if preset.head == "flow":
        return {
            "kind": "flow",
            "prediction": "velocity",
            "time": "tau = timestep / train_timesteps",
            "update": "euler",
            "train_timesteps": int(preset.train_timesteps),
        }
    return {
        "kind": "ddpm",
        "prediction": "epsilon",
        "time": "diffusion step",
        "update": "ddpm / ddim",
        "train_timesteps": int(preset.train_timesteps),
    }


def _manifest(policy, specs: dict, files: dict, sampler_list, source: dict, f_ds_hz, exporter: str, tmp: Path) -> dict:
    from tactilab.policy.data.downsample import DEFAULT_F_DS_HZ

    p = policy.preset
    To, Tp = p.obs_horizon, p.pred_horizon
    trained = source.get("data") or {}
    return {
        "format": MANIFEST_FORMAT,
        "preset": p.to_dict(),
        "sensors": list(policy.sensors),
        "horizons": {"obs": To, "pred": Tp, "action": p.action_horizon, "action_start": To - 1},
        "action_dim": 7,
        "latent_dim": p.latent_dim,
        "cond_dim": policy.cond_dim,
        "n_layers": p.n_layers,
        "d_model": p.d_model,
        "f_ds_hz": float(DEFAULT_F_DS_HZ if f_ds_hz is None else f_ds_hz),
        "action_field": trained.get("action_field"),
        "action_frame": trained.get("action_frame", "absolute"),
        "head": _head_section(p),
        "sampler": {"name": sampler_list[0][0], "steps": sampler_list[0][1], "key": f"{sampler_list[0][0]}-{sampler_list[0][1]}"},
        "samplers": [f"{k}-{n}" for k, n in sampler_list],
        "image_specs": {s: specs[s].to_dict() for s in policy.sensors},
        "image_shapes": {s: list(policy_shape(specs[s])) for s in policy.sensors},
        "files": {"fp32": files},
        "normalizers": NORMALIZERS_FILE,
        "scheduler": SCHEDULER_FILE,
        "io": {
            "encoder": {
                "input": ENC_IN,
                "output": ENC_OUT,
                "input_shape": ["N", "C", "H", "W"],
                "output_shape": ["N", p.latent_dim],
            },
            "condition": {
                "inputs": {**{s: f"latent_{s}" for s in policy.sensors}, "ee_pose": COND_POSE},
                "output": COND_OUT,
                "output_shape": ["B", p.n_layers, 2, p.n_heads, To, p.d_model // p.n_heads],
            },
            "denoiser": {
                "inputs": {"noisy": DEN_NOISY, "timestep": DEN_T, "memory": DEN_MEM},
                "output": DEN_OUT,
                "output_shape": ["B", Tp, 7],
            },
        },
        "opset": opset_of(tmp / files["denoiser"]),
        "exporter": exporter,
        "versions": {"torch": torch.__version__, "onnxruntime": _ort_version()},
        "num_parameters": policy.num_parameters(),
        "source": source,
    }


def _write_variants(tmp: Path, files: dict, manifest: dict, fp16: bool, int8: bool, say) -> None:
    if fp16:
        say("fp16 variant")
        f16 = _variant_files(files, "fp16", encoders_too=True)
        for src, dst in _pairs(files, f16):
            to_fp16(tmp / src, tmp / dst)
        manifest["files"]["fp16"] = f16
    if int8:
        say("int8 variant")
        i8 = _variant_files(files, "int8", encoders_too=False)
        for src, dst in _pairs(files, i8):
            if src != dst:
                to_int8(tmp / src, tmp / dst)
        manifest["files"]["int8"] = i8


def _pairs(files: dict, variant: dict):
    for s, f in files["encoders"].items():
        yield f, variant["encoders"][s]
    yield files["condition"], variant["condition"]
    yield files["denoiser"], variant["denoiser"]


def _ort_version() -> str:
    import onnxruntime

    return onnxruntime.__version__


def parity_summary(manifest: dict) -> dict:
    """``{precision: {sampler: max_abs_diff}}`` of a manifest (what the CLI prints)."""
    out = {}
    for precision in ("fp32", "fp16", "int8"):
        entry = manifest.get("parity", {}).get(precision)
        if entry is None:
            continue
        if "error" in entry and not isinstance(entry.get("error"), dict) and len(entry) == 1:
            out[precision] = {"error": entry["error"]}
            continue
        out[precision] = {k: v.get("max_abs_diff") for k, v in entry.items()}
    return out
