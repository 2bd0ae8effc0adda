"""GelSight alone carries the in-hand pose, measured on frames of the real simulated cell.

Cells are built for random thesis poses with the ±6 mm / ±5° grasp error; a
least-squares fit of the true pose on simple image features of the first
GelSight frame, trained on 30 seeds, must recover the angle within 3° and the
coverage within 3 mm on 10 held-out seeds.
"""

from __future__ import annotations

import math

import numpy as np
from test_sim_sensors import imprint_features

from tactilab.robot.sim.cell import THESIS_POSES, SimCellConfig, SimWorkCell


def test_gelsight_frames_of_the_cell_recover_the_true_pose_on_held_out_seeds():
    rng = np.random.default_rng(7)
    features, angles, coverages = [], [], []
    for seed in range(40):
        pose = THESIS_POSES[int(rng.integers(len(THESIS_POSES)))]
        cell = SimWorkCell(SimCellConfig(), pose, seed)
        frame = cell.sensors["gelsight"].latest().data
        features.append(imprint_features(frame, cell.rig.gelsight.background))
        angles.append(math.degrees(cell.true_angle_rad))
        coverages.append(cell.true_coverage_m * 1e3)
    features, angles, coverages = np.array(features), np.array(angles), np.array(coverages)
    angle_design = np.column_stack([np.ones(40), features[:, 0]])
    tilt = np.abs(np.sin(np.radians(features[:, 0])))
    coverage_design = np.column_stack([np.ones(40), features[:, 1], features[:, 2], tilt])
    train, test = slice(0, 30), slice(30, 40)
    angle_fit = np.linalg.lstsq(angle_design[train], angles[train], rcond=None)[0]
    coverage_fit = np.linalg.lstsq(coverage_design[train], coverages[train], rcond=None)[0]
    angle_error = np.abs(angle_design[test] @ angle_fit - angles[test]).max()
    coverage_error = np.abs(coverage_design[test] @ coverage_fit - coverages[test]).max()
    assert angle_error < 3.0, f"angle error {angle_error:.2f} deg"
    assert coverage_error < 3.0, f"coverage error {coverage_error:.2f} mm"
