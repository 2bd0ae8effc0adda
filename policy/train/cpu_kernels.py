"""Which CPU kernels a training step runs on: torch's defaults, or oneDNN for the matrix products.

On this lab's AMD EPYC hosts torch's default fp32 matrix product is MKL's, which runs far below
the core's AVX-512 rate (measured at 2 threads, 640×256 · 256×1024: MKL 1.7 ms, oneDNN 0.8 ms).
``"onednn"`` routes fp32 matrix products through oneDNN and computes attention in its plain
form (softmax(q kᵀ) v as matrix products): the fused flash-attention kernel for CPU is slower than
that on the denoiser's 10-token sequences, and slower still beside oneDNN products. torch reaches
oneDNN's product only through its ``fp32_precision = "bf16"`` switch, which *allows* oneDNN to
round the inputs to bfloat16 where the CPU has a fast path for it (AMX); on the EPYC hosts here it
computes in fp32 (:func:`matmul_probe_rel_err` below 1e-6, against 4e-3 for a true bfloat16 product).
So every run records that probe (``config.json``), and a machine where the products would be
rounded says so.
On one thread oneDNN is off altogether (:func:`~.cpu_threads.cpu_threads`), and ``"onednn"`` changes
only the attention.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

# torch is imported where it is used: the command-line parsers read CPU_KERNELS without it
CPU_KERNELS = ("default", "onednn")
"""``TrainConfig.cpu_kernels`` values (see the module docstring)."""


def check_cpu_kernels(mode: str) -> str:
    """``mode`` if it is one of :data:`CPU_KERNELS`, else ValueError naming them."""
    if mode not in CPU_KERNELS:
        raise ValueError(f"cpu_kernels must be one of {CPU_KERNELS}, got {mode!r}")
    return mode


@contextmanager
def cpu_kernels(mode: str) -> Iterator[str]:
    """Run the block with the CPU kernels of ``mode``; torch's previous settings are restored after.

    The settings are process-wide (torch keeps them globally), so the block should be the whole
    training run of a process, as :func:`tactilab.policy.train.trainer.train` uses it.
    """
    check_cpu_kernels(mode)
    if mode == "default":
        yield mode
        return
    import torch
    from torch.nn.attention import SDPBackend, sdpa_kernel

    matmul = torch.backends.mkldnn.matmul
    old_precision = matmul.fp32_precision
    with sdpa_kernel(SDPBackend.MATH):
        matmul.fp32_precision = "bf16"
        try:
            yield mode
        finally:
            matmul.fp32_precision = old_precision


def matmul_probe_rel_err(size: int = 256, seed: int = 0) -> float:
    """Largest relative error of one fp32 matrix product under the current settings, against float64.

    A ``size``×``size`` product of standard normals, the error divided by the largest |entry| of the
    exact product: below 1e-6 when the product ran in fp32, ≈ 4e-3 when its inputs were rounded to
    bfloat16 (both measured here).
    """
    import torch

    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(size, size, generator=gen)
    b = torch.randn(size, size, generator=gen)
    exact = a.double() @ b.double()
    return float((((a @ b).double() - exact).abs().max() / exact.abs().max()).item())
