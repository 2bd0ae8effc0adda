"""Encoder analyses (λ, eq. 5.2; pose recovery, eq. 5.3–5.5), per-pose latents in the
simulated cell, and the plotly figure builders."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tactilab.policy.analysis import (
    cosine_similarity_matrix,
    latest_step_latents,
    pca_scores,
    pose_label,
    pose_recovery,
    responsiveness_by_modality,
    temporal_responsiveness,
)

# --- temporal responsiveness --------------------------------------------------------------


def test_linearly_moving_latent_has_its_step_norm():
    rng = np.random.default_rng(0)
    start, step = rng.normal(size=16), rng.normal(size=16)
    n = 12
    latents = start + np.arange(n)[:, None] * step
    t = 0.1 * np.arange(n)
    for T in (1, 2, 4):
        times, lam = temporal_responsiveness(latents, t, obs_horizon=T)
        np.testing.assert_array_equal(times, t)
        np.testing.assert_allclose(lam[T:], np.linalg.norm(step), rtol=1e-12)
        # padded history (the FIFO's repetition): i of the T steps have happened at sample i
        np.testing.assert_allclose(lam[:T], np.arange(T) / T * np.linalg.norm(step), rtol=1e-12)
        tv, lv = temporal_responsiveness(latents, t, obs_horizon=T, edge="valid")
        np.testing.assert_array_equal(tv, t[T:])
        np.testing.assert_allclose(lv, np.linalg.norm(step), rtol=1e-12)


def test_constant_latent_gives_zero_and_a_jump_spreads_over_the_window():
    const = np.tile(np.arange(5.0), (8, 1))
    _, lam = temporal_responsiveness(const)
    np.testing.assert_array_equal(lam, 0.0)

    jump = np.zeros((8, 3))
    jump[4:] = [3.0, 4.0, 0.0]  # one step of length 5 between samples 3 and 4
    _, lam = temporal_responsiveness(jump, obs_horizon=2)
    np.testing.assert_allclose(lam, [0, 0, 0, 0, 2.5, 2.5, 0, 0])


def test_responsiveness_by_modality_and_edge_cases():
    lat = {"gelsight": np.zeros((5, 4)), "evetac": np.outer(np.arange(5.0), [1.0, 0.0])}
    t, lam = responsiveness_by_modality(lat, t_s=np.linspace(0, 0.4, 5))
    assert set(lam) == {"gelsight", "evetac"} and len(t) == 5
    np.testing.assert_allclose(lam["evetac"], [0, 0.5, 1, 1, 1])
    np.testing.assert_array_equal(lam["gelsight"], 0.0)

    t1, l1 = temporal_responsiveness(np.ones((1, 3)))
    assert l1.tolist() == [0.0] and t1.tolist() == [0.0]
    tv, lv = temporal_responsiveness(np.ones((2, 3)), obs_horizon=2, edge="valid")
    assert len(tv) == len(lv) == 0
    with pytest.raises(ValueError, match="t_s"):
        temporal_responsiveness(np.ones((3, 2)), t_s=[0, 1])
    with pytest.raises(ValueError, match="different numbers"):
        responsiveness_by_modality({"a": np.ones((3, 2)), "b": np.ones((4, 2))})
    with pytest.raises(ValueError, match="obs_horizon"):
        temporal_responsiveness(np.ones((3, 2)), obs_horizon=0)

    fifo = [{"gelsight": np.array([[0.0, 0.0], [float(i), 1.0]])} for i in range(3)]
    np.testing.assert_array_equal(latest_step_latents(fifo)["gelsight"], [[0, 1], [1, 1], [2, 1]])


# --- pose recovery -----------------------------------------------------------------------


def _check_similarity(m: np.ndarray, p: int):
    assert m.shape == (p, p)
    assert np.all(np.isfinite(m))
    np.testing.assert_array_equal(m, m.T)
    np.testing.assert_array_equal(np.diag(m), 1.0)
    assert np.all(m <= 1.0) and np.all(m >= -1.0)


def test_cosine_similarity_closed_forms():
    f = np.array([[1.0, 0.0], [0.0, 2.0], [-3.0, 0.0], [1.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    m = cosine_similarity_matrix(f)
    _check_similarity(m, 6)
    assert m[0, 1] == 0.0  # orthogonal
    assert m[0, 2] == pytest.approx(-1.0)
    assert m[0, 3] == pytest.approx(1 / math.sqrt(2))
    assert m[4, 5] == 1.0 and m[4, 0] == 0.0  # zero vectors: equal to each other, unrelated to the rest


def test_pose_recovery_orthogonal_and_identical_poses():
    # Modality a separates poses 0 / 1, modality b poses 2 / 3; poses 4, 5 repeat 0, 1 (both
    # modalities have zero mean over the poses, so the centred scores are a, b themselves).
    e1, e2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    a = [2 * e1, -2 * e1, 0 * e1, 0 * e1, 2 * e1, -2 * e1]
    b = [0 * e2, 0 * e2, e2, -e2, 0 * e2, 0 * e2]
    poses = [{"a": a[i] + 5.0, "b": b[i] + 7.0} for i in range(6)]  # offsets vanish in the centring
    r = pose_recovery(poses)
    _check_similarity(r.similarity, 6)
    assert r.features.shape == (6, 2)
    np.testing.assert_allclose(np.abs(r.features), [[2, 0], [2, 0], [0, 1], [0, 1], [2, 0], [2, 0]], atol=1e-12)
    assert r.similarity[0, 1] == pytest.approx(-1.0)
    assert r.similarity[0, 4] == pytest.approx(1.0)  # identical poses
    assert r.similarity[0, 2] == pytest.approx(0.0, abs=1e-12)  # orthogonal score vectors
    assert r.similarity[2, 3] == pytest.approx(-1.0)
    assert r.explained_variance_ratio["a"][0] == pytest.approx(1.0)

    # Per-modality axis signs do not change the matrix.
    flipped = [{"a": -p["a"], "b": p["b"]} for p in poses]
    np.testing.assert_allclose(pose_recovery(flipped).similarity, r.similarity, atol=1e-12)


def test_pose_recovery_degenerate_inputs_give_no_nans():
    rng = np.random.default_rng(1)
    # all poses identical: indistinguishable → all ones
    same = [{"gelsight": np.full(8, 0.3), "evetac": np.full(8, -1.0)} for _ in range(4)]
    r = pose_recovery(same)
    np.testing.assert_array_equal(r.similarity, np.ones((4, 4)))
    np.testing.assert_array_equal(r.features, 0.0)
    # zero latents
    zeros = [{"realsense": np.zeros(8)} for _ in range(3)]
    np.testing.assert_array_equal(pose_recovery(zeros).similarity, np.ones((3, 3)))
    # one modality, N_PCA = 1: scalar scores, similarity is a sign (±1)
    one = [{"realsense": rng.normal(size=8)} for _ in range(5)]
    m = pose_recovery(one).similarity
    _check_similarity(m, 5)
    np.testing.assert_allclose(np.abs(m), 1.0)
    # more components than poses: extra axes are zero, still finite; a (T, D) input uses its last row
    r = pose_recovery([{"gelsight": rng.normal(size=(2, 6))} for _ in range(3)], n_pca=5)
    _check_similarity(r.similarity, 3)
    assert r.features.shape == (3, 5)
    np.testing.assert_array_equal(r.features[:, 2:], 0.0)
    # a constant modality next to a varying one contributes zeros
    mixed = [{"gelsight": rng.normal(size=6), "evetac": np.ones(6)} for _ in range(4)]
    r = pose_recovery(mixed)
    np.testing.assert_array_equal(r.scores["evetac"], 0.0)
    assert r.explained_variance_ratio["evetac"][0] == 0.0
    # a single pose
    _check_similarity(pose_recovery([{"gelsight": rng.normal(size=6)}]).similarity, 1)
    with pytest.raises(ValueError, match="NaN"):
        pose_recovery([{"gelsight": np.array([np.nan, 1.0])}, {"gelsight": np.ones(2)}])
    with pytest.raises(KeyError, match="evetac"):
        pose_recovery([{"gelsight": np.ones(2), "evetac": np.ones(2)}, {"gelsight": np.ones(2)}])


def test_pca_scores_match_the_projection_on_the_principal_axis():
    x = np.array([[0.0, 0.0], [2.0, 1.0], [4.0, 2.0], [6.0, 3.0]])  # points on a line along (2, 1)
    scores, ratio = pca_scores(x, 2)
    axis = np.array([2.0, 1.0]) / math.sqrt(5)
    np.testing.assert_allclose(scores[:, 0], (x - x.mean(0)) @ axis, atol=1e-12)
    np.testing.assert_allclose(scores[:, 1], 0.0, atol=1e-12)
    assert ratio[0] == pytest.approx(1.0)


def test_pose_labels():
    assert pose_label(7, -20) == "S,-20" and pose_label(14.0, 0.0) == "M,0" and pose_label(21, 30) == "L,30"


# --- per-pose latents in the simulated cell ------------------------------------------------


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    from tactilab.policy.export.untrained import SENSORS, cached_export

    return cached_export(tmp_path_factory.mktemp("analysis-export"), SENSORS, exporter="torchscript", threads=1)


def test_collect_pose_latents_on_a_tiny_exported_policy(tiny_export):
    from tactilab.backend.analysis import collect_pose_latents
    from tactilab.backend.analysis.pose_latents import hold_and_capture
    from tactilab.policy.runtime.onnx_policy import OnnxPolicy
    from tactilab.robot.sim.cell import MatchPose

    out, manifest = tiny_export
    policy = OnnxPolicy(out, threads=1)
    poses = [MatchPose(7.0, -20.0), MatchPose(21.0, 30.0), MatchPose(7.0, -20.0)]
    seen = []
    r = collect_pose_latents(policy, poses, seed=3, settle_s=0.1, on_progress=lambda i, n: seen.append((i, n)))
    assert seen == [(1, 3), (2, 3), (3, 3)]
    assert r.labels == ["S,-20", "L,30", "S,-20"]
    assert r.sensors == tuple(manifest["sensors"])
    for s in r.sensors:
        assert r.latents[s].shape == (3, 128) and np.all(np.isfinite(r.latents[s]))
        assert np.all(r.frame_t_s[s] <= 0.1 + 1e-9) and np.all(r.frame_t_s[s] >= 0.0)
    _check_similarity(r.similarity, 3)
    # same pose, same seed: the same frames, the same latents, similarity 1
    for s in r.sensors:
        np.testing.assert_array_equal(r.latents[s][0], r.latents[s][2])
    assert r.similarity[0, 2] == pytest.approx(1.0)
    # GelSight sees the pose; Evetac at rest does not (noise only, the same for one seed)
    assert np.abs(r.latents["gelsight"][0] - r.latents["gelsight"][1]).max() > 1e-4
    np.testing.assert_array_equal(r.latents["evetac"][0], r.latents["evetac"][1])
    np.testing.assert_array_equal(r.recovery.scores["evetac"], 0.0)
    assert policy.fifo_len == 0  # left reset

    # the encoded frame is the inference preprocessing of the held cell's latest frame
    obs, _ = hold_and_capture(poses[1], r.sensors, seed=3, settle_s=0.1)
    policy.observe(obs)
    frames, _ = policy.fifo_inputs()
    np.testing.assert_allclose(policy.encode("gelsight", frames["gelsight"][-1:])[0], r.latents["gelsight"][1], atol=1e-6)
    json.dumps(r.to_dict())


# --- figures ---------------------------------------------------------------------------------


def _records(rng, rate_fn):
    from tactilab.backend.views.figures import ANGLES_DEG, COVERAGES_MM

    return [
        {"coverage_mm": c, "angle_deg": a, "n": 20, "successes": int(round(20 * rate_fn(c, a)))}
        for c in COVERAGES_MM
        for a in ANGLES_DEG
    ]


def _is_figure(d):
    assert isinstance(d, dict) and "data" in d and "layout" in d
    json.dumps(d)  # plain JSON, no numpy
    return d


def test_success_heatmap_and_marginals():
    from tactilab.backend.views.figures import marginal_success_bars, marginals, success_grid, success_heatmap

    rng = np.random.default_rng(0)
    recs = [r for r in _records(rng, lambda c, a: (a + 20) / 50) if not (r["coverage_mm"] == 21 and r["angle_deg"] == 30)]
    recs += [{"coverage_mm": 7, "angle_deg": 0, "success": True}]  # a per-trial row pools into its cell
    fig = _is_figure(success_heatmap(recs, sensors=("gelsight", "evetac")))
    heat = fig["data"][0]
    z = heat["z"]
    grid = success_grid(recs)
    assert z == grid["rates"]
    assert z[2][5] is None  # Long, 30°: no trials → empty cell
    assert z[0][0] == 0.0 and z[1][5] == pytest.approx(1.0)
    assert z[0][2] == pytest.approx(9 / 21) and grid["n"][0][2] == 21
    assert heat["y"] == ["Short", "Middle", "Long"] and len(heat["x"]) == 6
    assert "n=21" in heat["text"][0][2]
    assert "GelSight" in fig["layout"]["title"]["text"]

    m = marginals(recs)
    assert m["by_coverage"][0] == pytest.approx(np.mean(grid["rates"][0]))
    assert m["by_angle"][5] == pytest.approx(1.0)  # mean of the two cells that have trials
    fig = _is_figure(marginal_success_bars({"gelsight+evetac": recs, ("realsense",): _records(rng, lambda c, a: 0.2)}))
    names = [t["name"] for t in fig["data"]]
    assert "mean of combinations" in names and "{GelSight, Evetac}" in names
    with pytest.raises(ValueError, match="angle_deg"):
        success_grid([{"coverage_mm": 7, "angle_deg": 5, "success": True}])


def test_mean_success_bars_include_the_thesis_values():
    from tactilab.backend.views.figures import COMBINATION_COLORS, THESIS_MEAN_SUCCESS, mean_success_bars

    fig = _is_figure(mean_success_bars({"gelsight+evetac": 0.6, "realsense,gelsight,evetac": {"successes": 9, "n": 18}}))
    sim, thesis = fig["data"]
    assert thesis["name"].startswith("thesis")
    assert len(thesis["x"]) == 5
    labels = thesis["x"]
    assert thesis["y"][labels.index("{GelSight, Evetac}")] == 0.54
    assert thesis["y"][labels.index("{RealSense}")] == 0.17
    assert sorted(v for v in thesis["y"]) == sorted(THESIS_MEAN_SUCCESS.values())
    assert sim["y"][labels.index("{GelSight, Evetac}")] == 0.6
    assert sim["y"][labels.index("{RealSense, GelSight, Evetac}")] == 0.5
    assert sim["y"][labels.index("{RealSense}")] is None
    assert sim["marker"]["color"][labels.index("{GelSight, Evetac}")] == COMBINATION_COLORS["gelsight+evetac"]


def test_mean_success_bars_show_zero_bars_and_wilson_error_bars():
    from tactilab.backend.analysis.intervals import wilson_interval
    from tactilab.backend.views.figures import marginal_success_bars, mean_success_bars
    from tactilab.backend.views.figures_intervals import ZERO_BAR_HEIGHT

    fig = _is_figure(
        mean_success_bars(
            {"realsense": {"successes": 0, "n": 40}, "gelsight+evetac": {"successes": 30, "n": 40}}, include_thesis=False
        )
    )
    (sim,) = fig["data"]
    rs, ge = sim["x"].index("{RealSense}"), sim["x"].index("{GelSight, Evetac}")
    assert sim["y"][rs] == ZERO_BAR_HEIGHT > 0 and sim["text"][rs] == "0%"  # drawn, and still read as 0 %
    low, high = wilson_interval(30, 40)
    assert sim["error_y"]["array"][ge] == pytest.approx(high - 0.75) and sim["error_y"]["arrayminus"][ge] == pytest.approx(
        0.75 - low
    )
    assert sim["error_y"]["arrayminus"][rs] == 0.0 and sim["error_y"]["array"][rs] == pytest.approx(wilson_interval(0, 40)[1])
    assert "n=40" in sim["customdata"][ge][1] and "95 % CI" in sim["customdata"][ge][1]
    marg = marginal_success_bars({"realsense": [{"coverage_mm": 7, "angle_deg": 0, "success": False}]})
    assert marg["data"][0]["y"][2] == ZERO_BAR_HEIGHT  # the 0° column of a combination that never lit


def test_robustness_table():
    from tactilab.backend.views.figures import robustness_table

    fig = _is_figure(
        robustness_table({"gelsight+evetac": {"force": 0.8, "tactile": {"successes": 2, "n": 10}}, "realsense": {"force": True}})
    )
    cells = fig["data"][0]["cells"]["values"]
    header = fig["data"][0]["header"]["values"]
    rows = cells[0]
    ge = rows.index("{GelSight, Evetac}")
    col = {h: cells[i] for i, h in enumerate(header)}
    assert col["Force perturb. — sim"][ge].startswith("Robust (80%")
    assert col["Tactile perturb. — sim"][ge].startswith("Not Robust (20%")
    assert col["Visual perturb. — sim"][ge] == "N/A"  # no RealSense in the combination
    assert col["Visual perturb. — thesis"][ge] == "N/A"
    assert col["Tactile perturb. — thesis"][ge] == "Not Robust"
    assert col["Tactile perturb. — sim"][rows.index("{RealSense}")] == "N/A"


def test_outcome_bars_stack_the_shares_in_thesis_order():
    from tactilab.backend.views.figures import OUTCOME_COLORS, outcome_bars

    fig = _is_figure(outcome_bars({"realsense": {"no_contact": 3, "lit": 1}, ("gelsight", "evetac"): {"lit": 3, "odd": 1}}))
    traces = {t["name"]: t for t in fig["data"]}
    assert list(traces) == ["lit", "no contact", "odd"]  # outcomes nobody had are left out; unknown ones last
    assert traces["lit"]["y"] == ["{GelSight, Evetac}", "{RealSense}"]
    assert traces["lit"]["x"] == [0.75, 0.25] and traces["lit"]["customdata"] == [3, 1]
    assert traces["no contact"]["x"] == [0.0, 0.75]
    assert traces["lit"]["marker"]["color"] == OUTCOME_COLORS["lit"]
    assert fig["layout"]["barmode"] == "stack"


def test_analysis_figures():
    from tactilab.backend.views.figures import SENSOR_COLORS
    from tactilab.backend.views.figures_analysis import pose_similarity_heatmap, responsiveness_figure, training_curves

    t = np.linspace(0, 5, 51)
    lam = {"realsense": np.abs(np.sin(t)), "gelsight": np.zeros(51), "evetac": np.r_[np.zeros(20), np.ones(31)]}
    fig = _is_figure(responsiveness_figure(t, lam, {"first_contact_t_s": 2.0, "ignition": 3.1, "end_t_s": None}))
    lines = [d for d in fig["data"] if d["name"] in ("RealSense", "GelSight", "Evetac")]
    assert [d["name"] for d in lines] == ["Evetac", "GelSight", "RealSense"]
    assert lines[2]["line"]["color"] == SENSOR_COLORS["realsense"]
    np.testing.assert_allclose(lines[0]["y"], lam["evetac"])
    xs = sorted(s["x0"] for s in fig["layout"]["shapes"])
    assert xs == [2.0, 3.1]  # no marker for a missing event
    # events close together and one after the last λ sample: all on the axis, labels on separate lines
    fig = _is_figure(responsiveness_figure(t, lam, {"first_contact": 4.9, "ignition": 4.95, "end": 6.5}))
    lo, hi = fig["layout"]["xaxis"]["range"]
    assert lo <= 0.0 and hi >= 6.5
    labels = [a for a in fig["layout"]["annotations"] if a.get("name", "").startswith("event-")]
    assert [a["text"].split(" ")[0] for a in labels] == ["initial", "match", "finished"]
    assert len({a["yshift"] for a in labels}) == 3

    m = np.array([[1.0, 0.2], [0.2, 1.0]])
    fig = _is_figure(pose_similarity_heatmap(m, ["S,-20", "S,-10"], sensors="gelsight"))
    assert fig["data"][0]["z"] == m.tolist() and fig["data"][0]["x"] == ["S,-20", "S,-10"]
    with pytest.raises(ValueError, match="labels"):
        pose_similarity_heatmap(m, ["S,-20"])

    metrics = [
        {
            "epoch": e,
            "train_loss": 1.0 / e,
            "test_loss": (1.2 / e if e % 2 == 0 else None),
            "test_action_err_mm": (10.0 / e if e % 2 == 0 else None),
            "test_action_err_deg": (3.0 / e if e % 2 == 0 else None),
        }
        for e in range(1, 7)
    ]
    fig = _is_figure(training_curves(metrics))
    by_name = {d["name"]: d for d in fig["data"]}
    assert by_name["train loss"]["x"] == [1, 2, 3, 4, 5, 6]
    assert by_name["test loss"]["x"] == [2, 4, 6]
    np.testing.assert_allclose(by_name["position error (mm)"]["y"], [5.0, 2.5, 10 / 6])
    assert "rotation error (deg)" in by_name


def test_ranking_explanation_names_the_outcome_gaps_and_the_sensor_cues():
    from tactilab.backend.study.explain import explain_ranking

    outcomes = {
        "realsense+evetac": {"lit": 230, "weak_strike": 60, "no_contact": 40, "broken": 30},
        "realsense+gelsight": {"lit": 212, "weak_strike": 86, "no_contact": 39, "missed_strip": 23},
        "realsense": {"lit": 116, "weak_strike": 111, "no_contact": 133},
    }
    trials = {k: sum(v.values()) for k, v in outcomes.items()}
    success = {k: v["lit"] / trials[k] for k, v in outcomes.items()}
    thesis = {"realsense+gelsight": 0.46, "realsense+evetac": 0.34, "realsense": 0.17}
    ranking = ["realsense+evetac", "realsense+gelsight", "realsense"]
    first, second = explain_ranking(ranking, success, trials, outcomes, thesis)
    assert (first["higher"], first["lower"], first["agrees_with_thesis"]) == ("realsense+evetac", "realsense+gelsight", False)
    assert first["within_noise"] and abs(first["z"]) < 2  # 64 % vs 59 % of 360
    assert first["outcome_gaps"][0]["outcome"] == "weak_strike"  # the biggest share it lost less
    assert "order reversed" in first["text"] and "within sampling noise" in first["text"]
    assert "Evetac's vibration events" in first["text"] and "broken" in first["text"]  # the cue, and what it loses more
    assert second["agrees_with_thesis"] and not second["within_noise"] and second["z"] > 5
    assert "no contact 11% vs 37%" in second["text"] and "Evetac's onset strongly" in second["text"]
    # a non-neighbour pair the thesis orders the other way is explained too
    thesis_reversed = {**thesis, "realsense": 0.9}
    pairs = [(e["higher"], e["lower"]) for e in explain_ranking(ranking, success, trials, outcomes, thesis_reversed)]
    assert ("realsense+evetac", "realsense") in pairs and len(pairs) == 3
    assert explain_ranking(["realsense"], {"realsense": 0.3}, {"realsense": 10}, {"realsense": {"lit": 3}}, thesis) == []


def test_wilson_interval_matches_published_values():
    from tactilab.backend.analysis.intervals import interval_text, rate_with_interval, seed_spread, wilson_interval

    # Newcombe (1998), Table I, Wilson score method: 81/263 → 0.2553–0.3662; 15/148 → 0.0624–0.1605;
    # 0/20 → 0–0.1611; 1/29 → 0.0061–0.1718.
    for (k, n), expected in {
        (81, 263): (0.2553, 0.3662),
        (15, 148): (0.0624, 0.1605),
        (0, 20): (0.0, 0.1611),
        (1, 29): (0.0061, 0.1718),
    }.items():
        np.testing.assert_allclose(wilson_interval(k, n), expected, atol=1e-4)
    assert wilson_interval(0, 0) is None and rate_with_interval(0, 0)["ci95"] is None
    assert wilson_interval(20, 20)[1] == 1.0 and interval_text(224, 360) == "62% [57–67%], n=360"
    with pytest.raises(ValueError):
        wilson_interval(5, 4)
    assert seed_spread([0.73, 0.59, None]) == {"mean": 0.66, "sd": 0.099, "min": 0.59, "max": 0.73, "seeds": 2}


def test_tactile_beats_vision_only_only_when_the_intervals_part():
    from tactilab.backend.analysis.intervals import rate_with_interval
    from tactilab.backend.study.statistics import above_by_intervals

    rs = rate_with_interval(100, 360)  # 27.8 %, 23.4–32.7 %
    apart = {"realsense": rs, "realsense+gelsight": rate_with_interval(150, 360)}  # 41.7 %, 36.7–46.8 %
    assert above_by_intervals(apart, "realsense") is True
    # 33.3 % is above 27.8 % but its interval (28.7–38.4 %) reaches into {RS}'s: not met.
    close = {**apart, "realsense+evetac": rate_with_interval(120, 360)}
    assert above_by_intervals(close, "realsense") is False
    assert above_by_intervals({"realsense": rs}, "realsense") is None
    assert above_by_intervals({"realsense+gelsight": apart["realsense+gelsight"]}, "realsense") is None
    assert above_by_intervals({**apart, "gelsight": rate_with_interval(0, 0)}, "realsense") is None  # not run yet


def test_ranking_with_overlapping_seeds_is_within_noise():
    from tactilab.backend.study.explain import explain_ranking

    outcomes = {"realsense+gelsight": {"lit": 260, "weak_strike": 100}, "realsense+evetac": {"lit": 215, "weak_strike": 145}}
    trials = {k: 360 for k in outcomes}
    success = {k: v["lit"] / 360 for k, v in outcomes.items()}
    by_seed = {"realsense+gelsight": [0.60, 0.79], "realsense+evetac": [0.55, 0.64]}
    (pair,) = explain_ranking(list(outcomes), success, trials, outcomes, {}, by_seed)
    assert pair["z"] > 2 and pair["seeds_agree"] is False and pair["within_noise"]
    assert "the seeds overlap" in pair["text"] and "seeds 60% / 79%" in pair["text"] and "n=360" in pair["text"]
    by_seed["realsense+evetac"] = [0.55, 0.58]
    (pair,) = explain_ranking(list(outcomes), success, trials, outcomes, {}, by_seed)
    assert pair["seeds_agree"] and not pair["within_noise"]


def test_weak_strike_causes_and_stroke_profile():
    """A weak strike is named by what most of its strip contact lacked; the profile counts them."""
    from tactilab.backend.analysis.strokes import stroke_profile, weak_strike_cause

    light = {"strip_contact_s": 1.0, "light_share": 0.7, "slow_share": 0.2, "heat_fraction": 0.1, "strip_slide_mm": 30.0}
    slow = {"strip_contact_s": 1.0, "light_share": 0.1, "slow_share": 0.8, "heat_fraction": 0.3, "strip_slide_mm": 20.0}
    short = {"strip_contact_s": 0.2, "light_share": 0.2, "slow_share": 0.3, "heat_fraction": 0.6, "strip_slide_mm": 10.0}
    lit = {"strip_contact_s": 1.2, "light_share": 0.05, "slow_share": 0.6, "heat_fraction": 1.0, "strip_slide_mm": 60.0}
    assert [weak_strike_cause(s) for s in (light, slow, short)] == ["light", "slow", "short"]
    records = [("weak_strike", light), ("weak_strike", slow), ("weak_strike", short), ("lit", lit), ("no_contact", None)]
    profile = stroke_profile(records)
    assert profile["n"] == 4 and profile["weak_strikes"] == 3
    assert profile["weak_causes"] == {"light": 1, "slow": 1, "short": 1}
    assert profile["median_lit"]["strip_slide_mm"] == 60.0 and profile["median_weak"]["strip_slide_mm"] == 20.0
    assert profile["median"]["heat_fraction"] == 0.45  # over the four that touched the strip
    assert stroke_profile([]) == {
        "n": 0,
        "median": None,
        "median_lit": None,
        "median_weak": None,
        "weak_strikes": 0,
        "weak_causes": {"light": 0, "slow": 0, "short": 0},
    }
