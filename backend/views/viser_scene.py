"""Static geometry of the viser work-cell view: Panda meshes, plate, striker strip, match.

Everything here is built once when the view starts; :mod:`.viser_view` only
moves the handles these functions return. World frame = robot base frame, z up,
metres throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import viser

from tactilab.robot.sim.sensor_scene import GraspGeometry, PlateGeometry

ROBOT_WHITE = (235, 235, 235)
FINGER_GREY = (70, 70, 70)
PLATE_COLOR = (200, 190, 170)
STRIP_COLOR = (120, 70, 50)
MATCH_WOOD = (222, 184, 135)
MATCH_HEAD = (150, 20, 20)
FLAME_COLOR = (255, 140, 0)
FORCE_COLOR = (220, 30, 30)
PREDICTED_COLOR = (30, 144, 255)
EXECUTED_COLOR = (40, 170, 60)

PLATE_THICKNESS_M = 0.005
STRIP_THICKNESS_M = 0.001
FLAME_RADIUS_M = 0.008
FORCE_SCALE_M_PER_N = 0.02
"""Arrow length per newton: the 1–4.5 N ignition window draws as 2–9 cm."""
FORCE_MIN_N = 0.05
"""Below this the contact is noise; the arrow is hidden."""


def wxyz_from_rotation(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """3x3 rotation matrix → unit quaternion in viser's (w, x, y, z) order."""
    quat = pin.Quaternion(rotation)
    return (quat.w, quat.x, quat.y, quat.z)


def wxyz_about_y(angle_rad: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``angle_rad`` about the local y axis."""
    return (math.cos(0.5 * angle_rad), 0.0, math.sin(0.5 * angle_rad), 0.0)


@dataclass(frozen=True)
class LinkMesh:
    """One visual geometry of the robot, in its own geometry frame (m)."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[int, int, int]


_MESH_CACHE: dict[int, tuple[pin.GeometryModel, tuple["LinkMesh", ...]]] = {}


def link_meshes(visual_model: pin.GeometryModel) -> tuple[LinkMesh, ...]:
    """Triangle meshes of every visual geometry (~90 k vertices for the Panda, ~0.2 s once)."""
    cached = _MESH_CACHE.get(id(visual_model))
    # The cache keeps the model alive, so its id cannot be reused by another one.
    if cached is not None and cached[0] is visual_model:
        return cached[1]
    meshes = []
    for geom in visual_model.geometryObjects:
        bvh = geom.geometry
        # pinocchio already loaded the .dae files through assimp; trimesh would
        # need pycollada for them, which is not installed, so reuse that mesh.
        # The loader already applied geom.meshScale to these vertices.
        vertices = np.asarray(bvh.vertices(), dtype=np.float32)
        tris = (bvh.tri_indices(i) for i in range(bvh.num_tris))
        faces = np.array([(t[0], t[1], t[2]) for t in tris], dtype=np.uint32).reshape(-1, 3)
        color = FINGER_GREY if "finger" in geom.name else ROBOT_WHITE
        meshes.append(LinkMesh(geom.name, vertices, faces, color))
    _MESH_CACHE[id(visual_model)] = (visual_model, tuple(meshes))
    return tuple(meshes)


def add_robot(server: viser.ViserServer, visual_model: pin.GeometryModel) -> list[viser.MeshHandle]:
    """One mesh node per visual geometry, in the order of ``visual_model.geometryObjects``."""
    return [
        server.scene.add_mesh_simple(f"/panda/{mesh.name}", mesh.vertices, mesh.faces, color=mesh.color)
        for mesh in link_meshes(visual_model)
    ]


def plate_frame(plate: PlateGeometry) -> np.ndarray:
    """Rotation whose columns are (across strip, along strip, plate normal): right-handed."""
    return np.column_stack([plate.lateral, plate.strip_direction, plate.normal])


def add_cell(server: viser.ViserServer, plate: PlateGeometry) -> None:
    """Ground grid, robot-base marker, the tilted plate on a post and its striker strip."""
    server.scene.set_up_direction("+z")
    server.scene.add_grid("/ground", width=2.0, height=2.0, cell_size=0.1, section_size=0.5)
    rotation = plate_frame(plate)
    wxyz = wxyz_from_rotation(rotation)
    center = np.asarray(plate.center_m, dtype=float)
    normal = np.asarray(plate.normal, dtype=float)
    # The contact plane is the plate's front face at center_m: the disc sits behind it.
    server.scene.add_cylinder(
        "/cell/plate",
        radius=plate.radius_m,
        height=PLATE_THICKNESS_M,
        color=PLATE_COLOR,
        radial_segments=48,
        wxyz=wxyz,
        position=center - 0.5 * PLATE_THICKNESS_M * normal,
    )
    server.scene.add_box(
        "/cell/strip",
        color=STRIP_COLOR,
        dimensions=(plate.strip_width_m, plate.strip_length_m, STRIP_THICKNESS_M),
        wxyz=wxyz,
        position=center + 0.5 * STRIP_THICKNESS_M * normal,
    )
    post_top = center - (PLATE_THICKNESS_M + 0.01) * normal
    server.scene.add_cylinder(
        "/cell/post",
        radius=0.012,
        height=float(post_top[2]),
        color=(110, 110, 110),
        position=(post_top[0], post_top[1], 0.5 * post_top[2]),
    )
    server.initial_camera.position = (1.3, -1.1, 1.0)
    server.initial_camera.look_at = (0.35, 0.0, 0.4)


@dataclass
class MatchState:
    """What the view draws of the match; offsets in the EE (TCP) frame, m."""

    tip_in_ee: np.ndarray
    butt_in_ee: np.ndarray
    angle_rad: float
    """In-hand angle: rotation of the stick about EE y."""
    broken: bool = False
    lit: bool = False
    force_n: np.ndarray | None = None
    """Contact force on the tip in the world (N)."""

    @classmethod
    def nominal(cls, grasp: GraspGeometry, coverage_m: float) -> "MatchState":
        """A fresh match at 0° in the gripper (drawn when no cell is attached)."""
        return cls(grasp.tip_offset_in_ee(0.0, coverage_m), grasp.butt_offset_in_ee(0.0, coverage_m), 0.0)

    @classmethod
    def of_cell(cls, cell) -> "MatchState":
        """Read a running SimWorkCell's match; everything is copied because the cell keeps stepping."""
        angle = float(cell.match_angle_rad)
        match = cell.match
        return cls(
            tip_in_ee=np.array(cell.tip_offset_in_ee(), dtype=float),
            butt_in_ee=cell.config.grasp.butt_offset_in_ee(angle, cell.true_coverage_m),
            angle_rad=angle,
            broken=bool(match.broken),
            lit=bool(match.flame_burning(cell.time_s())),
            force_n=np.array(cell._contact_wrench[:3], dtype=float),
        )


@dataclass
class MatchHandles:
    """Scene nodes that move with the match; ``tcp`` is their parent frame (the EE)."""

    tcp: viser.FrameHandle
    stick: viser.BoxHandle
    head: viser.IcosphereHandle
    flame: viser.IcosphereHandle
    force: viser.ArrowsHandle
    width_m: float

    def show(self, m: MatchState, tcp_position: np.ndarray, tcp_rotation: np.ndarray) -> None:
        """Pose the stick (in the TCP frame) and the world-frame flame and force arrow for TCP pose (m, 3x3)."""
        length = float(np.linalg.norm(m.tip_in_ee - m.butt_in_ee))
        self.stick.position = 0.5 * (m.tip_in_ee + m.butt_in_ee)
        self.stick.wxyz = wxyz_about_y(m.angle_rad)
        # Rounded so that sub-0.1 mm gel wobble does not resend the box every update.
        self.stick.dimensions = (self.width_m, self.width_m, round(length, 4))
        self.head.position = m.tip_in_ee
        self.head.visible = not m.broken
        tip_world = tcp_position + tcp_rotation @ m.tip_in_ee
        self.flame.visible = m.lit
        if m.lit:
            self.flame.position = tip_world + np.array([0.0, 0.0, 1.5 * FLAME_RADIUS_M])
        force = m.force_n
        if force is not None and float(force @ force) >= FORCE_MIN_N**2:
            self.force.points = np.array([[tip_world, tip_world + FORCE_SCALE_M_PER_N * force]], dtype=np.float32)
            self.force.visible = True
        else:
            self.force.visible = False


def add_match(server: viser.ViserServer, grasp: GraspGeometry) -> MatchHandles:
    """The match (stick along the TCP frame's local z, re-posed per update), its head, flame and force arrow."""
    tcp = server.scene.add_frame("/panda_tcp", show_axes=False)
    stick = server.scene.add_box(
        "/panda_tcp/match", color=MATCH_WOOD, dimensions=(grasp.match_width_m, grasp.match_width_m, grasp.match_length_m)
    )
    head = server.scene.add_icosphere("/panda_tcp/head", radius=0.6 * grasp.match_width_m, color=MATCH_HEAD, subdivisions=2)
    # Flames rise in the world, not along the stick: a world node, stretched along z.
    flame = server.scene.add_icosphere(
        "/flame", radius=FLAME_RADIUS_M, color=FLAME_COLOR, subdivisions=2, scale=(1.0, 1.0, 2.2), opacity=0.85, visible=False
    )
    force = server.scene.add_arrows(
        "/force",
        points=np.zeros((1, 2, 3)),
        colors=FORCE_COLOR,
        shaft_radius=0.002,
        head_radius=0.005,
        head_length=0.012,
        visible=False,
    )
    return MatchHandles(tcp, stick, head, flame, force, grasp.match_width_m)


def add_polyline(server: viser.ViserServer, name: str, color: tuple[int, int, int]) -> viser.LineSegmentsHandle:
    """A hidden line-segment node to be filled with :func:`polyline_segments`."""
    return server.scene.add_line_segments(name, np.zeros((1, 2, 3)), color, thickness=0.003, visible=False)


def as_points(points_xyz: np.ndarray) -> np.ndarray:
    """Validated float32 copy of (N, 3) points (m); an empty input gives (0, 3)."""
    points = np.asarray(points_xyz, dtype=np.float32)
    if points.size == 0:
        return np.zeros((0, 3), dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise ValueError(f"points must be a finite (N, 3) array, got shape {points.shape}")
    return points.copy()


def show_polyline(handle: viser.LineSegmentsHandle, points_xyz: np.ndarray) -> None:
    """Draw (N, 3) points (m) as consecutive segments; fewer than 2 points hide the line."""
    if len(points_xyz) < 2:
        handle.visible = False
        return
    points = np.asarray(points_xyz, dtype=np.float32)
    handle.points = np.stack([points[:-1], points[1:]], axis=1)
    handle.visible = True
