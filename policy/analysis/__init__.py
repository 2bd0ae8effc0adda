"""Analyses of trained encoders (thesis §5.4.3–5.4.4): temporal responsiveness λ and
match-pose recovery. Pure numpy: no torch, no onnxruntime."""

from tactilab.policy.analysis.pose_recovery import (
    PoseRecovery,
    cosine_similarity_matrix,
    pca_scores,
    pose_label,
    pose_recovery,
    pose_similarity_matrix,
)
from tactilab.policy.analysis.responsiveness import (
    latest_step_latents,
    responsiveness_by_modality,
    step_norms,
    temporal_responsiveness,
)

__all__ = [
    "PoseRecovery",
    "cosine_similarity_matrix",
    "latest_step_latents",
    "pca_scores",
    "pose_label",
    "pose_recovery",
    "pose_similarity_matrix",
    "responsiveness_by_modality",
    "step_norms",
    "temporal_responsiveness",
]
