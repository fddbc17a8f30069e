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

from web.scene import framing_camera
from web.ui import CAMERA_ECHO_S

pytestmark = pytest.mark.e2e


def _user_orbits(wire: WireClient, position, look_at=(0.0, 0.0, 0.5)) -> None:
    wire.send(
        "ViewerCameraMessage",
        wxyz=[1.0, 0.0, 0.0, 0.0],
        position=[float(c) for c in position],
        fov=1.0,
        near=0.01,
        far=1000.0,
        image_height=720,
        image_width=1280,
        look_at=[float(c) for c in look_at],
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


def test_framing_at_connect_outlasts_the_pages_older_reports(ui, monkeypatch):
    """A page's first reports carry viser's default camera, from before it applied any the
    server sent: it is framed at connect from the default side, and follow mode waits until
    the page shows that framing rather than shifting an older pose."""
    kin = ui.ui.kin
    robot_xy = {"now": kin.base_ground_xy_m()}
    base = robot_xy["now"].copy()
    monkeypatch.setattr(kin, "base_ground_xy_m", lambda: robot_xy["now"].copy())
    wire = WireClient(ui.url)  # its first report: (3, -3, 1.5), not the framing
    try:
        assert wait_for(lambda: len(ui.ui.client_ids()) == 1, 10)
        panel = ui.ui.panels[ui.ui.client_ids()[0]]
        camera = panel.client.camera
        goal = ui.ui._latest.targets["goal"]
        look_at, eye = framing_camera(kin.com_world_m(), None, (goal["x"], goal["y"]))
        np.testing.assert_allclose(camera.position, eye, atol=1e-9)
        np.testing.assert_allclose(camera.look_at, look_at, atol=1e-9)

        _user_orbits(wire, [3.0, -3.0, 1.5])  # the page, not yet showing the framing
        assert wait_for(lambda: np.allclose(camera.position, [3.0, -3.0, 1.5]), 5)
        robot_xy["now"] = base + [0.5, 0.0]
        time.sleep(0.5)  # five GUI updates
        np.testing.assert_allclose(camera.position, [3.0, -3.0, 1.5], atol=1e-9)

        _user_orbits(wire, eye, look_at)  # the page shows the framing: follow goes on from it
        assert wait_for(lambda: np.allclose(camera.position - eye, [0.5, 0, 0], atol=1e-9), 10)
    finally:
        wire.close()
