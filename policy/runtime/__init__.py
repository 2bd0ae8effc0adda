"""tactilab.policy.runtime: real-time inference of an exported policy on onnxruntime — no torch.

- :class:`~.onnx_policy.OnnxPolicy` — observation FIFO, encoders, condition, sampler, chunk.
- :mod:`.draws` — how an inference draws its chunk: ``chunk_samples`` averaged draws, ``noise_scale``.
- :class:`~.async_runner.AsyncPolicyRunner` — inference in a background thread at f_ds,
  chunks interpolated to 1 kHz into the robot's trajectory buffer (latest chunk wins).
- :mod:`.bench` — ``bench_inference()`` (imports torch for the side-by-side comparison;
  not imported here).
"""

from tactilab.policy.runtime.async_runner import AsyncPolicyRunner
from tactilab.policy.runtime.onnx_policy import InferenceResult, OnnxPolicy, load_manifest

__all__ = ["AsyncPolicyRunner", "InferenceResult", "OnnxPolicy", "load_manifest"]
