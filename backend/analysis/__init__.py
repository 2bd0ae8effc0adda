"""Encoder analyses that need the simulated cell (thesis §5.4.4): per-pose latents of an
exported policy. The numpy side lives in :mod:`tactilab.policy.analysis`."""

from tactilab.backend.analysis.pose_latents import DEFAULT_SETTLE_S, PoseLatents, collect_pose_latents, hold_and_capture

__all__ = ["DEFAULT_SETTLE_S", "PoseLatents", "collect_pose_latents", "hold_and_capture"]
