"""From episodes to training samples (tactilab.policy.data): alignment, sequences, normalisation,
preprocessing, augmentation, split, loader. In-memory episodes only (no episode store)."""

from __future__ import annotations

import dataclasses
import json
import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from tactilab.policy.data.augment import DEFAULT_AUGMENT, AugmentParams, ImageAugmenter
from tactilab.policy.data.downsample import align_streams
from tactilab.policy.data.loader_bench import bench_loader
from tactilab.policy.data.normalize import ImageNormalizer, LowDimNormalizer, Normalizers
from tactilab.policy.data.preprocess import DEFAULT_IMAGE_SPECS, ImageSpec, preprocess_frames
from tactilab.policy.data.sequence_dataset import (
    SequenceConfig,
    SequenceDataset,
    canonicalize_quaternions,
    collate_batch,
    make_loader,
)
from tactilab.policy.data.split import split_by_pose
from tactilab.policy.data.synthetic import ArrayEpisode, synthetic_episode

RATES = {"proprio": 600.0, "gelsight": 18.0, "evetac": 100.0, "realsense": 30.0}
SHAPES = {"gelsight": (120, 160, 3), "evetac": (120, 160), "realsense": (240, 320, 3)}
STARTS = {"proprio": 0.0, "gelsight": 0.13, "evetac": 0.0, "realsense": 0.21}


def timed_episode(duration_s: float = 2.0, jitter_s: float = 0.004, seed: int = 0) -> ArrayEpisode:
    """Every sample encodes its own index: frame k is filled with k (mod 256); ee_pose x = t (s).

    GelSight and RealSense start late (0.13 s, 0.21 s) and their stamps jitter by ±``jitter_s``.
    """
    rng = np.random.default_rng(seed)
    data = {}
    for name, rate in RATES.items():
        n = int((duration_s - STARTS[name]) * rate) + 1
        t = STARTS[name] + np.arange(n) / rate
        if name in ("gelsight", "realsense"):
            t = t + rng.uniform(-jitter_s, jitter_s, n)
            t[0] = STARTS[name]
        if name == "proprio":
            pose = np.zeros((n, 7))
            pose[:, 0], pose[:, 1], pose[:, 6] = t, -t, 1.0
            data[name] = {"t": t, "ee_pose": pose, "target_pose": pose + 0.5}
        else:
            k = (np.arange(n) % 256).astype(np.uint8)
            frames = np.broadcast_to(k.reshape(-1, *[1] * len(SHAPES[name])), (n, *SHAPES[name])).copy()
            data[name] = {"t": t, "frames": frames}
    return ArrayEpisode(data, {"coverage_class_mm": 14.0, "angle_class_deg": 0.0})


@pytest.fixture(scope="module")
def small_episodes() -> list[ArrayEpisode]:
    return [synthetic_episode(duration_s=2.0, seed=s) for s in range(3)]


@pytest.fixture(scope="module")
def full_dataset(small_episodes) -> SequenceDataset:
    return SequenceDataset(small_episodes, SequenceConfig(), train=True, seed=0)


# --- downsampling / alignment --------------------------------------------------------
def test_alignment_picks_latest_sample_at_or_before_each_tick():
    ep = timed_episode()
    ts = {s: ep.timestamps(s) for s in RATES}
    al = align_streams(ts, f_ds_hz=10.0)
    ticks = al.tick_times_s
    # tick grid anchored on the first proprio sample, every 0.1 s; ticks before RealSense starts (0.21 s) dropped
    assert ticks[0] == pytest.approx(0.3)
    # ... and ends at the last tick where every stream is still live (GelSight's last frame: 1.96 s)
    assert ticks[-1] == pytest.approx(np.floor(min(t[-1] for t in ts.values()) * 10) / 10) == pytest.approx(1.9)
    np.testing.assert_allclose(np.diff(ticks), 0.1, atol=1e-12)
    for name, t in ts.items():
        idx = al.indices[name]
        assert idx.dtype == np.int64 and idx.shape == ticks.shape
        assert np.all(t[idx] <= ticks + 1e-6), name
        later = idx + 1 < len(t)
        assert np.all(t[idx[later] + 1] > ticks[later] + 1e-6), name  # nothing later is still at-or-before
    # exact hits: evetac has a sample on every tick; proprio too
    np.testing.assert_array_equal(al.indices["evetac"], np.round(ticks * 100).astype(int))
    np.testing.assert_array_equal(al.indices["proprio"], np.round(ticks * 600).astype(int))
    # a grid that starts before every stream has a sample keeps only ticks after the last start
    al2 = align_streams({"proprio": ts["proprio"], "gelsight": ts["gelsight"]}, f_ds_hz=10.0)
    assert al2.tick_times_s[0] == pytest.approx(0.2) and al2.indices["gelsight"][0] == 1


def test_dataset_reads_the_aligned_samples():
    ep = timed_episode()
    ds = SequenceDataset([ep], SequenceConfig(), train=False)
    al = align_streams({s: ep.timestamps(s) for s in RATES}, 10.0)
    assert len(ds) == len(al)
    for m in ("gelsight", "evetac", "realsense"):  # frames were filled with their own index
        stored = ds.frames[m][:, 0, 0, 0].numpy()
        np.testing.assert_array_equal(stored, al.indices[m] % 256)
    np.testing.assert_allclose(ds.raw_obs_ee_pose[:, 0], al.tick_times_s, atol=1e-9)
    np.testing.assert_allclose(ds.tick_times_s[0], al.tick_times_s)


# --- sequences -------------------------------------------------------------------------
def test_sequence_shapes_and_padding_at_both_edges():
    ep = timed_episode()
    ds = SequenceDataset([ep], SequenceConfig(obs_horizon=2, pred_horizon=10), train=False)
    L = len(ds)
    ticks = ds.tick_times_s[0]
    s0, last = ds[0], ds[L - 1]
    shapes = {k: tuple(v.shape) for k, v in s0.items()}
    assert shapes == {
        "obs.realsense": (2, 3, 120, 120),
        "obs.gelsight": (2, 3, 108, 144),
        "obs.evetac": (2, 1, 108, 144),
        "obs.ee_pose": (2, 7),
        "action": (10, 7),
        "episode_index": (),
        "step": (),
    }
    assert all(s0[k].dtype == torch.float32 for k in shapes if k.startswith("obs.") or k == "action")
    act_n, obs_n = ds.normalizers.lowdim["action"], ds.normalizers.lowdim["obs.ee_pose"]
    t_act0 = act_n.unnormalize(s0["action"].double())[:, 0].numpy()
    t_obs0 = obs_n.unnormalize(s0["obs.ee_pose"].double())[:, 0].numpy()
    np.testing.assert_allclose(t_obs0, ticks[[0, 0]], atol=1e-6)  # t-1 padded with step 0
    np.testing.assert_allclose(t_act0, ticks[[0, 0, 1, 2, 3, 4, 5, 6, 7, 8]], atol=1e-6)
    t_actL = act_n.unnormalize(last["action"].double())[:, 0].numpy()
    np.testing.assert_allclose(t_actL, ticks[[L - 2] + [L - 1] * 9], atol=1e-6)  # end padded with last step
    mid = ds[5]
    np.testing.assert_allclose(act_n.unnormalize(mid["action"].double())[:, 0].numpy(), ticks[4:14], atol=1e-6)
    assert int(mid["step"]) == 5 and int(mid["episode_index"]) == 0
    # T_o = 3: obs t-2..t, actions from t-2
    ds3 = SequenceDataset([ep], SequenceConfig(obs_horizon=3, pred_horizon=4, sensors=("evetac",)), train=False)
    t3 = ds3.normalizers.lowdim["action"].unnormalize(ds3[1]["action"].double())[:, 0].numpy()
    ticks3 = ds3.tick_times_s[0]  # Evetac starts at 0 s: this grid starts at 0
    assert ticks3[0] == 0.0
    np.testing.assert_allclose(t3, ticks3[[0, 0, 1, 2]], atol=1e-6)


def test_action_can_be_the_impedance_target():
    ep = timed_episode()
    ds = SequenceDataset([ep], SequenceConfig(sensors=("evetac",), action_field="target_pose"), train=False)
    np.testing.assert_allclose(ds.raw_action[:, 0], ds.raw_obs_ee_pose[:, 0] + 0.5)


def test_relative_actions_are_offsets_from_the_current_position():
    ep = timed_episode()
    base = SequenceConfig(sensors=("evetac",), action_field="target_pose")
    absolute = SequenceDataset([ep], base, train=False)
    relative = SequenceDataset([ep], dataclasses.replace(base, relative_position=True), train=False)
    assert len(relative) == len(absolute)
    for i in (0, 5, len(absolute) - 1):
        a_abs = absolute.normalizers.lowdim["action"].inverse(absolute[i]["action"].numpy())
        a_rel = relative.normalizers.lowdim["action"].inverse(relative[i]["action"].numpy())
        current = absolute.normalizers.lowdim["obs.ee_pose"].inverse(absolute[i]["obs.ee_pose"].numpy())[-1]
        np.testing.assert_allclose(a_rel[:, :3] + current[:3], a_abs[:, :3], atol=1e-5)
        np.testing.assert_allclose(a_rel[:, 3:], a_abs[:, 3:], atol=1e-5)  # orientations stay absolute


def test_ee_pose_noise_is_millimetres_per_step_in_training_only():
    ep = timed_episode()
    base = SequenceConfig(sensors=("evetac",), action_field="target_pose")
    clean = SequenceDataset([ep], base, train=True, seed=1)
    noisy = SequenceDataset([ep], dataclasses.replace(base, ee_pose_noise_m=0.002), train=True, seed=1)
    idx = list(range(len(clean)))
    norm = clean.normalizers.lowdim["obs.ee_pose"]
    diff = norm.inverse(noisy.__getitems__(idx)["obs.ee_pose"].numpy()) - norm.inverse(
        clean.__getitems__(idx)["obs.ee_pose"].numpy()
    )
    assert np.std(diff[..., :3]) == pytest.approx(0.002, rel=0.2)  # metres, on every position axis
    assert np.abs(np.corrcoef(diff[:, 0, 0], diff[:, 1, 0])[0, 1]) < 0.3  # independent per observation step
    np.testing.assert_allclose(diff[..., 3:], 0.0, atol=1e-6)  # orientations untouched
    noisy.eval_mode()
    np.testing.assert_allclose(
        noisy.__getitems__(idx)["obs.ee_pose"].numpy(), clean.eval_mode().__getitems__(idx)["obs.ee_pose"].numpy()
    )
    with pytest.raises(ValueError, match="ee_pose_noise_m"):
        SequenceConfig(ee_pose_noise_m=-0.001)


def test_trim_after_contact_drops_the_ticks_after_the_last_touch():
    ep = synthetic_episode(duration_s=3.0, seed=0)
    t = ep.timestamps("proprio")
    wrench = ep.read("proprio", "wrench")  # the array itself: edited in place below
    wrench[(t > 0.8) & (t < 1.2), 2] = 2.0  # touching the plate from 0.8 to 1.2 s
    cfg = SequenceConfig(sensors=("gelsight",))
    full = SequenceDataset([ep], cfg, train=False)
    trimmed = SequenceDataset([ep], dataclasses.replace(cfg, trim_after_contact_s=0.5), train=False)
    assert full.tick_times_s[0][-1] > 2.5
    assert trimmed.tick_times_s[0][-1] <= 1.2 + 0.5 + 1e-9 and trimmed.tick_times_s[0][-1] > 1.5
    assert np.array_equal(trimmed.tick_times_s[0], full.tick_times_s[0][: len(trimmed.tick_times_s[0])])
    wrench[:] = 0.0  # no contact at all: nothing is cut
    untouched = SequenceDataset([ep], dataclasses.replace(cfg, trim_after_contact_s=0.5), train=False)
    assert len(untouched) == len(full)


def test_quaternions_are_put_in_one_hemisphere():
    # orientations near qw = 0 (as in the sim cell): the sign of qw says nothing, the reference does
    q = np.array([[-0.93, 0, -0.37, 0.0003], [0.93, 0, 0.37, 0.0002], [-0.9, 0, -0.43, -0.0004], [0.89, 0, 0.45, 0]])
    pose = np.concatenate([np.ones((4, 3)), q], axis=1)
    out = canonicalize_quaternions(pose, q[0])
    assert np.all(out[:, 3] < 0) and np.all(out[:, 5] < 0)
    np.testing.assert_array_equal(np.abs(out), np.abs(pose))
    ep = timed_episode()
    flipped = ep._data["proprio"]["ee_pose"]
    flipped[1::2, 3:7] *= -1  # every other sample stored with the opposite sign
    ds = SequenceDataset([ep], SequenceConfig(sensors=("evetac",)), train=False)
    np.testing.assert_allclose(ds.raw_obs_ee_pose[:, 6], 1.0)
    assert ds.normalizers.quat_reference == [0.0, 0.0, 0.0, 1.0]
    back = Normalizers.from_dict(json.loads(json.dumps(ds.normalizers.to_dict())))
    assert back.quat_reference == [0.0, 0.0, 0.0, 1.0]


def test_configured_image_stats_replace_fitted_ones():
    ep = timed_episode()
    cfg = SequenceConfig(sensors=("evetac", "gelsight"), image_stats={"evetac": ([0.5], [0.5])})
    ds = SequenceDataset([ep], cfg, train=False)
    ev = ds.normalizers.images["evetac"]
    assert ev.mean.tolist() == [0.5] and ev.std.tolist() == [0.5]
    assert ds.normalizers.images["gelsight"].std[0] != 0.5


def test_sensor_combination_only_reads_what_it_uses():
    ep = synthetic_episode(duration_s=2.0, seed=4)
    ds = SequenceDataset([ep], SequenceConfig(sensors=("gelsight",)), train=True)
    touched = {stream for stream, _ in ep.reads}
    assert touched == {"proprio", "gelsight"}
    assert set(ds.frames) == {"gelsight"}
    assert ep.reads[("proprio", "q")] == 0 and ep.reads[("proprio", "wrench")] == 0
    # only the frames at the ticks (21 at 10 Hz over 2 s), not all 37 recorded
    assert ep.samples_read[("gelsight", "frames")] == len(ds) == 21
    assert set(ds[0]) == {"obs.gelsight", "obs.ee_pose", "action", "episode_index", "step"}


# --- normalisation ---------------------------------------------------------------------
def test_lowdim_normalizer_range_and_inverse(full_dataset):
    x = full_dataset.raw_obs_ee_pose
    n = LowDimNormalizer.fit(x)
    z = n.normalize(x)
    assert z.min() >= -1 - 1e-12 and z.max() <= 1 + 1e-12
    varying = x.max(0) - x.min(0) > 1e-6
    np.testing.assert_allclose(z.min(0)[varying], -1.0) and np.testing.assert_allclose(z.max(0)[varying], 1.0)
    np.testing.assert_allclose(z[:, ~varying], 0.0)  # zero-range guard: constant dims → 0, no NaN
    np.testing.assert_allclose(n.unnormalize(z), x, atol=1e-12)
    xt = torch.from_numpy(x).float()
    zt = n.normalize(xt)
    assert isinstance(zt, torch.Tensor) and zt.dtype == torch.float32
    torch.testing.assert_close(n.unnormalize(zt), xt, atol=1e-5, rtol=0)
    n2 = LowDimNormalizer.from_dict(json.loads(json.dumps(n.to_dict())))
    np.testing.assert_allclose(n2.normalize(x), z)
    # the dataset's stored low-dim values are exactly these
    stored = full_dataset._obs_ee.numpy()
    np.testing.assert_allclose(stored, full_dataset.normalizers.lowdim["obs.ee_pose"].normalize(x), atol=1e-6)


def test_image_normalizer_stats(full_dataset):
    frames = full_dataset.frames["realsense"]
    n = ImageNormalizer.fit(frames)
    ref = frames.numpy().astype(np.float64) / 255.0
    np.testing.assert_allclose(n.mean, ref.mean(axis=(0, 2, 3)), rtol=1e-9)
    np.testing.assert_allclose(n.std, ref.std(axis=(0, 2, 3)), rtol=1e-9)
    z = n.normalize(frames)
    assert z.dtype == torch.float32
    np.testing.assert_allclose(z.double().mean(dim=(0, 2, 3)).numpy(), 0.0, atol=1e-4)
    np.testing.assert_allclose(z.double().std(dim=(0, 2, 3)).numpy(), 1.0, atol=1e-3)
    np.testing.assert_allclose(n.normalize(frames[:4].numpy()), z[:4].numpy(), atol=1e-5)  # numpy path
    torch.testing.assert_close(n.unnormalize(z[:4]), frames[:4].float() / 255, atol=1e-5, rtol=0)
    assert ImageNormalizer([0.5], [0.0]).std[0] == 1.0  # zero std guard
    d = json.loads(json.dumps(full_dataset.normalizers.to_dict()))
    back = Normalizers.from_dict(d)
    np.testing.assert_allclose(back.images["gelsight"].mean, full_dataset.normalizers.images["gelsight"].mean)


def test_test_split_uses_train_statistics(small_episodes, full_dataset):
    test_ds = SequenceDataset(small_episodes[:1], normalizers=full_dataset.normalizers, train=False)
    assert test_ds.normalizers is full_dataset.normalizers
    with pytest.raises(ValueError, match="normalizers"):
        SequenceDataset(small_episodes[:1], normalizers=Normalizers(), train=False)


# --- preprocessing ---------------------------------------------------------------------
def test_preprocess_shapes_and_realsense_roi():
    for m, spec in DEFAULT_IMAGE_SPECS.items():
        raw = np.random.default_rng(0).integers(0, 256, size=(3, *SHAPES[m]), dtype=np.uint8)
        out = preprocess_frames(raw, spec)
        assert out.shape == (3, *spec.shape) and out.dtype == np.uint8 and out.flags.c_contiguous
    assert DEFAULT_IMAGE_SPECS["gelsight"].shape == (3, 108, 144)
    assert DEFAULT_IMAGE_SPECS["evetac"].shape == (1, 108, 144)
    assert DEFAULT_IMAGE_SPECS["realsense"].shape == (3, 120, 120)
    rs = np.zeros((1, 240, 320, 3), np.uint8)
    rs[:, 30:210, 70:250] = (200, 100, 50)  # exactly the centre 180 px ROI
    out = preprocess_frames(rs, DEFAULT_IMAGE_SPECS["realsense"])
    assert np.all(out[0, 0] == 200) and np.all(out[0, 1] == 100) and np.all(out[0, 2] == 50)
    with pytest.raises(ValueError, match="frames"):
        preprocess_frames(np.zeros((2, 120, 160), np.uint8), DEFAULT_IMAGE_SPECS["gelsight"])
    with pytest.raises(ValueError, match="roi"):
        spec = ImageSpec("realsense", 3, (120, 120), roi_hw=(180, 180))
        preprocess_frames(np.zeros((1, 100, 100, 3), np.uint8), spec)


# --- augmentation ----------------------------------------------------------------------
def _batch(shape, seed=0):
    return torch.randint(20, 236, shape, dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("modality", ["gelsight", "realsense", "evetac"])
def test_augmentation_shapes_train_eval_and_seed(modality):
    C, H, W = DEFAULT_IMAGE_SPECS[modality].shape
    aug = ImageAugmenter(DEFAULT_AUGMENT[modality])
    for x in (_batch((8, C, H, W)), _batch((8, 2, C, H, W)), _batch((8, C, H, W)).float() / 255):
        y = aug(x, torch.Generator().manual_seed(1))
        assert y.shape == x.shape and y.dtype == x.dtype
        assert not torch.equal(y, x)  # train mode changes the images
        assert torch.equal(y, aug(x, torch.Generator().manual_seed(1)))  # same seed, same result
        assert not torch.equal(y, aug(x, torch.Generator().manual_seed(2)))
        if x.is_floating_point():
            assert 0.0 <= float(y.min()) and float(y.max()) <= 1.0
    aug.enabled = False
    x = _batch((4, C, H, W))
    assert torch.equal(aug(x, torch.Generator().manual_seed(1)), x)  # evaluation: identity


def test_augmentation_components():
    x = _batch((16, 3, 108, 144)).float() / 255 * 0.5 + 0.1  # values in [0.1, 0.6]: no clipping
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    y = ImageAugmenter(AugmentParams(crop_scale=(1.0, 1.0), brightness=0.3))(x, g())
    ratio = (y / x).reshape(16, -1)
    torch.testing.assert_close(ratio, ratio[:, :1].expand_as(ratio), atol=1e-4, rtol=0)  # one factor per sample
    assert float(ratio[:, 0].std()) > 0.01
    y = ImageAugmenter(AugmentParams(crop_scale=(1.0, 1.0), autocontrast_p=1.0))(x, g())
    torch.testing.assert_close(y.amin(dim=(2, 3)), torch.zeros(16, 3), atol=1e-6, rtol=0)
    torch.testing.assert_close(y.amax(dim=(2, 3)), torch.ones(16, 3), atol=1e-6, rtol=0)
    gray = x[:, :1].expand(16, 3, 108, 144).contiguous()  # hue and saturation keep grey images grey
    y = ImageAugmenter(AugmentParams(crop_scale=(1.0, 1.0), hue=0.5, saturation=0.5))(gray, g())
    torch.testing.assert_close(y, gray, atol=1e-5, rtol=0)
    ev = torch.full((32, 1, 108, 144), 0.5)
    y = ImageAugmenter(AugmentParams(crop_scale=(1.0, 1.0), noise_std=0.05))(ev, g())
    assert float((y - ev).std()) == pytest.approx(0.05, rel=0.05) and abs(float((y - ev).mean())) < 0.005
    # crop: a sample's frames share one crop (observation history stays consistent)
    seq = _batch((6, 1, 3, 120, 120)).expand(6, 2, 3, 120, 120)
    y = ImageAugmenter(DEFAULT_AUGMENT["realsense"])(seq, g())
    assert torch.equal(y[:, 0], y[:, 1])


def test_fused_fetch_equals_augment_then_normalize(full_dataset):
    frames = full_dataset.frames["gelsight"]
    norm = full_dataset.normalizers.images["gelsight"]
    idx = torch.tensor([[0, 1], [5, 6], [9, 9]])
    aug = ImageAugmenter(DEFAULT_AUGMENT["gelsight"])
    fused = aug.fetch(frames, idx, torch.Generator().manual_seed(7), norm)
    plain = aug.fetch(frames, idx, torch.Generator().manual_seed(7), None)
    torch.testing.assert_close(fused, norm.normalize(plain), atol=1e-4, rtol=1e-4)
    aug.enabled = False
    torch.testing.assert_close(aug.fetch(frames, idx, None, norm), norm.normalize(frames[idx]), atol=1e-5, rtol=0)


def test_dataset_train_and_eval_modes(full_dataset):
    ds = full_dataset
    ds.eval_mode()
    a, b = ds.__getitems__([3, 4]), ds.__getitems__([3, 4])
    assert all(torch.equal(a[k], b[k]) for k in a)  # evaluation is deterministic
    single = ds[4]
    assert all(torch.equal(single[k], a[k][1]) for k in a)
    ds.train_mode()
    c = ds.__getitems__([3, 4])
    assert not torch.equal(c["obs.realsense"], a["obs.realsense"])
    assert torch.equal(c["action"], a["action"])  # low-dim is never augmented


# --- split -----------------------------------------------------------------------------
def thesis_labels():
    """Table 5.1: 8 demos per pose at −20°/−10°, 5 elsewhere; 3 coverages × 6 angles = 108."""
    return [(c, a) for c in (7.0, 14.0, 21.0) for a in (-20.0, -10.0, 0.0, 10.0, 20.0, 30.0) for _ in range(8 if a < 0 else 5)]


def test_split_counts_and_determinism():
    labels = thesis_labels()
    assert len(labels) == 108
    s = split_by_pose(labels, seed=0)
    assert len(s.test) == 24 and len(s.train) == 84
    assert set(s.test).isdisjoint(s.train) and sorted(s.test + s.train) == list(range(108))
    for pose in set(labels):
        n_test = sum(labels[i] == pose for i in s.test)
        assert n_test == (2 if pose[1] in (-20.0, -10.0) else 1), pose
    assert split_by_pose(labels, seed=0) == s
    assert split_by_pose(labels, seed=1).test != s.test
    # labels as episode attrs work too
    attrs = [{"coverage_class_mm": c, "angle_class_deg": a, "seed": i} for i, (c, a) in enumerate(labels)]
    assert split_by_pose(attrs, seed=0).test == s.test
    nested = [{"pose_label": {"coverage_mm": c, "angle_deg": a}} for c, a in labels]
    assert split_by_pose(nested, seed=0).test == s.test


def test_split_rejects_poses_with_too_few_demos():
    labels = thesis_labels()
    short = [lab for lab in labels if lab != (7.0, -20.0)] + [(7.0, -20.0)] * 2
    with pytest.raises(ValueError, match=r"coverage 7 mm, angle -20°\) has 2 demos"):
        split_by_pose(short)
    with pytest.raises(ValueError, match="angle class 45"):
        split_by_pose(labels + [(7.0, 45.0)] * 5)


# --- loader ----------------------------------------------------------------------------
def test_dataloader_with_two_workers(full_dataset):
    full_dataset.train_mode()
    loader = make_loader(full_dataset, batch_size=16, num_workers=2, seed=0, drop_last=True)
    batches = list(loader)
    assert len(batches) == len(full_dataset) // 16
    for b in batches:
        assert tuple(b["obs.realsense"].shape) == (16, 2, 3, 120, 120)
        assert tuple(b["obs.gelsight"].shape) == (16, 2, 3, 108, 144)
        assert tuple(b["obs.evetac"].shape) == (16, 2, 1, 108, 144)
        assert tuple(b["obs.ee_pose"].shape) == (16, 2, 7) and tuple(b["action"].shape) == (16, 10, 7)
        assert b["obs.realsense"].dtype == torch.float32 and b["episode_index"].dtype == torch.int64
    steps = torch.cat([b["step"] for b in batches])
    assert len(set(zip(torch.cat([b["episode_index"] for b in batches]).tolist(), steps.tolist()))) == len(steps)
    clone = pickle.loads(pickle.dumps(full_dataset))
    assert len(clone) == len(full_dataset)


def test_workers_draw_their_own_reproducible_augmentations(full_dataset):
    full_dataset.train_mode()

    def run(seed):
        loader = DataLoader(
            full_dataset,
            batch_sampler=[[0, 1], [0, 1]],
            num_workers=2,
            collate_fn=collate_batch,
            generator=torch.Generator().manual_seed(seed),
        )
        return [b["obs.gelsight"] for b in loader]

    a, b = run(0), run(0)
    assert not torch.equal(a[0], a[1])  # the two workers fetched the same samples, augmented differently
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])  # and reproducibly for a loader seed
    assert not torch.equal(run(1)[0], a[0])


def test_bench_loader_smoke():
    r = bench_loader(batch_size=8, steps=2, passes=1, warmup_steps=1, n_episodes=1, episode_s=2.0)
    assert r["samples_per_s"] > 0 and r["batch_shapes"]["obs.realsense"] == [8, 2, 3, 120, 120]


# --- bad input -------------------------------------------------------------------------
def test_bad_input_is_refused_naming_the_parameter():
    with pytest.raises(ValueError, match="sensors.*'lidar'"):
        SequenceConfig(sensors=("gelsight", "lidar"))
    with pytest.raises(ValueError, match="sensors.*empty"):
        SequenceConfig(sensors=())
    with pytest.raises(ValueError, match="f_ds_hz.*gelsight"):
        SequenceConfig(f_ds_hz=20.0)
    SequenceConfig(sensors=("realsense",), f_ds_hz=20.0)  # below RealSense's 30 Hz: fine
    with pytest.raises(ValueError, match="f_ds_hz"):
        SequenceConfig(f_ds_hz=0.0)
    with pytest.raises(ValueError, match="obs_horizon"):
        SequenceConfig(obs_horizon=0)
    with pytest.raises(ValueError, match="pred_horizon"):
        SequenceConfig(pred_horizon=1)
    with pytest.raises(ValueError, match="action_field"):
        SequenceConfig(action_field="q")
    with pytest.raises(ValueError, match="f_ds_hz.*measured"):  # a stream recorded slower than its nominal rate
        align_streams({"proprio": np.arange(0, 2, 1 / 600), "gelsight": np.arange(0, 2, 1 / 8)}, 10.0)
    ep = synthetic_episode(duration_s=1.0, sensors=("gelsight",))
    with pytest.raises(ValueError, match="'realsense' missing"):
        SequenceDataset([ep], SequenceConfig(sensors=("realsense",)))


def test_realsense_roi_of_a_real_camera_reaches_the_preprocessing():
    """``tactilab train --realsense-roi 360,360`` crops a 640 x 480 frame as the simulator's 180 px ROI crops 320 x 240."""
    import argparse

    from tactilab.policy.train.args import add_train_arguments, config_from_args
    from tactilab.policy.train.trainer import image_specs_for

    parser = add_train_arguments(argparse.ArgumentParser())
    config, _ = config_from_args(parser.parse_args(["--dataset", "lab", "--realsense-roi", "360,360,10,-20"]))
    spec = image_specs_for(config)["realsense"]
    assert spec.roi_hw == (360, 360) and spec.roi_offset == (10, -20) and spec.out_hw == (120, 120)
    frame = np.zeros((1, 480, 640, 3), np.uint8)
    frame[0, 70:430, 120:480] = 255  # exactly the ROI: centre (60, 140) shifted by (10, -20)
    assert preprocess_frames(frame, spec).min() == 255
    with pytest.raises(SystemExit):
        parser.parse_args(["--dataset", "lab", "--realsense-roi", "360"])
    default = image_specs_for(config_from_args(parser.parse_args(["--dataset", "lab"]))[0])["realsense"]
    assert default.roi_hw == (180, 180)
