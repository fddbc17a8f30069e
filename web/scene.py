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
LIMIT_COLOR = (255, 60, 30)  # a link whose joint's torque is at its limit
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
        mujoco.mj_comPos(self.model, self.data)  # the initial camera aims at this CoM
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
        self.geom_handles: dict[int, list] = {}  # body id → its clickable primitives
        self._colors: dict[int, tuple] = {}  # id(handle) → its own colour
        self._highlighted: frozenset[int] = frozenset()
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
        added = []
        if gtype == g.mjGEOM_BOX:
            added.append(scene.add_box(name, dimensions=2.0 * size, **common))
        elif gtype == g.mjGEOM_SPHERE:
            added.append(scene.add_icosphere(name, radius=float(size[0]), **common))
        elif gtype == g.mjGEOM_ELLIPSOID:
            added.append(scene.add_icosphere(name, radius=1.0, scale=tuple(size), **common))
        elif gtype == g.mjGEOM_CYLINDER:
            added.append(
                scene.add_cylinder(
                    name, radius=float(size[0]), height=2.0 * float(size[1]), **common
                )
            )
        elif gtype == g.mjGEOM_CAPSULE:
            (radius, height), ends = capsule_parts(float(size[0]), float(size[1]))
            scene.add_frame(name, show_axes=False, **pose)
            added.append(
                scene.add_cylinder(
                    f"{name}/c", radius=radius, height=height, color=color, opacity=opacity
                )
            )
            for i, end in enumerate(ends):
                added.append(
                    scene.add_icosphere(
                        f"{name}/s{i}", radius=radius, color=color, opacity=opacity, position=end
                    )
                )
        elif gtype == g.mjGEOM_MESH:
            vertices, faces = mesh_arrays(model, int(model.geom_dataid[gid]))
            added.append(scene.add_mesh_simple(name, vertices, faces, **common))
        # planes are drawn as the ground grid; heightfields/SDFs are not part of our robots
        self.geom_handles.setdefault(int(model.geom_bodyid[gid]), []).extend(added)
        self._colors.update({id(h): color for h in added})

    def update(self) -> None:
        """Pose every body frame from the kinematics' current data (call inside atomic())."""
        data = self.kin.data
        for body_id, frame in self.body_frames.items():
            frame.position = data.xpos[body_id]
            frame.wxyz = data.xquat[body_id]

    def highlight(self, body_ids: set[int] | frozenset[int]) -> None:
        """Tint these bodies LIMIT_COLOR (e.g. the links whose joint is at its torque limit),
        the others their own colour; only what changed is sent."""
        body_ids = frozenset(body_ids)
        if body_ids == self._highlighted:
            return
        for body_id in body_ids ^ self._highlighted:
            for handle in self.geom_handles.get(body_id, []):
                handle.color = LIMIT_COLOR if body_id in body_ids else self._colors[id(handle)]
        self._highlighted = body_ids

    def set_visible(self, visible: bool) -> None:
        if self.root_frame.visible != visible:
            self.root_frame.visible = visible

    def remove(self) -> None:
        self.root_frame.remove()
        self.body_frames, self.geom_handles = {}, {}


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

    def set_segments(self, segments: np.ndarray) -> None:
        """(N, 2, 3) segments drawn as they are (not a polyline)."""
        segments = np.asarray(segments, dtype=np.float32)
        if not self._shown_unchanged(segments):
            self._draw(segments, segments)

    def set(self, points: np.ndarray | None) -> None:
        if points is None:
            if self.handle is not None and self.handle.visible:
                self.handle.visible = False
            return
        if not self._shown_unchanged(points):
            self._draw(points, polyline_segments(points))

    def _shown_unchanged(self, key: np.ndarray) -> bool:
        """Shown again (if hidden) and True when `key` is what was drawn last."""
        last = self._last
        if last is None or last.shape != key.shape or not np.allclose(last, key, atol=1e-4):
            return False
        if not self.handle.visible:
            self.handle.visible = True
        return True

    def _draw(self, key: np.ndarray, segments: np.ndarray) -> None:
        self._last = key
        if self.handle is None:
            self.handle = self.scene.add_line_segments(
                self.name, segments, colors=self.color, thickness=self.thickness_m
            )
        else:
            self.handle.points = segments
            self.handle.visible = True


PUSH_COLOR = (220, 40, 160)
SPRING_COLOR = (250, 170, 0)
PUSH_ARROW_M_PER_N = 1.0 / 200.0  # a 200 N push is drawn 1 m long


def arrow_segments(tail_m: np.ndarray, head_m: np.ndarray) -> np.ndarray:
    """(3, 2, 3) segments: the shaft and two barbs of an arrow from tail to head [m, world]."""
    tail, head = np.asarray(tail_m, float), np.asarray(head_m, float)
    shaft = head - tail
    length = float(np.linalg.norm(shaft))
    if length < 1e-6 or not np.isfinite(shaft).all():
        return np.zeros((0, 2, 3), dtype=np.float32)
    direction = shaft / length
    side = np.cross(direction, [0.0, 0.0, 1.0])
    if np.linalg.norm(side) < 1e-6:  # a vertical arrow: barbs in the x-z plane
        side = np.array([1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    barb = min(0.25 * length, 0.12)
    left = head - barb * direction + 0.5 * barb * side
    right = head - barb * direction - 0.5 * barb * side
    return np.array([[tail, head], [head, left], [head, right]], dtype=np.float32)


class ArrowSet:
    """Arrows drawn as one line-segments node; hidden when there are none."""

    def __init__(self, scene: viser.SceneApi, name: str, color, thickness_m: float):
        self.line = PathLine(scene, name, color, thickness_m)

    def set(self, arrows: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        segments = [arrow_segments(tail, head) for tail, head in arrows]
        segments = [s for s in segments if len(s)]
        if not segments:
            self.line.set(None)
            return
        self.line.set_segments(np.concatenate(segments))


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


CONTACT_COLOR = (20, 150, 220)
SUPPORT_COLOR = (60, 60, 60)
EE_ERROR_COLOR = (230, 60, 60)
CONTACT_ARROW_M_PER_N = 1.0 / 400.0  # a 400 N normal force is drawn 1 m long


class PhysicsOverlays:
    """What MuJoCo's simulate shows and a snapshot's qpos alone does not: contact points with
    their normal forces (mj_forward on the view's private MjData with the snapshot's qvel and
    torques: the sim's own data is never touched), the CoM's drop line to the ground, the
    wheel-axle support line on the ground, and each end-effector's actual site against its
    target. Each part can be shown or hidden (`set_visible`)."""

    PARTS = ("contacts", "support", "ee_error")

    def __init__(self, scene: viser.SceneApi, kin: Kinematics, root: str = "/overlay/physics"):
        self.kin = kin
        robot = kin.robot
        self.root = scene.add_frame(root, show_axes=False)
        self.contacts = ArrowSet(scene, f"{root}/contacts", CONTACT_COLOR, 0.012)
        self.contact_points = None
        self.support = PathLine(scene, f"{root}/support", SUPPORT_COLOR, 0.02)
        self.com_drop = PathLine(scene, f"{root}/com_drop", COM_COLOR, 0.008)
        self.ee_error = PathLine(scene, f"{root}/ee_error", EE_ERROR_COLOR, 0.008)
        self.ee_sites = [
            kin.site_id(site) for site in robot.frames.get("end_effectors", {}).values()
        ]
        self.ee_actual = [
            scene.add_icosphere(f"{root}/ee_actual{i}", radius=0.018, color=(60, 60, 60))
            for i in range(len(self.ee_sites))
        ]
        self._wheel_bodies = [
            int(kin.model.jnt_bodyid[kin.model.joint(name).id]) for name in robot.wheel_joints
        ]
        self.shown = {"contacts": False, "support": True, "ee_error": True}
        self._data = mujoco.MjData(kin.model)  # contacts: its own data, forward-simulated

    def set_visible(self, part: str, visible: bool) -> None:
        self.shown[part] = bool(visible)
        if part == "contacts" and not visible:
            self.contacts.set([])
        if part == "support" and not visible:
            self.support.set(None)
            self.com_drop.set(None)
        if part == "ee_error" and not visible:
            self.ee_error.set(None)
            for sphere in self.ee_actual:
                sphere.visible = False

    def update(self, snap, com_world_m: np.ndarray, ee_targets_world_m: list[np.ndarray]) -> None:
        """Call inside atomic(), after the kinematics took the snapshot's qpos."""
        data = self.kin.data
        if self.shown["support"]:
            wheels = np.array([data.xpos[b] for b in self._wheel_bodies])
            if len(wheels) >= 2:
                wheels[:, 2] = PATH_Z_M
                self.support.set(wheels)
            if np.isfinite(com_world_m).all():
                foot = np.array([com_world_m[0], com_world_m[1], PATH_Z_M])
                self.com_drop.set(np.array([com_world_m, foot]))
        if self.shown["ee_error"]:
            segments = []
            for sid, sphere, target in zip(
                self.ee_sites, self.ee_actual, ee_targets_world_m, strict=False
            ):
                actual = data.site_xpos[sid].copy()
                sphere.position = actual
                if not sphere.visible:
                    sphere.visible = True
                segments.append([actual, np.asarray(target, dtype=float)])
            if segments:
                self.ee_error.set_segments(np.array(segments))
        if self.shown["contacts"]:
            self.contacts.set(self._contact_arrows(snap))

    def _contact_arrows(self, snap) -> list[tuple[np.ndarray, np.ndarray]]:
        model, d = self.kin.model, self._data
        qpos, qvel = np.asarray(snap.qpos, float), np.asarray(snap.qvel, float)
        if qpos.shape != (model.nq,) or qvel.shape != (model.nv,):
            return []
        d.qpos[:], d.qvel[:] = qpos, qvel
        tau = getattr(snap, "tau_nm", None)
        if tau is not None and np.shape(tau) == (model.nu,):
            d.ctrl[:] = tau
        mujoco.mj_forward(model, d)
        arrows, wrench = [], np.zeros(6)
        for i in range(d.ncon):
            contact = d.contact[i]
            mujoco.mj_contactForce(model, d, i, wrench)
            normal = np.asarray(contact.frame[:3])
            # the force on geom2 from geom1 along the normal (which points geom1 → geom2)
            tip = contact.pos + CONTACT_ARROW_M_PER_N * float(wrench[0]) * normal
            arrows.append((contact.pos.copy(), tip))
        return arrows

    def remove(self) -> None:
        self.root.remove()


GOAL_COLOR = (30, 170, 80)
GOAL_GIZMO_PX = 120.0  # handles sized in screen pixels (viser's `fixed`): graspable at any zoom
GOAL_POLE_M = 1.2  # the marker's pole: its top stands clear of the robots (wip7, Krang)


def goal_gizmo_options(planar: bool) -> dict:
    """The ground goal's handles: only those that apply. x (and y on the ground plane unless
    the robot is planar), the heading ring about z where the planner takes a heading (the
    8-state WIPM: not planar). Drawn over the robot (no depth test) so it is never hidden."""
    return {
        "fixed": True,
        "scale": GOAL_GIZMO_PX,
        "line_width": 3.0,
        "active_axes": (True, not planar, False),
        "disable_sliders": planar,
        "disable_rotations": planar,
        "depth_test": False,
    }


def add_goal_marker(scene: viser.SceneApi, parent: str) -> None:
    """What the goal looks like under its handles: a disc on the ground, a pole and a ball
    above the robot's height and a label, so it reads as a goal from any view."""
    scene.add_cylinder(
        f"{parent}/disc",
        radius=0.22,
        height=0.01,
        color=GOAL_COLOR,
        opacity=0.75,
        position=(0.0, 0.0, 0.008),
    )
    scene.add_cylinder(
        f"{parent}/pole",
        radius=0.012,
        height=GOAL_POLE_M,
        color=GOAL_COLOR,
        position=(0.0, 0.0, GOAL_POLE_M / 2),
    )
    scene.add_icosphere(
        f"{parent}/top", radius=0.05, color=GOAL_COLOR, position=(0.0, 0.0, GOAL_POLE_M)
    )
    scene.add_label(
        f"{parent}/label", "goal: drag the arrows", position=(0.0, 0.0, GOAL_POLE_M + 0.12)
    )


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


CAMERA_VIEW_DIR = np.array([-0.25, -1.0, 0.42])  # from the right, a little behind and above
CAMERA_FOV_RAD = np.radians(55.0)  # vertical; viser's 75° left the robot small in empty floor
CAMERA_MIN_DISTANCE_M = 4.0  # the whole of a 1.7 m robot in view, with margin
CAMERA_GOAL_RANGE_M = 8.0  # a goal this close is framed with the robot, a farther one is not


def aim_initial_camera(
    server: viser.ViserServer, robot_point_m: np.ndarray, goal_xy_m: Sequence[float] | None = None
) -> None:
    """The camera new clients start with (and "Reset View" returns to): the robot, and the
    goal when it is near, both in view."""
    look_at, eye = framing_camera(robot_point_m, goal_xy_m=goal_xy_m)
    if not np.isclose(server.initial_camera.fov, CAMERA_FOV_RAD):
        server.initial_camera.fov = CAMERA_FOV_RAD
    server.initial_camera.look_at = tuple(look_at)
    server.initial_camera.position = tuple(eye)
    server.initial_camera.up = (0.0, 0.0, 1.0)


def framing_camera(
    robot_point_m: np.ndarray,
    view_dir_m: np.ndarray | None = None,
    goal_xy_m: Sequence[float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(look_at, eye) [m, world] with the robot (its CoM `robot_point_m`) in view, and the goal
    on the ground at `goal_xy_m` too when it is within CAMERA_GOAL_RANGE_M. `view_dir_m`
    (eye - look_at of the user's current view) keeps the side the user looks from, at the
    default elevation."""
    robot = np.asarray(robot_point_m, dtype=float)
    look_at = np.array([robot[0], robot[1], 0.75 * robot[2]])
    distance_m = CAMERA_MIN_DISTANCE_M
    if goal_xy_m is not None and np.isfinite(goal_xy_m).all():
        gap = np.asarray(goal_xy_m, dtype=float)[:2] - robot[:2]
        if 0.3 < np.linalg.norm(gap) < CAMERA_GOAL_RANGE_M:
            look_at[:2] += 0.38 * gap  # a little toward the robot: it is nearer, so larger
            distance_m = max(distance_m, 0.85 * float(np.linalg.norm(gap)) + 1.6)
    direction = CAMERA_VIEW_DIR
    if view_dir_m is not None and np.isfinite(view_dir_m).all():
        ground = np.asarray(view_dir_m, dtype=float)[:2]
        if np.linalg.norm(ground) > 1e-6:
            ground = ground / np.linalg.norm(ground) * np.linalg.norm(CAMERA_VIEW_DIR[:2])
            direction = np.array([ground[0], ground[1], CAMERA_VIEW_DIR[2]])
    direction = direction / np.linalg.norm(direction)
    return look_at, look_at + distance_m * direction
