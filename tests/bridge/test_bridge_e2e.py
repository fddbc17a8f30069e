"""The bridge as a real subprocess with the MuJoCo twin, real Zenoh sessions on loopback.

Most tests use the stand-in HoldController (no balancing needed: modes, leases, rejects,
network faults). `test_balanced_stop_*` needs controllers.hierarchical and is skipped only
while that module is missing.
"""

from __future__ import annotations

import json
import signal
import time

import bridge_harness as h
import numpy as np
import pytest

from robots import load_robot
from server import commands as sc
from server import protocol as proto
from server.remote import RemoteLoop

pytestmark = pytest.mark.e2e

ROBOT_ID = "wip-e2e"


@pytest.fixture(scope="module")
def bridge():
    port = h.free_port()
    proc = h.start_bridge(port, ROBOT_ID)
    h.wait_line(proc, "wheelie bridge:")
    endpoint = f"tcp/127.0.0.1:{port}"
    watcher = h.Watcher(ROBOT_ID, endpoint)
    watcher.wait(lambda s: s["mode"] == "idle")
    yield {"proc": proc, "port": port, "endpoint": endpoint, "watcher": watcher}
    watcher.close()
    h.stop(proc)


def arm_operator(bridge, name="op", hz=50.0, endpoint=None, v=0.3):
    op = h.start_operator(endpoint or bridge["endpoint"], ROBOT_ID, name=name, hz=hz, v=v)
    h.wait_line(op, "armed")
    bridge["watcher"].wait(lambda s: s["mode"] == "armed" and s["operator"] == name)
    return op


def kill(proc):
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def rejected(status, reason):
    return status["rejected"].get(reason, 0)


def test_config_queryable_and_telemetry(bridge):
    w = bridge["watcher"]
    replies = list(w.session.get(w.keys.config, timeout=3.0))
    config = json.loads(replies[0].ok.payload.to_bytes())
    assert config["version"] == proto.PROTOCOL_VERSION and config["robot"] == "wip7"
    assert config["watchdog_ms"] == 200.0 and config["diag_names"] == list(proto.DIAG_NAMES)
    n_frames, n_status = len(w.frames), len(w.statuses)
    time.sleep(0.5)
    frames = w.frames[n_frames:]
    assert len(frames) > len(w.statuses[n_status:]) > 0  # state is faster than status
    assert len(frames[-1].q) == config["nq"] and len(frames[-1].tau_nm) == len(config["actuators"])
    assert frames[-1].t_sim_s > frames[0].t_sim_s  # the twin runs


def test_remote_loop_arms_sends_and_shows_bridge_telemetry(bridge):
    robot = load_robot("wip7")
    remote = RemoteLoop(robot, ROBOT_ID, connect=[bridge["endpoint"]], operator="app")
    remote.start()
    try:
        h_wait(lambda: remote.bridge_alive and remote.snapshot().t_s > 0)
        remote.arm()
        h_wait(lambda: remote.mode() == "armed")
        remote.submit(sc.SetDrive(v=0.2, omega=0.0))
        remote.submit(sc.Pause())  # no remote twin: counted locally, never raised
        time.sleep(0.5)  # the heartbeat thread keeps the lease fed past the 200 ms watchdog
        snap = remote.snapshot()
        assert snap.diagnostics["remote"]["mode"] == "armed"
        assert snap.diagnostics["remote"]["operator"] == "app"
        assert snap.qpos.shape == (robot.mj_model.nq,) and snap.rejected_commands >= 1
        assert remote.query_config()["robot_id"] == ROBOT_ID
    finally:
        remote.stop()
    # the app going away releases the lease: balanced stop
    status = bridge["watcher"].wait(lambda s: s["mode"] in ("stopping", "stopped"))
    assert status["stop_reason"] in ("lease_lost", "watchdog")


def h_wait(pred, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError("condition never became true")


def test_bad_payloads_are_rejected_counted_and_never_applied(bridge):
    w = bridge["watcher"]
    op = arm_operator(bridge, v=0.0)
    try:
        before = w.wait(lambda s: True)
        bad = [
            b'{"operator":"op","seq":999999,"t":1,"v":NaN,"omega":0}',
            b'{"operator":"op","seq":999999,"t":1,"v":Infinity,"omega":0}',
            b'{"operator":"op","seq":999999,"t":1,"v":1e999,"omega":0}',
            proto.encode_command("drive", "op", 999999, time.time(), v=50.0, omega=0.0),
            proto.encode_command("drive", "op", 999999, time.time(), v=0.1, boost=1),
            b"not json",
            b"[]",
        ]
        for payload in bad:
            w.put("drive", payload)
        w.session.put(f"wheelie/{ROBOT_ID}/cmd/op/warp", b"{}")
        pose = {"position": [0.3, 0.0, 0.5], "rpy": [0.0, 0.0, 0.0]}
        w.put(
            "ee-target", proto.encode_command("ee-target", "op", 999999, 1.0, name="nope", **pose)
        )
        after = w.wait(lambda s: s["rejected_total"] >= before["rejected_total"] + len(bad) + 2)
        assert rejected(after, "unknown_ee") - rejected(before, "unknown_ee") == 1
        assert rejected(after, "malformed") - rejected(before, "malformed") == 4
        assert rejected(after, "invalid") - rejected(before, "invalid") == 3
        assert rejected(after, "unknown_kind") - rejected(before, "unknown_kind") == 1
        assert after["mode"] == "armed" and after["operator"] == "op"  # robot unaffected
    finally:
        kill(op)


def test_second_operator_is_rejected(bridge):
    w = bridge["watcher"]
    op = arm_operator(bridge, name="alice", v=0.0)
    try:
        before = w.wait(lambda s: True)
        token = w.session.liveliness().declare_token(w.keys.alive_operator("mallory"))
        time.sleep(0.2)
        w.put("arm", proto.encode_command("arm", "mallory", 1, time.time()))
        w.put("drive", proto.encode_command("drive", "mallory", 2, time.time(), v=1.0, omega=0))
        w.put("heartbeat", proto.encode_command("heartbeat", "mallory", 3, time.time()))
        after = w.wait(
            lambda s: (
                rejected(s, "not_leaseholder") >= rejected(before, "not_leaseholder") + 2
                and rejected(s, "lease_held") > rejected(before, "lease_held")
            )
        )
        assert after["rejected_by_sender"].get("mallory", 0) >= 3
        assert after["operator"] == "alice" and after["mode"] == "armed"
        token.undeclare()
    finally:
        kill(op)


def test_sigkill_mid_drive_stops_and_latches_until_rearmed(bridge):
    """Operator killed mid-drive: `stopping` (watchdog or lost token), then `stopped`, latched.
    Figures (bridge clock): last accepted command → stopping, and SIGKILL → stopping."""
    w = bridge["watcher"]
    figures = []
    for _trial in range(3):
        op = arm_operator(bridge, hz=50.0)
        time.sleep(0.3)
        t_kill = time.monotonic()  # CLOCK_MONOTONIC: the same clock as the bridge's
        kill(op)
        status = w.wait(
            lambda s, t=t_kill: s["mode"] in ("stopping", "stopped") and s["stop_since"] > t - 1.0
        )
        figures.append(
            {
                "cmd_to_stop_ms": (status["stop_since"] - status["last_cmd_rx"]) * 1e3,
                "kill_to_stop_ms": (status["stop_since"] - t_kill) * 1e3,
                "reason": status["stop_reason"],
            }
        )
        w.wait(lambda s: s["mode"] == "stopped", timeout_s=15.0)
        time.sleep(0.3)
        assert w.status["mode"] == "stopped"  # latched: nobody re-armed
    print("sigkill figures:", figures)
    for fig in figures:
        assert fig["reason"] in ("watchdog", "lease_lost")
        assert fig["cmd_to_stop_ms"] > 0.0


def test_stall_then_burst_never_applies_stale_commands(bridge):
    w = bridge["watcher"]
    relay = h.Relay(bridge["port"])
    op = arm_operator(bridge, hz=100.0, endpoint=f"tcp/127.0.0.1:{relay.port}")
    try:
        before = w.wait(lambda s: True)
        relay.stall()  # the operator keeps sending; its bytes queue up
        status = w.wait(lambda s: s["mode"] in ("stopping", "stopped"))
        assert status["stop_reason"] == "watchdog"
        time.sleep(0.4)
        relay.resume()  # the queued commands arrive in a burst, all late
        time.sleep(0.5)
        after = w.status
        stale = sum(rejected(after, r) - rejected(before, r) for r in ("stale_time", "not_armed"))
        assert stale > 0
        assert after["mode"] in ("stopping", "stopped")  # nothing re-armed or moved it
        assert after["max_applied_delay_ms"] <= 100.0 + 1e-6
    finally:
        kill(op)
        relay.close()


def test_dropped_link_stops_the_robot(bridge):
    w = bridge["watcher"]
    relay = h.Relay(bridge["port"])
    op = arm_operator(bridge, hz=50.0, endpoint=f"tcp/127.0.0.1:{relay.port}")
    try:
        relay.drop()
        status = w.wait(lambda s: s["mode"] in ("stopping", "stopped"))
        assert status["stop_reason"] in ("watchdog", "lease_lost")
    finally:
        kill(op)
        relay.close()


def test_1khz_command_burst_keeps_the_loop_running(bridge):
    w = bridge["watcher"]
    op = arm_operator(bridge, hz=1000.0, v=0.0)
    try:
        before = w.wait(lambda s: True)
        time.sleep(2.0)
        after = w.status
        ticks = after["ticks"] - before["ticks"]
        misses = after["deadline_misses"] - before["deadline_misses"]
        accepted = after["accepted"] - before["accepted"]
        print(
            f"1 kHz burst: {accepted} commands accepted, {ticks} ticks, {misses} deadline "
            f"misses, max late {after['max_late_us']:.0f} µs"
        )
        assert after["mode"] == "armed" and ticks > 0 and accepted > 0
        assert after["controller_errors"] == 0
    finally:
        kill(op)


def test_bridge_restart_is_noticed_by_the_remote_loop():
    port = h.free_port()
    robot_id = "wip-restart"
    proc = h.start_bridge(port, robot_id)
    h.wait_line(proc, "wheelie bridge:")
    remote = RemoteLoop(load_robot("wip7"), robot_id, connect=[f"tcp/127.0.0.1:{port}"])
    remote.start()
    try:
        h_wait(lambda: remote.bridge_alive and remote.status.get("boot_id"))
        first_boot = remote.status["boot_id"]
        kill(proc)
        h_wait(lambda: not remote.bridge_alive)
        proc = h.start_bridge(port, robot_id)
        h.wait_line(proc, "wheelie bridge:")
        h_wait(lambda: remote.bridge_alive and remote.bridge_restarts == 1, timeout_s=20.0)
        assert remote.status["boot_id"] != first_boot
        # the app's view: the next snapshot carries the restart count
        h_wait(lambda: remote.snapshot().diagnostics["remote"]["bridge_restarts"] == 1)
    finally:
        remote.stop()
        h.stop(proc)


@pytest.mark.skipif(
    not h.hierarchical_available(), reason="needs controllers.hierarchical (balancing)"
)
@pytest.mark.parametrize("robot", ["wip7", "krang"])
def test_drives_and_stops_balanced_after_operator_sigkill(robot):
    """The hierarchical controller through the bridge (wip7 planar; Krang 3D, 19 DoF): drive,
    SIGKILL the operator, stop without falling."""
    port = h.free_port()
    robot_id = f"{robot}-e2e"
    proc = h.start_bridge(
        port, robot_id, robot=robot, controller="controllers.hierarchical:HierarchicalController"
    )
    h.wait_line(proc, "wheelie bridge:", timeout_s=60.0)
    w = h.Watcher(robot_id, f"tcp/127.0.0.1:{port}")
    try:
        w.wait(lambda s: s["mode"] == "idle", timeout_s=30.0)
        op = h.start_operator(f"tcp/127.0.0.1:{port}", robot_id, hz=50.0, v=0.3)
        h.wait_line(op, "armed")
        moving = w.wait(lambda s: s["mode"] == "armed" and (s["v"] or 0.0) > 0.1, timeout_s=60.0)
        kill(op)
        halted = w.wait(lambda s: s["mode"] in ("stopping", "stopped", "fallen"))
        assert halted["stop_reason"] in ("lease_lost", "watchdog")
        # a loaded machine runs Krang's twin slower than real time: generous wall-clock waits
        stopped = w.wait(lambda s: s["mode"] in ("stopped", "fallen"), timeout_s=60.0)
        assert stopped["mode"] == "stopped", stopped
        assert abs(stopped["v"]) < 0.03 and abs(stopped["pitch"]) < 0.5
        assert stopped["x"] > moving["x"] and stopped["controller_errors"] == 0
        assert np.isfinite(stopped["x"])
        assert set(stopped["tick_profile_us"]) >= {"read", "safety", "control", "step", "tick"}
    finally:
        w.close()
        h.stop(proc)
