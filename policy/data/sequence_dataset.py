"""Observation-action sequences for Diffusion Policy training (thesis eq. 4.4), as a torch Dataset.

Each episode is downsampled to ``f_ds_hz`` (:mod:`.downsample`), giving L steps. Sample
``(episode, t)`` for every step t holds

- an observation history of T_o steps ``t-T_o+1 … t``: ``obs.<modality>`` (T_o, C, H, W)
  float32 images normalised per channel (eq. 4.6) and ``obs.ee_pose`` (T_o, 7);
- an action sequence of T_p steps starting at the first observation step,
  ``t-T_o+1 … t-T_o+T_p``: ``action`` (T_p, 7) EE poses [x, y, z (m), qx, qy, qz, qw];

low-dim values min-max normalised to [-1, 1] (eq. 4.5). Steps outside the episode repeat
the first / last step (padding by repetition). ``episode_index`` and ``step`` (t) come
along.

On construction every episode is read once — the selected streams only, and image frames
only at the downsampled ticks — preprocessed to the policy shapes (:mod:`.preprocess`) and
kept as uint8 tensors. ``__getitems__`` fetches, augments (train mode) and normalises a
whole batch in one vectorised call; use :func:`make_loader` (or pass
``collate_fn=collate_batch``) to get those batches from a ``DataLoader``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, get_worker_info

from tactilab.policy.data.augment import DEFAULT_AUGMENT, AugmentParams, ImageAugmenter
from tactilab.policy.data.downsample import DEFAULT_F_DS_HZ, align_episode, check_f_ds
from tactilab.policy.data.normalize import ImageNormalizer, LowDimNormalizer, Normalizers
from tactilab.policy.data.preprocess import DEFAULT_IMAGE_SPECS, ImageSpec, preprocess_frames

SENSORS = ("realsense", "gelsight", "evetac")
"""Image modalities a policy may observe; every sensor combination is a non-empty subset."""


def validate_sensors(sensors) -> tuple[str, ...]:
    """A sensor combination as a tuple in the given order; ValueError naming ``sensors`` if
    it is empty, names an unknown sensor or repeats one."""
    combination = (sensors,) if isinstance(sensors, str) else tuple(sensors)
    if not combination:
        raise ValueError(f"sensors: the combination is empty; choose a non-empty subset of {SENSORS}")
    unknown = [x for x in combination if x not in SENSORS]
    if unknown:
        raise ValueError(f"sensors: unknown sensor {unknown[0]!r}; choose from {SENSORS}")
    if len(set(combination)) != len(combination):
        raise ValueError(f"sensors: duplicate entries in {combination}")
    return combination


ACTION_FIELDS = ("ee_pose", "target_pose")


@dataclass(frozen=True)
class SequenceConfig:
    """What a sample holds. Horizons in downsampled steps; ``f_ds_hz`` in Hz.

    ``sensors``: non-empty subset of :data:`SENSORS`. ``action_field``: proprio field used
    as action (``"ee_pose"``, thesis; ``"target_pose"``: the impedance target).
    ``canonical_quaternions``: put every quaternion in the hemisphere of one reference
    quaternion (q and −q are one rotation; sign jumps would corrupt min-max statistics
    and action sequences); the reference is saved in ``Normalizers.quat_reference`` so the
    policy runtime applies the same rule to live observations.
    ``image_stats``: modality → fixed per-channel (mean, std) in [0, 1] units used instead
    of fitted ones (eq. 4.6 allows configured values; e.g. Evetac, mostly flat grey, gets
    very small fitted stds).
    ``rates_hz``: nominal stream rates (Hz) overriding the recording rates (proprio 600, Evetac
    100, RealSense 30, GelSight 18).
    ``relative_position``: action positions relative to the EE position of the current
    observation step (metres; orientations stay absolute). The min-max range of the
    motion within one horizon (a few cm) is far smaller than the workspace, so the same
    normalised error is several times fewer millimetres — what pressing through a stiff
    impedance controller needs. The runtime adds the current position back.
    """

    sensors: tuple[str, ...] = SENSORS
    f_ds_hz: float = DEFAULT_F_DS_HZ
    obs_horizon: int = 2
    pred_horizon: int = 10
    action_field: str = "ee_pose"
    canonical_quaternions: bool = True
    image_stats: Mapping[str, tuple[Sequence[float], Sequence[float]]] | None = None
    image_specs: Mapping[str, ImageSpec] = field(default_factory=lambda: dict(DEFAULT_IMAGE_SPECS))
    augment: Mapping[str, AugmentParams] = field(default_factory=lambda: dict(DEFAULT_AUGMENT))
    rates_hz: Mapping[str, float] | None = None
    relative_position: bool = False
    trim_after_contact_s: float | None = None
    """Drop the ticks later than this many seconds after the last contact (|wrench| above
    ``contact_force_n``): the lift, retreat and wait look like the start of a demo (the
    arm at home) and teach a policy to "retreat" before it has struck. None: keep all."""
    contact_force_n: float = 0.8
    ee_pose_noise_m: float = 0.0
    """Training only: std (m) of Gaussian noise added to each observed EE position, independently per
    observation step. With T_o = 2 the EE-pose history tells the velocity, and a policy that extrapolates
    it closes a positive feedback loop with the arm (it sees itself move and commands more); noise of a
    few millimetres makes that cue unreliable, so the images have to carry the state. 0: off."""

    def __post_init__(self):
        sensors = validate_sensors(self.sensors)
        object.__setattr__(self, "sensors", sensors)
        if int(self.obs_horizon) != self.obs_horizon or self.obs_horizon < 1:
            raise ValueError(f"obs_horizon (T_o) must be an integer >= 1, got {self.obs_horizon!r}")
        if int(self.pred_horizon) != self.pred_horizon or self.pred_horizon < self.obs_horizon:
            raise ValueError(
                f"pred_horizon (T_p) must be an integer >= obs_horizon (T_o)={self.obs_horizon}, "
                f"got {self.pred_horizon!r}"
            )
        if self.action_field not in ACTION_FIELDS:
            raise ValueError(f"action_field must be one of {ACTION_FIELDS}, got {self.action_field!r}")
        for s in sensors:
            if s not in self.image_specs:
                raise ValueError(f"image_specs: no ImageSpec for sensor {s!r}")
        check_f_ds(self.f_ds_hz, ("proprio", *sensors), self.rates_hz)
        if not 0.0 <= self.ee_pose_noise_m < 0.05:
            raise ValueError(f"ee_pose_noise_m must be in [0, 0.05) m, got {self.ee_pose_noise_m!r}")

    @property
    def streams(self) -> tuple[str, ...]:
        return ("proprio", *self.sensors)


def canonicalize_quaternions(pose: np.ndarray, reference) -> np.ndarray:
    """(N, 7) poses [x, y, z, qx, qy, qz, qw] with each quaternion flipped to ``q · reference ≥ 0``.

    Stateless per sample, so live observations can be treated alike; unambiguous while
    orientations stay within 180° of rotation from the reference (this task: tens of degrees).
    """
    pose = np.array(pose, dtype=np.float64, copy=True)
    ref = np.asarray(reference, dtype=np.float64).reshape(4)
    q = pose[..., 3:7]
    pose[..., 3:7] = np.where((q @ ref)[..., None] < 0, -q, q)
    return pose


def _edge_index(length: int, start: int, count: int) -> np.ndarray:
    """(length, count) indices ``t + start + k`` clipped to [0, length-1] (padding by repetition)."""
    t = np.arange(length)[:, None] + start + np.arange(count)[None, :]
    return np.clip(t, 0, length - 1)


@dataclass
class _SampleRows:
    """Per sample, rows of the stacked episode steps: observation (N, T_o), action (N, T_p),
    and the sample's episode label and step (N,)."""

    obs: np.ndarray
    act: np.ndarray
    episode: np.ndarray
    step: np.ndarray


def _episode_labels(episodes: Sequence, episode_ids: Sequence[int] | None) -> list[int]:
    """One label per episode (default 0 … len-1); ValueError when none are given or counts differ."""
    ids = list(range(len(episodes))) if episode_ids is None else [int(i) for i in episode_ids]
    if len(ids) != len(episodes):
        raise ValueError("episode_ids must have one id per episode")
    if not episodes:
        raise ValueError("episodes: no episodes given")
    return ids


class SequenceDataset(Dataset):
    """Eq. 4.4 samples of a list of episodes (``EpisodeSource``), kept in memory.

    ``normalizers``: fitted statistics to use (pass the train dataset's ones to a test
    dataset); None fits them on this dataset — build it from the train split only.
    ``train``: augment images (switch with :meth:`train_mode` / :meth:`eval_mode`).
    ``seed``: seed of the augmentation generator (workers use their own seed, see
    :meth:`generator`). ``episode_ids``: labels returned as ``episode_index`` (default
    0 … len(episodes)-1).
    """

    def __init__(
        self,
        episodes: Sequence,
        config: SequenceConfig | None = None,
        normalizers: Normalizers | None = None,
        train: bool = True,
        seed: int = 0,
        episode_ids: Sequence[int] | None = None,
    ):
        self.config = config or SequenceConfig()
        self.train = bool(train)
        self.seed = int(seed)
        rows = self._read_episodes(episodes, _episode_labels(episodes, episode_ids))
        quat_reference = self._canonicalize_orientations(normalizers)
        if self.config.relative_position:
            rows.act = self._make_action_positions_relative(rows.obs, rows.act)
        self.normalizers = normalizers if normalizers is not None else self._fit_normalizers(quat_reference)
        self._check_normalizers()
        self._index_normalized_samples(rows)
        no_aug = AugmentParams(crop_scale=(1.0, 1.0))
        self.augmenters = {m: ImageAugmenter(self.config.augment.get(m, no_aug)) for m in self.config.sensors}
        self._gen: torch.Generator | None = None
        self._gen_key = None

    # --- construction steps ---------------------------------------------------------
    def _read_episodes(self, episodes: Sequence, ids: list[int]) -> _SampleRows:
        """Read, align and preprocess every episode; stack their steps; index each sample's rows.

        Sets ``frames`` (uint8 image tensors per modality), ``raw_obs_ee_pose``, ``raw_action``
        and ``tick_times_s``; returns the rows of the stacked steps each sample reads.
        """
        cfg = self.config
        frames: dict[str, list[torch.Tensor]] = {m: [] for m in cfg.sensors}
        obs_low, act_low, obs_rows, act_rows, ep_col, step_col = [], [], [], [], [], []
        self.tick_times_s: list[np.ndarray] = []
        offset = 0
        for src, eid in zip(episodes, ids):
            al = self._align(src, eid)
            length = len(al)
            self.tick_times_s.append(al.tick_times_s)
            ee, act = self._read_poses(src, al.indices["proprio"])
            obs_low.append(ee)
            act_low.append(act)
            for m in cfg.sensors:
                raw = self._read_frames(src, m, al.indices[m])
                frames[m].append(torch.from_numpy(preprocess_frames(raw, cfg.image_specs[m])))
            obs_rows.append(offset + _edge_index(length, 1 - cfg.obs_horizon, cfg.obs_horizon))
            act_rows.append(offset + _edge_index(length, 1 - cfg.obs_horizon, cfg.pred_horizon))
            ep_col.append(np.full(length, eid))
            step_col.append(np.arange(length))
            offset += length
        self.frames: dict[str, torch.Tensor] = {m: torch.cat(v).contiguous() for m, v in frames.items()}
        self.raw_obs_ee_pose = np.concatenate(obs_low)
        self.raw_action = np.concatenate(act_low)
        return _SampleRows(
            np.concatenate(obs_rows), np.concatenate(act_rows), np.concatenate(ep_col), np.concatenate(step_col)
        )

    def _align(self, src, eid: int):
        """The episode's ticks at ``f_ds_hz`` (trimmed after the last contact if configured)."""
        cfg = self.config
        present = set(src.streams())
        missing = [s for s in cfg.streams if s not in present]
        if missing:
            raise ValueError(f"episode {eid}: stream {missing[0]!r} missing (has {sorted(present)})")
        al = align_episode(src, cfg.streams, cfg.f_ds_hz, cfg.rates_hz)
        if cfg.trim_after_contact_s is not None:
            al = _trim_after_contact(src, al, cfg.trim_after_contact_s, cfg.contact_force_n)
        if len(al) == 0:
            raise ValueError(f"episode {eid}: no tick at {cfg.f_ds_hz:g} Hz where every stream has a sample")
        return al

    def _read_poses(self, src, proprio_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Observed EE poses and actions (each (L, 7)) at the downsampled proprio samples."""
        ee = self._read_at(src, "proprio", "ee_pose", proprio_idx)
        if self.config.action_field == "ee_pose":
            return ee, ee
        return ee, self._read_at(src, "proprio", self.config.action_field, proprio_idx)

    def _canonicalize_orientations(self, normalizers: Normalizers | None) -> list[float] | None:
        """Flip every quaternion into one hemisphere; the reference used (None when off).

        The reference is the given normalisers' (a test set follows its train set), else the
        first observed orientation of this (train) data.
        """
        if not self.config.canonical_quaternions:
            return None
        quat_ref = normalizers.quat_reference if normalizers is not None else None
        if quat_ref is None:
            q0 = self.raw_obs_ee_pose[0, 3:7]
            quat_ref = (q0 / max(np.linalg.norm(q0), 1e-12)).tolist()
        self.raw_obs_ee_pose = canonicalize_quaternions(self.raw_obs_ee_pose, quat_ref)
        self.raw_action = canonicalize_quaternions(self.raw_action, quat_ref)
        return quat_ref

    def _make_action_positions_relative(self, obs_rows: np.ndarray, act_rows: np.ndarray) -> np.ndarray:
        """One (T_p, 7) action sequence per sample, positions minus the current EE position (m).

        Replaces ``raw_action`` by those sequences, stacked; returns their rows per sample.
        """
        seq = self.raw_action[act_rows].copy()
        seq[..., :3] -= self.raw_obs_ee_pose[obs_rows[:, -1], None, :3]
        self.raw_action = seq.reshape(-1, seq.shape[-1])
        return np.arange(len(self.raw_action)).reshape(seq.shape[:2])

    def _fit_normalizers(self, quat_reference: list[float] | None) -> Normalizers:
        """Min-max statistics of poses and actions, per-channel image statistics (configured ones win)."""
        stats = dict(self.config.image_stats or {})
        return Normalizers(
            lowdim={
                "obs.ee_pose": LowDimNormalizer.fit(self.raw_obs_ee_pose),
                "action": LowDimNormalizer.fit(self.raw_action),
            },
            images={
                m: ImageNormalizer(*stats[m]) if m in stats else ImageNormalizer.fit(self.frames[m])
                for m in self.config.sensors
            },
            quat_reference=quat_reference,
        )

    def _index_normalized_samples(self, rows: _SampleRows) -> None:
        """Normalised low-dim tensors and the per-sample row indices ``__getitems__`` gathers from."""
        lowdim = self.normalizers.lowdim
        self._obs_ee = torch.from_numpy(lowdim["obs.ee_pose"].normalize(self.raw_obs_ee_pose).astype(np.float32))
        self._act = torch.from_numpy(lowdim["action"].normalize(self.raw_action).astype(np.float32))
        self._obs_rows = torch.from_numpy(rows.obs).long()
        self._act_rows = torch.from_numpy(rows.act).long()
        self._episode = torch.from_numpy(rows.episode).long()
        self._step = torch.from_numpy(rows.step).long()
        self.episode_lengths = [len(t) for t in self.tick_times_s]

    def _read_frames(self, src, sensor: str, idx: np.ndarray) -> np.ndarray:
        """The recorded frames one sensor's observations see at the tick indices ``idx``: the frame
        at each, or the merge of the ``window_frames`` frames ending at it (fewer at the start)."""
        window = self.config.image_specs[sensor].window_frames
        if window == 1:
            return self._read_at(src, sensor, "frames", idx)
        from tactilab.robot.evetac_frames import merge_frames

        # (L, window) indices, oldest first, clipped at the first frame
        rows = np.maximum(np.asarray(idx)[:, None] - np.arange(window - 1, -1, -1)[None, :], 0)
        flat = self._read_at(src, sensor, "frames", rows.reshape(-1))
        frames = flat.reshape(rows.shape[0], window, *flat.shape[1:])
        return np.stack([merge_frames(f) for f in frames])  # a repeated first frame merges to itself

    @staticmethod
    def _read_at(src, stream: str, field: str, idx: np.ndarray) -> np.ndarray:
        """Samples at (possibly repeated) tick indices: read each distinct sample once, sorted."""
        uniq, inverse = np.unique(idx, return_inverse=True)
        return np.asarray(src.read(stream, field, uniq))[inverse]

    def _check_normalizers(self) -> None:
        n = self.normalizers
        for key in ("obs.ee_pose", "action"):
            if key not in n.lowdim:
                raise ValueError(f"normalizers: no low-dim normaliser for {key!r}")
        for m in self.config.sensors:
            if m not in n.images:
                raise ValueError(f"normalizers: no image normaliser for {m!r}")
            if n.images[m].channels != self.frames[m].shape[1]:
                raise ValueError(f"normalizers: {m} normaliser has {n.images[m].channels} channels")

    # --- train / eval -------------------------------------------------------------
    def train_mode(self, on: bool = True) -> "SequenceDataset":
        """Augment (True) or not (False, evaluation)."""
        self.train = bool(on)
        return self

    def eval_mode(self) -> "SequenceDataset":
        return self.train_mode(False)

    def generator(self) -> torch.Generator:
        """The augmentation generator of this process.

        Main process: seeded with ``seed``. DataLoader worker: seeded with the worker's seed
        (``get_worker_info().seed`` = ``torch.initial_seed()`` there, derived from the
        loader's generator), so workers draw different, reproducible augmentations.
        """
        info = get_worker_info()
        key = None if info is None else (info.id, info.seed)
        if self._gen is None or key != self._gen_key:
            self._gen = torch.Generator().manual_seed(self.seed if info is None else int(info.seed))
            self._gen_key = key
        return self._gen

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_gen"], state["_gen_key"] = None, None
        return state

    # --- samples ------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._episode.shape[0])

    def __getitems__(self, indices) -> dict[str, torch.Tensor]:
        """A batch (dict of tensors with a leading batch dimension) for a list of sample indices."""
        idx = torch.as_tensor(indices, dtype=torch.long).reshape(-1)
        if idx.numel() and (int(idx.min()) < -len(self) or int(idx.max()) >= len(self)):
            raise IndexError(f"sample index out of range for a dataset of {len(self)}")
        idx = idx % max(1, len(self))
        obs_rows = self._obs_rows[idx]
        gen = self.generator() if self.train else None
        batch: dict[str, torch.Tensor] = {}
        for m in self.config.sensors:
            aug = self.augmenters[m]
            aug.enabled = self.train
            batch[f"obs.{m}"] = aug.fetch(self.frames[m], obs_rows, gen, self.normalizers.images[m])
        batch["obs.ee_pose"] = self._obs_ee[obs_rows]
        if gen is not None and self.config.ee_pose_noise_m > 0:
            # In normalised units: min-max maps a metre to 1 / half_range.
            half = torch.as_tensor(self.normalizers.lowdim["obs.ee_pose"].half_range[:3], dtype=torch.float32)
            noise = torch.randn(*obs_rows.shape, 3, generator=gen) * (self.config.ee_pose_noise_m / half)
            batch["obs.ee_pose"] = batch["obs.ee_pose"].clone()
            batch["obs.ee_pose"][..., :3] += noise
        batch["action"] = self._act[self._act_rows[idx]]
        batch["episode_index"] = self._episode[idx]
        batch["step"] = self._step[idx]
        return batch

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([int(i)]).items()}


def _trim_after_contact(src, al, after_s: float, force_n: float):
    """``al`` cut ``after_s`` after the last proprio sample whose force exceeds ``force_n`` (unchanged without contact)."""
    from tactilab.policy.data.downsample import Alignment

    wrench = np.asarray(src.read("proprio", "wrench", None))
    t = np.asarray(src.timestamps("proprio"))
    touching = np.flatnonzero(np.linalg.norm(wrench[:, :3], axis=1) > force_n)
    if not len(touching):
        return al
    keep = al.tick_times_s <= t[touching[-1]] + after_s
    return Alignment(al.f_ds_hz, al.tick_times_s[keep], {k: v[keep] for k, v in al.indices.items()})


def collate_batch(data):
    """``collate_fn`` for :class:`SequenceDataset`: passes a ``__getitems__`` batch through,
    stacks a list of single samples (e.g. from a custom sampler without ``__getitems__``)."""
    if isinstance(data, Mapping):
        return data
    return {k: torch.stack([d[k] for d in data]) for k in data[0]}


def make_loader(
    dataset: SequenceDataset,
    batch_size: int = 64,
    shuffle: bool = True,
    num_workers: int = 0,
    seed: int = 0,
    drop_last: bool = False,
    **kwargs,
) -> DataLoader:
    """A ``DataLoader`` that fetches whole batches through ``__getitems__`` (seeded shuffling)."""
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        num_workers=num_workers,
        collate_fn=collate_batch,
        generator=torch.Generator().manual_seed(int(seed)),
        drop_last=drop_last,
        persistent_workers=kwargs.pop("persistent_workers", num_workers > 0),
        **kwargs,
    )
