"""Pushes on the arm while a simulated demonstration approaches the plate (DART-style state noise).

A policy trained on perfect demonstrations only ever sees the states of those
demonstrations; its own small errors take it off them, where it has never seen
what to do, and the errors compound (measured here: policies whose first action
is within millimetres of the expert's leave the demonstrated states within a
second of closed loop). Laskey et al.'s DART answers this by perturbing the
demonstrator while it demonstrates, so the data shows the expert's intention
from perturbed states.

Here the perturbation is physical: a few short force pushes on the end
effector before the tip reaches the plate. The expert's impedance target (the
action label) stays the one it intends; the measured pose (the observation) is
pushed off it and is pulled back by the impedance. Pushes stop before the
earliest possible contact and have no component along the plate normal once
the expert feels for the contact, so the expert's force-based contact
detection and its press are untouched. Optional approach pushes (``approach_pushes``, off by
default) act later, in the plate plane along the strip, and end at the first contact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tactilab.robot.sim.perturbation import Perturbation, PerturbationKind
from tactilab.robot.sim.sensor_scene import PlateGeometry


@dataclass(frozen=True)
class JostleConfig:
    """Ranges (uniform) of the pushes of one demonstration. Times s on the cell clock, forces N."""

    pushes: tuple[int, int] = (2, 4)
    """Number of pushes, inclusive range."""
    force_n: tuple[float, float] = (4.0, 10.0)
    """Push magnitude: with the 1200 N/m task stiffness 3–8 mm of displacement, the size of the
    closed-loop errors of a CPU-trained policy. The robustness test's push is 10 N."""
    duration_s: tuple[float, float] = (0.15, 0.5)
    window_s: tuple[float, float] = (0.1, 1.9)
    """Pushes start and end inside this window. The expert's earliest first contact is ~2.5 s
    (shortest transfer 1.2 s + the shortest approach), so every push is over before it."""
    normal_until_s: float = 1.1
    """Before this time (the expert is still transferring and does not feel for contact) a push may
    point anywhere; after it, pushes lie in the plate plane."""
    approach_pushes: tuple[int, int] = (0, 0)
    """Further pushes along the strip (either way) during the slow approach, inclusive range; each
    ends at the tip's first contact. Why: a policy that drifts a few millimetres up the strip in the
    air sees the states of the stroke (the EE further up the strip) and strokes on in the air; the
    default pushes are over before the approach nears the plate, so no demo shows the way back from
    that drift. Measured (``thesis-jostled-approach``, one cpu-fast seed): 10 of 90 lit against 35,
    with 74 ``no_contact`` — the weak strikes went (3) but the policy went to the lifted state of the
    demos' end without striking (docs/results.md, "Where the policies go instead")."""
    approach_window_s: tuple[float, float] = (1.9, 4.5)
    """Approach pushes start inside this window (the slow approach runs from ~1.2–1.8 s to the first
    contact at ~2.5–4.6 s); one that would start after the first contact is skipped."""

    def __post_init__(self):
        lo, hi = self.pushes
        if not 0 <= lo <= hi:
            raise ValueError(f"pushes must be a range 0 <= lo <= hi, got {self.pushes}")
        lo, hi = self.approach_pushes
        if not 0 <= lo <= hi:
            raise ValueError(f"approach_pushes must be a range 0 <= lo <= hi, got {self.approach_pushes}")
        for name in ("force_n", "duration_s", "window_s", "approach_window_s"):
            a, b = getattr(self, name)
            if not 0 <= a <= b:
                raise ValueError(f"{name} must be a range 0 <= lo <= hi, got {(a, b)}")
        if self.duration_s[1] > self.window_s[1] - self.window_s[0]:
            raise ValueError("the longest push must fit into window_s")


def jostle_pushes(config: JostleConfig, plate: PlateGeometry, seed: int) -> list[Perturbation]:
    """The pushes of the demonstration with ``seed`` (same seed, same pushes), as cell perturbations."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0x105,)))
    normal = np.asarray(plate.normal, dtype=float)
    pushes = []
    for _ in range(int(rng.integers(config.pushes[0], config.pushes[1] + 1))):
        duration = float(rng.uniform(*config.duration_s))
        start = float(rng.uniform(config.window_s[0], config.window_s[1] - duration))
        direction = rng.standard_normal(3)
        if start + duration > config.normal_until_s:
            direction -= np.dot(direction, normal) * normal
        direction /= np.linalg.norm(direction)
        pushes.append(
            Perturbation(
                PerturbationKind.FORCE,
                duration_s=duration,
                magnitude=float(rng.uniform(*config.force_n)),
                at_s=start,
                direction=tuple(float(v) for v in direction),
            )
        )
    along = np.asarray(plate.stroke_direction, dtype=float)
    for _ in range(int(rng.integers(config.approach_pushes[0], config.approach_pushes[1] + 1))):
        sign = 1.0 if rng.random() < 0.5 else -1.0
        pushes.append(
            Perturbation(
                PerturbationKind.FORCE,
                duration_s=float(rng.uniform(*config.duration_s)),
                magnitude=float(rng.uniform(*config.force_n)),
                at_s=float(rng.uniform(*config.approach_window_s)),
                direction=tuple(float(v) for v in sign * along),
                until_contact=True,
            )
        )
    return pushes
