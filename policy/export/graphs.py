"""The three kinds of ONNX graph of an export (encoder, condition, denoiser step) as torch
modules, written with torch.onnx, and their fp16 / int8 variants (see :mod:`.onnx_export`)."""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import torch
from torch import nn


class EncoderGraph(nn.Module):
    def __init__(self, encoder: nn.Module):
        super().__init__()
        self.encoder = encoder

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.encoder(image)


class ConditionBase(nn.Module):
    def __init__(self, denoiser: nn.Module):
        super().__init__()
        self.denoiser = denoiser

    def _memory(self, parts) -> torch.Tensor:
        return self.denoiser.encode_condition(torch.cat(parts, dim=-1))


class Condition1(ConditionBase):
    def forward(self, l0, ee_pose):
        return self._memory([l0, ee_pose])


class Condition2(ConditionBase):
    def forward(self, l0, l1, ee_pose):
        return self._memory([l0, l1, ee_pose])


class Condition3(ConditionBase):
    def forward(self, l0, l1, l2, ee_pose):
        return self._memory([l0, l1, l2, ee_pose])


CONDITIONS = {1: Condition1, 2: Condition2, 3: Condition3}


class DenoiserGraph(nn.Module):
    """``denoise_step`` with the time token's K/V gathered from a table of all train steps."""

    def __init__(self, denoiser: nn.Module, train_timesteps: int):
        super().__init__()
        self.denoiser = denoiser
        with torch.no_grad():
            table = denoiser.time_kv(torch.arange(int(train_timesteps)))  # (T, L, 2, H, 1, d_head)
        self.register_buffer("time_kv_table", table.detach().clone(), persistent=False)

    def forward(self, noisy_actions, timestep, memory_obs):
        kv = self.time_kv_table.index_select(0, timestep)
        return self.denoiser.denoise_step(noisy_actions, timestep, memory_obs, time_kv=kv)


@contextlib.contextmanager
def quiet(root_logger: bool = False):
    """torch.onnx prints progress to stdout and logs warnings; keep the CLI's stdout clean."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    if root_logger:  # onnxruntime.quantization warns through the root logger
        loggers.append(logging.getLogger())
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


def export_graph(
    module: nn.Module, args: tuple, path: Path, input_names, output_names, batch_axes: dict, exporter: str, opset: int | None
) -> None:
    """Export ``module`` on ``args`` to ``path``; ``batch_axes``: input name → dim name of axis 0."""
    module.eval()
    with quiet(), torch.no_grad():
        if exporter == "dynamo":
            dims = {d: torch.export.Dim(d) for d in set(batch_axes.values())}
            shapes = tuple({0: dims[batch_axes[n]]} if n in batch_axes else None for n in input_names)
            program = torch.onnx.export(
                module,
                args,
                dynamo=True,
                input_names=list(input_names),
                output_names=list(output_names),
                dynamic_shapes=shapes,
                opset_version=opset,
                external_data=False,
                optimize=True,
                verbose=False,
            )
            program.save(str(path), external_data=False)
        else:
            axes = {n: {0: d} for n, d in batch_axes.items()}
            axes.update({n: {0: next(iter(batch_axes.values()))} for n in output_names})
            torch.onnx.export(
                module,
                args,
                str(path),
                dynamo=False,
                input_names=list(input_names),
                output_names=list(output_names),
                dynamic_axes=axes,
                opset_version=opset or 17,
                do_constant_folding=True,
            )


def opset_of(path: Path) -> int:
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    return int(next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0))


def to_fp16(src: Path, dst: Path) -> None:
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    with quiet():
        model = convert_float_to_float16(onnx.load(str(src)), keep_io_types=True)
    onnx.save(model, str(dst))


def int8_excluded_nodes(model) -> list[str]:
    """The first and the last matrix product of ``model`` (an onnx ModelProto), left in fp32 by :func:`to_int8`.

    Dynamic quantisation gives every product's input one scale per tensor. The first product of the
    denoiser reads the seven numbers of the noisy action chunk and the first of the condition graph the
    latents beside the seven pose numbers; the last product of the denoiser writes the predicted noise.
    Quantised, they moved a trained policy's chunks systematically (0.2–0.6 mm per axis) and its
    closed-loop success by up to 25 points either way (docs/results.md, "int8 denoiser"); they are
    the two smallest products of the graph, so keeping them fp32 costs next to nothing."""
    products = [n.name for n in model.graph.node if n.op_type in ("MatMul", "Gemm")]
    return sorted({products[0], products[-1]}) if products else []


def to_int8(src: Path, dst: Path) -> None:
    """Dynamic int8 quantisation (int8 weights, per-tensor activations) of the MatMul / Gemm nodes of
    ``src`` except :func:`int8_excluded_nodes`, written to ``dst``."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    excluded = int8_excluded_nodes(onnx.load(str(src), load_external_data=False))
    with quiet(root_logger=True):
        quantize_dynamic(
            str(src), str(dst), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"], nodes_to_exclude=excluded
        )
