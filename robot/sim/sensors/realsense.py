"""Simulated wrist RealSense: a flat-shaded pinhole rendering of the cell near the hand.

The camera sits on the wrist above the hand (EE +x, world up for the cell's
hand orientations, slightly towards the Evetac finger) and looks along EE +z
towards the fingertips, so the two fingers are fixed in the image, the match
sticks out between them, and the plate with its striker strip comes into view
as the hand approaches. Objects are projected with a pinhole model and filled
with OpenCV in painter's order (far to near), then blurred and noised.

What it carries, as the thesis attributes to the RealSense: the scene, but the
match pose and the tip contact only roughly — it is monocular, slightly blurred,
and flat-shaded, with no depth cue beyond perspective.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from tactilab.robot.sim.sensor_scene import GraspGeometry, PlateGeometry, SensorScene
from tactilab.robot.sim.sensors.gelsight import noise_bank

_SUB = 16  # fixed-point factor of cv2 drawing (shift = 4 bits): sub-pixel vertices
_SHIFT = 4


@dataclass(frozen=True)
class RealSenseConfig:
    """Parameters of the simulated wrist camera (assumptions unless stated)."""

    rate_hz: float = 30.0
    """Thesis §2: RealSense recorded at 30 Hz."""
    height_px: int = 240
    width_px: int = 320
    focal_length_px: float = 190.0
    """Pinhole focal length (px) for 320 x 240: ~80° horizontal field like a D405 stream, downscaled."""
    camera_position_in_ee_m: tuple[float, float, float] = (0.08, -0.02, -0.07)
    """Camera centre in the EE frame (m). Assumption: on the wrist above the hand (EE +x, up in
    ``robot.sim.cell.hand_rotation``) and 2 cm towards the Evetac finger (EE -y), so that no
    in-hand angle in [-25°, 35°] points the match into the lens."""
    camera_target_in_ee_m: tuple[float, float, float] = (0.0, 0.0, 0.06)
    """EE point on the optical axis (m): between the fingertips and the free match, so both sit in
    the centre crop the policy uses."""
    image_down_in_ee: tuple[float, float, float] = (-1.0, 0.0, 0.0)
    """EE direction that appears downwards in the image: EE -x, the hand below the camera."""
    near_clip_m: float = 0.01
    """Geometry closer than this to the camera plane is clipped (m)."""

    blur_kernel_px: int = 3
    """Optical blur: Gaussian kernel size (px) with OpenCV's default sigma (0.8 px for 3), the
    camera focusing farther than the fingertips."""
    noise_sigma_dn: float = 2.5
    """Per-pixel camera noise (DN, 1 sigma)."""

    # --- hand --------------------------------------------------------------
    finger_half_width_m: float = 0.012
    """Half extent of a finger with its sensor along EE x (m). Assumption: ~GelSight Mini body."""
    finger_thickness_m: float = 0.020
    """Sensor body thickness beyond the gel pad along EE y (m). Assumption."""
    finger_base_z_m: float = -0.05
    """EE z where the fingers leave the hand (m): outside the view anyway."""
    fingertip_margin_m: float = 0.003
    """How far the finger bodies reach beyond the pad edge along EE z (m)."""

    # --- match and flame ---------------------------------------------------
    head_length_m: float = 0.006
    head_width_m: float = 0.0055
    """Safety-match head (m): a slightly thicker red/brown tip. Assumption."""
    flame_length_m: float = 0.022
    flame_width_m: float = 0.009
    """Steady flame size (m): a match flame is ~2 cm tall, ~1 cm wide."""
    flame_flare_boost: float = 0.7
    """The head flares at ignition: extra relative size decaying over ``flame_flare_s``."""
    flame_flare_s: float = 0.4
    """Decay time of the ignition flare (s)."""
    flame_fade_s: float = 6.0
    """Time constant (s) of the flame dying down after the flare."""
    flame_flicker: float = 0.18
    """Relative random size change frame to frame."""

    # --- colours (RGB, flat-shaded; chosen to resemble the real cell) ----------
    backdrop_rgb: tuple[int, int, int] = (176, 178, 182)
    table_rgb: tuple[int, int, int] = (128, 104, 82)
    plate_rgb: tuple[int, int, int] = (214, 214, 206)
    plate_rim_rgb: tuple[int, int, int] = (150, 150, 146)
    strip_rgb: tuple[int, int, int] = (62, 48, 42)
    gelsight_finger_rgb: tuple[int, int, int] = (40, 40, 44)
    """Black GelSight Mini housing, on the EE +y finger (assumption; the pad images do not depend on it)."""
    evetac_finger_rgb: tuple[int, int, int] = (168, 170, 168)
    """Light grey 3-D-printed Evetac housing, on the EE -y finger."""
    finger_front_shade: float = 1.25
    """Brightness of the camera-facing finger face relative to the body (flat shading)."""
    wood_rgb: tuple[int, int, int] = (224, 188, 132)
    head_rgb: tuple[int, int, int] = (150, 36, 28)
    flame_outer_rgb: tuple[int, int, int] = (255, 140, 20)
    flame_inner_rgb: tuple[int, int, int] = (255, 236, 150)


class SimRealSense:
    """Renders :class:`SensorScene` s to wrist-camera RGB frames (uint8, H x W x 3)."""

    def __init__(self, config: RealSenseConfig, grasp: GraspGeometry, plate: PlateGeometry, rng: np.random.Generator) -> None:
        self.config = config
        self.grasp = grasp
        self.plate = plate
        self.rng = rng
        h, w = config.height_px, config.width_px
        self._cx, self._cy = (w - 1) / 2.0, (h - 1) / 2.0
        # Camera axes in the EE frame: z along the view, image rows (y) along ``image_down_in_ee``
        # made orthogonal to the view, image columns (x) = y_cam x z_cam.
        eye = np.asarray(config.camera_position_in_ee_m, float)
        z_cam = np.asarray(config.camera_target_in_ee_m, float) - eye
        z_cam /= np.linalg.norm(z_cam)
        down = np.asarray(config.image_down_in_ee, float)
        y_cam = down - (down @ z_cam) * z_cam
        y_cam /= np.linalg.norm(y_cam)
        self._rot_ee_cam = np.stack([np.cross(y_cam, z_cam), y_cam, z_cam], axis=1)
        self._eye_ee = eye
        self._rot_ee_cam_rows = tuple(tuple(float(v) for v in row) for row in self._rot_ee_cam)
        self._eye_tuple = tuple(float(v) for v in eye)
        # Plate disc and strip in the world, fixed: transformed per frame.
        centre = np.asarray(plate.center_m, float)
        u_axis, v_axis = plate.strip_direction, plate.lateral
        angles = np.linspace(0.0, 2 * np.pi, 48, endpoint=False)
        rim = np.outer(np.cos(angles), u_axis) + np.outer(np.sin(angles), v_axis)
        self._plate_world = centre + plate.radius_m * rim
        half_l, half_w = plate.strip_length_m / 2, plate.strip_width_m / 2
        lift = 0.0005 * plate.normal  # the strip lies on the plate surface
        self._strip_world = (
            centre + lift + np.array([s * half_l * u_axis + t * half_w * v_axis for s, t in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        )
        self._fingers = self._finger_polygons()
        self._noise_up, self._noise_down = noise_bank(rng, h * w * 3, config.noise_sigma_dn)
        self._frame = np.empty((h, w, 3), np.uint8)
        self._table_image = np.empty((h, w, 3), np.uint8)
        self._table_image[:] = config.table_rgb
        self._backdrop_image = np.empty((h, w, 3), np.uint8)
        self._backdrop_image[:] = config.backdrop_rgb
        self._corners_px = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
        f = config.focal_length_px
        self._corner_rays = np.column_stack(
            [(self._corners_px[:, 0] - self._cx) / f, (self._corners_px[:, 1] - self._cy) / f, np.ones(4)]
        )

    # ----------------------------------------------------------- projection
    def project_ee(self, points_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and camera depth (N,) of EE-frame points (N, 3) in metres."""
        cam = (np.asarray(points_ee, float) - self._eye_ee) @ self._rot_ee_cam
        return self._pixels(cam), cam[:, 2]

    def _pixels(self, cam: np.ndarray) -> np.ndarray:
        z = np.maximum(cam[:, 2], 1e-6)
        f = self.config.focal_length_px
        return np.stack([self._cx + f * cam[:, 0] / z, self._cy + f * cam[:, 1] / z], axis=1)

    def _polygon_px(self, cam: np.ndarray) -> np.ndarray | None:
        """Fixed-point pixel polygon of a planar convex polygon in camera coordinates, near-clipped."""
        if cam[:, 2].min() < self.config.near_clip_m:
            cam = _clip_polygon(cam, self.config.near_clip_m)
            if cam is None:
                return None
        return np.round(self._pixels(cam) * _SUB).astype(np.int32)

    def _finger_polygons(self) -> dict[str, list[tuple[np.ndarray, tuple[int, int, int]]]]:
        """Fixed image polygons of the finger on the camera's side ("near") and the other ("far"):
        silhouette, then the face towards the camera."""
        cfg, grasp = self.config, self.grasp
        polygons = {}
        z0, z1 = cfg.finger_base_z_m, grasp.pad_edge_z_m + cfg.fingertip_margin_m
        x0, x1 = -cfg.finger_half_width_m, cfg.finger_half_width_m
        inner = grasp.match_width_m / 2  # the pads touch the match
        for side, colour in ((1.0, cfg.gelsight_finger_rgb), (-1.0, cfg.evetac_finger_rgb)):
            y0, y1 = side * inner, side * (inner + cfg.finger_thickness_m)
            corners = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)])
            px, _ = self.project_ee(corners)
            hull = cv2.convexHull(np.round(px * _SUB).astype(np.int32))
            # Flat shading: the face towards the camera (EE +-x, the camera's side) is lit.
            xf = x1 if cfg.camera_position_in_ee_m[0] > 0 else x0
            front = np.array([[xf, y0, z0], [xf, y1, z0], [xf, y1, z1], [xf, y0, z1]])
            px, _ = self.project_ee(front)
            lit = tuple(int(min(255, c * cfg.finger_front_shade + 12)) for c in colour)
            near = (side > 0) == (cfg.camera_position_in_ee_m[1] > 0)
            polygons["near" if near else "far"] = [(hull, colour), (np.round(px * _SUB).astype(np.int32), lit)]
        return polygons

    # --------------------------------------------------------------- render
    def render(self, scene: SensorScene) -> np.ndarray:
        """Wrist-camera RGB frame (uint8, H x W x 3); all black while ``realsense_blackout``."""
        cfg = self.config
        h, w = cfg.height_px, cfg.width_px
        if scene.realsense_blackout:
            return np.zeros((h, w, 3), np.uint8)
        img = self._frame
        # World -> camera: p_cam = (p_w - eye_w) @ R_wc with R_wc = R_we R_ec.
        rot_world_cam = np.asarray(scene.ee_rotation, float) @ self._rot_ee_cam
        eye_world = np.asarray(scene.ee_position_m, float) + np.asarray(scene.ee_rotation, float) @ self._eye_ee

        self._draw_background(img, rot_world_cam)
        for points, colour in ((self._plate_world, cfg.plate_rgb), (self._strip_world, cfg.strip_rgb)):
            poly = self._polygon_px((points - eye_world) @ rot_world_cam)
            if poly is not None:
                cv2.fillPoly(img, [poly], colour, cv2.LINE_AA, _SHIFT)
                if colour == cfg.plate_rgb:
                    cv2.polylines(img, [poly], True, cfg.plate_rim_rgb, 1, cv2.LINE_AA, _SHIFT)
        # The camera sits beside the Evetac finger: the GelSight finger is behind the match, the
        # Evetac finger in front of it.
        for poly, colour in self._fingers["far"]:
            cv2.fillPoly(img, [poly], colour, cv2.LINE_AA, _SHIFT)
        tip_ee, head_start_ee = self._draw_match(img, scene)
        if scene.lit and not scene.broken:
            self._draw_flame(img, scene, tip_ee, head_start_ee)
        for poly, colour in self._fingers["near"]:
            cv2.fillPoly(img, [poly], colour, cv2.LINE_AA, _SHIFT)

        out = cv2.GaussianBlur(img, (cfg.blur_kernel_px, cfg.blur_kernel_px), 0)
        n = h * w * 3
        offset = int(self.rng.integers(0, self._noise_up.size - n))
        cv2.add(out, self._noise_up[offset : offset + n].reshape(h, w, 3), dst=out)
        cv2.subtract(out, self._noise_down[offset : offset + n].reshape(h, w, 3), dst=out)
        return out

    def _draw_background(self, img: np.ndarray, rot_world_cam: np.ndarray) -> None:
        """Backdrop above the table's horizon, table below it."""
        cfg = self.config
        # A pixel sees the table if its viewing ray points down in the world: (R_wc d)_z < 0.
        below = -(self._corner_rays @ rot_world_cam[2])
        if below.min() >= 0.0:
            np.copyto(img, self._table_image)  # looking down at the table: the usual case
            return
        np.copyto(img, self._backdrop_image)
        table = _clip_polygon(np.column_stack([self._corners_px, below]), 0.0, keep=2)
        if table is not None:
            cv2.fillPoly(img, [np.round(table[:, :2] * _SUB).astype(np.int32)], cfg.table_rgb, cv2.LINE_AA, _SHIFT)

    def _project_point(self, p: tuple[float, float, float]) -> tuple[float, float, float]:
        """(u, v, depth) of one EE-frame point; plain floats, cheaper than numpy for a handful of points."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._rot_ee_cam_rows
        dx, dy, dz = p[0] - self._eye_tuple[0], p[1] - self._eye_tuple[1], p[2] - self._eye_tuple[2]
        xc = r00 * dx + r10 * dy + r20 * dz
        yc = r01 * dx + r11 * dy + r21 * dz
        zc = max(r02 * dx + r12 * dy + r22 * dz, 1e-6)
        f = self.config.focal_length_px
        return self._cx + f * xc / zc, self._cy + f * yc / zc, zc

    def _draw_match(self, img: np.ndarray, scene: SensorScene) -> tuple[tuple, tuple]:
        """The stick from the butt to the tip (a stub when broken) and its head; returns tip, head start (EE)."""
        cfg, grasp = self.config, self.grasp
        a, coverage = float(scene.match_angle_rad), max(float(scene.match_coverage_m), 0.0)
        sa, ca = math.sin(a), math.cos(a)
        inside = coverage / max(ca, 0.2)
        edge = grasp.pad_edge_z_m
        free = max(float(scene.broken_free_length_m), 0.0) if scene.broken else grasp.match_length_m - inside

        def point(s: float) -> tuple[float, float, float]:  # along the match from the pad-edge exit
            return (s * sa, 0.0, edge + s * ca)

        butt, tip = point(-inside), point(free)
        head_start = point(free - cfg.head_length_m)
        if scene.broken:
            self._draw_stick(img, butt, tip, grasp.match_width_m, cfg.wood_rgb)
        else:
            self._draw_stick(img, butt, head_start, grasp.match_width_m, cfg.wood_rgb)
            self._draw_stick(img, head_start, tip, cfg.head_width_m, cfg.head_rgb, rounded=True)
        return tip, head_start

    def _draw_stick(
        self, img: np.ndarray, start: tuple, end: tuple, width_m: float, colour: tuple[int, int, int], rounded: bool = False
    ) -> None:
        """A straight bar of constant 3-D width, drawn as a perspective quad."""
        u0, v0, d0 = self._project_point(start)
        u1, v1, d1 = self._project_point(end)
        if min(d0, d1) < self.config.near_clip_m:
            return
        norm = math.hypot(u1 - u0, v1 - v0)
        nu, nv = ((v0 - v1) / norm, (u1 - u0) / norm) if norm > 1e-6 else (1.0, 0.0)
        f = self.config.focal_length_px
        h0, h1 = 0.5 * width_m * f / d0 * _SUB, 0.5 * width_m * f / d1 * _SUB  # half-widths, fixed point
        u0, v0, u1, v1 = u0 * _SUB, v0 * _SUB, u1 * _SUB, v1 * _SUB
        quad = (
            np.array(
                [
                    [u0 + h0 * nu, v0 + h0 * nv],
                    [u1 + h1 * nu, v1 + h1 * nv],
                    [u1 - h1 * nu, v1 - h1 * nv],
                    [u0 - h0 * nu, v0 - h0 * nv],
                ]
            )
            .round()
            .astype(np.int32)
        )
        cv2.fillPoly(img, [quad], colour, cv2.LINE_AA, _SHIFT)
        if rounded:
            cv2.circle(img, (round(u1), round(v1)), round(h1), colour, -1, cv2.LINE_AA, _SHIFT)

    def _draw_flame(self, img: np.ndarray, scene: SensorScene, tip_ee: tuple, head_ee: tuple) -> None:
        """Flickering orange/yellow blob around the head, rising along world up, fading with age."""
        cfg = self.config
        age = max(float(scene.flame_age_s), 0.0)
        scale = (1.0 + cfg.flame_flare_boost * math.exp(-age / cfg.flame_flare_s)) * math.exp(-age / cfg.flame_fade_s)
        scale *= 1.0 + cfg.flame_flicker * float(self.rng.uniform(-1.0, 1.0))
        if scale < 0.05:
            return
        # World up in the EE frame (the third row of R_we): the flame rises whatever the hand's pose;
        # it sways a little in the EE x-z plane.
        ux, uy, uz = (float(v) for v in np.asarray(scene.ee_rotation)[2])
        sway = float(self.rng.normal(0.0, 0.15))
        ux, uz = ux - sway * uz, uz + sway * ux
        norm = math.sqrt(ux * ux + uy * uy + uz * uz)
        length = cfg.flame_length_m * scale / norm
        base = tuple(0.5 * (t + h) for t, h in zip(tip_ee, head_ee))
        top = (base[0] + length * ux, base[1] + length * uy, base[2] + length * uz)
        u0, v0, d0 = self._project_point(base)
        u1, v1, d1 = self._project_point(top)
        if min(d0, d1) < cfg.near_clip_m:
            return
        angle = math.degrees(math.atan2(v1 - v0, u1 - u0))
        reach = math.hypot(u1 - u0, v1 - v0)
        for colour, size in ((cfg.flame_outer_rgb, 1.0), (cfg.flame_inner_rgb, 0.55)):
            centre = (round((u0 + (u1 - u0) * 0.45 * size) * _SUB), round((v0 + (v1 - v0) * 0.45 * size) * _SUB))
            axis_len = 0.55 * size * reach + 1.0
            axis_w = 0.5 * size * cfg.flame_width_m * scale * cfg.focal_length_px / d0 + 1.0
            cv2.ellipse(
                img, centre, (round(axis_len * _SUB), round(axis_w * _SUB)), angle, 0, 360, colour, -1, cv2.LINE_AA, _SHIFT
            )


def _clip_polygon(points: np.ndarray, limit: float, keep: int = 2) -> np.ndarray | None:
    """Sutherland–Hodgman: the part of a convex polygon (N, D) where coordinate ``keep`` >= ``limit``."""
    out = []
    n = len(points)
    for i in range(n):
        p, q = points[i], points[(i + 1) % n]
        p_in, q_in = p[keep] >= limit, q[keep] >= limit
        if p_in:
            out.append(p)
        if p_in != q_in:
            out.append(p + (q - p) * ((limit - p[keep]) / (q[keep] - p[keep])))
    return np.array(out) if len(out) >= 3 else None
