"""The 3D scene: the MuJoCo model's geoms as viser primitives, posed from snapshot qpos.

`RobotScene` adds one viser frame per MuJoCo body and the body's geoms as children of that frame
(geom pose relative to its body is constant), so a state update is one position + orientation
per body. Poses come from `mujoco.mj_kinematics` on a private `MjData` fed with the snapshot's
qpos: the sim's own data is never touched (the UI is a view, docs/architecture.md).

`Overlays` draws what is not a body: the CoM marker and its ground projection, the DDP plan and
the MPC prediction (paper section III-B: high-level planner and its receding-horizon MPC) as
line paths.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import viser

GROUND_GRID_SIZE_M = 40.0
PLAN_COLOR = (40, 120, 230)
MPC_COLOR = (240, 120, 20)
COM_COLOR = (230, 30, 30)
GHOST_COLOR = (90, 170, 255)
PATH_Z_M = 0.01  # lift ground paths a little above the grid so they are not z-fighting


def rgb255(rgba: Sequence[float]) -> tuple[int, int, int]:
    return tuple(int(round(255 * min(max(float(c), 0.0), 1.0))) for c in rgba[:3])


def geom_rgba(model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """A geom's colour: its material's when it has one (MuJoCo's own precedence)."""
    mat_id = int(model.geom_matid[geom_id])
    return model.mat_rgba[mat_id] if mat_id >= 0 else model.geom_rgba[geom_id]


def yaw_from_wxyz(wxyz: Sequence[float]) -> float:
    """Heading ψ [rad]: the angle of the body's x axis projected on the ground."""
    w, x, y, z = (float(c) for c in wxyz)
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def wxyz_from_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    return (float(np.cos(yaw_rad / 2)), 0.0, 0.0, float(np.sin(yaw_rad / 2)))


def matrix_from_wxyz(wxyz: Sequence[float]) -> np.ndarray:
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, np.asarray(wxyz, dtype=float))
    return mat.reshape(3, 3)


def wxyz_from_matrix(rotation: np.ndarray) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.asarray(rotation, dtype=float).reshape(9))
    return quat


def rpy_from_matrix(rotation: np.ndarray) -> tuple[float, float, float]:
    """Roll-pitch-yaw with R = Rz(yaw) Ry(pitch) Rx(roll) (the usual ZYX convention)."""
    r = np.asarray(rotation)
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


def matrix_from_rpy(rpy: Sequence[float]) -> np.ndarray:
    roll, pitch, yaw = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def rot_z(yaw_rad: float) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class HeadingFrame:
    """The heading frame (docs/architecture.md): origin on the axle midpoint at wheel height,
    x along the heading ψ, z up."""

    origin_world_m: np.ndarray
    heading_rad: float

    def to_heading(self, p_world_m: np.ndarray, r_world: np.ndarray | None = None):
        rz_t = rot_z(self.heading_rad).T
        p = rz_t @ (np.asarray(p_world_m, dtype=float) - self.origin_world_m)
        return p, (None if r_world is None else rz_t @ r_world)

    def to_world(self, p_heading_m: np.ndarray, r_heading: np.ndarray | None = None):
        rz = rot_z(self.heading_rad)
        p = rz @ np.asarray(p_heading_m, dtype=float) + self.origin_world_m
        return p, (None if r_heading is None else rz @ r_heading)


class Kinematics:
    """Private MjData for forward kinematics of snapshot qpos (never the sim's data)."""

    def __init__(self, robot):
        self.robot = robot
        self.model: mujoco.MjModel = robot.mj_model
        self.data = mujoco.MjData(self.model)
        self.data.qpos[:] = robot.initial_qpos()
        mujoco.mj_kinematics(self.model, self.data)
        self._base_id = self.body_id(robot.frames["base_body"])

    def body_id(self, name: str) -> int:
        bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            raise KeyError(f"body {name!r} not in {self.robot.name}")
        return bid

    def site_id(self, name: str) -> int:
        sid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)
        if sid < 0:
            raise KeyError(f"site {name!r} not in {self.robot.name}")
        return sid

    def update(self, qpos: Sequence[float]) -> None:
        qpos = np.asarray(qpos, dtype=float)
        if qpos.shape != (self.model.nq,) or not np.isfinite(qpos).all():
            return  # a malformed snapshot keeps the last pose rather than breaking the view
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)  # subtree_com: mj_kinematics leaves it at zero

    def heading_frame(self) -> HeadingFrame:
        """From the base body: its origin is the axle midpoint (MJCF convention)."""
        base = self.data.xpos[self._base_id].copy()
        base[2] = self.robot.wheel_radius_m
        heading = 0.0 if self.robot.planar else yaw_from_wxyz(self.data.xquat[self._base_id])
        return HeadingFrame(base, heading)

    def base_ground_xy_m(self) -> np.ndarray:
        return self.data.xpos[self._base_id][:2].copy()

    def forward_speed_mps(self, qvel: Sequence[float]) -> float:
        """ẋ: the base's velocity along the heading (MuJoCo: a free joint's linear velocity is
        in the world frame; planar root_x is world x)."""
        qvel = np.asarray(qvel, dtype=float)
        if self.robot.planar:
            return float(qvel[self.robot.mj_joint_dof_adr("root_x")])
        heading = self.heading_frame().heading_rad
        return float(np.cos(heading) * qvel[0] + np.sin(heading) * qvel[1])

    def com_world_m(self) -> np.ndarray:
        """Whole-robot CoM (subtree of the base body: robot only, not the free cup)."""
        return self.data.subtree_com[self._base_id].copy()

    def site_pose_world(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        sid = self.site_id(name)
        return self.data.site_xpos[sid].copy(), self.data.site_xmat[sid].reshape(3, 3).copy()


def capsule_parts(radius: float, half_length: float):
    """A capsule as (cylinder, two sphere offsets) along z."""
    return (radius, 2.0 * half_length), ((0.0, 0.0, half_length), (0.0, 0.0, -half_length))


class RobotScene:
    """All bodies of the MuJoCo model under `root`, one frame per body."""

    def __init__(
        self,
        scene: viser.SceneApi,
        kinematics: Kinematics,
        root: str = "/robot",
        color: tuple[int, int, int] | None = None,
        opacity: float | None = None,
    ):
        self.scene, self.kin, self.root = scene, kinematics, root
        model = kinematics.model
        # An explicit root: removing it removes every body and geom (viser cascades), so the
        # scene can be rebuilt for another robot.
        self.root_frame = scene.add_frame(root, show_axes=False)
        self.body_frames: dict[int, viser.FrameHandle] = {}
        for body_id in range(1, model.nbody):
            self.body_frames[body_id] = scene.add_frame(f"{root}/b{body_id}", show_axes=False)
        for geom_id in range(model.ngeom):
            body_id = int(model.geom_bodyid[geom_id])
            rgba = geom_rgba(model, geom_id)
            if rgba[3] <= 0.0:
                continue  # invisible in MuJoCo too
            parent = f"{root}/b{body_id}" if body_id > 0 else root
            alpha = opacity if opacity is not None else (None if rgba[3] >= 1.0 else rgba[3])
            self._add_geom(f"{parent}/g{geom_id}", geom_id, color or rgb255(rgba), alpha)
        self.update()

    def _add_geom(self, name: str, gid: int, color, opacity: float | None) -> None:
        model, scene = self.kin.model, self.scene
        gtype, size = int(model.geom_type[gid]), model.geom_size[gid]
        pose = {"position": model.geom_pos[gid].copy(), "wxyz": model.geom_quat[gid].copy()}
        common = {"color": color, "opacity": opacity, **pose}
        g = mujoco.mjtGeom
        if gtype == g.mjGEOM_BOX:
            scene.add_box(name, dimensions=2.0 * size, **common)
        elif gtype == g.mjGEOM_SPHERE:
            scene.add_icosphere(name, radius=float(size[0]), **common)
        elif gtype == g.mjGEOM_ELLIPSOID:
            scene.add_icosphere(name, radius=1.0, scale=tuple(size), **common)
        elif gtype == g.mjGEOM_CYLINDER:
            scene.add_cylinder(name, radius=float(size[0]), height=2.0 * float(size[1]), **common)
        elif gtype == g.mjGEOM_CAPSULE:
            (radius, height), ends = capsule_parts(float(size[0]), float(size[1]))
            scene.add_frame(name, show_axes=False, **pose)
            scene.add_cylinder(
                f"{name}/c", radius=radius, height=height, color=color, opacity=opacity
            )
            for i, end in enumerate(ends):
                scene.add_icosphere(
                    f"{name}/s{i}", radius=radius, color=color, opacity=opacity, position=end
                )
        elif gtype == g.mjGEOM_MESH:
            vertices, faces = mesh_arrays(model, int(model.geom_dataid[gid]))
            scene.add_mesh_simple(name, vertices, faces, **common)
        # planes are drawn as the ground grid; heightfields/SDFs are not part of our robots

    def update(self) -> None:
        """Pose every body frame from the kinematics' current data (call inside atomic())."""
        data = self.kin.data
        for body_id, frame in self.body_frames.items():
            frame.position = data.xpos[body_id]
            frame.wxyz = data.xquat[body_id]

    def set_visible(self, visible: bool) -> None:
        if self.root_frame.visible != visible:
            self.root_frame.visible = visible

    def remove(self) -> None:
        self.root_frame.remove()
        self.body_frames = {}


def mesh_arrays(model: mujoco.MjModel, mesh_id: int) -> tuple[np.ndarray, np.ndarray]:
    vadr, vnum = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
    fadr, fnum = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
    return model.mesh_vert[vadr : vadr + vnum].copy(), model.mesh_face[fadr : fadr + fnum].copy()


def polyline_segments(points_xyz: np.ndarray) -> np.ndarray:
    """(N, 3) polyline → (N-1, 2, 3) segments for `add_line_segments`."""
    pts = np.asarray(points_xyz, dtype=np.float32)
    return np.stack([pts[:-1], pts[1:]], axis=1)


def ground_path(xy: Sequence[Sequence[float]] | None, max_points: int = 400) -> np.ndarray | None:
    """[[x, y], ...] → (N, 3) points at PATH_Z_M, decimated; None when not drawable."""
    if xy is None:
        return None
    arr = np.asarray(xy, dtype=float)
    if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 2 or not np.isfinite(arr).all():
        return None
    stride = max(1, int(np.ceil(arr.shape[0] / max_points)))
    arr = arr[::stride]
    return np.column_stack([arr[:, 0], arr[:, 1], np.full(arr.shape[0], PATH_Z_M)])


class PathLine:
    """A ground path drawn as line segments; redrawn only when its points change."""

    def __init__(self, scene: viser.SceneApi, name: str, color, thickness_m: float):
        self.scene, self.name, self.color, self.thickness_m = scene, name, color, thickness_m
        self.handle: viser.LineSegmentsHandle | None = None
        self._last: np.ndarray | None = None
        self._source: object = None

    def set_xy(self, xy) -> None:
        """A path given as [[x, y], ...]; the same object as last time costs nothing (snapshots
        share one array until the controller has a new plan / MPC result)."""
        if xy is not None and xy is self._source:
            return
        self._source = xy
        self.set(ground_path(xy))

    def set(self, points: np.ndarray | None) -> None:
        if points is None:
            if self.handle is not None and self.handle.visible:
                self.handle.visible = False
            return
        if (
            self._last is not None
            and self._last.shape == points.shape
            and np.allclose(self._last, points, atol=1e-4)
        ):
            if not self.handle.visible:
                self.handle.visible = True
            return
        self._last = points
        segments = polyline_segments(points)
        if self.handle is None:
            self.handle = self.scene.add_line_segments(
                self.name, segments, colors=self.color, thickness=self.thickness_m
            )
        else:
            self.handle.points = segments
            self.handle.visible = True


class Overlays:
    """CoM marker + ground projection, DDP plan and MPC prediction paths."""

    def __init__(self, scene: viser.SceneApi):
        self.com = scene.add_icosphere("/overlay/com", radius=0.04, color=COM_COLOR)
        self.com_ground = scene.add_cylinder(
            "/overlay/com_ground", radius=0.06, height=0.004, color=COM_COLOR, opacity=0.6
        )
        self.plan = PathLine(scene, "/overlay/ddp_plan", PLAN_COLOR, 0.02)
        self.mpc = PathLine(scene, "/overlay/mpc_prediction", MPC_COLOR, 0.035)

    def update(self, com_world_m: np.ndarray, plan_xy, mpc_pred_xy) -> None:
        """CoM [m, world]; the DDP plan's and the MPC prediction's ground paths ([[x, y], ...],
        world frame, or None)."""
        if np.isfinite(com_world_m).all():
            self.com.position = com_world_m
            self.com_ground.position = (com_world_m[0], com_world_m[1], 0.003)
        self.plan.set_xy(plan_xy)
        self.mpc.set_xy(mpc_pred_xy)


def add_environment(server: viser.ViserServer, look_at_m: np.ndarray) -> None:
    """Ground grid, lights and a camera looking at the robot from the front-left."""
    scene = server.scene
    scene.add_grid(
        "/ground",
        width=GROUND_GRID_SIZE_M,
        height=GROUND_GRID_SIZE_M,
        cell_size=0.25,
        section_size=1.0,
        cell_color=(205, 208, 212),
        section_color=(150, 155, 162),
        plane_color=(238, 240, 242),
        plane_opacity=1.0,
        shadow_opacity=0.25,
        position=(0.0, 0.0, -0.001),
    )
    scene.set_up_direction("+z")
    # viser's default lights + environment map light the primitives well; shadows on.
    scene.configure_default_lights(enabled=True, cast_shadow=True)
    aim_initial_camera(server, look_at_m)


CAMERA_LOOK_OFFSET_M = np.array([0.9, 0.0, -0.35])  # look a little ahead of the robot, lower
CAMERA_EYE_OFFSET_M = np.array([0.3, -3.3, 1.25])  # from its right-front, a little above


def aim_initial_camera(server: viser.ViserServer, robot_point_m: np.ndarray) -> None:
    """The camera new clients start with (and "Reset View" returns to): the robot and the
    ground ahead of it, where goals and plans are, both in view."""
    look_at = np.asarray(robot_point_m, dtype=float) + CAMERA_LOOK_OFFSET_M
    server.initial_camera.look_at = tuple(look_at)
    server.initial_camera.position = tuple(look_at + CAMERA_EYE_OFFSET_M)
    server.initial_camera.up = (0.0, 0.0, 1.0)
