"""Simulated Evetac: an event camera watching a dotted gel membrane.

The membrane is bright with a grid of blurred dark dots. Each 10 ms window the
dots are displaced by a smooth field — contact load localised around the match
on this (mirrored) pad, vibration while the tip slides or the tip force changes,
a small inertial shake — and the image is warped accordingly. Events follow the ESIM/v2e model: per
pixel the log intensity is compared with a reference; every crossing of the
contrast threshold C emits an event (timestamps interpolated between rendered
sub-steps, at most one per refractory period) and moves the reference by C.
Shot-noise events fire at random pixels.

What it carries, as the thesis attributes to the Evetac: contact onset and
sliding strongly; the static match pose not at all (constant loads give a
constant image, hence only noise events).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tactilab.robot.sim.sensor_scene import GraspGeometry, SensorScene
from tactilab.robot.sim.sensors.gelsight import near_band_weight, pad_pixel_grid_m, pad_view_center_z_m

_ROUGHNESS = 0.6
"""Spatially random part of the sliding vibration relative to the common jolt."""

EVENT_DTYPE = np.dtype([("t", "<f8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])
"""Raw Evetac events: time (s), pixel column, pixel row, polarity ±1."""


@dataclass(frozen=True)
class EvetacConfig:
    """Parameters of the simulated Evetac (assumptions unless stated)."""

    rate_hz: float = 100.0
    """Thesis §2: events accumulated over 10 ms windows."""
    height_px: int = 120
    width_px: int = 160
    view_center_z_m: float | None = None
    """EE z at the image centre row (m); None: bottom border at the pad edge, as the GelSight."""
    substeps: int = 2
    """Images rendered per window; crossing times are interpolated between them."""

    # --- membrane image ----------------------------------------------------
    dot_rows: int = 7
    dot_cols: int = 9
    """Evetac: a 7 x 9 dot grid."""
    dot_radius_px: float = 4.0
    """Dot radius (px, ~1 mm). Assumption, from the look of Evetac frames."""
    dot_edge_blur_px: float = 1.8
    """Gaussian blur of the dot edges (px): keeps log-intensity slopes gentle, avoiding event storms."""
    membrane_intensity: float = 0.85
    dot_intensity: float = 0.12
    """Relative brightness of membrane and dot centres (0..1)."""
    log_offset: float = 0.02
    """Added before the log (relative intensity), as in v2e, so dark pixels are not infinitely sensitive."""

    # --- event pixel -------------------------------------------------------
    contrast_threshold: float = 0.2
    """Log-intensity step per event (ESIM/v2e typical)."""
    contrast_threshold_sigma: float = 0.02
    """Pixel-to-pixel spread of the threshold (fixed pattern)."""
    refractory_s: float = 0.5e-3
    """Minimum time between two events of one pixel (s), applied as a cap on the events per pixel
    and sub-step; the reference then lags and the pixel keeps firing in the next sub-step."""
    noise_rate_hz_per_px: float = 0.2
    """Background-activity (shot noise) events per pixel per second; the sensor is binned to 160 x 120."""

    # --- membrane motion ---------------------------------------------------
    contact_spread_m: float = 4e-3
    """Gaussian radius of the displaced region around the match imprint band (m): ~ gel thickness."""
    normal_gain_px_per_n: float = 0.9
    """Outward dot displacement one spread radius from the match per N of pad normal load (px/N):
    the pressed gel bulges sideways. Assumption: ~2 px at 2 N, a clear onset."""
    shear_gain_px_per_n: float = 1.5
    """Dot displacement at the match per N of pad shear (px/N). Assumption: the Evetac gel is
    softer than the GelSight's, so the same shear moves it more."""
    vibration_gain_px_per_n_m_per_s: float = 3.5
    """RMS dot displacement at the match per (tip normal force N x sliding speed m/s) (px): stick-slip
    scales with the friction power. Assumption: ~1.4 px at 2 N and 0.2 m/s."""
    transient_gain_px_per_n_per_s: float = 0.05
    """RMS dot vibration per N/s of change of the tip normal force (px): an impact or a change of
    pressure rings the match and the gel, so even a gentle contact onset is a burst of events.
    Assumption: ~0.5 px at 10 N/s (1 N in 0.1 s)."""
    vibration_max_px: float = 1.5
    """Cap on the RMS vibration (px): the gel's motion saturates, and the event model needs motion of
    about a pixel per sub-step at most."""
    inertial_gain_px_per_m_per_s2: float = 0.02
    """Membrane sag at the pad centre per m/s^2 of in-plane EE acceleration (px): a light gel."""
    coarse_cell_px: int = 8
    """The displacement field is smooth: computed on cells of this size, then upsampled."""


class SimEvetac:
    """Stateful event-sensor renderer; call :meth:`render` once per window, in time order."""

    def __init__(self, config: EvetacConfig, grasp: GraspGeometry, rng: np.random.Generator) -> None:
        self.config = config
        self.grasp = grasp
        self.rng = rng
        h, w = config.height_px, config.width_px
        self.window_s = 1.0 / config.rate_hz
        self._m_per_px = grasp.pad_fov_height_m / h
        self.log_image = np.log(self._make_membrane() + np.float32(config.log_offset)).astype(np.float32)
        """Undisplaced log intensity of the membrane (float32 H x W)."""
        self._grid_uv = cv2.merge(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)))
        coarse = (max(w // config.coarse_cell_px, 2), max(h // config.coarse_cell_px, 2))
        # This pad sees the match mirrored in u: its columns run along EE -x.
        x_m, z_m = pad_pixel_grid_m(grasp, h, w, pad_view_center_z_m(config.view_center_z_m, grasp), mirror_u=True)
        self._coarse_x = cv2.resize(x_m, coarse, interpolation=cv2.INTER_AREA).astype(np.float64)
        self._coarse_z = cv2.resize(z_m, coarse, interpolation=cv2.INTER_AREA).astype(np.float64)
        # The gel is held at its rim, so it sags most in the middle under acceleration.
        cu = np.sin(np.pi * (np.arange(coarse[0]) + 0.5) / coarse[0])
        cv = np.sin(np.pi * (np.arange(coarse[1]) + 0.5) / coarse[1])
        self._dome = np.outer(cv, cu)
        threshold = rng.normal(config.contrast_threshold, config.contrast_threshold_sigma, (h, w))
        self._threshold = np.maximum(threshold, 0.5 * config.contrast_threshold).astype(np.float32)
        self._inv_threshold = (1.0 / self._threshold).astype(np.float32)
        self._max_events_per_substep = max(int(self.window_s / config.substeps / config.refractory_s), 1)
        self._frame = np.empty(h * w, np.uint8)
        self._last_signal_t = np.empty(h * w)
        self.reset()

    def _make_membrane(self) -> np.ndarray:
        """Bright membrane with blurred dark dots, relative intensity float32 (H, W)."""
        cfg = self.config
        h, w = cfg.height_px, cfg.width_px
        ink = np.zeros((h, w), np.float32)
        sub = 16  # 4 fixed-point bits: sub-pixel dot centres
        for r in range(cfg.dot_rows):
            for c in range(cfg.dot_cols):
                cu, cv = (c + 0.5) * w / cfg.dot_cols - 0.5, (r + 0.5) * h / cfg.dot_rows - 0.5
                cv2.circle(ink, (round(cu * sub), round(cv * sub)), round(cfg.dot_radius_px * sub), 1.0, -1, cv2.LINE_AA, 4)
        ink = cv2.GaussianBlur(ink, (0, 0), cfg.dot_edge_blur_px)
        return (cfg.membrane_intensity + (cfg.dot_intensity - cfg.membrane_intensity) * ink).astype(np.float32)

    def reset(self, scene: SensorScene | None = None) -> None:
        """Re-initialise the per-pixel reference: to the rest membrane, or to ``scene``'s loaded membrane."""
        self._last_field = None if scene is None else self._load_field(scene)
        self._last_tip_force_n = 0.0 if scene is None else float(scene.tip_normal_force_n)
        self._last_log_field = self._last_field
        self._last_log = self._warp(self._last_field)
        self._reference = self._last_log.copy()
        self._backlog = False

    # ------------------------------------------------------------------ model
    def _load_field(self, scene: SensorScene, contact: tuple | None = None) -> np.ndarray | None:
        """Quasi-static dot displacement (coarse, px, float64 (h, w, 2)) from contact load and acceleration."""
        cfg = self.config
        normal = max(float(scene.pad_normal_load_n), 0.0)
        shear_u, shear_v = (float(s) for s in scene.pad_shear_n)
        accel = scene.ee_accel_m_per_s2
        field = None
        if normal > 1e-4 or abs(shear_u) + abs(shear_v) > 1e-4:
            weight, du, dv, sigma = contact or self._contact_weight(scene)
            # Mirrored pad: the u axis (and the u shear) flips.
            field = np.empty(weight.shape + (2,))
            spread = normal * cfg.normal_gain_px_per_n * np.exp(0.5) / sigma
            field[..., 0] = weight * (spread * du - cfg.shear_gain_px_per_n * shear_u)
            field[..., 1] = weight * (spread * dv + cfg.shear_gain_px_per_n * shear_v)
        ax, az = float(accel[0]), float(accel[2])
        if abs(ax) + abs(az) > 1e-6:
            # The gel lags the hand: it sags against the acceleration.
            sag = np.empty(self._dome.shape + (2,))
            sag[..., 0] = self._dome * (cfg.inertial_gain_px_per_m_per_s2 * ax)
            sag[..., 1] = self._dome * (-cfg.inertial_gain_px_per_m_per_s2 * az)
            field = sag if field is None else field + sag
        return field

    def _contact_weight(self, scene: SensorScene) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Weight around the imprint band and the pixel offsets (du, dv) from it, on the coarse grid."""
        sigma_m = self.config.contact_spread_m
        weight, dx, dz = near_band_weight(
            self._coarse_x, self._coarse_z, self.grasp, float(scene.match_angle_rad), float(scene.match_coverage_m), sigma_m
        )
        # Pixel offsets: u runs along -x on this pad.
        return weight, -dx / self._m_per_px, dz / self._m_per_px, sigma_m / self._m_per_px

    def _vibration_amplitude_px(self, scene: SensorScene) -> float:
        """RMS vibration at the match this window (px): stick-slip while sliding plus force transients."""
        cfg = self.config
        tip_force = float(scene.tip_normal_force_n)
        sliding = cfg.vibration_gain_px_per_n_m_per_s * abs(tip_force) * abs(float(scene.sliding_speed_m_per_s))
        transient = cfg.transient_gain_px_per_n_per_s * abs(tip_force - self._last_tip_force_n) / self.window_s
        return min(sliding + transient, cfg.vibration_max_px)

    def _vibration_field(self, scene: SensorScene, amplitude: float, contact: tuple | None) -> np.ndarray | None:
        """Random displacement of one sub-step (coarse, px) with RMS ``amplitude`` at the match, or None."""
        if amplitude < 1e-4:
            return None
        weight = (contact or self._contact_weight(scene))[0]
        # Random phase each sub-step: a common jolt of fixed size in a random direction plus a rough
        # component, both around the contact, scaled so the RMS magnitude at the band is ``amplitude``.
        phase = self.rng.uniform(0.0, 2.0 * np.pi)
        jolt = np.array([np.cos(phase), np.sin(phase)])
        rough = self.rng.normal(0.0, _ROUGHNESS, weight.shape + (2,))
        return (amplitude / np.sqrt(1.0 + 2.0 * _ROUGHNESS**2)) * weight[..., None] * (jolt + rough)

    def _warp(self, coarse_field: np.ndarray | None) -> np.ndarray:
        """Log image with the dots moved by the (coarse) displacement field."""
        if coarse_field is None:
            return self.log_image
        cfg = self.config
        field = cv2.resize(coarse_field.astype(np.float32), (cfg.width_px, cfg.height_px), interpolation=cv2.INTER_LINEAR)
        # Sample at p - d(p): the dots move by +d (small, smooth fields).
        return cv2.remap(
            self.log_image, cv2.subtract(self._grid_uv, field), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )

    # ----------------------------------------------------------------- render
    def render(self, scene: SensorScene) -> tuple[np.ndarray, np.ndarray]:
        """Events of the window ending at ``scene.t_s``: (frame uint8 H x W, events EVENT_DTYPE).

        Frame: 127 where no event, 255 / 0 where the pixel's last event was positive / negative.
        Events are sorted by time, all within ``(t_s - 1/rate_hz, t_s]``.
        """
        cfg = self.config
        h, w = cfg.height_px, cfg.width_px
        t_end = float(scene.t_s)
        t_start = t_end - self.window_s
        dt = self.window_s / cfg.substeps
        amplitude = self._vibration_amplitude_px(scene)
        self._last_tip_force_n = float(scene.tip_normal_force_n)
        loaded = float(scene.pad_normal_load_n) > 0.0 or bool(np.any(np.asarray(scene.pad_shear_n) != 0.0))
        contact = self._contact_weight(scene) if amplitude >= 1e-4 or loaded else None  # shared below
        field_now = self._load_field(scene, contact)
        field_before = self._last_field
        self._frame.fill(127)
        self._last_signal_t.fill(-np.inf)
        times, pixels, polarities = [], [], []
        for k in range(1, cfg.substeps + 1):
            # Loads are interpolated linearly across the window; vibration is fresh each sub-step.
            field = _blend(field_before, field_now, k / cfg.substeps)
            vibration = self._vibration_field(scene, amplitude, contact)
            if vibration is None and not self._backlog and _close(field, self._last_log_field):
                continue  # the image is unchanged to well below one threshold: no events, skip the warp
            if vibration is not None:
                field = vibration if field is None else field + vibration
            log_now = self._warp(field)
            self._emit(log_now, t_start + (k - 1) * dt, dt, times, pixels, polarities)
            self._last_log, self._last_log_field = log_now, field
        self._last_field = field_now

        n_noise = int(self.rng.poisson(cfg.noise_rate_hz_per_px * h * w * self.window_s))
        if n_noise:
            t_noise = t_end - self.rng.uniform(0.0, self.window_s, n_noise)
            pix_noise = self.rng.integers(0, h * w, n_noise)
            pol_noise = (self.rng.integers(0, 2, n_noise) * 2 - 1).astype(np.int8)
            times.append(t_noise)
            pixels.append(pix_noise)
            polarities.append(pol_noise)
            # A noise event shows in the frame if it is its pixel's latest event of the window.
            order = np.argsort(t_noise)[::-1]
            unique_pix, first = np.unique(pix_noise[order], return_index=True)
            latest = order[first]
            wins = t_noise[latest] > self._last_signal_t[unique_pix]
            self._frame[unique_pix[wins]] = np.where(pol_noise[latest[wins]] > 0, 255, 0)
        frame = self._frame.reshape(h, w).copy()
        if not times:
            return frame, np.empty(0, EVENT_DTYPE)
        t = np.concatenate(times)
        pix = np.concatenate(pixels)
        order = np.argsort(t)
        events = np.empty(t.size, EVENT_DTYPE)
        events["t"] = t[order]
        pix = pix[order]
        events["x"] = pix % w
        events["y"] = pix // w
        events["p"] = np.concatenate(polarities)[order]
        return frame, events

    def _emit(self, log_now: np.ndarray, t0: float, dt: float, times: list, pixels: list, polarities: list) -> None:
        """Threshold crossings between the reference and ``log_now`` in ``[t0, t0 + dt]``; updates the reference."""
        steps = (log_now - self._reference) * self._inv_threshold
        fired = np.flatnonzero(np.abs(steps) >= 1.0)
        self._backlog = False
        if fired.size == 0:
            return
        signed = np.trunc(steps.ravel()[fired])
        sign = np.sign(signed)
        count = np.abs(signed).astype(np.int64)
        if count.max() > self._max_events_per_substep:
            # Refractory limit: the reference stays behind and the pixel keeps firing next sub-step.
            np.minimum(count, self._max_events_per_substep, out=count)
            self._backlog = True
        threshold = self._threshold.ravel()[fired]
        reference = self._reference.ravel()
        ref_before = reference[fired]
        reference[fired] = ref_before + sign * count * threshold
        # ESIM: the k-th crossing happens where the linearly interpolated log intensity reaches ref + k C.
        start = self._last_log.ravel()[fired]
        change = log_now.ravel()[fired] - start
        change[np.abs(change) < 1e-9] = 1e-9
        ends = np.cumsum(count)
        owner = np.repeat(np.arange(fired.size), count)
        k = np.arange(owner.size) - (ends - count)[owner] + 1
        level = ref_before[owner] + (sign * threshold)[owner] * k
        t = t0 + dt * np.clip((level - start[owner]) / change[owner], 1e-6, 1.0)
        times.append(t)
        pixels.append(fired[owner])
        polarities.append(sign[owner].astype(np.int8))
        # Every pixel fires once per sub-step group, all with one polarity: later sub-steps overwrite.
        self._frame[fired] = np.where(sign > 0, 255, 0)
        self._last_signal_t[fired] = t[ends - 1]


def _blend(before: np.ndarray | None, after: np.ndarray | None, frac: float) -> np.ndarray | None:
    """Linear interpolation between two coarse fields, None meaning zero."""
    if before is None and after is None:
        return None
    if before is None:
        return after * frac
    if after is None:
        return before * (1.0 - frac)
    return before + (after - before) * frac


def _close(a: np.ndarray | None, b: np.ndarray | None, tol_px: float = 0.02) -> bool:
    """Whether two coarse fields differ by less than ``tol_px`` everywhere (None meaning zero)."""
    if a is None and b is None:
        return True
    if a is None:
        return float(np.abs(b).max()) < tol_px
    if b is None:
        return float(np.abs(a).max()) < tol_px
    return float(np.abs(a - b).max()) < tol_px
