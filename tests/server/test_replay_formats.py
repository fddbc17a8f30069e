"""Replay = live: one command naming (a replayed `wheelie run` shows its goal), the torques, the
plan and the MPC path of a fresh recording; files of the older JSON version still play; files
with nothing to play say why; the replay's camera frames the robot wherever it is."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from mcap.writer import Writer
from serverkit import free_port, wait_for

from server import commands as cmds
from server import replay
from server.recording import Recorder, canonical_command
from server.replay import Recording, ReplayError, ReplayLoop
from server.runner import run_scenario

pytestmark = pytest.mark.e2e

OLD_FILE = "recordings/v1-wip7-goal-run.mcap"  # `wheelie run` before this version: README there


def test_one_command_naming_across_run_serve_and_remote():
    live = cmds.command_to_dict(cmds.SetGoal(x=3.0, y=1.0, heading=0.5))
    assert live["type"] == "set_goal"
    assert canonical_command({"type": "SetGoal", "x": 3.0})["type"] == "set_goal"  # old run
    remote = canonical_command({"type": "remote/goal", "x": 3.0, "y": 1.0, "heading": 0.5})
    assert remote == {**live, "via": "remote"}
    task = canonical_command({"type": "remote/tasks", "tasks": [{"name": "posture", "kp": 2.0}]})
    assert task == {"type": "set_task", "name": "posture", "kp": 2.0, "via": "remote"}
    assert canonical_command({"type": "remote/estop"})["type"] == "estop"


def test_a_replayed_run_shows_goal_torques_plan_and_mpc_path(tmp_path):
    run_scenario("wip7", "goal", duration_s=0.3, out_dir=tmp_path)
    recording = Recording(tmp_path / "run.mcap")
    assert recording.truncation is None
    snap = ReplayLoop(recording).snapshot()
    assert snap.targets["goal"] == {"x": 5.0, "y": 0.0, "heading": None}
    assert snap.tau_nm.shape == (ReplayLoop(recording).robot.mj_model.nu,)
    assert snap.plan_xy is not None and snap.plan_xy[-1][0] == pytest.approx(5.0, abs=0.05)
    assert snap.mpc_pred_xy is not None and len(snap.mpc_pred_xy) > 10
    assert recording.diagnostics and "theta_ref" in recording.diagnostics[-1]
    assert recording.missing() == []


def test_an_old_json_recording_still_plays_with_its_goal(request):
    path = request.path.parent / OLD_FILE
    recording = Recording(path)
    assert recording.meta["robot"] == "wip7" and recording.meta["scenario"] == "goal"
    loop = ReplayLoop(recording)  # its scene (tray, no cup) from the scenario: qpos lengths match
    assert loop.robot.scene.tray and not loop.robot.scene.cup
    assert recording.qpos.shape == (50, loop.robot.mj_model.nq)
    snap = loop.snapshot()
    assert snap.targets["goal"] == {"x": 5.0, "y": 0.0, "heading": None}  # "SetGoal" then
    assert snap.tau_nm is None and snap.plan_xy is None  # what such a file cannot show
    assert recording.missing() == ["torques", "DDP plan", "MPC path"]


def test_a_file_without_state_says_what_it_holds(tmp_path, capsys):
    path = tmp_path / "commands-only.mcap"
    with Recorder(path, {"robot": "wip7", "scenario": None}) as rec:
        rec.record_command(0.0, {"type": "pause"}, None)
    with pytest.raises(ReplayError, match=r"recording of wip7 with no robot state.*/commands ×1"):
        Recording(path)
    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    assert replay.main(parser.parse_args([str(path)])) == 2  # `wheelie replay FILE`
    assert "no robot state" in capsys.readouterr().err
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("x", "jsonschema", b"{}")
        channel = writer.register_channel("/camera", "json", schema)
        writer.add_message(channel, 1, b"{}", 1)
        writer.finish()
    with pytest.raises(ReplayError, match=r"not a wheelie recording.*/camera ×1"):
        Recording(other)


def test_the_replay_camera_frames_the_robot(robot, tmp_path):
    """A recording whose robot stands 3 m from its keyframe: the UI aims there."""
    path = tmp_path / "far.mcap"
    qpos = robot.initial_qpos()
    qpos[robot.mj_joint_qpos_adr("root_x")] += 3.0
    with Recorder(path, {"robot": "wip7", "tray": True, "cup": False}, robot=robot) as rec:
        for i in range(20):
            rec.record_state(0.01 * i, qpos, np.zeros(robot.mj_model.nv))
    from web.ui import start_ui

    loop = ReplayLoop(Recording(path))
    loop.start()
    ui = start_ui(loop, "127.0.0.1", free_port())
    try:
        look_at = wait_for(
            lambda: (x := np.asarray(ui.server.initial_camera.look_at))[0] > 2.0 and tuple(x),
            timeout_s=20,
        )
    finally:
        ui.stop()
        loop.stop()
    assert abs(look_at[0] - 3.0) < 1.5 and abs(look_at[1]) < 1.0
