"""Headless scenario runs end to end (real MuJoCo, Pinocchio, PIQP, numba MPC), shortened."""

from __future__ import annotations

import json

import pytest

from server.cli import main as cli_main
from server.runner import run_scenario, success

pytestmark = pytest.mark.e2e

METRIC_KEYS = {
    "robot",
    "scenario",
    "controller",
    "sim_time_s",
    "wall_time_s",
    "realtime_factor",
    "success",
    "fell",
    "goal_error_m",
    "time_to_goal_s",
    "heading_error_rad",
    "ee_pos_err_max_m",
    "ee_ori_err_max_rad",
    "tray_tilt_max_rad",
    "cup_on_tray",
    "cup_slip_max_m",
    "theta_track_err_rms_rad",
    "qp_failures",
    "ll_tick_us_p50",
    "ll_tick_us_p99",
    "mpc_solve_ms_p50",
    "mpc_solve_ms_p99",
}


def test_wip7_goal_holds_the_end_effector_while_driving(tmp_path):
    metrics = run_scenario("wip7", "goal", duration_s=4.0, out_dir=tmp_path)
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert set(written) == METRIC_KEYS
    assert not metrics["fell"]
    assert metrics["qp_failures"] == 0
    assert metrics["ee_pos_err_max_m"] <= 0.02
    assert metrics["ee_ori_err_max_rad"] <= 0.035
    assert metrics["theta_track_err_rms_rad"] < 0.01
    assert (tmp_path / "run.mcap").stat().st_size > 0
    assert (tmp_path / "plots" / "fig3a_wipm_tracking.png").is_file()
    assert (tmp_path / "plots" / "fig3b_strobe.png").is_file()


def test_krang_rejects_the_push(tmp_path):
    """24 N·s on the torso at t = 2 s: Krang stays up and comes back toward its start."""
    metrics = run_scenario("krang", "push", duration_s=4.0, out_dir=tmp_path)
    assert not metrics["fell"]
    assert metrics["goal_error_m"] < 0.5


def test_success_criteria_semantics():
    assert success({"a": 1.0, "fell": False}, {"a_max": 1.0, "fell": False})
    assert not success({"a": 1.1, "fell": False}, {"a_max": 1.0})
    assert not success({"a": None}, {"a_max": 1.0})
    assert not success({"fell": True}, {"fell": False})


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--robot", "nope", "--scenario", "goal"],
        ["run", "--robot", "wip7", "--scenario", "nope"],
    ],
)
def test_bad_usage_exits_2(argv, capsys):
    assert cli_main(argv) == 2
    assert "known" in capsys.readouterr().err


def test_fall_detector_sees_a_body_on_the_floor_but_not_the_wheels():
    """RunMonitor's floor check: upright on its wheels, no; tipped over onto the floor (the
    unactuated robot let fall for 2 s), yes."""
    import mujoco

    from server.runner import RunMonitor, prepare_scenario

    rig = prepare_scenario("krang", "cup-tray")
    monitor = RunMonitor(rig.robot, rig.scenario, rig.backend)
    m, d = rig.backend.model, rig.backend.data
    mujoco.mj_forward(m, d)
    assert d.ncon > 0 and not monitor._touches_floor()  # the wheels touch it
    d.ctrl[:] = 0.0
    d.qvel[:] = 0.0
    d.qvel[4] = 1.0  # a nudge about the axle: it falls over
    for _ in range(2000):
        mujoco.mj_step(m, d)
    assert monitor._touches_floor()
