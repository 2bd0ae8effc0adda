"""Simulated GelSight Mini: photometric RGB image of the match imprint in the gel.

The gel is modelled as a height map (indentation depth in pixels) that the match
presses in: a band as wide as the match, from the butt to the pad edge, along
the in-hand angle. Three coloured LEDs (R, G, B) light the gel from different
sides at a grazing angle, so every channel brightens where the surface faces its
light and darkens where it faces away — the look of a real GelSight image. Dark
marker dots printed on the gel move with the tangential (shear) load.

What it carries, as the thesis attributes to the GelSight: the in-hand pose
(angle, coverage) clearly, contact load only faintly (depth grows with the
square root of the load, markers shift a few px at several N).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tactilab.robot.sim.sensor_scene import GraspGeometry, SensorScene


def pad_pixel_grid_m(
    grasp: GraspGeometry, height_px: int, width_px: int, view_center_z_m: float, mirror_u: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """EE-frame (x, z) in metres of every pad-image pixel centre, float32 (H, W) each.

    Column ``u`` runs along EE +x (``-x`` when ``mirror_u``, the Evetac pad),
    row ``v`` along EE +z, the view centred on ``view_center_z_m``.
    """
    m_per_px_u = grasp.pad_fov_width_m / width_px
    m_per_px_v = grasp.pad_fov_height_m / height_px
    x = (np.arange(width_px, dtype=np.float32) + 0.5 - width_px / 2) * m_per_px_u
    if mirror_u:
        x = -x
    z = view_center_z_m + (np.arange(height_px, dtype=np.float32) + 0.5 - height_px / 2) * m_per_px_v
    grid_x, grid_z = np.meshgrid(x, z)
    return grid_x.astype(np.float32), grid_z.astype(np.float32)


def near_band_weight(
    x_m: np.ndarray, z_m: np.ndarray, grasp: GraspGeometry, angle_rad: float, coverage_m: float, spread_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussian weight of the distance from the in-grasp part of the match, and the offset to it (m).

    The gel spreads a load from the imprint over about its own thickness, so load-driven
    displacements are localised around the band from the match butt to the pad edge.
    Returns (weight, dx, dz) on the given EE-frame points (float64).
    """
    direction = np.array([np.sin(angle_rad), np.cos(angle_rad)])
    inside_m = max(coverage_m, 0.0) / max(np.cos(angle_rad), 0.2)
    # Relative to the exit point (0, pad_edge_z); closest point on the segment from the butt
    # (along = -inside) to the exit point (along = 0).
    rel_x, rel_z = x_m, z_m - grasp.pad_edge_z_m
    along = np.clip(rel_x * direction[0] + rel_z * direction[1], -inside_m, 0.0)
    dx, dz = rel_x - along * direction[0], rel_z - along * direction[1]
    weight = np.exp(-(dx * dx + dz * dz) / (2.0 * spread_m**2))
    return weight, dx, dz


def pad_view_center_z_m(configured: float | None, grasp: GraspGeometry) -> float:
    """EE z of a pad image's centre row (m): as configured, else the bottom border at the pad edge."""
    return grasp.pad_edge_z_m - grasp.pad_fov_height_m / 2 if configured is None else configured


def noise_bank(rng: np.random.Generator, n_values: int, sigma: float, frames: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Pre-drawn Gaussian noise (DN) of ``frames`` images as (positive, negative) parts, rounded uint8.

    A frame adds one random window of the first and subtracts the same window of the second with
    saturating cv2.add / cv2.subtract: signed noise on uint8 images at the cost of two copies.
    """
    noise = np.round(rng.normal(0.0, sigma, size=n_values * frames))
    return np.clip(noise, 0, 255).astype(np.uint8), np.clip(-noise, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class GelSightConfig:
    """Parameters of the simulated GelSight Mini (assumptions unless stated)."""

    rate_hz: float = 18.0
    """Thesis §2: GelSight Mini recorded at 18 Hz."""
    height_px: int = 120
    width_px: int = 160
    view_center_z_m: float | None = None
    """EE z at the image centre row (m). None: the bottom border is the pad edge, where the match
    leaves the gel — the gel fills the view as in a real GelSight Mini. Assumption."""

    # --- imprint -----------------------------------------------------------
    depth_at_ref_force_m: float = 0.45e-3
    """Indentation depth at ``ref_force_n`` (m). Assumption: soft gel, ~0.5 mm at a firm grip."""
    ref_force_n: float = 20.0
    """Squeeze at which the depth is ``depth_at_ref_force_m`` (N); the sim's default grip."""
    depth_force_exponent: float = 0.5
    """depth ∝ F^exponent. Assumption: the gel stiffens as it thins, so extra load barely deepens the print."""
    edge_softness_m: float = 1.0e-3
    """Width of the gel's slope around the imprint edges (m). Assumption: ~ gel coating thickness."""
    crown_fraction: float = 0.35
    """Depth lost from the match centreline to its side (fraction): the match's rounded corners
    press less at the sides, which shades the inside of the band too."""
    pad_edge_softness_m: float = 0.3e-3
    """The gel rolls off over this distance inside the pad edge where the match leaves the grasp (m)."""

    # --- lighting ----------------------------------------------------------
    light_elevation_deg: float = 30.0
    """Elevation of the three LEDs above the gel plane (deg). GelSight lights are near-grazing."""
    light_azimuth_deg: tuple[float, float, float] = (90.0, 210.0, 330.0)
    """Image-plane azimuth of the R, G, B lights (deg, 0 = +u, 90 = +v): one colour per side."""
    shading_gain_dn: float = 230.0
    """Intensity change (0–255 DN) per unit change of n·L. Assumption: imprint edges near saturation."""
    background_rgb: tuple[float, float, float] = (150.0, 142.0, 156.0)
    """Flat-gel colour at the image centre (DN); grey with a violet cast like GelSight Mini frames."""
    background_tint_dn: float = 14.0
    """Each channel brightens by this much towards its own light's side (DN): the coloured gradient."""
    vignetting: float = 0.18
    """Relative darkening at the image corners."""
    depth_darkening_dn_per_mm: float = 12.0
    """Pressed gel looks slightly darker (DN per mm of depth): the faint direct cue of load."""

    # --- markers -----------------------------------------------------------
    marker_rows: int = 7
    marker_cols: int = 9
    """Marker grid (rows x columns), about the GelSight Mini's printed pattern at this resolution."""
    marker_radius_px: float = 2.3
    """Marker dot radius (px, ~0.6 mm). Assumption."""
    marker_blur_px: float = 0.9
    """Gaussian blur of the dot edges (px): the dots sit under the gel coating, slightly out of focus."""
    marker_darkness: float = 0.5
    """Fraction of the light a marker absorbs at its centre."""
    shear_gain_px_per_n: float = 0.6
    """Marker shift at the imprint per N of pad shear (px/N). Assumption: a few px at several N."""
    shear_spread_m: float = 3e-3
    """Gaussian radius of the marker-shift field around the imprint band (m): ~ gel thickness."""

    # --- noise -------------------------------------------------------------
    noise_sigma_dn: float = 1.5
    """Per-pixel camera noise (DN, 1 sigma)."""


class SimGelSight:
    """Renders :class:`SensorScene` s to GelSight RGB images (uint8, H x W x 3).

    Stateless apart from the random stream (noise only; it never changes the
    geometry), so frames are reproducible from the generator's seed.
    """

    def __init__(self, config: GelSightConfig, grasp: GraspGeometry, rng: np.random.Generator) -> None:
        self.config = config
        self.grasp = grasp
        self.rng = rng
        h, w = config.height_px, config.width_px
        self._m_per_px = grasp.pad_fov_height_m / h
        self.view_center_z_m = pad_view_center_z_m(config.view_center_z_m, grasp)
        self._x_m, self._z_m = pad_pixel_grid_m(grasp, h, w, self.view_center_z_m)
        self._z_rel_m = (self._z_m - grasp.pad_edge_z_m).astype(np.float32)
        # The match touches the gel only inside the pad: a fixed roll-off just inside the pad edge.
        self._inside_pad = _smooth_step(-self._z_rel_m / np.float32(config.pad_edge_softness_m) - np.float32(0.5))

        elev = np.deg2rad(config.light_elevation_deg)
        az = np.deg2rad(np.asarray(config.light_azimuth_deg))
        self._light_uv = np.stack([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az)], axis=1)
        self._light_z = float(np.sin(elev))

        self._marker_map = self._make_marker_map()
        self._bg_planes = self._make_background_planes()
        self._bg_marked_planes = [plane * self._marker_map for plane in self._bg_planes]
        self.background = cv2.merge(self._bg_marked_planes)
        """Flat gel with markers and no match (float32 H x W x 3, DN): the reference frame."""
        self._grid_uv = cv2.merge(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)))
        # The marker-shift field is smooth: compute it on a coarse grid and upsample.
        coarse = (w // 4, h // 4)
        self._coarse_x = cv2.resize(self._x_m, coarse, interpolation=cv2.INTER_AREA).astype(np.float64)
        self._coarse_z = cv2.resize(self._z_m, coarse, interpolation=cv2.INTER_AREA).astype(np.float64)
        self._noise_up, self._noise_down = noise_bank(rng, h * w * 3, config.noise_sigma_dn)

    # ------------------------------------------------------------------ setup
    def _make_background_planes(self) -> list[np.ndarray]:
        """Flat-gel colour per channel (float32 H x W): tinted towards each light, vignetted."""
        cfg = self.config
        h, w = cfg.height_px, cfg.width_px
        gu, gv = np.meshgrid(np.linspace(-1.0, 1.0, w, dtype=np.float32), np.linspace(-1.0, 1.0, h, dtype=np.float32))
        vignette = 1.0 - cfg.vignetting * 0.5 * (gu**2 + gv**2)
        planes = []
        for c in range(3):
            towards_light = gu * self._light_uv[c, 0] + gv * self._light_uv[c, 1]
            plane = (cfg.background_rgb[c] + cfg.background_tint_dn * towards_light) * vignette
            planes.append(plane.astype(np.float32))
        return planes

    def _make_marker_map(self) -> np.ndarray:
        """Transmission of the marker layer (1 = clear, 1 - darkness at a dot centre), float32 (H, W)."""
        cfg = self.config
        h, w = cfg.height_px, cfg.width_px
        ink = np.zeros((h, w), np.float32)
        sub = 16  # 4 fixed-point bits: sub-pixel dot centres
        for r in range(cfg.marker_rows):
            for c in range(cfg.marker_cols):
                cu, cv = (c + 0.5) * w / cfg.marker_cols - 0.5, (r + 0.5) * h / cfg.marker_rows - 0.5
                cv2.circle(ink, (round(cu * sub), round(cv * sub)), round(cfg.marker_radius_px * sub), 1.0, -1, cv2.LINE_AA, 4)
        ink = cv2.GaussianBlur(ink, (0, 0), cfg.marker_blur_px)
        return (1.0 - cfg.marker_darkness * np.clip(ink, 0.0, 1.0)).astype(np.float32)

    # ----------------------------------------------------------------- render
    def _imprint_roi(self, scene: SensorScene) -> tuple[slice, slice]:
        """Pixel window holding the imprint and its slopes (rows, cols); empty when no contact."""
        cfg, grasp = self.config, self.grasp
        a = float(scene.match_angle_rad)
        inside_m = max(float(scene.match_coverage_m), 0.0) / max(np.cos(a), 0.2)
        reach = grasp.match_width_m / 2 + cfg.edge_softness_m
        xs = np.array([0.0, -inside_m * np.sin(a)])
        zs = np.array([grasp.pad_edge_z_m + 0.5 * cfg.pad_edge_softness_m, grasp.pad_edge_z_m - inside_m * np.cos(a)])
        cols = xs / self._m_per_px + cfg.width_px / 2 - 0.5
        rows = (zs - self.view_center_z_m) / self._m_per_px + cfg.height_px / 2 - 0.5
        margin = reach / self._m_per_px + 3  # +3 px: Sobel support and smooth-step tails
        r0, r1 = int(max(rows.min() - margin, 0)), int(min(rows.max() + margin + 1, cfg.height_px))
        c0, c1 = int(max(cols.min() - margin, 0)), int(min(cols.max() + margin + 1, cfg.width_px))
        return slice(r0, max(r0, r1)), slice(c0, max(c0, c1))

    def _depth_in(self, scene: SensorScene, rows: slice, cols: slice) -> np.ndarray:
        """Indentation depth (px units, float32) inside the pixel window ``rows, cols``."""
        cfg, grasp = self.config, self.grasp
        a = float(scene.match_angle_rad)
        sa, ca = np.float32(np.sin(a)), np.float32(np.cos(a))
        inside_m = max(float(scene.match_coverage_m), 0.0) / max(np.cos(a), 0.2)
        force = max(float(scene.grip_force_n) + float(scene.pad_normal_load_n), 0.0)
        depth_px = cfg.depth_at_ref_force_m * (force / cfg.ref_force_n) ** cfg.depth_force_exponent / self._m_per_px
        soft = np.float32(1.0 / cfg.edge_softness_m)
        half_w = grasp.match_width_m / 2
        x, z_rel = self._x_m[rows, cols], self._z_rel_m[rows, cols]
        # Along the match from the pad-edge exit point (negative inside the grasp), and across it.
        along = x * sa + z_rel * ca
        across = np.abs(x * ca - z_rel * sa)
        profile = _smooth_step((np.float32(half_w) - across) * soft)
        crown = np.minimum(across * np.float32(1.0 / half_w), np.float32(1.0))
        profile *= np.float32(1.0) - np.float32(cfg.crown_fraction) * crown * crown
        profile *= _smooth_step((along + np.float32(inside_m)) * soft)
        profile *= self._inside_pad[rows, cols]
        profile *= np.float32(depth_px)
        return profile

    def imprint_depth_px(self, scene: SensorScene) -> np.ndarray:
        """Indentation depth of the gel (px units, float32 H x W) for the scene's match pose and load."""
        depth = np.zeros((self.config.height_px, self.config.width_px), np.float32)
        rows, cols = self._imprint_roi(scene)
        depth[rows, cols] = self._depth_in(scene, rows, cols)
        return depth

    def marker_shift_px(self, scene: SensorScene) -> np.ndarray | None:
        """Marker displacement (px, float32 H x W x 2 as (du, dv)) from pad shear; None when negligible."""
        shear = np.asarray(scene.pad_shear_n, dtype=np.float64)
        if float(np.hypot(shear[0], shear[1])) < 1e-3:
            return None
        cfg = self.config
        weight, _, _ = near_band_weight(
            self._coarse_x,
            self._coarse_z,
            self.grasp,
            float(scene.match_angle_rad),
            float(scene.match_coverage_m),
            cfg.shear_spread_m,
        )
        coarse = cv2.merge([(weight * (cfg.shear_gain_px_per_n * shear[k])).astype(np.float32) for k in (0, 1)])
        return cv2.resize(coarse, (cfg.width_px, cfg.height_px), interpolation=cv2.INTER_LINEAR)

    def render(self, scene: SensorScene) -> np.ndarray:
        """GelSight RGB frame (uint8, H x W x 3) of the scene."""
        cfg = self.config
        h, w = cfg.height_px, cfg.width_px
        rows, cols = self._imprint_roi(scene)
        planes = [p.copy() for p in self._bg_marked_planes]
        markers = self._marker_map
        shift = self.marker_shift_px(scene)
        if shift is not None:
            # Markers move only near the imprint: redo the marker layer in the imprint window grown by
            # three shift radii, sampling the undisplaced layer at p - d(p) so the dots move by +d.
            grow = int(2.5 * cfg.shear_spread_m / self._m_per_px)
            mr = slice(max(rows.start - grow, 0), min(rows.stop + grow, h))
            mc = slice(max(cols.start - grow, 0), min(cols.stop + grow, w))
            markers = self._marker_map.copy()
            markers[mr, mc] = cv2.remap(
                self._marker_map,
                cv2.subtract(self._grid_uv[mr, mc], shift[mr, mc]),
                None,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REFLECT,
            )
            for plane, bg in zip(planes, self._bg_planes):
                np.multiply(bg[mr, mc], markers[mr, mc], out=plane[mr, mc])

        if rows.stop > rows.start and cols.stop > cols.start:
            depth = self._depth_in(scene, rows, cols)
            # Surface height is -depth; its gradients give the normals n = (-gu, -gv, 1)/|.|.
            grad_u = cv2.Sobel(depth, cv2.CV_32F, 1, 0, ksize=3, scale=-0.125, borderType=cv2.BORDER_REPLICATE)
            grad_v = cv2.Sobel(depth, cv2.CV_32F, 0, 1, ksize=3, scale=-0.125, borderType=cv2.BORDER_REPLICATE)
            inv_norm = 1.0 / np.sqrt(1.0 + grad_u * grad_u + grad_v * grad_v)
            # Terms common to all lights: the Lz part of n·L - Lz, and the faint depth darkening.
            common = (inv_norm - 1.0) * np.float32(self._light_z * cfg.shading_gain_dn)
            common -= depth * np.float32(cfg.depth_darkening_dn_per_mm * self._m_per_px * 1e3)
            marks = markers[rows, cols]
            for c in range(3):
                lu, lv = self._light_uv[c] * cfg.shading_gain_dn
                channel = grad_u * np.float32(-lu)
                channel -= grad_v * np.float32(lv)
                channel *= inv_norm
                channel += common
                channel *= marks
                window = planes[c][rows, cols]
                window += channel
                np.maximum(window, 0.0, out=window)  # only shading can go negative: clip it here
        image = cv2.merge(planes)
        # To uint8 (saturating; values are non-negative by now), then signed noise as two saturating
        # uint8 slices of a pre-drawn bank: far cheaper than float noise and clipping.
        image = cv2.convertScaleAbs(image)
        n = h * w * 3
        offset = int(self.rng.integers(0, self._noise_up.size - n))
        cv2.add(image, self._noise_up[offset : offset + n].reshape(h, w, 3), dst=image)
        cv2.subtract(image, self._noise_down[offset : offset + n].reshape(h, w, 3), dst=image)
        return image


def _smooth_step(x: np.ndarray) -> np.ndarray:
    """Smooth 0→1 ramp over x ∈ [-0.5, 0.5] (C1 smoothstep), float32."""
    t = np.clip(x + np.float32(0.5), 0.0, 1.0)
    return t * t * (np.float32(3.0) - np.float32(2.0) * t)
