"""The export folder's manifest and the onnxruntime sessions of :class:`~.onnx_policy.OnnxPolicy`:
providers, options (no spinning threads: several sessions share 2 cores) and the thread plan."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

MANIFEST_FORMAT = "tactilab.policy.onnx/1"
MANIFEST_FILE = "manifest.json"
PRECISIONS = ("fp32", "fp16", "int8")


def load_manifest(export_dir: str | Path) -> dict:
    """``manifest.json`` of an export folder (ValueError if it is not one)."""
    path = Path(export_dir) / MANIFEST_FILE
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{export_dir}: no {MANIFEST_FILE} (not a policy export folder)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if manifest.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"{path}: format {manifest.get('format')!r}, expected {MANIFEST_FORMAT!r}")
    return manifest


def resolve_providers(providers=None) -> list:
    """onnxruntime providers: None / "cpu" → CPU; "cuda" / "auto" → CUDA first when this
    onnxruntime build has it (else CPU); a list passes through."""
    import onnxruntime as ort

    if providers is None or providers == "cpu":
        return ["CPUExecutionProvider"]
    if isinstance(providers, str):
        if providers not in ("cuda", "auto"):
            raise ValueError(f"providers: expected None, 'cpu', 'cuda', 'auto' or a list, got {providers!r}")
        if "CUDAExecutionProvider" in ort.get_available_providers():
            return ["CUDAExecutionProvider", "CPUExecutionProvider"]
        return ["CPUExecutionProvider"]
    return list(providers)


def session_options(threads: int = 2):
    """SessionOptions: all graph optimisations, ``threads`` intra-op threads, no spinning."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


THREAD_PARTS = ("encoder", "condition", "denoiser")
SMALL_DENOISER_WEIGHTS = 8_000_000
"""Below this many decoder weights read per step (≈ 14 · n_layers · d_model²) the condition and
denoiser sessions get one intra-op thread: at batch 1 they are a few hundred small,
memory-bound ops, and waking a non-spinning second thread for each costs more than it
brings (cpu preset, 3.7 M: 1.37 vs 1.69 ms per step on 2 cores; thesis, 29 M: 2 threads
win, 10.8 vs 14.5 ms)."""


def thread_plan(threads, manifest: Mapping | None = None) -> dict[str, int]:
    """``threads``: the intra-op thread budget of every session (the condition and denoiser of
    a small model use 1, see :data:`SMALL_DENOISER_WEIGHTS`), or an explicit
    ``{part: n}`` for "encoder", "condition", "denoiser" (missing parts: 1)."""
    if isinstance(threads, Mapping):
        unknown = sorted(set(threads) - set(THREAD_PARTS))
        if unknown:
            raise ValueError(f"threads: unknown part(s) {unknown}; known: {THREAD_PARTS}")
        plan = {p: int(threads.get(p, 1)) for p in THREAD_PARTS}
    else:
        n = int(threads)
        plan = dict.fromkeys(THREAD_PARTS, n)
        if manifest is not None:
            weights = 14 * int(manifest.get("n_layers", 0)) * int(manifest.get("d_model", 0)) ** 2
            if weights < SMALL_DENOISER_WEIGHTS:
                plan["condition"] = plan["denoiser"] = min(n, 1)
    if any(n < 1 for n in plan.values()):
        raise ValueError(f"threads must be >= 1, got {threads!r}")
    return plan
