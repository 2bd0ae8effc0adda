"""Collect the per-pose latents of an exported policy in the simulated cell and compare the
poses (thesis §5.4.4, Fig. 6.5).

For every match pose a fresh :class:`~tactilab.robot.sim.cell.SimWorkCell` is built with
the labelled pose exactly (no grasp error) and the **same seed**, so that every sensor's
noise realisation is the same for all poses and differences between their latents come
from the pose alone. The robot is held at its home pose (nothing commands it; the
impedance controller holds the start target) for ``settle_s`` of simulated time, as the
thesis keeps the robot still "to prevent background change"; then the latest frame of
each of the policy's sensors is preprocessed exactly as at inference
(:meth:`OnnxPolicy.observe`) and encoded by that sensor's encoder graph.

What carries pose information at rest (no contact, see ``robot/sim/sensors/``):

* **GelSight** — the imprint of the match in the gel at its in-hand angle and coverage
  (band width, direction and length), shaded photometrically: the pose clearly.
* **RealSense** — the wrist view of the fingers and the match sticking out between them,
  the plate in the background (the same for every pose at home): the pose roughly, from
  where the match appears.
* **Evetac** — nothing: a constant grip load gives a constant membrane image, hence only
  shot-noise events, which for a fixed seed are the same for every pose. Its latent is
  then identical across poses and contributes zero after the across-pose PCA centring
  (:mod:`tactilab.policy.analysis.pose_recovery`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from tactilab.policy.analysis.pose_recovery import PoseRecovery, pose_label, pose_recovery
from tactilab.robot.frame_window import observation_sources
from tactilab.robot.sim.cell import THESIS_POSES, MatchPose, SimCellConfig, SimWorkCell

DEFAULT_SETTLE_S = 0.3
"""Simulated hold time before the frames are taken (s): several frames of every stream
(GelSight 18 Hz is the slowest: 6 frames), Evetac windows after the start transient."""


@dataclass
class PoseLatents:
    """Result of :func:`collect_pose_latents`.

    ``poses`` in order; ``labels`` e.g. ``"S,-20"``; ``sensors`` the policy's modalities;
    ``latents`` sensor → (P, D) float32 latest-frame latents (encoder output units);
    ``frame_t_s`` sensor → (P,) capture time of the encoded frame (s of simulated time);
    ``recovery`` the :class:`PoseRecovery` (similarity matrix, PCA scores); ``seed``,
    ``settle_s`` as used.
    """

    poses: list[MatchPose]
    labels: list[str]
    sensors: tuple[str, ...]
    latents: dict[str, np.ndarray]
    frame_t_s: dict[str, np.ndarray]
    recovery: PoseRecovery
    seed: int
    settle_s: float

    @property
    def similarity(self) -> np.ndarray:
        """(P, P) cosine similarity matrix (eq. 5.5) in pose order."""
        return self.recovery.similarity

    def to_dict(self, include_latents: bool = False) -> dict:
        """JSON-ready summary: poses, labels, sensors, similarity, PCA scores (latents only
        when asked: P × D floats per sensor)."""
        out = {
            "poses": [{"coverage_mm": p.coverage_mm, "angle_deg": p.angle_deg} for p in self.poses],
            "labels": list(self.labels),
            "sensors": list(self.sensors),
            "seed": self.seed,
            "settle_s": self.settle_s,
            **self.recovery.to_dict(),
        }
        if include_latents:
            out["latents"] = {s: v.tolist() for s, v in self.latents.items()}
        return out


def hold_and_capture(
    pose: MatchPose,
    sensors: Sequence[str],
    seed: int = 0,
    settle_s: float = DEFAULT_SETTLE_S,
    cell_config: SimCellConfig | None = None,
    frame_windows: Mapping[str, int] | None = None,
) -> tuple[dict, dict[str, float]]:
    """Build the cell for ``pose`` (no grasp error), hold the robot at home for ``settle_s``
    s of simulated time, and return ``(observation, frame times)``: the observation is
    ``{sensor: latest raw frame, "ee_pose": (7,)}`` as :meth:`OnnxPolicy.observe` takes it,
    the frame times are sensor → capture time (s). ``frame_windows``: the policy's frames per
    observation (its Evetac window; default the latest frame)."""
    cell = SimWorkCell(cell_config, pose=pose, seed=seed, grasp_error=False)
    if not cell.sensors:
        raise ValueError("cell_config.render_sensors is False: the cell renders no frames to encode")
    missing = [s for s in sensors if s not in cell.sensors]
    if missing:
        raise KeyError(f"the simulated cell has no sensor(s) {missing} (has {sorted(cell.sensors)})")
    sources = observation_sources(cell, frame_windows or {})
    try:
        for _ in range(int(round(settle_s / cell.dt_s))):
            cell.step()
        obs: dict = {}
        times: dict[str, float] = {}
        for s in sensors:
            frame = sources[s].latest()
            obs[s] = frame.data
            times[s] = float(frame.t_s)
        obs["ee_pose"] = cell.robot.ee_pose()
    finally:
        cell.close()
    return obs, times


def collect_pose_latents(
    policy,
    poses: Sequence[MatchPose] = THESIS_POSES,
    seed: int = 0,
    settle_s: float = DEFAULT_SETTLE_S,
    n_pca: int = 1,
    cell_config: SimCellConfig | None = None,
    threads: int = 2,
    on_progress: Callable[[int, int], None] | None = None,
) -> PoseLatents:
    """Latest-frame latents of every pose and their similarity matrix for one policy.

    ``policy``: an :class:`~tactilab.policy.runtime.onnx_policy.OnnxPolicy` or its export
    folder (loaded on the CPU with ``threads``); ``poses``: default the 18 thesis poses;
    ``seed``: the one cell seed used for every pose; ``settle_s``: hold time (s);
    ``n_pca``: N_PCA (thesis 1); ``on_progress(done, total)`` after each pose (about 1 s
    each on a 2-core CPU, mostly building the cell). The policy's observation FIFO is
    reset before and after. Returns :class:`PoseLatents`.
    """
    from tactilab.policy.runtime.onnx_policy import OnnxPolicy

    if not poses:
        raise ValueError("poses: none given")
    if settle_s < 0:
        raise ValueError(f"settle_s must be >= 0, got {settle_s!r}")
    if not isinstance(policy, OnnxPolicy):
        policy = OnnxPolicy(Path(policy), threads=threads)
    sensors = tuple(policy.sensors)
    poses = list(poses)

    frames: dict[str, list[np.ndarray]] = {s: [] for s in sensors}
    frame_t: dict[str, list[float]] = {s: [] for s in sensors}
    try:
        for i, pose in enumerate(poses):
            obs, times = hold_and_capture(pose, sensors, seed, settle_s, cell_config, getattr(policy, "frame_windows", None))
            # observe() is the inference preprocessing (crop / resize / eq. 4.6); the first
            # call fills the FIFO with this one observation, whose last slot is the frame.
            policy.reset()
            policy.observe(obs)
            normalised, _ = policy.fifo_inputs()
            for s in sensors:
                frames[s].append(normalised[s][-1])
                frame_t[s].append(times[s])
            if on_progress is not None:
                on_progress(i + 1, len(poses))
    finally:
        policy.reset()

    # One batch per encoder: GroupNorm is per sample, so batching does not mix poses.
    latents = {s: np.asarray(policy.encode(s, np.stack(frames[s])), dtype=np.float32) for s in sensors}
    per_pose = [{s: latents[s][i] for s in sensors} for i in range(len(poses))]
    recovery = pose_recovery(per_pose, n_pca=n_pca, sensors=sensors)
    return PoseLatents(
        poses=poses,
        labels=[pose_label(p.coverage_mm, p.angle_deg) for p in poses],
        sensors=sensors,
        latents=latents,
        frame_t_s={s: np.asarray(v) for s, v in frame_t.items()},
        recovery=recovery,
        seed=int(seed),
        settle_s=float(settle_s),
    )
