"""RemoteLoop against a real bridge (the stand-in controller on wip7), no browser: one ordered
command stream, the API's drive expiry, and the deadman of a watched source.

- A long drive session from four sending threads (three "clients" and the heartbeat) gives the
  bridge zero `stale_seq` rejections of the app's own commands: every put is made under the
  send lock and the sequence numbers leave the app strictly increasing (a proxy session checks
  both at each put). `WHEELIE_STREAM_S` sets the length (default 60 s).
- A single API drive expires after 0.5 s (DRIVE_TIMEOUT_S) like the local sim's: the app sends
  one drive (0, 0) and keeps the robot armed.
- A watched source (a stand-in for a browser tab) that goes silent, or away, stops the app's
  heartbeats: the bridge's watchdog stops the robot, the lease stays the app's (no release).
"""

from __future__ import annotations

import json
import os
import threading
import time
from typing import Any

import bridge_harness as h
import numpy as np
import pytest

from robots import load_robot
from server import commands as sc
from server.remote import DRIVE_TIMEOUT_S, RemoteLoop

pytestmark = pytest.mark.e2e

ROBOT_ID = "wip-stream"
STREAM_S = float(os.environ.get("WHEELIE_STREAM_S", "60"))


@pytest.fixture(scope="module")
def bridge():
    port = h.free_port()
    # `--wait sleep`: a spinning bridge loop takes one of the host's two cores, and the app's
    # threads starved by it fed the watchdog late (bench/remote_deadman.py BRIDGE_ARGS)
    proc = h.start_bridge(port, ROBOT_ID, extra=["--wait", "sleep"])
    h.wait_line(proc, "wheelie bridge:", timeout_s=60.0)
    endpoint = f"tcp/127.0.0.1:{port}"
    watcher = h.Watcher(ROBOT_ID, endpoint)
    try:
        yield {"endpoint": endpoint, "watcher": watcher}
    finally:
        watcher.close()
        h.stop(proc)


class CheckedSession:
    """The RemoteLoop's zenoh session, checked at every put: the send lock is held and the
    app's sequence numbers only grow, in the order the puts are made."""

    def __init__(self, session: Any, lock: threading.Lock):
        self._session, self._lock = session, lock
        self.seqs: list[int] = []
        self.kinds: list[tuple[str, dict[str, Any]]] = []
        self.times: list[float] = []  # our monotonic clock at each put
        self.unlocked_puts = 0

    def put(self, key: str, payload: bytes, **kwargs: Any) -> None:
        if not self._lock.locked():
            self.unlocked_puts += 1
        body = json.loads(payload)
        self.seqs.append(body["seq"])
        self.kinds.append((key.rsplit("/", 1)[-1], body))
        self.times.append(time.monotonic())
        self._session.put(key, payload, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._session, name)


def start_loop(bridge: dict, operator: str) -> tuple[RemoteLoop, CheckedSession]:
    loop = RemoteLoop(load_robot("wip7"), ROBOT_ID, connect=[bridge["endpoint"]], operator=operator)
    loop.start()
    wait(lambda: loop.connected(), "the loop sees the bridge", 20.0)
    checked = CheckedSession(loop._session, loop._lock)
    loop._session = checked
    return loop, checked


def arm(loop: RemoteLoop, bridge: dict, source: str = "api") -> dict:
    assert loop.arm(source=source) is None
    return bridge["watcher"].wait(lambda s: s["mode"] == "armed" and s["operator"] == loop.operator)


def wait(pred, what: str, timeout_s: float = 10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.005)
    raise AssertionError(f"never: {what}")


def after(checked: CheckedSession, t_s: float) -> int:
    """Puts made after t_s: the stop is timed by what the app sent, the host's load aside."""
    return sum(t > t_s for t in checked.times)


def starved(checked: CheckedSession, stop_s: float, window_s: float = 0.4) -> bool:
    """The app's puts paused over half the watchdog before a stop (its threads held by the
    host's other jobs: ~120 puts/s leave gaps of ~10 ms): a stop the stream did not cause."""
    times = [stop_s - window_s, *(t for t in checked.times if stop_s - window_s < t < stop_s)]
    return float(np.max(np.diff([*times, stop_s]))) > 0.1


def rejected(status: dict, reason: str) -> int:
    return int(status["rejected"].get(reason, 0))


@pytest.mark.timeout(STREAM_S + 60)
def test_a_long_drive_session_has_no_stale_seq(bridge):
    loop, checked = start_loop(bridge, "streamer")
    watcher = bridge["watcher"]
    stop = threading.Event()
    halts: list[dict] = []
    try:
        before = arm(loop, bridge)

        def client(source: str, hz: float, v_mps: float) -> None:
            while not stop.wait(1.0 / hz):
                loop.submit(sc.SetDrive(v=v_mps, omega=0.0), source=source)

        clients = [
            threading.Thread(target=client, args=("api", 50.0, 0.1), daemon=True),
            threading.Thread(target=client, args=("api", 33.0, 0.2), daemon=True),
            threading.Thread(target=client, args=("api", 20.0, 0.0), daemon=True),
        ]
        for thread in clients:
            thread.start()
        t_start = time.monotonic()
        while time.monotonic() < t_start + STREAM_S:
            if watcher.status.get("mode") not in ("armed", None):
                # a starved host (the 2-core VM under other jobs) can hold the app's puts past
                # the 200 ms watchdog: that is the bridge doing its job, not a stream fault;
                # counted, re-armed, the session goes on
                halts.append(watcher.status)
                arm(loop, bridge)
            time.sleep(0.1)
        elapsed_s = time.monotonic() - t_start
        stop.set()
        for thread in clients:
            thread.join(2.0)
        time.sleep(0.3)  # the last puts reach the bridge
        after = watcher.wait(lambda s: True)
    finally:
        stop.set()
        loop.stop()
    sent = len(checked.seqs)
    accepted = after["accepted"] - before["accepted"]
    stale_seq = rejected(after, "stale_seq") - rejected(before, "stale_seq")
    stale_time = rejected(after, "stale_time") - rejected(before, "stale_time")
    other = after["rejected_total"] - before["rejected_total"] - stale_seq - stale_time
    print(
        f"{elapsed_s:.0f} s drive session: {sent} commands sent ({sent / elapsed_s:.0f}/s), "
        f"{accepted} accepted, stale_seq {stale_seq}, stale_time {stale_time}, "
        f"other rejects {other} ({after['rejected']}); halts (re-armed) {len(halts)}, "
        f"{sum(starved(checked, halt['stop_since']) for halt in halts)} after a starved put "
        f"{[halt['stop_reason'] for halt in halts]}"
    )
    assert checked.unlocked_puts == 0
    assert checked.seqs == sorted(checked.seqs) and len(set(checked.seqs)) == sent
    assert stale_seq == 0
    assert sent > 60 * elapsed_s  # three clients and the heartbeat: ~120 puts per second
    unexplained = [halt for halt in halts if not starved(checked, halt["stop_since"])]
    assert len(unexplained) <= 1 + elapsed_s / 120, "the stream keeps the watchdog fed"


def test_a_single_api_drive_expires_after_half_a_second(bridge):
    loop, checked = start_loop(bridge, "api-driver")
    try:
        arm(loop, bridge)
        first = len(checked.times)
        sent_s = time.monotonic()
        loop.submit(sc.SetDrive(v=0.2, omega=0.0))
        wait(lambda: loop.teleop_status()["drive"]["v"] == 0.0, "the drive expired", 3.0)
        assert loop.drive_timeouts == 1
        wait(lambda: loop.snapshot().drive_timeouts == 1, "the snapshot counts it", 2.0)
        drives = [body for kind, body in checked.kinds if kind == "drive"]
        assert drives[-1]["v"] == 0.0 and any(d["v"] == 0.2 for d in drives)
        # timed at the puts, not by this polling thread: the expiry never comes early, and late
        # by at most one heartbeat period more than the heartbeat thread's longest gap here
        # (a host starved by other jobs delays that thread, and this one, alike)
        expiry = next(i for i, (k, b) in enumerate(checked.kinds) if k == "drive" and b["v"] == 0)
        times = checked.times[first : expiry + 1]
        late_s = checked.times[expiry] - sent_s - DRIVE_TIMEOUT_S
        assert 0.0 <= late_s < 0.2 + max(0.0, max(np.diff(times), default=0.0) - 0.05), late_s
        n_puts = len(checked.times)
        time.sleep(0.6)  # the API is no watched source: heartbeats keep the robot armed
        status = bridge["watcher"].wait(lambda s: True)
        gaps = np.diff(checked.times[n_puts - 1 :])
        # ... unless the host held the heartbeat thread past the watchdog: the bridge's due stop
        assert status["mode"] == "armed" or max(gaps, default=0.0) > 0.2, status["stop_reason"]
        n_drives = len(drives)
        time.sleep(0.3)
        later = [body for kind, body in checked.kinds if kind == "drive"]
        assert len(later) == n_drives, "after the expiry only heartbeats follow"
    finally:
        loop.release()
        loop.stop()


def test_a_silent_or_vanished_source_has_the_bridge_stop_the_robot(bridge):
    loop, checked = start_loop(bridge, "tab-owner")
    watcher = bridge["watcher"]
    silence_s = [0.0]
    try:
        loop.watch_client("ui:7", lambda: silence_s[0])
        arm(loop, bridge, source="ui:7")
        loop.submit(sc.SetDrive(v=0.2, omega=0.0), source="ui:7")
        time.sleep(0.5)
        assert watcher.status["mode"] == "armed"
        # the tab goes silent (a frozen browser, a cut network): no more heartbeats
        silenced_s = time.monotonic()
        silence_s[0] = 1.0
        halted = watcher.wait(lambda s: s["mode"] in ("stopping", "stopped"), 3.0)
        assert halted["stop_reason"] == "deadman" and halted["operator"] == "tab-owner"
        # the stop, and at most the put whose check came just before
        assert after(checked, silenced_s) <= 2
        assert [kind for kind, _ in checked.kinds].count("stop") == 1
        assert halted["stop_since"] - silenced_s < 1.0
        lapse = loop.teleop_status()["deadman"]["lapse"]
        assert lapse["source"] == "ui:7" and not lapse["gone"]
        assert not any(kind == "release" for kind, _ in checked.kinds)
        # back, re-armed; then the tab closes (forget_client): the same stop
        silence_s[0] = 0.0
        arm(loop, bridge, source="ui:7")
        assert loop.teleop_status()["deadman"]["lapse"] is None
        loop.submit(sc.SetDrive(v=0.2, omega=0.0), source="ui:7")
        time.sleep(0.3)
        gone_s = time.monotonic()
        loop.forget_client("ui:7")
        halted = watcher.wait(lambda s: s["mode"] in ("stopping", "stopped"), 3.0)
        assert halted["stop_reason"] == "deadman" and halted["stop_since"] - gone_s < 1.0
        assert after(checked, gone_s) <= 2
        assert loop.teleop_status()["deadman"]["lapse"]["gone"]
        # an API command takes the motion over: heartbeats resume (accepted, nothing moves)
        loop.submit(sc.SetDrive(v=0.0, omega=0.0))
        n_puts = len(checked.seqs)
        time.sleep(0.3)
        assert len(checked.seqs) > n_puts
    finally:
        loop.release()
        loop.stop()
