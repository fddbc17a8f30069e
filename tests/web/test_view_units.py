"""Pure parts of the view of issue 19: framing, log sliders, plot axes, the key script, the
goal's handles, arrows, and the contact overlay's forces."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import viser
from webkit import free_port

from robots import load_robot
from web.keys import TELEOP_KEY_CODES, keys_script
from web.plots import PLOTS, nice_step, readout_markdown, series_config, y_range
from web.scene import (
    CONTACT_ARROW_M_PER_N,
    Kinematics,
    PhysicsOverlays,
    arrow_segments,
    framing_camera,
    goal_gizmo_options,
)
from web.ui import log10_clipped, log_marks


def test_framing_keeps_robot_and_near_goal_in_front_of_the_camera():
    robot = np.array([1.0, 2.0, 0.7])
    look_at, eye = framing_camera(robot, goal_xy_m=(6.0, 2.0))
    assert robot[0] < look_at[0] < 6.0, "looks between the robot and the goal"
    assert eye[2] > look_at[2] > 0.0, "from above, at the robot's height"
    assert np.linalg.norm(eye - look_at) >= 4.0
    # A goal far away is not framed: the robot alone, close.
    far_look, far_eye = framing_camera(robot, goal_xy_m=(500.0, 0.0))
    np.testing.assert_allclose(far_look[:2], robot[:2])
    # The user's side is kept.
    _, side_eye = framing_camera(robot, view_dir_m=np.array([3.0, 0.0, 1.0]))
    assert side_eye[0] > robot[0] + 2.0


def test_goal_handles_are_only_those_that_apply():
    planar = goal_gizmo_options(planar=True)
    assert planar["active_axes"] == (True, False, False) and planar["disable_rotations"]
    spatial = goal_gizmo_options(planar=False)
    assert spatial["active_axes"] == (True, True, False)  # x, y, the ring about z
    assert not spatial["disable_rotations"] and not spatial["depth_test"] and spatial["fixed"]


def test_log_slider_positions_and_marks():
    assert log10_clipped(10.0, -3, 3) == 1.0
    assert log10_clipped(0.0, -3, 3) == -3  # 0 sits at the low end (exact entry allows it)
    assert log10_clipped(1e9, -3, 3) == 3
    assert log10_clipped(float("nan"), -3, 3) == -3
    marks = log_marks(-3, 3)
    assert marks[0] == (-3.0, "0.001") and marks[-1] == (3.0, "1000") and len(marks) == 7


def test_plot_axes_are_readable_for_a_flat_line():
    """The ẋ axis whose ticks all read 0.004: a flat line gets at least min_span of axis."""
    flat = (np.full(50, 0.004),)
    lo, hi = y_range(flat, 0.1)
    assert hi - lo >= 0.1 and lo <= 0.004 <= hi
    for span in (0.013, 0.1, 7.0, 450.0):
        mantissa = nice_step(span) / 10.0 ** np.floor(np.log10(nice_step(span)))
        assert round(mantissa, 9) in (1.0, 2.0, 5.0) and 4 <= span / nice_step(span) <= 10
    lo, hi = y_range((np.array([0.0, 10.0]),), 0.1)
    assert -3.0 <= lo < 0.0 and 10.0 < hi <= 13.0, (lo, hi)
    spec = PLOTS[1]
    assert [s["label"] for s in series_config(spec)] == ["t [s]", "robot", "plan"]
    assert "world x" in spec.title
    data = {spec.key: (np.zeros(3), np.ones(3), 2 * np.ones(3))}
    assert readout_markdown(data) == f"{spec.title}: robot **1** · plan **2**"


def test_keys_script_carries_the_teleop_state():
    on, off = keys_script(True), keys_script(False)
    assert "state.teleop = true" in on and "state.teleop = false" in off
    assert all(code in on for code in TELEOP_KEY_CODES)
    assert "__" not in on.replace("__wheelieKeys", "")


def test_arrow_segments():
    segs = arrow_segments(np.zeros(3), np.array([1.0, 0.0, 0.0]))
    assert segs.shape == (3, 2, 3)
    np.testing.assert_allclose(segs[0], [[0, 0, 0], [1, 0, 0]])
    assert arrow_segments(np.zeros(3), np.zeros(3)).shape == (0, 2, 3)


@pytest.mark.parametrize("name", ["wip7", "krang"])
def test_contact_forces_of_a_robot_standing_carry_its_weight(name):
    robot = load_robot(name)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        kin = Kinematics(robot)
        overlay = PhysicsOverlays(server.scene, kin)
        # 50 ms of sim from the initial pose: the wheels settle into the floor (touching at
        # exactly zero distance, MuJoCo makes no contact force yet)
        data = mujoco.MjData(robot.mj_model)
        data.qpos[:] = robot.initial_qpos()
        for _ in range(int(0.05 / robot.mj_model.opt.timestep)):
            mujoco.mj_step(robot.mj_model, data)
        snap = type("Snap", (), {"qpos": data.qpos.copy(), "qvel": data.qvel.copy()})()
        arrows = overlay._contact_arrows(snap)
        assert arrows, "a robot on the floor has contacts"
        up = sum(float(head[2] - tail[2]) for tail, head in arrows) / CONTACT_ARROW_M_PER_N
        model = robot.mj_model
        weight_n = float(model.body_subtreemass[0]) * 9.81
        # the whole model's weight (robot + tray / cup) rests on the floor, within the
        # transient of a soft contact at zero velocity
        assert 0.5 * weight_n < up < 1.5 * weight_n, (up, weight_n)
    finally:
        server.stop()


def test_links_at_their_torque_limit_are_tinted_and_restored():
    from types import SimpleNamespace

    from web.scene import LIMIT_COLOR, RobotScene
    from web.ui import WheelieUi

    robot = load_robot("wip7")
    model = robot.mj_model
    limits = np.asarray(robot.torque_limits_nm, dtype=float)
    tau = 0.5 * limits
    tau[0] = -limits[0]  # the first actuator at its (negative) limit
    snap = SimpleNamespace(tau_nm=tau, tau_limit_nm=limits)
    bodies = WheelieUi._bodies_at_torque_limit(SimpleNamespace(robot=robot), snap)
    assert bodies == {int(model.jnt_bodyid[model.actuator_trnid[0, 0]])}

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        scene = RobotScene(server.scene, Kinematics(robot))
        (body,) = bodies
        handles = scene.geom_handles[body]
        own = [tuple(h.color) for h in handles]
        scene.highlight(bodies)
        assert all(tuple(h.color) == LIMIT_COLOR for h in handles)
        scene.highlight(set())
        assert [tuple(h.color) for h in handles] == own
    finally:
        server.stop()
