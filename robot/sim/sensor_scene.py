"""What the simulated sensors see at one instant: the hand-off from physics to rendering.

The physics (``robot/sim/cell.py``) owns the state; every tick a sensor is due it
builds one :class:`SensorScene` and hands it to the renderers in
``robot/sim/sensors``. The renderers never reach back into the physics, so they
can be tested with hand-made scenes.

Frames used throughout:

* **EE frame** — ``panda_hand_tcp``: z points out of the hand between the
  fingers, y is the closing direction of the fingers, x completes the frame.
* **Pad frame** — the GelSight pad seen from its camera: image column axis ``u``
  runs along EE +x, image row axis ``v`` runs along EE +z (towards the match
  tip, i.e. down the image). The Evetac pad on the other finger sees the same
  match mirrored in ``u``.
* The match lies in the EE x–z plane. Its tip direction is
  ``(sin a, 0, cos a)`` in the EE frame for in-hand angle ``a`` (the thesis'
  "match angle", the angle between the tip direction and EE z).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class GraspGeometry:
    """Where the match sits in the gripper; shared by physics and tactile renderers.

    All lengths in metres, in the EE frame.
    """

    pad_edge_z_m: float = 0.012
    """EE z of the gel pad's lower edge, where the match leaves the grasp.
    Assumption: pad centred on the TCP, edge 12 mm towards the tip."""
    pad_fov_height_m: float = 0.032
    """Pad field of view along EE z (image rows). Assumption: large enough
    that the longest coverage (21 mm + 6 mm grasp error) stays in view, since
    the thesis reads coverage off the GelSight image (Fig. 4.3)."""
    pad_fov_width_m: float = 0.032 * 4.0 / 3.0
    """Pad field of view along EE x (image columns), 4:3 like the camera."""
    match_length_m: float = 0.100
    """Thesis §4.1: safety matches of 100 ± 5 mm."""
    match_width_m: float = 0.004
    """Thesis §4.1: 4 ± 1 mm square section."""

    def tip_offset_in_ee(self, angle_rad: float, coverage_m: float) -> np.ndarray:
        """Match-tip position in the EE frame (m) for an in-hand angle and coverage.

        The match leaves the pad at ``(0, 0, pad_edge_z_m)``; the covered part
        projects to ``coverage_m`` along EE z, so ``coverage/cos(a)`` of the
        length is inside the grasp and the rest sticks out towards the tip.
        """
        direction = np.array([np.sin(angle_rad), 0.0, np.cos(angle_rad)])
        inside_m = coverage_m / max(np.cos(angle_rad), 0.2)
        free_m = self.match_length_m - inside_m
        return np.array([0.0, 0.0, self.pad_edge_z_m]) + free_m * direction

    def butt_offset_in_ee(self, angle_rad: float, coverage_m: float) -> np.ndarray:
        """Position of the match's back end (inside the grasp) in the EE frame (m)."""
        direction = np.array([np.sin(angle_rad), 0.0, np.cos(angle_rad)])
        inside_m = coverage_m / max(np.cos(angle_rad), 0.2)
        return np.array([0.0, 0.0, self.pad_edge_z_m]) - inside_m * direction


@dataclass(frozen=True)
class PlateGeometry:
    """The striker plate in the world frame (robot base frame, z up). Metres."""

    center_m: tuple[float, float, float] = (0.60, 0.0, 0.50)
    """Assumption: in front of the robot at a height where the hand, pointing
    forward and down, reaches the whole strip for every match pose."""
    tilt_deg: float = 75.0
    """Thesis §4.1: plate raised to a 75° tilt to avoid joint singularities."""
    radius_m: float = 0.060
    """Thesis §4.1: 120 mm diameter plate."""
    strip_width_m: float = 0.020
    """Thesis §4.1: 20 x 120 mm striker strip across the diameter."""
    strip_length_m: float = 0.120

    @property
    def normal(self) -> np.ndarray:
        """Unit plate normal, pointing back towards the robot and up."""
        t = np.deg2rad(self.tilt_deg)
        return np.array([-np.sin(t), 0.0, np.cos(t)])

    @property
    def strip_direction(self) -> np.ndarray:
        """Unit vector along the strip, pointing down the slope."""
        return np.cross(self.normal, np.array([0.0, 1.0, 0.0]))

    @property
    def stroke_direction(self) -> np.ndarray:
        """Unit vector of the strike: up the strip, the match head trailing below the grasp."""
        return -self.strip_direction

    @property
    def lateral(self) -> np.ndarray:
        """Unit in-plane vector across the strip (world y)."""
        return np.array([0.0, 1.0, 0.0])


@dataclass
class SensorScene:
    """Everything a simulated sensor may render at time ``t_s``.

    Loads are what the match transmits into the gel pads; the physics computes
    them from the tip contact force and the grip.
    """

    t_s: float
    match_angle_rad: float
    """True in-hand angle including slip (rad)."""
    match_coverage_m: float
    """True coverage including slip (m)."""
    grip_force_n: float
    """Static squeeze of the gripper on the match (N); sets the imprint depth."""
    pad_normal_load_n: float
    """Extra load pressing the match into the pads from contact (N, >= 0)."""
    pad_shear_n: np.ndarray
    """Tangential load on the pad in pad image axes (u, v) (N), from the tip force."""
    sliding_speed_m_per_s: float
    """Tip speed along the plate while in contact (m/s); 0 when free."""
    in_contact: bool
    tip_normal_force_n: float
    ee_accel_m_per_s2: np.ndarray
    """Linear EE acceleration in the EE frame (m/s^2), for inertial shakes of the gel."""
    ee_position_m: np.ndarray
    """TCP position in the world (m)."""
    ee_rotation: np.ndarray
    """TCP orientation in the world, 3x3 rotation matrix."""
    tip_position_m: np.ndarray
    """Match-tip position in the world (m)."""
    lit: bool = False
    flame_age_s: float = 0.0
    """Seconds since ignition; meaningful only when ``lit``."""
    broken: bool = False
    broken_free_length_m: float = 0.0
    """Remaining free length of the match stub after breakage (m)."""
    realsense_blackout: bool = False
    tip_push_n: float = 0.0
    """Magnitude of a tactile perturbation push on the match tip (N)."""
    extra: dict = field(default_factory=dict)
