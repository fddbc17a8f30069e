"""Pure parts of the UI: presets, roles, frame conversions, geometry, plots, diagnostics text."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import viser
from webkit import free_port

from web import presets
from web.plots import PLOTS, PlotHistory, sample_from_diagnostics
from web.roles import RoleManager
from web.scene import (
    HeadingFrame,
    Kinematics,
    RobotScene,
    ground_path,
    matrix_from_rpy,
    matrix_from_wxyz,
    polyline_segments,
    rpy_from_matrix,
    wxyz_from_matrix,
    wxyz_from_yaw,
    yaw_from_wxyz,
)
from web.ui import diagnostics_markdown, mpc_diagonals, mpc_state_labels, mpc_weights


# --- presets --------------------------------------------------------------------------------
def test_preset_round_trip_is_diffable_toml(tmp_path):
    task_params = {
        "balance": {"weight": 10.0, "kp": 50.0, "kv": 100.0, "enabled": True},
        "posture": {"weight": 1.0, "kp": 10.0, "kv": 20.0, "enabled": False},
    }
    mpc = {"horizon_steps": 10, "weights": {"theta": 1.0, "x": 0.1}}
    path = presets.preset_path(tmp_path, "tuned")
    presets.save_preset(path, presets.preset_from_snapshot("wip7", task_params, mpc))
    text = path.read_text()
    assert "[tasks.balance]" in text and "weight = 10.0" in text
    loaded = presets.load_preset(path)
    assert loaded.robot == "wip7"
    assert loaded.tasks == task_params
    assert loaded.mpc == mpc
    assert presets.list_presets(tmp_path) == ["tuned"]


@pytest.mark.parametrize("name", ["../etc/passwd", "a/b", "", "x" * 65, "name.toml"])
def test_preset_names_cannot_leave_the_folder(tmp_path, name):
    with pytest.raises(presets.PresetError):
        presets.preset_path(tmp_path, name)


def test_bad_preset_files_name_the_key(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[tasks.balance]\nweight = nan\n")
    with pytest.raises(presets.PresetError, match="tasks.balance.weight"):
        presets.load_preset(path)
    path.write_text("[tasks.balance]\nstiffness = 1.0\n")
    with pytest.raises(presets.PresetError, match="stiffness"):
        presets.load_preset(path)
    with pytest.raises(presets.PresetError, match="does not exist"):
        presets.load_preset(tmp_path / "missing.toml")


# --- roles ----------------------------------------------------------------------------------
def test_roles_one_operator_requests_queue_and_hand_over():
    roles, changes = RoleManager(), []
    roles.on_change(lambda old, new: changes.append((old, new)))
    roles.connect(1)
    roles.connect(2)
    roles.connect(3)
    assert roles.operator == 1 and changes == [(None, 1)]
    assert roles.request(3) is False and roles.request(2) is False
    assert roles.requests() == [3, 2]
    roles.release(2)  # not the operator: nothing happens
    assert roles.operator == 1
    roles.disconnect(1)
    assert roles.operator == 3
    roles.release(3)
    assert roles.operator == 2
    roles.disconnect(2)
    assert roles.operator is None  # nobody asked: nobody gets it
    assert roles.request(3) is True and roles.operator == 3
    assert changes[-1] == (None, 3)


# --- frames and geometry ------------------------------------------------------------------
def test_rotation_conversions_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        rpy = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        rot = matrix_from_rpy(rpy)
        np.testing.assert_allclose(rpy_from_matrix(rot), rpy, atol=1e-9)
        np.testing.assert_allclose(matrix_from_wxyz(wxyz_from_matrix(rot)), rot, atol=1e-9)
    for yaw in (-3.0, -0.5, 0.0, 1.2, 3.1):
        assert yaw_from_wxyz(wxyz_from_yaw(yaw)) == pytest.approx(yaw)


def test_heading_frame_round_trip():
    frame = HeadingFrame(np.array([2.0, -1.0, 0.25]), 0.7)
    p_world = np.array([2.5, -0.4, 1.1])
    r_world = matrix_from_rpy((0.1, -0.2, 1.0))
    p_h, r_h = frame.to_heading(p_world, r_world)
    assert rpy_from_matrix(r_h)[2] == pytest.approx(1.0 - 0.7)
    p_back, r_back = frame.to_world(p_h, r_h)
    np.testing.assert_allclose(p_back, p_world, atol=1e-12)
    np.testing.assert_allclose(r_back, r_world, atol=1e-12)
    # The origin's heading-frame x axis points along the heading.
    p_ahead, _ = frame.to_heading(frame.origin_world_m + [math.cos(0.7), math.sin(0.7), 0.0])
    np.testing.assert_allclose(p_ahead, [1.0, 0.0, 0.0], atol=1e-12)


def test_paths_are_decimated_and_reject_garbage():
    xy = [[0.01 * i, 0.0] for i in range(2001)]
    pts = ground_path(xy, max_points=400)
    assert 2 <= len(pts) <= 401 and pts[0, 0] == 0.0
    assert polyline_segments(pts).shape == (len(pts) - 1, 2, 3)
    assert ground_path(None) is None
    assert ground_path([[0.0, 0.0]]) is None
    assert ground_path([[0.0, float("nan")], [1.0, 0.0]]) is None


@pytest.mark.parametrize("name", ["wip7", "krang"])
def test_scene_has_a_frame_per_body_posed_like_mujoco(name):
    from robots import load_robot

    robot = load_robot(name)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        kin = Kinematics(robot)
        scene = RobotScene(server.scene, kin)
        assert len(scene.body_frames) == robot.mj_model.nbody - 1
        qpos = robot.initial_qpos()
        qpos[0] += 1.5
        kin.update(qpos)
        scene.update()
        base = kin.body_id(robot.frames["base_body"])
        np.testing.assert_allclose(scene.body_frames[base].position, kin.data.xpos[base])
        kin.update(np.full(robot.mj_model.nq, np.nan))  # ignored: the last good pose stays
        np.testing.assert_allclose(scene.body_frames[base].position, kin.data.xpos[base])
    finally:
        server.stop()


@pytest.mark.parametrize("name", ["wip7", "krang"])
def test_the_views_com_is_the_robots_wherever_it_stands(name):
    """The camera aims at this CoM: it must follow the robot (mj_kinematics alone leaves
    subtree_com at zero, and the view looked at the world origin)."""
    from robots import load_robot

    robot = load_robot(name)
    kin = Kinematics(robot)
    qpos = robot.initial_qpos()
    qpos[0] += 3.0  # 3 m along world x (root_x / the free joint's x)
    kin.update(qpos)
    data = mujoco.MjData(robot.mj_model)
    data.qpos[:] = qpos
    mujoco.mj_forward(robot.mj_model, data)
    base = kin.body_id(robot.frames["base_body"])
    np.testing.assert_allclose(kin.com_world_m(), data.subtree_com[base], atol=1e-12)
    assert abs(kin.com_world_m()[0] - kin.data.xpos[base][0]) < 0.5


# --- plots and text -------------------------------------------------------------------------
def test_plot_history_window_reset_and_nan():
    history = PlotHistory(window_s=1.0)
    limits, wheels = np.array([10.0, 100.0]), [0]
    for i in range(300):
        diag = {
            "theta": 0.01 * i,
            "theta_ref": float("nan") if i % 2 else 0.0,
            "tau": [5.0, 50.0],
            "qp_solve_us": 100.0,
        }
        history.append(0.01 * i, sample_from_diagnostics(diag, limits, wheels))
    history.append(2.99, {})  # the same time again (paused): ignored
    t, theta, theta_ref = history.data(PLOTS[0])
    assert t[-1] - t[0] <= 1.0 + 1e-9 and len(t) in (100, 101)  # float rounding at the edge
    assert np.isfinite(theta_ref).all()
    t, wheel_pct, body_pct, limit = history.data(PLOTS[3])
    assert wheel_pct[-1] == pytest.approx(50.0) and body_pct[-1] == pytest.approx(50.0)
    history.append(0.0, {})  # time went back: a reset clears the window
    assert len(history) == 1


def test_diagnostics_markdown_survives_missing_fields(sim_loop):
    text = diagnostics_markdown(sim_loop.snapshot())
    assert "QP" in text and "fallen" in text


def test_diagnostics_markdown_says_which_physical_limits_bind(sim_loop):
    snap = sim_loop.snapshot()
    snap = type(
        "Snap",
        (),
        {
            **{k: getattr(snap, k) for k in dir(snap) if not k.startswith("_")},
            "diagnostics": {"limits_binding": ["lean", "base_pitch"]},
        },
    )()
    assert "**physical limits binding** lean, base_pitch" in diagnostics_markdown(snap)


def test_mpc_weights_nested_or_flat():
    assert mpc_weights({"horizon_steps": 10, "weights": {"a": 1}}) == {"a": 1.0}
    assert mpc_weights({"horizon_steps": 10, "w_x": 2.0, "flag": True}) == {"w_x": 2.0}


def test_mpc_diagonals_are_tunable_per_state_and_dt_is_not():
    mpc = {
        "horizon_steps": 100,
        "dt": 0.01,
        "Q": [0, 10, 10, 0.1, 0.1, 0.1, 10, 10],
        "R": [0.01, 0.01],
        "Qf": [1, 2, 3, 4],
        "max_iter": 3,
    }
    assert set(mpc_diagonals(mpc)) == {"Q", "R", "Qf"}
    assert "dt" not in mpc_weights(mpc) and mpc_weights(mpc) == {"max_iter": 3.0}
    assert mpc_state_labels("Q", 8)[2] == "θ" and mpc_state_labels("R", 2) == ("θ̈_ref", "τ0")
    assert mpc_state_labels("Qf", 4) == ("θ", "θ̇", "x", "ẋ")
