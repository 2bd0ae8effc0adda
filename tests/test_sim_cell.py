"""Integration tests of the simulated work cell: real pinocchio arm, real match physics, real renderers.

Each test runs at most one short demonstration (~0.4 s wall physics-only, ~0.8 s with sensors);
the one full demonstration with sensors is recorded once per module and shared.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import DEMO_POSE, DEMO_SEED, record_streams

from tactilab.robot.control.interpolation import slerp
from tactilab.robot.interfaces import RobotMode, RobotState, WorkCell
from tactilab.robot.registry import build_workcell
from tactilab.robot.sim.cell import MatchPose, SimCellConfig, SimWorkCell
from tactilab.robot.sim.demonstrator import Demonstrator, min_jerk
from tactilab.robot.sim.demonstrator import Phase as DemoPhase
from tactilab.robot.sim.match_physics import MatchEvents
from tactilab.robot.sim.outcome import Outcome, classify
from tactilab.robot.sim.perturbation import Perturbation, PerturbationKind, Phase
from tactilab.robot.sim.sim_bench import run_demo

SENSORS = ("gelsight", "evetac", "realsense")
_EVETAC = SimCellConfig().evetac
NOISE_EVENTS_PER_WINDOW = _EVETAC.noise_rate_hz_per_px * _EVETAC.height_px * _EVETAC.width_px / _EVETAC.rate_hz
"""Expected background-noise events per 10 ms Evetac window (38.4 with the defaults)."""


@pytest.fixture(scope="module")
def recorded_demo():
    """The issue's example demonstration with all three sensors, every sample digested."""
    logs: list[dict] = []
    cell, demo, _ = run_demo(DEMO_POSE, DEMO_SEED, SimCellConfig(), lambda c, d: logs.append(record_streams(c, d)))
    return cell, demo, logs[0]


# ------------------------------------------------------------------ reproducibility
def test_same_seed_gives_same_outcome_times_and_bit_identical_frames(recorded_demo, fast_config):
    """A seed fixes everything: outcome, event times, phases and every sensor frame/event batch bit for bit;
    and rendering the sensors or not never changes the physics."""
    cell, demo, log = recorded_demo
    logs: list[dict] = []
    again, demo_again, _ = run_demo(DEMO_POSE, DEMO_SEED, SimCellConfig(), lambda c, d: logs.append(record_streams(c, d)))
    log_again = logs[0]
    assert again.result().as_dict() == cell.result().as_dict()
    assert demo_again.phase_log == demo.phase_log
    for stream in (*SENSORS, "evetac_events"):
        assert len(log[stream]) > 50
        assert log_again[stream] == log[stream], stream
    # The streams are not constant (otherwise bit-identity would prove nothing).
    for stream in SENSORS:
        assert len({entry[4] for entry in log[stream]}) > 10, stream
    physics_only, demo_fast, _ = run_demo(DEMO_POSE, DEMO_SEED, fast_config)
    assert physics_only.result().as_dict() == cell.result().as_dict()
    assert demo_fast.phase_log == demo.phase_log


def test_different_seeds_give_different_grasp_errors(fast_config):
    """The grasp error is drawn from the seed: distinct seeds, distinct true poses, within ±6 mm / ±5°."""
    cells = [SimWorkCell(fast_config, DEMO_POSE, seed) for seed in range(6)]
    coverages = [c.true_coverage_m * 1e3 for c in cells]
    angles = [math.degrees(c.true_angle_rad) for c in cells]
    assert len(set(np.round(coverages, 6))) == 6 and len(set(np.round(angles, 6))) == 6
    assert max(abs(c - DEMO_POSE.coverage_mm) for c in coverages) <= 6.0
    assert max(abs(a - DEMO_POSE.angle_deg) for a in angles) <= 5.0
    exact = SimWorkCell(fast_config, DEMO_POSE, 0, grasp_error=False)
    assert exact.true_coverage_m == pytest.approx(0.014) and exact.true_angle_rad == pytest.approx(math.radians(10.0))


def test_sensor_streams_at_their_rates_with_documented_frames(recorded_demo):
    """Every sensor publishes frames of its declared shape/dtype at its recording rate, in time order."""
    cell, _, log = recorded_demo
    duration = cell.time_s()
    for name in SENSORS:
        sensor = cell.sensors[name]
        entries = log[name]
        assert abs(len(entries) - sensor.rate_hz * duration) <= 2, name
        assert all(shape == sensor.frame_shape and dtype == sensor.frame_dtype for _, _, shape, dtype, *_ in entries)
        times = [e[0] for e in entries]
        assert np.all(np.diff(times) > 0) and np.all(np.diff([e[1] for e in entries]) == 1)
        assert sensor.latest().index == entries[-1][1] and sensor.latest().t_s == times[-1]
    assert all(names == ("t", "x", "y", "p") for _, _, names, *_ in log["evetac_events"])


# ------------------------------------------------------------------ demonstrator
EXPECTED_PHASES = ["transfer", "approach", "press", "stroke", "lift", "retreat", "wait", "done"]


def assert_successful_demo(cell: SimWorkCell, demo: Demonstrator) -> None:
    result = cell.result()
    assert result.outcome is Outcome.LIT and result.success
    assert 0.0 < result.first_contact_t_s < result.ignition_t_s < result.end_t_s
    assert result.break_t_s is None and result.safety_reason is None
    assert [name for name, _ in demo.phase_log] == EXPECTED_PHASES
    assert np.all(np.diff([t for _, t in demo.phase_log]) > 0)
    assert demo.phase_log[-1][1] == pytest.approx(result.end_t_s)
    assert set(result.as_dict()) >= {
        "outcome",
        "success",
        "first_contact_t_s",
        "ignition_t_s",
        "break_t_s",
        "end_t_s",
        "safety_reason",
        "stroke",
    }
    stroke = result.stroke  # a lit stroke: heat reached the match's ignition work, inside the force window
    assert stroke["heat_fraction"] == pytest.approx(1.0, abs=0.02) and 0.8 <= stroke["max_normal_force_n"] <= 6.0
    assert stroke["window_slide_mm"] > 5.0 and stroke["strip_slide_mm"] >= stroke["window_slide_mm"]
    shares = [stroke[k] for k in ("light_share", "heavy_share", "slow_share")]
    assert all(0.0 <= v <= 1.0 for v in shares) and sum(shares) < 1.0  # some of the contact was in the window


@pytest.mark.parametrize("pose, seed", [(MatchPose(7.0, -20.0), 1), (MatchPose(21.0, 30.0), 2)])
def test_demonstrator_lights_the_match(pose, seed, fast_config):
    """For extreme poses the scripted expert lights the match with events and phases in order."""
    cell, demo, _ = run_demo(pose, seed, fast_config)
    assert_successful_demo(cell, demo)


def test_recorded_demo_lights_the_match(recorded_demo):
    """The same holds with all sensors rendered (the issue's example pose and seed)."""
    cell, demo, _ = recorded_demo
    assert_successful_demo(cell, demo)


# ------------------------------------------------------------------ Evetac: contact, not pose
def test_evetac_bursts_at_first_contact(recorded_demo):
    """The 3 Evetac windows at/after first contact carry ≥ 5× the events of free motion before contact."""
    cell, _, log = recorded_demo
    contact = cell.result().first_contact_t_s
    windows = log["evetac_events"]
    free_phases = (DemoPhase.TRANSFER, DemoPhase.APPROACH)
    free = [n for t, n, _, _, phase in windows if phase in free_phases and t < contact - 0.02]
    onset = [n for t, n, *_ in windows if t >= contact][:3]
    assert len(free) > 100
    assert np.mean(onset) >= 5.0 * np.mean(free), f"onset windows {onset} vs free-motion mean {np.mean(free):.1f}"


def test_evetac_standing_still_gives_only_noise():
    """A cell left alone for 0.5 s (match held, no contact, no motion) shows background noise only."""
    cell = SimWorkCell(SimCellConfig(), DEMO_POSE, 0)
    log = record_streams(cell)
    cell.run(0.5)
    counts = [n for _, n, *_ in log["evetac_events"]]
    assert len(counts) == 51  # windows ending at t = 0, 0.01, …, 0.5 s
    assert np.mean(counts) <= 1.25 * NOISE_EVENTS_PER_WINDOW
    assert max(counts) <= 2.0 * NOISE_EVENTS_PER_WINDOW


# ------------------------------------------------------------------ perturbations
def test_visual_perturbation_blacks_out_realsense_in_its_window():
    """RealSense frames inside the blackout window are entirely black; before and after they are not."""
    start, duration = 0.2, 0.2
    blackout = Perturbation(PerturbationKind.VISUAL, duration_s=duration, at_s=start)
    cell = SimWorkCell(SimCellConfig(), DEMO_POSE, 0, [blackout])
    frames = []
    cell.subscribe(lambda s, t, p: frames.append(p) if s == "realsense" else None)
    cell.run(0.6)
    inside = [f for f in frames if start + 0.002 < f.t_s < start + duration - 0.002]
    outside = [f for f in frames if f.t_s < start - 0.002 or f.t_s > start + duration + 0.002]
    assert len(inside) >= 5 and len(outside) >= 8
    assert all(f.data.max() == 0 for f in inside)
    assert all(f.data.mean() > 30 for f in outside)
    (entry,) = cell.perturbations.log()
    assert entry["start_t_s"] == pytest.approx(start) and entry["end_t_s"] == pytest.approx(start + duration)


def test_force_perturbation_pushes_the_tcp_and_it_returns(fast_config):
    """10 N along world +y for 0.3 s moves the standing TCP several mm along +y; afterwards it comes back."""
    push = Perturbation(PerturbationKind.FORCE, duration_s=0.3, magnitude=10.0, at_s=0.5, direction=(0.0, 1.0, 0.0))
    cell = SimWorkCell(fast_config, DEMO_POSE, 0, [push])
    home = cell.robot.ee_pose()[:3].copy()
    track = []
    cell.subscribe(lambda s, t, p: track.append((t, *(p.ee_pose[:3] - home))) if s == "proprio" else None)
    cell.run(1.8)
    track = np.array(track)
    before, during = track[track[:, 0] < 0.5], track[(track[:, 0] > 0.5) & (track[:, 0] <= 0.8)]
    assert np.abs(before[:, 1:]).max() < 1e-4
    peak = during[np.argmax(during[:, 2])]
    assert 0.004 < peak[2] < 0.02  # several mm along the push (1200 N/m stiffness → ~8 mm static)
    assert abs(peak[1]) < 0.3 * peak[2] and abs(peak[3]) < 0.3 * peak[2]
    assert np.linalg.norm(track[-1, 1:]) < 0.001
    assert not cell.robot.safety_report()["stopped"]


def test_phase_perturbation_after_contact_is_skipped_and_logged(fast_config):
    """An APPROACH perturbation due after the first contact is skipped; the others are logged with start/end."""
    perturbations = [
        Perturbation(PerturbationKind.FORCE, duration_s=0.2, magnitude=3.0, phase=Phase.APPROACH, after_s=5.0),
        Perturbation(PerturbationKind.VISUAL, duration_s=0.3, phase=Phase.APPROACH, after_s=0.5),
        Perturbation(PerturbationKind.TACTILE, duration_s=0.1, magnitude=0.5, at_s=6.5),
    ]
    cell = SimWorkCell(fast_config, DEMO_POSE, DEMO_SEED, perturbations)
    cell.run(fast_config.time_limit_s, driver=Demonstrator(cell))
    assert cell.result().first_contact_t_s < 5.0
    late, visual, tactile = cell.perturbations.log()
    assert late["skipped"] and late["start_t_s"] is None and late["end_t_s"] is None
    assert not visual["skipped"]
    assert visual["start_t_s"] == pytest.approx(0.5) and visual["end_t_s"] == pytest.approx(0.8)
    assert tactile["start_t_s"] == pytest.approx(6.5) and tactile["end_t_s"] == pytest.approx(6.6)
    assert {e["kind"] for e in (late, visual, tactile)} == {"force", "visual", "tactile"}


@pytest.mark.parametrize("kwargs", [dict(at_s=1.0, phase=Phase.APPROACH), {}, dict(at_s=1.0, duration_s=0.0)])
def test_perturbation_rejects_ambiguous_start(kwargs):
    """A perturbation starts at a time or in a phase, exactly one of the two, and lasts > 0 s."""
    with pytest.raises(ValueError):
        Perturbation(PerturbationKind.VISUAL, **{"duration_s": 0.1, **kwargs})


# ------------------------------------------------------------------ safety through the cell
def test_target_outside_workspace_is_clamped_and_counted(fast_config):
    """A target 30 cm above the workspace box is clamped into it (counted), and the TCP stays inside."""
    cell = SimWorkCell(fast_config, DEMO_POSE, 0)
    target = cell.robot.ee_pose()
    target[2] = 1.0
    cell.robot.command_target(target)
    cell.run(0.5)
    box_top = fast_config.safety.workspace_max_m[2]
    assert cell.robot.safety_report()["workspace_clamps"] > 0
    assert cell.robot.state().target_pose[2] <= box_top + 1e-12
    assert cell.robot.ee_pose()[2] <= box_top + 0.002


def test_large_jump_is_step_limited(fast_config):
    """A 10 cm jump advances the target at most one step per tick (counted) and the TCP never moves faster."""
    cell = SimWorkCell(fast_config, DEMO_POSE, 0)
    max_step = fast_config.safety.max_target_step_m
    target = cell.robot.ee_pose()
    target[0] -= 0.10
    cell.robot.command_target(target)
    tcp, active = [cell.ee_position.copy()], [cell.robot.state().target_pose[:3]]
    for _ in range(300):
        cell.step()
        tcp.append(cell.ee_position.copy())
        active.append(cell.robot.state().target_pose[:3])
    assert np.linalg.norm(np.diff(active, axis=0), axis=1).max() <= max_step + 1e-12
    assert np.linalg.norm(np.diff(tcp, axis=0), axis=1).max() <= max_step
    assert cell.robot.safety_report()["step_clamps"] >= int(round(0.10 / max_step)) - 1
    assert np.allclose(active[-1], target[:3])


def test_estop_holds_the_pose_against_new_targets(fast_config):
    """After estop the mode is STOPPED, a far target commanded every tick moves the TCP < 1 mm in 0.5 s,
    every ignored target is counted, and the trial counts as a safety stop."""
    cell = SimWorkCell(fast_config, DEMO_POSE, 0)
    cell.run(0.1)
    cell.robot.estop()
    held = cell.ee_position.copy()
    far = cell.robot.ee_pose()
    far[0] += 0.10
    drift = 0.0
    for _ in range(500):
        cell.robot.command_target(far)
        cell.step()
        drift = max(drift, float(np.linalg.norm(cell.ee_position - held)))
    report = cell.robot.safety_report()
    assert cell.robot.mode is RobotMode.STOPPED and cell.robot.state().mode is RobotMode.STOPPED
    assert drift < 0.001
    assert report["stopped"] and report["stop_reason"] == "e-stop" and report["held_while_stopped"] >= 500
    assert cell.result().outcome is Outcome.SAFETY_STOP


def test_huge_external_force_triggers_safety_stop(fast_config):
    """A 60 N push exceeds the contact-force limit: the robot stops with a reason and the trial is a safety stop."""
    shove = Perturbation(PerturbationKind.FORCE, duration_s=0.3, magnitude=60.0, at_s=0.2)
    cell = SimWorkCell(fast_config, DEMO_POSE, 0, [shove])
    modes = []
    cell.subscribe(lambda s, t, p: modes.append((t, p.mode)) if s == "proprio" else None)
    cell.run(1.0)
    report = cell.robot.safety_report()
    assert report["stopped"] and report["force_stops"] == 1 and "limit" in report["stop_reason"]
    stopped_at = next(t for t, mode in modes if mode is RobotMode.STOPPED)
    assert 0.2 < stopped_at < 0.21
    result = cell.result()
    assert result.outcome is Outcome.SAFETY_STOP and result.safety_reason == report["stop_reason"]
    assert result.ignition_t_s is None


# ------------------------------------------------------------------ outcome classification
STRUCK = dict(first_contact_t_s=1.0, first_strip_contact_t_s=1.1, strip_slide_m=0.05)


@pytest.mark.parametrize(
    "ev, finished, safety, expected",
    [
        (MatchEvents(**STRUCK, ignition_t_s=1.5), True, None, Outcome.LIT),
        (MatchEvents(**STRUCK, ignition_t_s=1.5, break_t_s=1.8), True, None, Outcome.LIT),  # lit first, broke later
        (MatchEvents(**STRUCK, ignition_t_s=1.5), True, "contact force", Outcome.LIT),  # lit before the stop
        (MatchEvents(**STRUCK, break_t_s=1.4), True, None, Outcome.BROKEN),
        (MatchEvents(**STRUCK, break_t_s=1.4), True, "contact force", Outcome.SAFETY_STOP),
        (MatchEvents(), True, None, Outcome.NO_CONTACT),
        (MatchEvents(), False, None, Outcome.NO_CONTACT),
        (MatchEvents(**STRUCK), False, None, Outcome.TIMEOUT),
        (MatchEvents(first_contact_t_s=1.0), True, None, Outcome.MISSED_STRIP),
        (MatchEvents(**{**STRUCK, "strip_slide_m": 0.002}), True, None, Outcome.MISSED_STRIP),  # barely on the strip
        (MatchEvents(**STRUCK), True, None, Outcome.WEAK_STRIKE),
        (MatchEvents(), False, "e-stop", Outcome.SAFETY_STOP),
    ],
)
def test_classify(ev, finished, safety, expected):
    """Each outcome and the precedence rules (safety/break end a trial unless the match lit first)."""
    result = classify(ev, 2.0, finished, safety)
    assert result.outcome is expected and result.success == (expected is Outcome.LIT)
    assert (result.first_contact_t_s, result.ignition_t_s, result.break_t_s) == (
        ev.first_contact_t_s,
        ev.ignition_t_s,
        ev.break_t_s,
    )
    assert result.end_t_s == 2.0 and result.safety_reason == safety
    assert result.as_dict()["outcome"] == expected.value


def test_stroke_summary_splits_the_strip_contact_by_why_it_did_not_heat():
    """A weak strike's diagnosis: the strip-contact time below the force window, above it, too slow."""
    ev = MatchEvents(**STRUCK, strip_contact_s=1.0, strip_light_s=0.5, strip_heavy_s=0.1, strip_slow_s=0.25, heat_fraction=0.4)
    stroke = classify(ev, 2.0, True).stroke
    assert stroke == {
        "strip_slide_mm": 50.0,
        "window_slide_mm": 0.0,
        "max_normal_force_n": 0.0,
        "strip_contact_s": 1.0,
        "light_share": 0.5,
        "heavy_share": 0.1,
        "slow_share": 0.25,
        "heat_fraction": 0.4,
        "touchdown_mm": None,
        "liftoff_mm": None,
    }
    assert classify(MatchEvents(), 2.0, True).stroke["light_share"] is None  # never on the strip: no shares


def test_the_stroke_records_where_on_the_strip_it_touched_down_and_lifted_off(fast_config):
    """The expert touches down where it aimed (up the strip from the plate centre) and strokes up from there."""
    cell = SimWorkCell(fast_config, DEMO_POSE, DEMO_SEED)
    expert = Demonstrator(cell)
    aimed_m = float(np.dot(expert.contact_point - np.asarray(fast_config.plate.center_m), expert.stroke_dir))
    cell.run(fast_config.time_limit_s, driver=expert)
    stroke = cell.result().stroke
    assert cell.result().outcome.value == "lit"
    # The approach runs along the plate normal; the expert aims with its estimate of the in-hand pose.
    assert abs(stroke["touchdown_mm"] - 1e3 * aimed_m) < 6.0
    assert stroke["liftoff_mm"] - stroke["touchdown_mm"] > 0.5 * stroke["strip_slide_mm"] > 10.0


def test_pressing_the_tip_into_the_plate_breaks_the_match(fast_config):
    """Commanding the tip 2 cm behind the plate surface snaps the match (bending moment), without ignition."""
    cell = SimWorkCell(fast_config, MatchPose(14.0, 0.0), 0)
    expert = Demonstrator(cell)  # only for the geometry: true tip offset, hand orientation, contact point
    home = cell.robot.ee_pose()

    def tcp_for_tip(depth_m: float) -> np.ndarray:
        return np.concatenate([expert.contact_point - depth_m * expert.normal - expert.tip_offset_world, expert.quat])

    def press(c: SimWorkCell) -> bool:
        t = c.time_s()
        if t < 1.5:  # to 2 cm in front of the plate
            s, goal = min_jerk(t / 1.5), tcp_for_tip(-0.02)
            position = home[:3] + s * (goal[:3] - home[:3])
            c.robot.command_target(np.concatenate([position, slerp(home[3:], goal[3:], s)]))
        else:  # then 2 cm into it, and hold
            c.robot.command_target(tcp_for_tip(-0.02 + 0.04 * min_jerk((t - 1.5) / 0.5)))
        return t >= 3.0

    cell.run(5.0, driver=press)
    result = cell.result()
    assert result.outcome is Outcome.BROKEN
    assert 1.5 < result.first_contact_t_s <= result.break_t_s < 3.0
    assert result.ignition_t_s is None and result.safety_reason is None and cell.match.broken


def test_tip_never_near_the_plate_is_no_contact(fast_config):
    """A trial that finishes without the tip reaching the plate is ``no_contact``."""
    cell = SimWorkCell(fast_config, DEMO_POSE, 0)
    cell.run(1.0, driver=lambda c: c.time_s() >= 0.5)
    result = cell.result()
    assert cell.finished and result.outcome is Outcome.NO_CONTACT
    assert result.first_contact_t_s is None and result.end_t_s == pytest.approx(0.5)


# ------------------------------------------------------------------ registry and proprioception
def test_registry_builds_sim_workcell_with_documented_state(fast_config):
    """``build_workcell("sim", config)`` gives a WorkCell whose robot state has the documented shapes."""
    cell = build_workcell("sim", fast_config)
    assert isinstance(cell, WorkCell) and cell.sensors == {}
    state = cell.robot.state()
    assert isinstance(state, RobotState) and state.mode is RobotMode.IMPEDANCE
    assert state.q_rad.shape == (7,) and state.dq_rad_per_s.shape == (7,)
    assert state.ee_pose.shape == (7,) and state.target_pose.shape == (7,) and state.external_wrench.shape == (6,)
    assert np.linalg.norm(state.ee_pose[3:]) == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(state.ee_pose[:3], fast_config.home_position_m, atol=1e-4)
    assert set(build_workcell("sim").sensors) == set(SENSORS)


def test_registry_rejects_unknown_backend_and_wrong_config():
    """Unknown names fail with the known ones listed; a config of the wrong type is a TypeError."""
    with pytest.raises(ValueError, match="sim"):
        build_workcell("franka-real-nope")
    with pytest.raises(TypeError, match="SimCellConfig"):
        build_workcell("sim", {"render_sensors": False})


def test_proprio_stream_at_600_hz(fast_config):
    """With a subscriber, ``proprio`` RobotState samples arrive at 600 Hz with increasing time stamps."""
    cell = SimWorkCell(fast_config, DEMO_POSE, 0)
    log = record_streams(cell)
    cell.run(1.0)
    samples = log["proprio"]
    assert abs(len(samples) - 600) <= 1
    times = np.array([t for t, _ in samples])
    assert np.all(np.diff(times) > 0) and times[-1] <= 1.0 + 1e-9
    assert np.mean(np.diff(times)) == pytest.approx(1 / 600, rel=0.01)
    assert all(isinstance(s, RobotState) and s.t_s == t for t, s in samples)
