"""Train/test split of a demonstration dataset exactly as thesis §5.3.1.

For every match pose (coverage class × angle class) a fixed number of demonstrations is
drawn at random for the test set: **2** for the angle classes −20° and −10°, **1** for
0°, 10°, 20° and 30°. On the thesis dataset (Table 5.1: 8 demos per pose at −20°/−10°,
5 elsewhere; 3 coverages × 6 angles = 108 demos) this gives 2·6 + 1·12 = 24 test and 84
train demonstrations. The draw is seeded (numpy ``default_rng``), so a seed fixes the split.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

THESIS_TEST_PER_ANGLE: dict[float, int] = {-20.0: 2, -10.0: 2, 0.0: 1, 10.0: 1, 20.0: 1, 30.0: 1}
"""Test demos per pose by angle class (deg), thesis §5.3.1."""


@dataclass(frozen=True)
class Split:
    """Positions (into the label list given to :func:`split_by_pose`) of train and test demos, sorted."""

    train: list[int]
    test: list[int]
    seed: int


def pose_key(label: Any) -> tuple[float, float]:
    """(coverage_mm, angle_deg) of a pose label.

    Accepts a ``(coverage_mm, angle_deg)`` pair, an object with ``coverage_mm`` and
    ``angle_deg`` attributes (e.g. ``MatchPose``), or a mapping (e.g. episode ``attrs``) with
    ``coverage_class_mm``/``angle_class_deg`` (what the episode store writes) or
    ``coverage_mm``/``angle_deg``, at the top level or under ``"pose_label"``.
    """
    if isinstance(label, Mapping):
        if "pose_label" in label:
            return pose_key(label["pose_label"])
        for c_key, a_key in (("coverage_class_mm", "angle_class_deg"), ("coverage_mm", "angle_deg")):
            if c_key in label and a_key in label:
                return float(label[c_key]), float(label[a_key])
        raise ValueError(f"labels: no coverage_class_mm/angle_class_deg (or coverage_mm/angle_deg) in {dict(label)!r}")
    if hasattr(label, "coverage_mm") and hasattr(label, "angle_deg"):
        return float(label.coverage_mm), float(label.angle_deg)
    try:
        c, a = label
    except (TypeError, ValueError):
        raise ValueError(f"labels: not a pose label: {label!r}") from None
    return float(c), float(a)


def split_by_pose(
    labels: Sequence[Any],
    seed: int = 0,
    test_per_angle: Mapping[float, int] = THESIS_TEST_PER_ANGLE,
    min_train_per_pose: int = 1,
) -> Split:
    """Seeded per-pose train/test split (thesis §5.3.1).

    ``labels[i]``: the pose label of demo i (see :func:`pose_key`). Every pose present
    must have at least ``test_per_angle[angle] + min_train_per_pose`` demos, and every
    angle class must appear in ``test_per_angle``; otherwise ``ValueError``.
    """
    if min_train_per_pose < 0:
        raise ValueError("min_train_per_pose must be >= 0")
    per_angle = {float(a): int(n) for a, n in test_per_angle.items()}
    by_pose: dict[tuple[float, float], list[int]] = defaultdict(list)
    for i, label in enumerate(labels):
        by_pose[pose_key(label)].append(i)
    if not by_pose:
        raise ValueError("labels: no demonstrations to split")
    rng = np.random.default_rng(seed)
    test: list[int] = []
    for pose in sorted(by_pose):
        coverage, angle = pose
        if angle not in per_angle:
            raise ValueError(
                f"labels: angle class {angle:g}° of pose (coverage {coverage:g} mm) is not in "
                f"test_per_angle {sorted(per_angle)}"
            )
        members = by_pose[pose]
        need = per_angle[angle] + min_train_per_pose
        if len(members) < need:
            raise ValueError(
                f"labels: pose (coverage {coverage:g} mm, angle {angle:g}°) has {len(members)} demos; "
                f"the split needs at least {need} ({per_angle[angle]} test + {min_train_per_pose} train)"
            )
        test.extend(int(i) for i in rng.choice(members, size=per_angle[angle], replace=False))
    test_set = set(test)
    return Split(
        train=[i for i in range(len(labels)) if i not in test_set],
        test=sorted(test_set),
        seed=int(seed),
    )
