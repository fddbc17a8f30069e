"""Each client's camera (issue 19, item 1): follow mode shifts it with the robot but never while
its user moves the camera (it catches up after), and "Frame robot" puts the robot in view.
A viser client over the browser's wire format (webkit.WireClient) stands in for the browser:
its camera messages are what a user's orbit sends."""

from __future__ import annotations

import time

import numpy as np
import pytest
from view import project
from webkit import WireClient, wait_for

from web.ui import CAMERA_ECHO_S

pytestmark = pytest.mark.e2e


def _user_orbits(wire: WireClient, position) -> None:
    wire.send(
        "ViewerCameraMessage",
        wxyz=[1.0, 0.0, 0.0, 0.0],
        position=[float(c) for c in position],
        fov=1.0,
        near=0.01,
        far=1000.0,
        image_height=720,
        image_width=1280,
        look_at=[0.0, 0.0, 0.5],
        up_direction=[0.0, 0.0, 1.0],
    )


def test_follow_waits_for_the_users_orbit_then_catches_up(ui, monkeypatch):
    import web.ui

    hold_s = 3.0  # long: the checks inside the hold must not race it on a loaded machine
    monkeypatch.setattr(web.ui, "CAMERA_USER_HOLD_S", hold_s)
    kin = ui.ui.kin
    robot_xy = {"now": kin.base_ground_xy_m()}
    base = robot_xy["now"].copy()
    # The render thread follows what the kinematics say: here, where the test moves the robot.
    monkeypatch.setattr(kin, "base_ground_xy_m", lambda: robot_xy["now"].copy())
    wire = WireClient(ui.url)
    try:
        assert wait_for(lambda: len(ui.ui.client_ids()) == 1, 10)
        panel = ui.ui.panels[ui.ui.client_ids()[0]]
        camera = panel.client.camera
        assert wait_for(lambda: not panel._user_moving_camera(), hold_s + 5)  # connect's message
        start = camera.position.copy()
        robot_xy["now"] = base + [0.5, 0.0]
        assert wait_for(lambda: np.allclose(camera.position - start, [0.5, 0, 0], atol=1e-9), 10)

        time.sleep(CAMERA_ECHO_S + 0.1)  # sooner, it would pass for the echo of our write
        _user_orbits(wire, camera.position + [0.0, 0.3, 0.0])
        assert wait_for(lambda: panel._user_moving_camera(), 5), "the orbit was not seen"
        orbited = camera.position.copy()
        robot_xy["now"] = base + [1.0, 0.0]  # the robot drives on during the orbit
        time.sleep(0.5)  # five GUI updates
        assert panel._user_moving_camera(), "the machine was too slow for this check"
        np.testing.assert_allclose(camera.position, orbited, atol=1e-9)

        # Once the user lets go, the camera catches up with the robot's whole displacement.
        assert wait_for(
            lambda: np.allclose(camera.position - orbited, [0.5, 0, 0], atol=1e-9), hold_s + 10
        ), camera.position - orbited
    finally:
        wire.close()


def test_frame_robot_puts_the_robot_in_view(ui):
    wire = WireClient(ui.url)
    try:
        assert wait_for(lambda: len(ui.ui.client_ids()) == 1, 10)
        panel = ui.ui.panels[ui.ui.client_ids()[0]]
        camera = panel.client.camera
        # The user has looked away: far off, at the sky.
        camera.look_at = (40.0, 40.0, 5.0)
        camera.position = (60.0, 60.0, 6.0)
        panel.frame_robot()
        com = ui.ui.kin.com_world_m()
        u, v, depth = project(camera, [com])[0]
        assert depth > 0 and 0 < u < 1280 and 0 < v < 720, (u, v, depth)
        assert abs(u - 640) < 300 and abs(v - 360) < 250, "the robot is near the middle"
    finally:
        wire.close()
