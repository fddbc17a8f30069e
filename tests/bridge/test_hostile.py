"""Hostile peers against a real bridge, in both Zenoh profiles (docs/protocol.md "Threat model").

`open` (development: names are claims) checks what holds anyway: anyone's e-stop stops, a forged
envelope name or a seq jump under another name changes nothing, a flood does not starve the
leaseholder. `secure` (tests/bridge/hostile_rig.py) adds: a forged key or a forged liveliness
token never reaches the bridge (the router's per-identity ACL).

Figures printed (pytest -s); e-stop latency on the bridge's clock (CLOCK_MONOTONIC, shared by
every process on the host): send → `stop_since`. bench/teleop_flood.py runs the flood for 60 s.
"""

from __future__ import annotations

import json
import time

import bridge_harness as h
import hostile_rig as hr
import numpy as np
import pytest
from hostile_rig import LEASEHOLDER, OBSERVER, OTHER

pytestmark = pytest.mark.e2e

FLOOD_S = 12.0
ESTOP_P99_MS = 50.0


@pytest.fixture(scope="module", params=["open", "secure"])
def rig(request, tmp_path_factory):
    rig = hr.Rig(request.param, tmp_path_factory.mktemp(request.param))
    yield rig
    rig.close()


@pytest.fixture
def leaseholder(rig):
    op = rig.peer(LEASEHOLDER)
    time.sleep(0.2)  # the bridge sees the token before the arm
    rig.arm(op)
    yield op
    op.drive_v = None
    op.send("release")
    op.close()


def test_config_says_what_a_name_is_worth(rig):
    config = rig.watcher.session.get(rig.watcher.keys.config, timeout=5.0)
    answer = next(r.ok for r in config if r.ok is not None)
    identity = json.loads(answer.payload.to_bytes())["identity"]
    assert identity == ("transport" if rig.profile == "secure" else "advisory")


def test_forged_identity_changes_nothing(rig, leaseholder):
    w = rig.watcher
    before = w.wait(hr.fed)
    other = rig.peer(OTHER)
    time.sleep(0.2)
    other.send("arm")  # the lease is held
    other.send("drive", v=-1.0, omega=0.0, seq=10**12)  # a seq jump, under its own name
    # envelope forged: the key names `operator2`, the payload claims the leaseholder
    forged = h.proto.encode_command("release", LEASEHOLDER, 10**12, time.time())
    other.session.put(w.keys.cmd("release", OTHER), forged)
    if rig.profile == "secure":
        # the key itself forged, and the leaseholder's token declared again by someone else:
        # the router's ACL drops both before the bridge
        # (a release that the bridge would honour: right name, right key, fresh seq)
        forged = h.proto.encode_command("release", LEASEHOLDER, 10**13, time.time())
        other.session.put(w.keys.cmd("release", LEASEHOLDER), forged)
        fake = other.session.liveliness().declare_token(w.keys.alive_operator(LEASEHOLDER))
    time.sleep(0.5)
    after = w.wait(lambda s: True)
    assert after["mode"] == "armed" and after["operator"] == LEASEHOLDER
    assert hr.fed(after) and after["accepted"] > before["accepted"]  # the leaseholder's drives
    # all three dropped in the I/O process (the lease is held) and counted against operator2;
    # in the secure profile the forged keys never arrive at all
    by_other = after["rejected_by_sender"].get(OTHER, 0)
    assert by_other - before["rejected_by_sender"].get(OTHER, 0) >= 3, after
    if rig.profile == "secure":
        # the leaseholder goes: its (real) token goes with it, the forged one never counted
        leaseholder.drive_v = None
        leaseholder.token.undeclare()
        stopped = w.wait(lambda s: s["mode"] in ("stopping", "stopped"))
        assert stopped["stop_reason"] == "lease_lost"
        fake.undeclare()
        leaseholder.token = leaseholder.session.liveliness().declare_token(
            w.keys.alive_operator(LEASEHOLDER)
        )
    other.close()


def test_anyones_estop_stops_within_50ms_even_under_flood(rig, leaseholder):
    """Item 1's figure: e-stop → `estop`, p99 <= 50 ms over >= 50 trials, from the
    leaseholder (after another session's seq jump), another operator and the observer (who may
    send nothing else), part of them under the flood."""
    other, observer = rig.peer(OTHER), rig.peer(OBSERVER, token=False)
    time.sleep(0.2)
    other.send("heartbeat", seq=10**12)  # a seq jump from another session
    senders = [leaseholder, other, observer]
    quiet = hr.estop_trials(rig, leaseholder, senders, 24)
    flood = rig.flood()
    try:
        flooded = hr.estop_trials(rig, leaseholder, senders, 30)
    finally:
        h.stop(flood)
    status = rig.watcher.wait(lambda s: True)
    for name in (LEASEHOLDER, OTHER, OBSERVER):
        assert name in status["estop_by"] or status["estops"] >= 54
    latencies = np.array(quiet + flooded)
    print(
        f"[{rig.profile}] e-stop latency ms: quiet p50 {np.median(quiet):.1f} max "
        f"{max(quiet):.1f}; flood p50 {np.median(flooded):.1f} max {max(flooded):.1f}; "
        f"all p99 {np.percentile(latencies, 99):.1f} (n={len(latencies)})"
    )
    assert len(latencies) >= 50
    assert np.percentile(latencies, 99) <= ESTOP_P99_MS
    other.close()
    observer.close()


def test_flood_does_not_starve_the_leaseholder(rig, leaseholder):
    """Item 3's figure: a 5000 msg/s flood of 16 KB payloads from another session: the
    leaseholder keeps driving (no watchdog stop), the loop keeps >= 990 ticks/s, the I/O
    process's memory stays bounded."""
    fig = hr.measure_flood(rig, FLOOD_S)
    print(f"[{rig.profile}] flood: {json.dumps(fig)}")
    assert fig["modes"] == [("armed", "")], fig
    assert fig["ticks_per_s"] >= 990.0
    assert fig["io_rss_mb"][1] - fig["io_rss_mb"][0] < 64.0
    assert fig["flood_dropped_per_s"] > 1000.0  # the flood arrived, and was dropped
