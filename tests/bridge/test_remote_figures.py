"""The link figures of the remote UI (server/remote.py "Figures") through a real Zenoh session
and a real bridge (the stand-in controller on wip7), no browser:

- the bridge's status echoes the seq of the last command it accepted (`last_cmd_seq`), one the
  app sent; the app turns it into a round trip app↔bridge on its own clock (bridge hold
  removed), sampled at most once per seq;
- the ack of the operator's last command: an arm, a drive (a change; a held drive's refresh
  is not timed again), an e-stop; a watched source's own link round trip is shown with it.
Bounds are generous (a loaded 2-core host); the figures themselves are measured by
bench/remote_deadman.py --link-s."""

from __future__ import annotations

import time

import bridge_harness as h
import pytest
from test_remote_stream import start_loop, wait

from server import commands as sc

pytestmark = pytest.mark.e2e

ROBOT_ID = "wip-stream"  # start_loop's


@pytest.fixture(scope="module")
def bridge():
    port = h.free_port()
    proc = h.start_bridge(port, ROBOT_ID)
    h.wait_line(proc, "wheelie bridge:", timeout_s=60.0)
    endpoint = f"tcp/127.0.0.1:{port}"
    watcher = h.Watcher(ROBOT_ID, endpoint)
    try:
        yield {"endpoint": endpoint, "watcher": watcher}
    finally:
        watcher.close()
        h.stop(proc)


def link(loop) -> dict:
    return loop.teleop_status()["link"]


@pytest.mark.timeout(120)
def test_round_trip_and_the_ack_of_the_operators_last_command(bridge):
    loop, checked = start_loop(bridge, "figures")
    watcher = bridge["watcher"]
    try:
        before = link(loop)
        assert before["rtt_samples"] == 0 and before["rtt_ms"] is None
        assert before["last_command"] is None

        # a watched source (a stand-in tab) whose own link takes 20 ms there and back
        loop.watch_client("ui:1", lambda: 0.0, rtt_s=lambda: 0.02)
        assert loop.arm(source="ui:1") is None
        arm_seq = checked.seqs[-1]
        armed = watcher.wait(lambda s: s["mode"] == "armed" and s["operator"] == "figures")
        assert type(armed["last_cmd_seq"]) is int and armed["last_cmd_seq"] in checked.seqs
        acked = wait(lambda: link(loop)["last_command"], "the arm is acknowledged")
        assert acked["kind"] == "arm" and acked["seq"] == arm_seq and acked["source"] == "ui:1"
        assert 0.0 < acked["app_to_ack_ms"] < 5000.0
        assert acked["link_rtt_ms"] == pytest.approx(20.0)
        assert acked["key_to_ack_ms"] == pytest.approx(acked["app_to_ack_ms"] + 10.0)

        # the heartbeats give one round trip per status that echoes a new seq of ours
        wait(lambda: link(loop)["rtt_samples"] >= 10, "round trips from the heartbeats")
        figures = link(loop)
        assert 0.0 < figures["rtt_p50_ms"] <= figures["rtt_max_ms"] < 1000.0
        assert figures["rtt_samples"] <= len(set(checked.seqs))

        # a drive is a change: timed; its refreshes (same body) are not timed again
        loop.submit(sc.SetDrive(v=0.1, omega=0.0), source="ui:1")
        drive_seq = checked.seqs[-1]
        drive = wait(
            lambda: (c := link(loop)["last_command"])["kind"] == "drive" and c,
            "the drive is acknowledged",
        )
        assert drive["seq"] == drive_seq > arm_seq
        loop.submit(sc.SetDrive(v=0.1, omega=0.0), source="ui:1")
        time.sleep(0.3)
        assert link(loop)["last_command"]["seq"] == drive_seq
        assert link(loop)["unacked_ms"] is None

        # an API e-stop: acknowledged when status shows `estop`; the API has no link to time
        loop.estop()
        stopped = wait(
            lambda: (c := link(loop)["last_command"])["kind"] == "estop" and c,
            "the e-stop is acknowledged",
        )
        assert watcher.wait(lambda s: s["mode"] == "estop")["estop_by"] == "figures"
        assert stopped["source"] is None and stopped["link_rtt_ms"] is None
        assert stopped["key_to_ack_ms"] == stopped["app_to_ack_ms"]
    finally:
        loop.release()
        loop.stop()
