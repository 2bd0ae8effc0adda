"""Simulated sensor renderers: each carries the information the thesis attributes to it.

Hand-made scenes only; no physics. GelSight must show the in-hand pose clearly
and contact faintly, Evetac contact onset and sliding but no static pose,
RealSense the match roughly.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tactilab.robot.sim.sensor_scene import GraspGeometry, PlateGeometry, SensorScene
from tactilab.robot.sim.sensors import (
    EVENT_DTYPE,
    EvetacConfig,
    GelSightConfig,
    RealSenseConfig,
    SimEvetac,
    SimGelSight,
    SimRealSense,
)

GRASP = GraspGeometry()
PLATE = PlateGeometry()


def make_scene(
    angle_deg: float = 0.0,
    coverage_mm: float = 14.0,
    normal_n: float = 0.0,
    shear_n: tuple[float, float] = (0.0, 0.0),
    speed_m_per_s: float = 0.0,
    t_s: float = 0.0,
    accel: tuple[float, float, float] = (0.0, 0.0, 0.0),
    grip_n: float = 20.0,
    standoff_mm: float = 30.0,
    **flags,
) -> SensorScene:
    """A scene with the hand pointing the match at the plate, tip ``standoff_mm`` along the plate normal.

    EE axes as ``robot.sim.cell.hand_rotation``: EE z into the plate, EE y = world -y, EE x up.
    """
    angle = np.deg2rad(angle_deg)
    coverage = coverage_mm * 1e-3
    z_axis = -PLATE.normal
    y_axis = np.array([0.0, -1.0, 0.0])
    rotation = np.column_stack([np.cross(y_axis, z_axis), y_axis, z_axis])
    tip = np.asarray(PLATE.center_m) + standoff_mm * 1e-3 * PLATE.normal
    ee = tip - rotation @ GRASP.tip_offset_in_ee(angle, coverage)
    return SensorScene(
        t_s=t_s,
        match_angle_rad=angle,
        match_coverage_m=coverage,
        grip_force_n=grip_n,
        pad_normal_load_n=normal_n,
        pad_shear_n=np.asarray(shear_n, float),
        sliding_speed_m_per_s=speed_m_per_s,
        in_contact=normal_n > 0.0,
        tip_normal_force_n=normal_n,
        ee_accel_m_per_s2=np.asarray(accel, float),
        ee_position_m=ee,
        ee_rotation=rotation,
        tip_position_m=tip,
        **flags,
    )


# ---------------------------------------------------------------- GelSight
def small_gelsight(seed: int) -> SimGelSight:
    return SimGelSight(GelSightConfig(), GRASP, np.random.default_rng(seed))


def imprint_features(image: np.ndarray, background: np.ndarray) -> tuple[float, float, float]:
    """(edge orientation deg, top row, centroid row) of the |image - background| imprint.

    The orientation averages the gradient directions of the difference image in
    the quadrupled-angle sense: the match's sides (normal ⟂ match) and its butt
    end (normal ∥ match) then agree, whatever the coverage.
    """
    diff = np.abs(image.astype(np.float32) - background).sum(axis=2)
    grad_u = cv2.Sobel(diff, cv2.CV_32F, 1, 0)
    grad_v = cv2.Sobel(diff, cv2.CV_32F, 0, 1)
    weight = np.where(diff > 20.0, grad_u**2 + grad_v**2, 0.0)
    weight[-2:] = 0.0  # the pad edge is the bottom border
    orientation = np.degrees(np.angle((weight * np.exp(4j * np.arctan2(grad_v, grad_u))).sum()) / 4)
    rows, cols = np.nonzero(diff > 20.0)
    centroid_row = float(np.average(rows, weights=diff[rows, cols]))
    return float(orientation), float(rows.min()), centroid_row


def test_gelsight_frame_format():
    image = small_gelsight(0).render(make_scene())
    assert image.dtype == np.uint8 and image.shape == (120, 160, 3)
    # Grey-ish background, coloured imprint edges: all three channels in use, none saturated overall.
    assert 80 < image.mean() < 200
    assert min(image[..., c].std() for c in range(3)) > 3


def test_gelsight_recovers_in_hand_pose():
    rng = np.random.default_rng(42)
    angles = rng.uniform(-25.0, 35.0, 40)
    coverages = rng.uniform(1.0, 27.0, 40)
    features = []
    for seed, (angle, coverage) in enumerate(zip(angles, coverages)):
        sensor = small_gelsight(seed)
        features.append(imprint_features(sensor.render(make_scene(angle, coverage)), sensor.background))
    features = np.array(features)
    angle_design = np.column_stack([np.ones(40), features[:, 0]])
    tilt = np.abs(np.sin(np.radians(features[:, 0])))  # the butt's slant shifts the top row
    coverage_design = np.column_stack([np.ones(40), features[:, 1], features[:, 2], tilt])
    train, test = slice(0, 30), slice(30, 40)
    angle_fit = np.linalg.lstsq(angle_design[train], angles[train], rcond=None)[0]
    coverage_fit = np.linalg.lstsq(coverage_design[train], coverages[train], rcond=None)[0]
    assert np.abs(angle_design[test] @ angle_fit - angles[test]).max() < 3.0
    assert np.abs(coverage_design[test] @ coverage_fit - coverages[test]).max() < 3.0


def test_gelsight_shows_contact_only_faintly():
    # One seed for all renders: the same noise, so differences are the signal alone.
    def render(**kwargs) -> np.ndarray:
        return small_gelsight(1).render(make_scene(**kwargs)).astype(np.float32)

    free = render(angle_deg=10.0)
    load_change = np.abs(render(angle_deg=10.0, normal_n=2.0, shear_n=(3.0, 0.0)) - free).mean()
    pose_change = np.abs(render(angle_deg=20.0) - free).mean()
    assert load_change < 0.35 * pose_change
    # ... but the load is there: the markers near the contact moved by a few px.
    sensor = small_gelsight(1)
    shift = np.hypot(*np.moveaxis(sensor.marker_shift_px(make_scene(10.0, normal_n=2.0, shear_n=(3.0, 0.0))), -1, 0))
    assert 1.0 < shift.max() < 4.0
    assert load_change > 0.05 * pose_change


# ------------------------------------------------------------------ Evetac
WINDOW_S = 0.01
PIXELS = 120 * 160
NOISE_MEAN = EvetacConfig().noise_rate_hz_per_px * PIXELS * WINDOW_S


def run_windows(sensor: SimEvetac, scenes: list[SensorScene]) -> list[tuple[np.ndarray, np.ndarray]]:
    return [sensor.render(scene) for scene in scenes]


def test_evetac_static_loads_give_only_noise():
    sensor = SimEvetac(EvetacConfig(), GRASP, np.random.default_rng(0))
    sensor.reset()
    outputs = run_windows(sensor, [make_scene(5.0, 14.0, 2.0, (1.0, 0.5), t_s=(k + 1) * WINDOW_S) for k in range(24)])
    assert len(outputs[0][1]) > 5 * NOISE_MEAN  # the load appearing after reset is an onset
    settled = [len(events) for _, events in outputs[4:]]
    assert max(settled) <= 3 * NOISE_MEAN


def test_evetac_contact_onset_and_sliding():
    sensor = SimEvetac(EvetacConfig(), GRASP, np.random.default_rng(1))
    t = [0.0]

    def scene(**kwargs) -> SensorScene:
        t[0] += WINDOW_S
        return make_scene(10.0, 14.0, t_s=t[0], **kwargs)

    sensor.reset(scene())
    # Free motion with inertial shakes: a hand accelerating by a few m/s^2.
    free = run_windows(sensor, [scene(accel=(3.0 * np.sin(k / 4), 0.0, 3.0 * np.cos(k / 4))) for k in range(20)])
    free_mean = np.mean([len(e) for _, e in free])
    onset_frame, onset_events = sensor.render(scene(normal_n=2.0, shear_n=(1.0, 0.0)))
    assert len(onset_events) >= 5 * free_mean
    sliding = run_windows(sensor, [scene(normal_n=2.0, shear_n=(1.0, 0.0), speed_m_per_s=0.2) for _ in range(10)])
    assert min(len(e) for _, e in sliding) >= 5 * free_mean
    # The onset shows where the match is: events concentrate around the contact, not the whole pad.
    assert (onset_frame != 127).mean() < 0.5


def test_evetac_event_format_and_frame():
    sensor = SimEvetac(EvetacConfig(), GRASP, np.random.default_rng(2))
    sensor.reset()
    t_end = 0.37
    frame, events = sensor.render(make_scene(0.0, 10.0, 2.0, (0.5, 1.0), speed_m_per_s=0.1, t_s=t_end))
    assert events.dtype == EVENT_DTYPE
    assert events.dtype["t"] == np.float64 and events.dtype["x"] == np.uint16
    assert events.dtype["y"] == np.uint16 and events.dtype["p"] == np.int8
    assert len(events) > 0
    assert np.all(events["t"] > t_end - WINDOW_S - 1e-12) and np.all(events["t"] <= t_end + 1e-12)
    assert np.all(np.diff(events["t"]) >= 0)
    assert set(np.unique(events["p"])) <= {-1, 1}
    assert events["x"].max() < 160 and events["y"].max() < 120
    assert frame.dtype == np.uint8 and frame.shape == (120, 160)
    assert set(np.unique(frame)) <= {0, 127, 255}
    # Each pixel shows the polarity of its last event of the window.
    expected = np.full((120, 160), 127, np.uint8)
    for event in events:
        expected[event["y"], event["x"]] = 255 if event["p"] > 0 else 0
    np.testing.assert_array_equal(frame, expected)


def test_evetac_does_not_show_static_pose():
    frames = []
    for angle, coverage in ((-20.0, 7.0), (30.0, 21.0)):
        sensor = SimEvetac(EvetacConfig(), GRASP, np.random.default_rng(3))
        sensor.reset(make_scene(angle, coverage, 2.0, (1.0, 0.0)))
        outputs = run_windows(sensor, [make_scene(angle, coverage, 2.0, (1.0, 0.0), t_s=(k + 1) * WINDOW_S) for k in range(5)])
        assert max(len(e) for _, e in outputs) <= 3 * NOISE_MEAN
        frames.append(np.stack([f for f, _ in outputs]))
    # Both poses: sparse noise only, no imprint — the frames differ only at noise pixels.
    differing = (frames[0] != frames[1]).sum(axis=(1, 2))
    assert differing.max() <= 2 * 3 * NOISE_MEAN
    active = [(f != 127).mean() for f in frames]
    assert abs(active[0] - active[1]) < 3 * NOISE_MEAN / PIXELS


# --------------------------------------------------------------- RealSense
def small_realsense(seed: int = 0) -> SimRealSense:
    return SimRealSense(RealSenseConfig(), GRASP, PLATE, np.random.default_rng(seed))


def colour_mask(image: np.ndarray, rgb: tuple[int, int, int], tolerance: float = 30.0) -> np.ndarray:
    return np.abs(image.astype(np.int16) - np.array(rgb, np.int16)).max(axis=2) < tolerance


def centre_crop(image: np.ndarray, size: int = 180) -> np.ndarray:
    h, w = image.shape[:2]
    return image[(h - size) // 2 : (h + size) // 2, (w - size) // 2 : (w + size) // 2]


def test_realsense_blackout_is_black():
    image = small_realsense().render(make_scene(lit=True, flame_age_s=0.3, realsense_blackout=True))
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    assert not image.any()


def test_realsense_shows_match_and_fingers():
    cfg = RealSenseConfig()
    image = small_realsense().render(make_scene(0.0, 14.0))
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    crop = centre_crop(image)
    wood = colour_mask(crop, cfg.wood_rgb)
    assert wood.sum() > 150
    assert colour_mask(crop, cfg.gelsight_finger_rgb).sum() > 500
    assert colour_mask(crop, cfg.evetac_finger_rgb).sum() > 500
    # The match is visible for every thesis pose, including the most foreshortened ones.
    for angle in (-20.0, 30.0):
        for coverage in (7.0, 21.0):
            image = small_realsense().render(make_scene(angle, coverage))
            assert colour_mask(centre_crop(image), cfg.wood_rgb).sum() > 60
    # Turning the match moves it in the image.
    turned = centre_crop(small_realsense(1).render(make_scene(15.0, 14.0)))
    changed = np.abs(turned.astype(np.int16) - crop.astype(np.int16)).max(axis=2) > 40
    assert changed[wood].mean() > 0.3


def test_realsense_broken_match_is_a_stub():
    cfg = RealSenseConfig()
    whole = colour_mask(small_realsense().render(make_scene(0.0, 14.0)), cfg.wood_rgb).sum()
    stub = colour_mask(
        small_realsense().render(make_scene(0.0, 14.0, broken=True, broken_free_length_m=0.02)), cfg.wood_rgb
    ).sum()
    assert 0 < stub < 0.6 * whole


def test_realsense_flame_when_lit():
    def flame_pixels(image: np.ndarray) -> int:
        r, g, b = (image[..., c].astype(int) for c in range(3))
        return int(((r > 242) & (g > 100) & (r - b > 90)).sum())

    unlit = small_realsense().render(make_scene(0.0, 14.0))
    lit = small_realsense().render(make_scene(0.0, 14.0, lit=True, flame_age_s=0.5))
    old = small_realsense().render(make_scene(0.0, 14.0, lit=True, flame_age_s=8.0))
    assert flame_pixels(unlit) == 0
    assert flame_pixels(lit) > 40
    assert flame_pixels(old) < flame_pixels(lit)


# -------------------------------------------------------- reproducibility
@pytest.mark.parametrize("sensor_kind", ["gelsight", "evetac", "realsense"])
def test_same_seed_same_frames(sensor_kind):
    def build(seed: int):
        rng = np.random.default_rng(seed)
        if sensor_kind == "gelsight":
            return SimGelSight(GelSightConfig(), GRASP, rng)
        if sensor_kind == "evetac":
            return SimEvetac(EvetacConfig(), GRASP, rng)
        return SimRealSense(RealSenseConfig(), GRASP, PLATE, rng)

    scenes = [
        make_scene(
            5.0,
            12.0,
            normal_n=1.0 * k,
            shear_n=(0.5, 0.2 * k),
            speed_m_per_s=0.1 * (k > 2),
            t_s=(k + 1) * WINDOW_S,
            lit=k > 3,
            flame_age_s=0.1,
        )
        for k in range(6)
    ]
    runs = []
    for seed in (7, 7, 8):
        sensor = build(seed)
        outputs = [sensor.render(scene) for scene in scenes]
        runs.append([o if isinstance(o, tuple) else (o,) for o in outputs])
    for a, b in zip(runs[0], runs[1]):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(a[0], c[0]) for a, c in zip(runs[0], runs[2]))
