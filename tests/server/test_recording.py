"""MCAP recordings: round trip, a SIGKILLed writer leaves a readable file, the loop records,
replay plays a recording back through the Snapshot interface."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from serverkit import hold_factory, wait_for

from server import commands as cmds
from server.loop import SimLoop
from server.recording import (
    Recorder,
    list_recordings,
    read_file,
    read_recording,
    session_path,
)
from server.replay import Recording, ReplayLoop

pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parents[2]


def test_round_trip_and_foxglove_readable(tmp_path):
    path = tmp_path / "a.mcap"
    with Recorder(path, {"robot": "wip7"}) as rec:
        for i in range(50):
            rec.record_state(i * 0.01, np.arange(3.0) + i, np.zeros(3))  # not wip7's: /state only
        rec.record_command(0.2, {"type": "pause"}, None)
        rec.record_command(0.3, {"type": "set_task", "name": "x"}, "unknown task 'x'")
        rec.record_diagnostics(0.3, {"qp_status": "ok", "qp_iter": 7})
    messages = list(read_recording(path))
    topics = [m[0] for m in messages]
    assert topics.count("/state") == 50 and topics[0] == "/meta"
    assert messages[0][2]["robot"] == "wip7"  # the wheelie.run metadata record
    states = [m for m in messages if m[0] == "/state"]
    assert states[7][1] == 0.07 and states[7][2]["qpos"] == [7.0, 8.0, 9.0]
    rejected = [m[2] for m in messages if m[0] == "/commands" and not m[2]["accepted"]]
    assert rejected == [
        {
            "sim_time_s": 0.3,
            "accepted": False,
            "reason": "unknown task 'x'",
            "command": {"type": "set_task", "name": "x"},
        }
    ]
    # a finished file has its summary: mcap's seeking reader (what Foxglove uses) sees schemas
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert {s.encoding for s in summary.schemas.values()} == {"protobuf", "jsonschema"}
    assert {c.message_encoding for c in summary.channels.values()} >= {"protobuf", "json"}
    assert list_recordings(tmp_path)[0]["name"] == "a.mcap"
    assert session_path("krang", "cup-tray", tmp_path).name.endswith("-krang-cup-tray.mcap")


def test_a_killed_writer_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO)!r})
        from server.recording import Recorder
        rec = Recorder({str(path)!r}, {{"robot": "wip7"}}, flush_period_s=0.05)
        t = 0.0
        started, told = time.monotonic(), False
        while True:
            rec.record_state(t, [t, 1.0, 2.0], [0.0, 0.0, 0.0])
            t += 0.01
            if not told and time.monotonic() - started > 0.5:
                print("recording", flush=True)
                told = True
            time.sleep(0.001)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "recording"
        wait_for(lambda: read_file(path).counts.get("/state", 0) > 20, timeout_s=20)  # flushed
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    states = [m for m in read_recording(path) if m[0] == "/state"]
    assert len(states) > 20  # ~0.5 s at ~1 kHz, minus at most the last unflushed 50 ms
    times = [t for _, t, _ in states]
    assert times == sorted(times)
    assert all(abs(msg["qpos"][0] - t) < 1e-6 for _, t, msg in states)  # whole messages only


def test_loop_records_state_diagnostics_and_commands(robot, tmp_path):
    rec = Recorder.open_session(robot.name, "goal", tmp_path, tray=True, cup=False)
    loop = SimLoop(robot, hold_factory, scenario="goal", recorder=rec)
    loop.start()
    try:
        loop.submit(cmds.SetDrive(v=0.2, omega=0.0))
        loop.submit(cmds.SetTask(name="nope", weight=1.0))
        wait_for(lambda: loop.snapshot().t_s > 0.3)
    finally:
        loop.stop()
        rec.close()
    messages = list(read_recording(rec.path))
    meta = next(m[2] for m in messages if m[0] == "/meta")
    assert meta["robot"] == "wip7" and meta["scenario"] == "goal"
    states = [m for m in messages if m[0] == "/state"]
    diffs = np.diff([t for _, t, _ in states])
    assert np.allclose(diffs, 0.01, atol=1.5e-3)  # 100 Hz of sim time
    assert len(states[0][2]["qpos"]) == robot.mj_model.nq
    commands = [m[2] for m in messages if m[0] == "/commands"]
    assert [(c["command"]["type"], c["accepted"]) for c in commands] == [
        ("set_drive", True),
        ("set_task", False),
    ]
    assert "unknown task" in commands[1]["reason"]
    diagnostics = [m[2] for m in messages if m[0] == "/diagnostics"]
    assert diagnostics and diagnostics[-1]["qp_status"] == "ok"
    assert loop.scenario.goal.x_m == 5.0
    assert loop.snapshot().targets["drive"] == {"v": 0.2, "omega": 0.0}


def test_replay_serves_the_recorded_states(robot, tmp_path):
    rec = Recorder.open_session(robot.name, None, tmp_path, tray=True, cup=False)
    loop = SimLoop(robot, hold_factory, recorder=rec)
    loop.start()
    loop.submit(cmds.SetGoal(x=1.0))
    wait_for(lambda: loop.snapshot().t_s > 0.5)
    loop.stop()
    rec.close()

    recording = Recording(rec.path)
    replay = ReplayLoop(recording)
    assert replay.robot.name == "wip7" and replay.duration_s > 0.4
    replay.submit(cmds.Pause())
    replay.submit(cmds.Seek(t_s=0.25))
    replay.start()
    try:
        snap = wait_for(lambda: (s := replay.snapshot()).paused and s.t_s == 0.25 and s)
        frame = recording.frame_at(0.25)
        assert np.array_equal(snap.qpos, recording.qpos[frame])
        assert snap.targets["goal"] == {"x": 1.0, "y": 0.0, "heading": None}
        replay.submit(cmds.Step(n=3))
        wait_for(lambda: replay.snapshot().t_s == float(recording.t_s[frame + 3]))
        replay.submit(cmds.SetDrive(v=0.1))  # a recording cannot be steered
        wait_for(lambda: replay.snapshot().rejected_commands == 1)
        replay.submit(cmds.SetSpeed(factor=10.0))
        replay.submit(cmds.Resume())
        wait_for(lambda: replay.snapshot().paused and replay.t_s == recording.t_s[-1])  # the end
        seen = []
        unsubscribe = replay.subscribe(seen.append)
        replay.submit(cmds.Reset())
        wait_for(lambda: seen and seen[-1].t_s == recording.t_s[0])
        unsubscribe()
    finally:
        replay.stop()
