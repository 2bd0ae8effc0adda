"""Match-pose recovery: how differently the encoders embed the 18 in-hand poses
(thesis §5.4.4, eq. 5.3–5.5, Fig. 6.5).

Per pose p the latest-frame latent of every modality m is taken (the robot held still);
the thesis stacks them into X_p ∈ R^{N_m × D} (eq. 5.3), reduces X_p with PCA to
σ_p ∈ R^{N_m × N_PCA} (eq. 5.4), flattens σ_p and compares poses by the cosine
similarity of these vectors (eq. 5.5): the darker (lower) the off-diagonal similarities,
the better the encoders tell the poses apart.

**Interpretation of eq. 5.4.** Read literally, PCA is fitted on one pose's N_m × D matrix
alone. That is ill-posed for this use: the principal axis (and its sign) then differs
from pose to pose, so the scores of different poses are not in a common coordinate
system; with N_m = 1 the centred matrix is zero (no score at all) and with N_m = 2 the
scores are always ±d/2 (every similarity ±1). Here PCA is instead fitted **per modality
across the poses**: for modality m the P latents form Ξ_m ∈ R^{P × D}, centred on their
mean over the poses; its top N_PCA right singular vectors are the axes, and pose p's
centred latent projected onto them gives row m of σ_p ∈ R^{N_m × N_PCA}. Every pose is
then expressed on the same axes, σ_p keeps the thesis' shape, and a modality that does
not vary with the pose (e.g. Evetac at rest: only noise, identical for a fixed seed)
contributes zeros instead of noise. Cosine similarity is invariant to the arbitrary sign
of each axis (a sign flip negates that coordinate for every pose alike).

Consequences to keep in mind when reading the matrix: the similarity is relative to the
mean pose (centring), and with N_m · N_PCA = 1 (one modality, one component, e.g. the
{RealSense} policy) every pose is a scalar, so similarities are only ±1 (or 0 for a pose
at the mean) — use ``n_pca > 1`` for single-modality combinations if a graded picture
is wanted.

Degenerate cases never give NaN: an axis whose singular value is numerically zero
(relative to the latents' scale) has its scores set to 0; a pose whose flattened vector
is zero has similarity 1 with other zero poses (indistinguishable in the reduced space)
and 0 with the rest; the diagonal is always 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

ZERO_RTOL = 1e-9
"""Singular values / vector norms below this fraction of the data's scale count as zero
(round-off of centring identical latents is ~1e-16 relative)."""

COVERAGE_LETTERS = {7.0: "S", 14.0: "M", 21.0: "L"}
"""Thesis Fig. 6.5 labels: Short / Middle / Long coverage classes (mm)."""


def pose_label(coverage_mm: float, angle_deg: float) -> str:
    """Fig. 6.5 style label of a pose, e.g. ``"S,-20"`` (an unknown coverage: ``"9mm,-20"``)."""
    letter = COVERAGE_LETTERS.get(float(coverage_mm))
    cov = letter if letter is not None else f"{float(coverage_mm):g}mm"
    return f"{cov},{float(angle_deg):g}"


def cosine_similarity_matrix(features, zero_rtol: float = ZERO_RTOL) -> np.ndarray:
    """Pairwise cosine similarity (eq. 5.5) of the rows of ``features`` (P, F) → (P, P).

    Symmetric, unit diagonal, values in [−1, 1]. Rows with norm ≤ ``zero_rtol`` × the
    largest row norm (or exactly zero) are zero vectors: similarity 1 among themselves,
    0 with any other row.
    """
    f = np.asarray(features, dtype=float)
    if f.ndim != 2:
        raise ValueError(f"features: expected (P, F), got shape {f.shape}")
    if not np.all(np.isfinite(f)):
        raise ValueError("features contain NaN or inf")
    p = len(f)
    norms = np.linalg.norm(f, axis=1) if f.shape[1] else np.zeros(p)
    scale = norms.max() if p else 0.0
    zero = norms <= zero_rtol * scale if scale > 0 else np.ones(p, dtype=bool)
    unit = np.zeros_like(f)
    unit[~zero] = f[~zero] / norms[~zero, None]
    m = unit @ unit.T
    m[np.ix_(zero, zero)] = 1.0
    np.clip(m, -1.0, 1.0, out=m)
    m = 0.5 * (m + m.T)  # exact symmetry despite round-off of the matmul
    np.fill_diagonal(m, 1.0)
    return m


@dataclass
class PoseRecovery:
    """Result of :func:`pose_recovery`.

    ``similarity`` (P, P) cosine similarities M (eq. 5.5); ``features`` (P, N_m · N_PCA)
    the flattened σ_p, modality-major (σ_p row by row in ``sensors`` order); ``scores``
    sensor → (P, N_PCA) PCA scores (latent units); ``explained_variance_ratio`` sensor →
    (N_PCA,) share of that modality's across-pose variance each axis explains (0 when the
    modality does not vary); ``sensors`` the modality order; ``n_pca``.
    """

    similarity: np.ndarray
    features: np.ndarray
    scores: dict[str, np.ndarray]
    explained_variance_ratio: dict[str, np.ndarray]
    sensors: tuple[str, ...]
    n_pca: int
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready lists."""
        return {
            "similarity": self.similarity.tolist(),
            "features": self.features.tolist(),
            "scores": {s: v.tolist() for s, v in self.scores.items()},
            "explained_variance_ratio": {s: v.tolist() for s, v in self.explained_variance_ratio.items()},
            "sensors": list(self.sensors),
            "n_pca": self.n_pca,
        }


def pca_scores(x, n_pca: int = 1, zero_rtol: float = ZERO_RTOL) -> tuple[np.ndarray, np.ndarray]:
    """PCA of the rows of ``x`` (P, D) centred on their mean → (scores (P, n_pca), explained
    variance ratio (n_pca,)).

    Axes beyond the rank of the centred data, or with a singular value ≤ ``zero_rtol`` ×
    the data's scale, get zero scores (the output keeps n_pca columns). Each axis' sign is
    fixed so that its largest-magnitude loading is positive (deterministic output; the
    cosine similarity does not depend on it).
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2:
        raise ValueError(f"expected (P, D), got shape {x.shape}")
    n = int(n_pca)
    if n < 1:
        raise ValueError(f"n_pca must be >= 1, got {n_pca!r}")
    p = len(x)
    scores = np.zeros((p, n))
    ratio = np.zeros(n)
    if p < 2 or x.shape[1] == 0:
        return scores, ratio
    xc = x - x.mean(axis=0)
    _, s, vt = np.linalg.svd(xc, full_matrices=False)
    # Scale of the uncentred data: centring identical rows leaves round-off of this size.
    scale = max(np.abs(x).max(), np.finfo(float).tiny) * np.sqrt(xc.size)
    keep = min(n, len(s))
    total = float(np.sum(s**2))
    for k in range(keep):
        if s[k] <= zero_rtol * scale:
            break
        axis = vt[k]
        if axis[np.argmax(np.abs(axis))] < 0:
            axis = -axis
        scores[:, k] = xc @ axis
        ratio[k] = s[k] ** 2 / total
    return scores, ratio


def pose_recovery(
    latents_per_pose: Sequence[Mapping[str, np.ndarray]],
    n_pca: int = 1,
    sensors: Sequence[str] | None = None,
    zero_rtol: float = ZERO_RTOL,
) -> PoseRecovery:
    """Similarity matrix of match poses from their latest-frame latents (eq. 5.3–5.5).

    ``latents_per_pose``: one dict per pose (P of them, e.g. the 18 of ``THESIS_POSES``),
    sensor → latent (D,) (a (1, D) or (T, D) array uses its last row, the latest frame);
    ``n_pca``: N_PCA components per modality (thesis: 1); ``sensors``: modality order
    (default: the first pose's keys, all poses must have them). PCA is fitted per modality
    across the poses (see the module docstring for why). Returns :class:`PoseRecovery`
    with the (P, P) similarity matrix in pose order.
    """
    if not latents_per_pose:
        raise ValueError("latents_per_pose: no poses given")
    order = tuple(sensors) if sensors is not None else tuple(latents_per_pose[0])
    if not order:
        raise ValueError("latents_per_pose: no modality in the first pose")
    stacked: dict[str, np.ndarray] = {}
    for s in order:
        rows = []
        for i, pose in enumerate(latents_per_pose):
            if s not in pose:
                raise KeyError(f"pose {i} has no {s!r} latent (have {sorted(pose)})")
            v = np.asarray(pose[s], dtype=float)
            v = v.reshape(-1, v.shape[-1])[-1] if v.ndim > 1 else v.reshape(-1)
            rows.append(v)
        if len({len(r) for r in rows}) != 1:
            raise ValueError(f"{s}: latents of different lengths across poses {sorted({len(r) for r in rows})}")
        x = np.stack(rows)
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{s}: latents contain NaN or inf")
        stacked[s] = x
    scores: dict[str, np.ndarray] = {}
    ratios: dict[str, np.ndarray] = {}
    for s in order:
        scores[s], ratios[s] = pca_scores(stacked[s], n_pca, zero_rtol)
    # σ_p is N_m × N_PCA, flattened row-major: modality-major.
    features = np.concatenate([scores[s] for s in order], axis=1)
    return PoseRecovery(
        similarity=cosine_similarity_matrix(features, zero_rtol),
        features=features,
        scores=scores,
        explained_variance_ratio=ratios,
        sensors=order,
        n_pca=int(n_pca),
    )


def pose_similarity_matrix(
    latents_per_pose: Sequence[Mapping[str, np.ndarray]], n_pca: int = 1, sensors: Sequence[str] | None = None
) -> np.ndarray:
    """Just the (P, P) matrix of :func:`pose_recovery`."""
    return pose_recovery(latents_per_pose, n_pca, sensors).similarity
