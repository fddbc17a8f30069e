"""Where things are on a browser's screen: world points projected with the camera the browser
itself reported to viser (`client.camera`: pose, vertical fov, image size), so a test can aim
Playwright's mouse at a gizmo or check that the robot's pixels are in view."""

from __future__ import annotations

import mujoco
import numpy as np

from web.scene import matrix_from_wxyz


def project(camera, points_world_m) -> np.ndarray:
    """(N, 3) world points → (N, 3): pixel u (right), v (down) in the canvas and depth [m].
    viser's camera is OpenCV-like: +z forward, +y down; `wxyz` is the camera's orientation in
    the world; `fov` the vertical field of view."""
    pts = np.atleast_2d(np.asarray(points_world_m, dtype=float))
    r_world_cam = matrix_from_wxyz(camera.wxyz)
    p_cam = (pts - np.asarray(camera.position)) @ r_world_cam  # R^T (p - c), row-wise
    height, width = float(camera.image_height), float(camera.image_width)
    focal_px = 0.5 * height / np.tan(0.5 * float(camera.fov))
    depth = p_cam[:, 2]
    u = 0.5 * width + focal_px * p_cam[:, 0] / depth
    v = 0.5 * height + focal_px * p_cam[:, 1] / depth
    return np.column_stack([u, v, depth])


def robot_box_corners(kin) -> np.ndarray:
    """The 8 corners of the world box around the robot's geoms (bounding spheres), bodies of
    the robot's subtree only (not the cup or the tray's free bodies)."""
    model, data = kin.model, kin.data
    base = kin.body_id(kin.robot.frames["base_body"])
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for gid in range(model.ngeom):
        body = int(model.geom_bodyid[gid])
        if body == 0 or not _in_subtree(model, body, base):
            continue
        if model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        r = float(model.geom_rbound[gid])
        lo = np.minimum(lo, data.geom_xpos[gid] - r)
        hi = np.maximum(hi, data.geom_xpos[gid] + r)
    return np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )


def _in_subtree(model, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return False


def screen_box(camera, points_world_m) -> tuple[float, float, float, float]:
    """(u_min, v_min, u_max, v_max) [px] of the points' projection."""
    uvd = project(camera, points_world_m)
    return (
        float(uvd[:, 0].min()),
        float(uvd[:, 1].min()),
        float(uvd[:, 0].max()),
        float(uvd[:, 1].max()),
    )
