"""tactilab.policy.export: ONNX export of a trained diffusion policy (needs torch).

:func:`~.onnx_export.export_policy` writes the encoder, condition and denoiser graphs,
normalisers, scheduler tables and a manifest, after a parity check against PyTorch;
:class:`tactilab.policy.runtime.OnnxPolicy` runs the result without torch.
"""

from tactilab.policy.export.onnx_export import ExportError, export_policy, parity_summary
from tactilab.policy.export.parity import PARITY_TOLERANCE, ParityError

__all__ = ["PARITY_TOLERANCE", "ExportError", "ParityError", "export_policy", "parity_summary"]
