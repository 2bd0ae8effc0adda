"""Jostled demonstrations (DART-style pushes during the approach) in the real simulated cell."""

from __future__ import annotations

import numpy as np
import pytest

from tactilab.backend.demos.collection import plan_items, thesis_plan
from tactilab.backend.demos.sim_demonstration import record_sim_demonstration
from tactilab.policy.episodes.writer import EpisodeReader
from tactilab.robot.sim.cell import MatchPose, SimCellConfig, SimWorkCell
from tactilab.robot.sim.demonstrator import Demonstrator, DemonstratorParams, Phase
from tactilab.robot.sim.jostle import JostleConfig, jostle_pushes
from tactilab.robot.sim.sensor_scene import PlateGeometry


def test_pushes_are_seeded_in_their_window_and_in_plane_once_the_expert_feels_for_contact():
    config, plate = JostleConfig(), PlateGeometry()
    normal = np.asarray(plate.normal)
    counts = []
    for seed in range(200):
        pushes = jostle_pushes(config, plate, seed)
        assert pushes == jostle_pushes(config, plate, seed)
        counts.append(len(pushes))
        for p in pushes:
            assert config.window_s[0] <= p.at_s and p.at_s + p.duration_s <= config.window_s[1] + 1e-12
            assert config.force_n[0] <= p.magnitude <= config.force_n[1]
            assert np.linalg.norm(p.direction) == pytest.approx(1.0)
            if p.at_s + p.duration_s > config.normal_until_s:
                assert abs(np.dot(p.direction, normal)) < 1e-9
    assert set(counts) == {2, 3, 4}
    assert jostle_pushes(config, plate, 1) != jostle_pushes(config, plate, 2)


def test_bad_ranges_are_refused():
    with pytest.raises(ValueError, match="pushes"):
        JostleConfig(pushes=(3, 1))
    with pytest.raises(ValueError, match="force_n"):
        JostleConfig(force_n=(-1.0, 2.0))
    with pytest.raises(ValueError, match="window"):
        JostleConfig(duration_s=(0.1, 3.0))


def _run_expert(seed: int, jostle: JostleConfig | None, params: DemonstratorParams = DemonstratorParams()):
    cfg = SimCellConfig(render_sensors=False)
    pose = MatchPose(14.0, -10.0)
    pushes = jostle_pushes(jostle, cfg.plate, seed) if jostle else []
    cell = SimWorkCell(cfg, pose, seed, perturbations=pushes)
    demo = Demonstrator(cell, params)
    offsets = []
    while not demo(cell) and cell.time_s() < cfg.time_limit_s:
        cell.step()
        if demo.phase in (Phase.TRANSFER, Phase.APPROACH):
            offsets.append(cell.ee_position - cell.robot.active_target[:3])
    return cell, demo, np.asarray(offsets)


def test_the_pushes_move_the_arm_off_the_experts_target_and_the_expert_still_lights_the_match():
    jostled, demo, offsets = _run_expert(4, JostleConfig())
    calm, calm_demo, calm_offsets = _run_expert(4, None)
    assert jostled.result().outcome.value == "lit" == calm.result().outcome.value
    # The pushes are all over before the first contact, so the press and stroke are the expert's own.
    first_contact = jostled.result().first_contact_t_s
    assert all(p["end_t_s"] is not None and p["end_t_s"] <= first_contact for p in jostled.perturbations.log())
    # Off the target by millimetres more than the expert's own tracking lag.
    extra = np.linalg.norm(offsets[: len(calm_offsets)] - calm_offsets[: len(offsets)], axis=1)
    assert extra.max() > 0.003


def test_jostled_plan_is_the_thesis_plan_with_pushes_and_they_are_stored_in_the_episode(tmp_path):
    plan, jostled = thesis_plan(), plan_items("thesis-jostled")
    assert [(i.pose, i.seed) for i in jostled] == [(i.pose, i.seed) for i in plan]
    assert all(i.jostle == JostleConfig() for i in jostled) and all(i.jostle is None for i in plan)
    assert len({i.key for i in jostled} | {i.key for i in plan}) == 216
    item = jostled[0]
    out = record_sim_demonstration(tmp_path / "ep.zarr", item.pose, item.seed, jostle=item.jostle)
    stored = EpisodeReader(tmp_path / "ep.zarr").attrs["jostle_pushes"]
    expected = jostle_pushes(item.jostle, SimCellConfig().plate, item.seed)
    assert [s["at_s"] for s in stored] == [p.at_s for p in expected] and out.status == "complete"


def test_wide_touchdown_plan_is_the_jostled_plan_with_late_touchdowns_that_still_light(tmp_path):
    from tactilab.robot.sim.demonstrator import WIDE_TOUCHDOWN

    jostled, wide, long_press = (plan_items(f"thesis-jostled{v}") for v in ("", "-wide", "-long-press"))
    assert [(i.pose, i.seed, i.jostle) for i in wide] == [(i.pose, i.seed, i.jostle) for i in jostled]
    assert [(i.pose, i.seed, i.jostle) for i in long_press] == [(i.pose, i.seed, i.jostle) for i in jostled]
    assert all(i.demonstrator == WIDE_TOUCHDOWN for i in wide) and all(i.demonstrator is None for i in jostled)
    assert all(i.demonstrator.press_settle_s == (0.5, 0.8) for i in long_press)
    plate = SimCellConfig().plate
    default, late = [], []
    for seed in range(12):  # the touchdown along the strip over many experts: default range vs the wide one
        cell = SimWorkCell(SimCellConfig(render_sensors=False), MatchPose(14.0, -10.0), seed)
        for params, touchdowns in ((DemonstratorParams(), default), (WIDE_TOUCHDOWN, late)):
            touchdowns.append(float(np.dot(Demonstrator(cell, params).contact_point - plate.center_m, plate.stroke_direction)))
    assert -0.042 <= min(default) and max(default) <= -0.028  # the strip's lowest 14 mm (plate centre 0)
    assert -0.042 <= min(late) and max(late) > -0.020  # touchdowns up to the middle of the strip
    item = wide[1]
    out = record_sim_demonstration(tmp_path / "ep.zarr", item.pose, item.seed, jostle=item.jostle, demonstrator=item.demonstrator)
    assert out.status == "complete" and out.outcome == "lit"


def test_an_until_contact_push_ends_at_the_first_contact_and_one_due_after_it_is_skipped():
    from tactilab.robot.sim.perturbation import Perturbation, PerturbationKind, PerturbationSchedule

    early = Perturbation(PerturbationKind.FORCE, duration_s=1.0, magnitude=5.0, at_s=0.5, until_contact=True)
    late = Perturbation(PerturbationKind.FORCE, duration_s=1.0, magnitude=5.0, at_s=2.0, until_contact=True)
    plain = Perturbation(PerturbationKind.FORCE, duration_s=1.0, magnitude=5.0, at_s=0.5)
    schedule = PerturbationSchedule.of([early, late, plain])
    assert len(schedule.update(0.6, in_approach=True)) == 2
    active = schedule.update(0.7, in_approach=False)  # the tip touched the plate
    assert [a.perturbation for a in active] == [plain]
    assert schedule.items[0].end_t_s == pytest.approx(0.7) and not schedule.items[0].skipped
    assert schedule.update(2.1, in_approach=False) == [] and schedule.items[1].skipped


def test_approach_pushes_run_along_the_strip_until_the_first_contact_and_the_expert_still_lights():
    config, plate = JostleConfig(approach_pushes=(1, 2)), SimCellConfig().plate
    along = np.asarray(plate.stroke_direction)
    for seed in range(50):
        pushes = jostle_pushes(config, plate, seed)
        default = jostle_pushes(JostleConfig(), plate, seed)
        assert pushes[: len(default)] == default  # the default pushes are drawn first, unchanged
        extra = pushes[len(default) :]
        assert 1 <= len(extra) <= 2
        for p in extra:
            assert p.until_contact and config.approach_window_s[0] <= p.at_s <= config.approach_window_s[1]
            assert abs(abs(np.dot(p.direction, along)) - 1.0) < 1e-9
    with pytest.raises(ValueError, match="approach_pushes"):
        JostleConfig(approach_pushes=(2, 1))
    # Seed 1: an approach push is still on when the tip touches the plate.
    cell, demo, offsets = _run_expert(1, config)
    first_contact = cell.result().first_contact_t_s
    log = [p for p in cell.perturbations.log() if p["start_t_s"] is not None]
    assert cell.result().outcome.value == "lit"
    assert all(p["end_t_s"] <= first_contact + 2e-3 for p in log)  # within a 1 kHz tick or two
    assert any(p["end_t_s"] == pytest.approx(first_contact, abs=2e-3) for p in log)
    approach = offsets[-200:]  # the last 0.2 s (1 kHz) before the press
    assert np.abs(approach @ along).max() > 0.002  # pushed millimetres up or down the strip


def test_restart_plan_starts_every_third_demo_up_the_strip_and_the_expert_still_lights(tmp_path):
    from tactilab.backend.demos.collection import RESTART_SHIFT_M, _record_job
    from tactilab.robot.sim.cell import with_home_shift

    jostled, restart = plan_items("thesis-jostled"), plan_items("thesis-jostled-restart")
    assert [(i.pose, i.seed, i.jostle) for i in restart] == [(i.pose, i.seed, i.jostle) for i in jostled]
    shifted = [i for i in restart if i.start_shift_m is not None]
    assert len(shifted) == 36 and all(int(i.key.split(":")[1]) % 3 == 2 for i in shifted)
    (along_lo, along_hi), (normal_lo, normal_hi) = RESTART_SHIFT_M
    assert all(along_lo <= a <= along_hi and normal_lo <= n <= normal_hi for a, n in (i.start_shift_m for i in shifted))
    assert len({i.start_shift_m for i in shifted}) == 36  # one draw per demo
    config = SimCellConfig()
    moved = np.asarray(with_home_shift(config, 0.05, -0.02).home_position_m) - np.asarray(config.home_position_m)
    assert moved @ np.asarray(config.plate.stroke_direction) == pytest.approx(0.05)
    assert moved @ np.asarray(config.plate.normal) == pytest.approx(-0.02)
    item = shifted[0]
    out = _record_job(
        str(tmp_path / "ep.zarr"),
        item.pose.coverage_mm,
        item.pose.angle_deg,
        item.seed,
        None,
        item.jostle,
        None,
        item.start_shift_m,
    )
    stored = EpisodeReader(tmp_path / "ep.zarr")
    start = stored.read("proprio", "ee_pose")[0, :3]
    expected_home = with_home_shift(config, *item.start_shift_m).home_position_m
    assert stored.attrs["home_position_m"] == pytest.approx(list(expected_home))
    assert np.linalg.norm(start - np.asarray(expected_home)) < 0.005  # the arm starts there
    assert out.status == "complete" and out.outcome == "lit"


def test_the_full_stroke_expert_strokes_on_past_the_flame_where_the_default_one_lifts():
    from tactilab.robot.sim.demonstrator import FULL_STROKE

    items = plan_items("thesis-jostled-full-stroke")
    assert all(i.demonstrator == FULL_STROKE and not i.demonstrator.lift_on_flame for i in items)
    # The same expert (seed) both ways: the default one lifts a reaction time after ignition,
    # before its planned stroke is over; the full-stroke one lifts when the stroke is done.
    default_cell, default_demo, _ = _run_expert(0, None)
    full_cell, full_demo, _ = _run_expert(0, None, FULL_STROKE)
    default_phases, full_phases = dict(default_demo.phase_log), dict(full_demo.phase_log)
    assert default_cell.result().outcome.value == "lit" == full_cell.result().outcome.value
    ignition = default_cell.result().ignition_t_s
    default_stroke = default_phases["lift"] - default_phases["stroke"]
    assert default_phases["lift"] - ignition < 0.15 and default_stroke < default_demo.stroke_time - 0.05
    assert full_phases["lift"] - full_phases["stroke"] == pytest.approx(full_demo.stroke_time, abs=0.002)
    assert full_cell.result().ignition_t_s < full_phases["lift"] - 0.05
