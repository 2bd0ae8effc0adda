"""Real-time inference of an exported diffusion policy through onnxruntime — no torch.

An export folder (:func:`tactilab.policy.export.export_policy`) holds one ONNX graph per
image modality (``encoder_<sensor>.onnx``: normalised (N, C, H, W) → (N, latent)), the
condition graph (``condition.onnx``: the T_o latents of every modality + the normalised
EE poses → the cached cross-attention keys / values of the observation tokens,
``memory_obs`` (B, L, 2, H, T_o, d_head)), the per-step denoiser (``denoiser.onnx``: noisy
actions, train step, ``memory_obs`` → predicted noise; the time token's keys / values
are a table inside it), ``normalizers.json``, ``scheduler.json`` (the step coefficients
of every exported sampler) and ``manifest.json``.

One inference (:meth:`OnnxPolicy.infer`):

1. the observation FIFO of T_o steps (:meth:`OnnxPolicy.observe`: raw frames are
   preprocessed with the training :class:`~tactilab.policy.data.preprocess.ImageSpec` s and
   normalised, eq. 4.6; the pose gets the training quaternion hemisphere and min-max
   normalisation, eq. 4.5; the first call fills the FIFO by repetition, later calls shift);
2. encoders: only FIFO entries that have no latent yet are encoded (a frame's latent does
   not depend on the other frames — GroupNorm is per sample — so with ``cache_latents``
   each inference encodes the one new frame per modality; the padded first FIFO is one
   frame encoded once); ``cache_latents=False`` encodes all T_o frames every time;
3. the condition graph once; the denoiser once per sampler step, the sampler update in
   numpy from the exported coefficients (same formulas as
   :mod:`tactilab.policy.model.schedulers`);
4. denormalise (eq. 4.8), keep the T_a actions from the current step (chunk index
   T_o − 1 on), renormalise the quaternions.

Only the sensors of the policy are read from an observation dict. onnxruntime sessions run
with ``session.intra_op.allow_spinning = 0`` (several sessions share 2 cores; spinning
threads would steal them from each other) and ``intra_op_num_threads`` from the
``threads`` budget (the condition / denoiser of a small model get 1, see
:data:`SMALL_DENOISER_WEIGHTS`); the condition / denoiser sessions have their batch fixed
to 1 so that onnxruntime folds the shape arithmetic.
"""

from __future__ import annotations

import functools
import json
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from tactilab.policy.runtime.draws import MAX_CHUNK_SAMPLES, checked_chunk_samples, checked_draws
from tactilab.policy.runtime.normalize import ImageNorm, LowDimNorm, canonicalize_quaternion, image_spec_from_dict
from tactilab.policy.runtime.parallel_draws import DrawGroups, checked_draw_threads, predraw_step_noise
from tactilab.policy.runtime.samplers import sample_chunk, step_coefficient_row
from tactilab.policy.runtime.sessions import PRECISIONS, load_manifest, resolve_providers, session_options, thread_plan

__all__ = [
    "OnnxPolicy",
    "InferenceResult",
    "step_coefficient_row",
    "load_manifest",
    "MAX_CHUNK_SAMPLES",
    "checked_chunk_samples",
]


@dataclass
class InferenceResult:
    """One chunk.

    ``actions``: (T_a, 7) EE poses [x, y, z, qx, qy, qz, qw] (m, unit quaternion), the
    denormalised chunk from the current step on; ``actions_normalized``: the whole
    normalised chunk (T_p, 7) the sampler produced; ``latents``: sensor → (T_o, latent)
    encoder outputs of the FIFO (oldest first); ``timing_ms``: ``observe`` (the last
    :meth:`OnnxPolicy.observe`), ``encode``, ``condition``, ``denoise`` (all steps) and
    ``total`` (observe + infer); ``sampler``: the sampler key (e.g. ``"ddim-10"``);
    ``encoded_frames``: frames the encoders ran on in this inference.
    """

    actions: np.ndarray
    actions_normalized: np.ndarray
    latents: dict[str, np.ndarray]
    timing_ms: dict[str, float]
    sampler: str
    steps: int
    encoded_frames: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class _Entry:
    """One FIFO step: normalised frames, normalised pose, latents once encoded."""

    __slots__ = ("frames", "pose", "latents")

    def __init__(self, frames: dict[str, np.ndarray], pose: np.ndarray):
        self.frames = frames
        self.pose = pose
        self.latents: dict[str, np.ndarray] = {}


class OnnxPolicy:
    """An exported policy on onnxruntime (no torch). Not thread-safe: one caller at a time.

    ``export_dir``: folder written by ``export_policy``; ``providers``: None (CPU), "cuda",
    "auto" or an onnxruntime provider list; ``threads``: intra-op thread budget per session
    (an int: the encoders use it, the condition / denoiser of a small model 1 — see
    :data:`SMALL_DENOISER_WEIGHTS`; or ``{"encoder": n, "condition": n, "denoiser": n}``);
    ``precision``: "fp32", "fp16" (GPU providers) or "int8" (dynamic quantisation, CPU) —
    the variant must have been exported; ``sampler``: default sampler key (the preset's);
    ``cache_latents``: encode each frame once (see the module docstring); ``batch``: the
    batch size of the condition / denoiser sessions (1: :meth:`infer`; fixed sizes let
    onnxruntime fold the shape arithmetic), None for any batch (:meth:`sample_normalized`);
    ``chunk_samples``: chunks :meth:`infer` draws from one condition (one batched sampler run, the
    denoiser's batch is ``batch`` × this) and averages into the chunk it returns (1: one draw, thesis).
    Why average: the trials' weak strikes come from where a single draw puts the press, and the mean
    of several draws estimates the demonstrations' conditional mean with less sampling noise
    (docs/results.md, "Several draws per inference"). ``noise_scale``: the sampler starts from
    ``noise_scale``·N(0, I) and a stochastic sampler's step noise is scaled alike (1: the trained
    prior; 0 with a deterministic sampler — DDIM, flow — runs the ODE from the prior's centre: one
    deterministic chunk per observation at one draw's cost; see :mod:`~tactilab.policy.runtime.draws`).
    ``draw_threads``: with ``chunk_samples`` > 1, sample the draws in this many groups at once, each on
    its own denoiser session and thread (:mod:`~tactilab.policy.runtime.parallel_draws`; 1: one
    batched run). The same chunk to float rounding; faster where cores are free for it.
    """

    def __init__(
        self,
        export_dir: str | Path,
        providers=None,
        threads: int = 2,
        precision: str = "fp32",
        sampler: str | None = None,
        cache_latents: bool = True,
        batch: int | None = 1,
        chunk_samples: int = 1,
        noise_scale: float = 1.0,
        draw_threads: int = 1,
    ):
        self.export_dir = Path(export_dir)
        self.manifest = m = load_manifest(self.export_dir)
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        files = m["files"].get(precision)
        if files is None:
            raise ValueError(f"{export_dir}: no {precision} models exported (have {sorted(m['files'])})")
        self.precision = precision
        self.sensors: tuple[str, ...] = tuple(m["sensors"])
        h = m["horizons"]
        self.obs_horizon, self.pred_horizon, self.action_horizon = int(h["obs"]), int(h["pred"]), int(h["action"])
        self.action_start = int(h.get("action_start", self.obs_horizon - 1))
        self.action_dim = int(m.get("action_dim", 7))
        self.f_ds_hz = float(m.get("f_ds_hz", 10.0))
        self.relative_position = m.get("action_frame", "absolute") == "relative_position"
        self._last_position = np.zeros(3)
        self.providers = resolve_providers(providers)
        self.threads = thread_plan(threads, m)
        self.cache_latents = bool(cache_latents)

        self.batch = None if batch is None else int(batch)
        self.chunk_samples, self.noise_scale = checked_draws(chunk_samples, noise_scale)
        self.draw_threads = checked_draw_threads(draw_threads)

        self._open_sessions(files)
        io = m["io"]
        self._enc_in = io["encoder"]["input"]
        self._enc_out = io["encoder"]["output"]
        self._cond_inputs = io["condition"]["inputs"]  # sensor → name, plus "ee_pose"
        self._cond_out = io["condition"]["output"]
        self._den_in = io["denoiser"]["inputs"]  # noisy, timestep, memory
        self._den_out = io["denoiser"]["output"]

        norms = json.loads((self.export_dir / m["normalizers"]).read_text())
        self._img_norm = {s: ImageNorm(norms["images"][s]) for s in self.sensors}
        self._pose_norm = LowDimNorm(norms["lowdim"]["obs.ee_pose"])
        self._action_norm = LowDimNorm(norms["lowdim"]["action"])
        self.quat_reference = norms.get("quat_reference")
        self.image_specs = {s: image_spec_from_dict(s, m["image_specs"][s]) for s in self.sensors}
        self.frame_windows = {s: spec.window_frames for s, spec in self.image_specs.items()}
        """Sensor → recorded frames merged into one observation (the trial loops observe through
        :func:`~tactilab.robot.frame_window.observation_sources` with these)."""

        sched = json.loads((self.export_dir / m["scheduler"]).read_text())
        self.clip_sample = bool(sched["clip_sample"])
        self.samplers: dict[str, dict] = sched["samplers"]
        self.default_sampler = sampler or sched["default"]
        if self.default_sampler not in self.samplers:
            raise ValueError(f"sampler {self.default_sampler!r} not exported (have {sorted(self.samplers)})")

        from tactilab.policy.data.preprocess import preprocess_frames

        self._preprocess = preprocess_frames
        self._fifo: deque[_Entry] = deque(maxlen=self.obs_horizon)
        self._last_observe_ms = 0.0
        self.encoder_calls = 0

    def _open_sessions(self, files: Mapping) -> None:
        """The encoder, condition and denoiser sessions of ``files`` (one precision's models), and the
        parallel draws' denoisers when ``draw_threads`` > 1."""
        import onnxruntime as ort

        def session(name: str, part: str, draws: int | None = None):
            so = session_options(self.threads[part])
            if self.batch is not None and part != "encoder":
                # a fixed batch makes every shape static: ORT folds the shape arithmetic (~10 % per step)
                rows = self.chunk_samples if draws is None else draws
                so.add_free_dimension_override_by_name("batch", self.batch * (rows if part == "denoiser" else 1))
            return ort.InferenceSession(str(self.export_dir / name), so, providers=self.providers)

        self.encoders = {s: session(files["encoders"][s], "encoder") for s in self.sensors}
        self.condition_session = session(files["condition"], "condition")
        self._draw_groups = (
            DrawGroups(lambda rows: session(files["denoiser"], "denoiser", rows), self.chunk_samples, self.draw_threads)
            if self.draw_threads > 1 and self.chunk_samples > 1 and self.batch is not None
            else None
        )
        self._open_denoiser = lambda: session(files["denoiser"], "denoiser")
        # with the draws in groups, infer() runs only the groups' sessions: the full-batch one waits for a caller
        self._denoiser_session = self._open_denoiser() if self._draw_groups is None else None
        self.providers = list(self.condition_session.get_providers())  # what onnxruntime actually uses

    @property
    def denoiser_session(self):
        """The denoiser at the full draw batch (:meth:`run_sampler`'s default session), opened on first use
        when the draws run in groups."""
        if self._denoiser_session is None:
            self._denoiser_session = self._open_denoiser()
        return self._denoiser_session

    # --- observation FIFO ---------------------------------------------------------
    def reset(self) -> None:
        """Forget the observation history (the next :meth:`observe` pads again)."""
        self._fifo.clear()
        self._last_observe_ms = 0.0

    @property
    def fifo_len(self) -> int:
        return len(self._fifo)

    def _frame(self, obs: Mapping, sensor: str) -> np.ndarray:
        try:
            raw = obs[sensor]
        except KeyError:
            raise KeyError(f"observation has no {sensor!r} frame (policy sensors {self.sensors})") from None
        raw = getattr(raw, "data", raw)  # a SensorFrame passes its data
        spec = self.image_specs[sensor]
        raw = np.asarray(raw)
        u8 = self._preprocess(raw[None], spec)[0]  # (C, h, w) uint8, the training preprocessing
        return self._img_norm[sensor](u8)

    def normalize_pose(self, ee_pose) -> np.ndarray:
        """(…, 7) raw EE pose → normalised float32 (training quaternion hemisphere, eq. 4.5)."""
        pose = np.asarray(ee_pose, dtype=np.float64)
        if pose.shape[-1] != 7:
            raise ValueError(f"ee_pose: expected (7,), got {pose.shape}")
        if self.quat_reference is not None:
            pose = canonicalize_quaternion(pose, self.quat_reference)
        return self._pose_norm.normalize(pose).astype(np.float32)

    def observe(self, obs: Mapping) -> None:
        """Push one observation: ``{sensor: raw frame (as recorded, uint8), "ee_pose": (7,)}``.

        Reads only ``ee_pose`` and the policy's sensors (other keys may be absent). The first
        call after construction / :meth:`reset` fills all T_o slots with it; later calls
        shift the oldest out.
        """
        t0 = time.perf_counter()
        try:
            pose = obs["ee_pose"]
        except KeyError:
            raise KeyError("observation has no 'ee_pose'") from None
        raw_pose = np.asarray(getattr(pose, "ee_pose", pose), dtype=np.float64).reshape(7)
        self._last_position = raw_pose[:3].copy()
        pose = self.normalize_pose(raw_pose)
        entry = _Entry({s: self._frame(obs, s) for s in self.sensors}, pose)
        if not self._fifo:
            self._fifo.extend([entry] * self.obs_horizon)  # padding by repetition (one object)
        else:
            self._fifo.append(entry)
        self._last_observe_ms = (time.perf_counter() - t0) * 1e3

    def fifo_inputs(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The encoder inputs ``{sensor: (T_o, C, H, W)}`` and poses (T_o, 7) of the FIFO, oldest first."""
        if not self._fifo:
            raise RuntimeError("no observation yet: call observe() first")
        frames = {s: np.stack([e.frames[s] for e in self._fifo]) for s in self.sensors}
        return frames, np.stack([e.pose for e in self._fifo])

    # --- graphs ---------------------------------------------------------------------
    def encode(self, sensor: str, images: np.ndarray) -> np.ndarray:
        """(N, C, H, W) normalised float32 → (N, latent) through the sensor's encoder graph."""
        self.encoder_calls += 1
        return self.encoders[sensor].run([self._enc_out], {self._enc_in: np.ascontiguousarray(images, np.float32)})[0]

    def condition(self, latents: Mapping[str, np.ndarray], ee_pose: np.ndarray) -> np.ndarray:
        """(B, T_o, latent) per sensor + (B, T_o, 7) normalised poses → ``memory_obs``."""
        feeds = {self._cond_inputs[s]: np.ascontiguousarray(latents[s], np.float32) for s in self.sensors}
        feeds[self._cond_inputs["ee_pose"]] = np.ascontiguousarray(ee_pose, np.float32)
        return self.condition_session.run([self._cond_out], feeds)[0]

    def denoise(self, noisy: np.ndarray, timestep: int, memory: np.ndarray, session=None) -> np.ndarray:
        """One ε prediction (B, T_p, 7) at train step ``timestep`` (on ``session``, default the policy's denoiser)."""
        B = noisy.shape[0]
        feeds = {
            self._den_in["noisy"]: noisy,
            self._den_in["timestep"]: np.full((B,), int(timestep), dtype=np.int64),
            self._den_in["memory"]: memory,
        }
        return (session or self.denoiser_session).run([self._den_out], feeds)[0]

    def sampler_table(self, sampler: str | tuple | None = None) -> tuple[str, dict]:
        """``(key, table)`` of an exported sampler: None (default), "ddim-10", ("ddpm", 30)."""
        if sampler is None:
            key = self.default_sampler
        elif isinstance(sampler, (tuple, list)):
            key = f"{sampler[0]}-{int(sampler[1])}"
        else:
            key = str(sampler)
        try:
            return key, self.samplers[key]
        except KeyError:
            raise ValueError(f"sampler {key!r} not exported (have {sorted(self.samplers)})") from None

    def run_sampler(
        self,
        memory: np.ndarray,
        sampler: str | tuple | None = None,
        noise: np.ndarray | None = None,
        step_noise: np.ndarray | None = None,
        rng: np.random.Generator | int | None = None,
        session=None,
    ) -> tuple[np.ndarray, str, int]:
        """Normalised chunk (B, T_p, 7) from ``memory_obs``: x from ``noise`` (B, T_p, 7) or
        ``noise_scale``·N(0, I) drawn from ``rng``; stochastic steps (DDPM, DDIM η > 0) use
        ``step_noise`` (K, B, T_p, 7) row i at step i, or ``noise_scale``·N(0, I) from ``rng``;
        ``session``: the denoiser session to run (default the policy's)."""
        key, table, shape, gen = self._sampling_setup(memory, sampler, rng)
        x = self._draw(gen(), shape) if noise is None else np.asarray(noise, np.float32).reshape(shape)

        def noise_of_step(i: int) -> np.ndarray:
            return self._draw(gen(), shape) if step_noise is None else np.asarray(step_noise[i], np.float32).reshape(shape)

        chunk = sample_chunk(lambda xt, t: self.denoise(xt, t, memory, session), table, x, self.clip_sample, noise_of_step)
        return chunk, key, len(table["coefficients"])

    def _sampling_setup(self, memory: np.ndarray, sampler, rng) -> tuple[str, dict, tuple, Callable[[], np.random.Generator]]:
        """What every sampler run starts from: the sampler's key and table, the chunk shape of ``memory``'s
        batch, and a getter of the noise generator of ``rng`` (a Generator, a seed or None).

        The generator is built on first use: a run whose noise is given (each group of parallel draws)
        needs none, and seeding one from the OS (``rng=None``) costs 0.14 ms here, a tenth of a
        denoiser step."""
        key, table = self.sampler_table(sampler)
        shape = (memory.shape[0], self.pred_horizon, self.action_dim)
        generator = functools.cache(lambda: rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng))
        return key, table, shape, generator

    def _draw(self, gen: np.random.Generator, shape: tuple) -> np.ndarray:
        if self.noise_scale == 0.0:
            return np.zeros(shape, np.float32)
        z = gen.standard_normal(shape, dtype=np.float32)
        return z if self.noise_scale == 1.0 else (z * np.float32(self.noise_scale))

    def sample_normalized(
        self,
        images: Mapping[str, np.ndarray],
        ee_pose: np.ndarray,
        sampler: str | tuple | None = None,
        noise: np.ndarray | None = None,
        step_noise: np.ndarray | None = None,
        rng=None,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Batch path without the FIFO: ``{sensor: (B, T_o, C, H, W)}`` normalised images and
        (B, T_o, 7) normalised poses → ((B, T_p, 7) normalised chunk, latents (B, T_o, latent))."""
        latents = {}
        for s in self.sensors:
            x = np.asarray(images[s], np.float32)
            B, T = x.shape[:2]
            latents[s] = self.encode(s, x.reshape(B * T, *x.shape[2:])).reshape(B, T, -1)
        memory = self.condition(latents, ee_pose)
        chunk, _, _ = self.run_sampler(memory, sampler, noise, step_noise, rng)
        return chunk, latents

    # --- one inference ----------------------------------------------------------------
    def postprocess(self, chunk_normalized: np.ndarray) -> np.ndarray:
        """(T_p, 7) normalised chunk → (T_a, 7) EE poses: denormalise (eq. 4.8), keep T_a
        actions from the current step, add the current position back if the policy learned
        relative positions, unit quaternions."""
        a = self._action_norm.unnormalize(chunk_normalized)
        a = a[self.action_start : self.action_start + self.action_horizon].copy()
        if self.relative_position:
            a[:, :3] += self._last_position
        n = np.linalg.norm(a[:, 3:7], axis=1, keepdims=True)
        a[:, 3:7] /= np.maximum(n, 1e-12)
        return a

    def infer(
        self,
        rng: np.random.Generator | int | None = None,
        noise: np.ndarray | None = None,
        step_noise: np.ndarray | None = None,
        sampler: str | tuple | None = None,
    ) -> InferenceResult:
        """One action chunk for the current FIFO (see the module docstring).

        ``noise``: initial x (T_p, 7), or (S, T_p, 7) with S = ``chunk_samples`` (else
        ``noise_scale``·N(0, I) from ``rng``: a Generator, a seed or None); ``step_noise``: (K, T_p, 7) or (K, S, T_p, 7) per-step
        noise of a stochastic sampler; ``sampler``: an exported sampler key (default: the preset's).
        With ``chunk_samples`` S > 1 the S draws are averaged (normalised space) into one chunk.
        """
        if not self._fifo:
            raise RuntimeError("no observation yet: call observe() first")
        t0 = time.perf_counter()
        fifo = list(self._fifo)
        encoded = 0
        latents: dict[str, np.ndarray] = {}
        for s in self.sensors:
            if self.cache_latents:
                todo, seen = [], set()
                for e in fifo:
                    if s not in e.latents and id(e) not in seen:
                        todo.append(e)
                        seen.add(id(e))
                if todo:
                    out = self.encode(s, np.stack([e.frames[s] for e in todo]))
                    for e, lat in zip(todo, out):
                        e.latents[s] = lat
                    encoded += len(todo)
                latents[s] = np.stack([e.latents[s] for e in fifo])
            else:
                latents[s] = self.encode(s, np.stack([e.frames[s] for e in fifo]))
                encoded += len(fifo)
        t1 = time.perf_counter()
        pose = np.stack([e.pose for e in fifo])[None]
        memory = self.condition({s: v[None] for s, v in latents.items()}, pose)
        t2 = time.perf_counter()
        draws = self.chunk_samples
        if draws > 1:
            memory = np.repeat(memory, draws, axis=0)
        if noise is not None:
            noise = np.asarray(noise, np.float32).reshape(draws, self.pred_horizon, self.action_dim)
        if step_noise is not None:
            step_noise = np.asarray(step_noise, np.float32).reshape(-1, draws, self.pred_horizon, self.action_dim)
        if self._draw_groups is not None:
            chunk, key, steps = self._run_parallel_draws(memory, sampler, noise, step_noise, rng)
        else:
            chunk, key, steps = self.run_sampler(memory, sampler, noise, step_noise, rng)
        if draws > 1:
            chunk = chunk.mean(axis=0, keepdims=True)
        t3 = time.perf_counter()
        actions = self.postprocess(chunk[0])
        t4 = time.perf_counter()
        infer_ms = (t4 - t0) * 1e3
        timing = {
            "observe": self._last_observe_ms,
            "encode": (t1 - t0) * 1e3,
            "condition": (t2 - t1) * 1e3,
            "denoise": (t3 - t2) * 1e3,
            "total": self._last_observe_ms + infer_ms,
        }
        return InferenceResult(actions, chunk[0], latents, timing, key, steps, encoded)

    def _run_parallel_draws(self, memory, sampler, noise, step_noise, rng) -> tuple[np.ndarray, str, int]:
        """:meth:`run_sampler` over the draw groups at once, the noise drawn up front as the batched run draws it."""
        key, table, shape, gen = self._sampling_setup(memory, sampler, rng)
        coeffs = table["coefficients"]
        sigmas = [float(c.get("sigma", 0.0)) for c in coeffs]
        if noise is None:
            noise = self._draw(gen(), shape)
        if step_noise is None:
            step_noise = predraw_step_noise(lambda sh: self._draw(gen(), sh), shape, sigmas)

        def run_group(session, rows: slice) -> np.ndarray:
            part_steps = None if step_noise is None else step_noise[:, rows]
            return self.run_sampler(memory[rows], key, noise[rows], part_steps, session=session)[0]

        return self._draw_groups.run(run_group), key, len(coeffs)

    def close(self) -> None:
        """Stop the parallel draws' worker threads (nothing else holds resources beyond the sessions)."""
        if self._draw_groups is not None:
            self._draw_groups.close()

    def __repr__(self) -> str:  # pragma: no cover - cosmetic
        return (
            f"OnnxPolicy({str(self.export_dir)!r}, sensors={self.sensors}, preset={self.manifest['preset']['name']!r}, "
            f"sampler={self.default_sampler!r}, precision={self.precision!r}, providers={self.providers})"
        )
