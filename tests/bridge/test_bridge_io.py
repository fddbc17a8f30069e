"""The split bridge's IPC (server/bridge_io.py): command records through a real pipe, the
seqlock frame (never torn: deterministic cases and a concurrent writer process), the control
loop's reaction to the I/O process dying (balanced stop, operators forgotten), and the same end
to end: SIGKILL of a real bridge's I/O child mid-drive → balanced stop, a fresh child."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from multiprocessing import shared_memory

import bridge_harness as h
import numpy as np
import pytest

from controllers.interface import Drive
from robots import load_robot
from server import protocol as proto
from server.backends import make_backend
from server.bridge import ControlLoop
from server.bridge_io import (
    REC_ALIVE,
    REC_READY,
    AliveRecord,
    CommandGate,
    CommandRecord,
    ReadyRecord,
    RecordReader,
    Seqlock,
    TelemetryFrame,
    TelemetryLayout,
    TelemetrySegment,
    TokenBucket,
    decode_records,
    encode_command_record,
    encode_record,
)
from server.safety import SafetySupervisor
from tests.bridge.dev_controller import HoldController

BODIES = {
    "drive": {"v": 0.4, "omega": -0.2},
    "goal": {"x": 1.5, "y": -2.0, "heading": None},
    "gaze": {"point": [1.0, 2.0, 0.5]},
    "ee-target": {"name": "left", "position": [0.4, 0.1, 1.2], "rpy": [0.1, 0.0, -0.3]},
    "tasks": {"tasks": [{"name": "posture", "kp": 12.0}, {"name": "balance", "enabled": False}]},
    "arm": {},
    "heartbeat": {},
    "estop": {},
    "release": {},
    "reset": {},
    "stop": {},
}


def _record(kind: str, seq: int, rx_s: float, operator: str = "op") -> bytes:
    cmd = proto.decode_command(
        kind, proto.encode_command(kind, operator, seq, 100.0 + seq, **BODIES[kind])
    )
    return encode_command_record(cmd, rx_s)


def test_command_records_round_trip_through_a_pipe_in_any_chunking():
    stream = b"".join(_record(kind, i, 5.0 + i) for i, kind in enumerate(BODIES))
    stream += encode_record(REC_ALIVE, code=0, rx_s=9.0, text="op")
    whole: list = []
    assert decode_records(stream, whole) == len(stream)
    kinds = [r.kind for r in whole if isinstance(r, CommandRecord)]
    assert kinds == list(BODIES) and whole[-1] == AliveRecord("op", False, 9.0)
    drive, goal, gaze, ee, tasks = whole[:5]
    assert drive.floats == (0.4, -0.2) and drive.seq == 0 and drive.t_sender_s == 100.0
    assert goal.floats[:2] == (1.5, -2.0) and math.isnan(goal.floats[2])
    assert gaze.floats == (1.0, 2.0, 0.5) and ee.names == ("left",)
    assert ee.floats == (0.4, 0.1, 1.2, 0.1, 0.0, -0.3)
    assert tasks.names == ("posture", "balance") and tasks.floats[1] == 12.0
    assert math.isnan(tasks.floats[0]) and tasks.floats[7] == 0.0
    rng = np.random.default_rng(1)
    for _ in range(20):  # split anywhere: the reader keeps the partial tail for the next read
        cuts = np.sort(rng.integers(0, len(stream), size=5))
        got, pending = [], b""
        for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
            data = pending + stream[a:b]
            pending = data[decode_records(data, got) :]
        assert list(map(repr, got)) == list(map(repr, whole)) and pending == b""  # NaN
    r, w = os.pipe()
    reader = RecordReader(r)
    assert reader.drain() == []  # nothing waiting: no block
    os.write(w, stream)
    assert list(map(repr, reader.drain())) == list(map(repr, whole))
    os.close(w)
    assert reader.drain() == [] and reader.eof


def _lock(payload_bytes: int):
    buf = bytearray(Seqlock.nbytes(payload_bytes))
    return Seqlock(memoryview(buf), payload_bytes), buf


def test_seqlock_never_returns_a_torn_or_unfinished_frame():
    """Property over random frames and split points: a copy that mixes two frames, a frame
    being written (odd sequence), or a frame overwritten during the copy is never accepted."""
    rng = np.random.default_rng(7)
    n = 512
    lock, buf = _lock(n)
    out = np.zeros(n, dtype=np.uint8)
    assert lock.try_read(out) is None  # nothing written yet
    for _ in range(200):
        old, new = (rng.integers(0, 256, n, dtype=np.uint8) for _ in range(2))
        lock.write(old)
        seq = lock.try_read(out)
        assert seq is not None and seq % 2 == 0 and (out == old).all()
        cut = int(rng.integers(1, n))
        payload = np.frombuffer(buf, dtype=np.uint8, offset=Seqlock.HEADER_BYTES)
        payload[cut:] = new[cut:]  # a writer stopped half way, the header left as it was
        if not (new[cut:] == old[cut:]).all():
            assert lock.try_read(out) is None  # the CRC sees the mix
        hdr = np.frombuffer(buf, dtype=np.uint64, count=2)
        hdr[0] += 1  # a write in progress
        assert lock.try_read(out) is None
        hdr[0] -= 1
        lock.write(new)
        assert lock.try_read(out) == seq + 2 and (out == new).all()


@pytest.mark.e2e
def test_seqlock_frames_read_while_another_process_writes_are_never_torn():
    payload_bytes = 256 * 1024
    shm = shared_memory.SharedMemory(create=True, size=Seqlock.nbytes(payload_bytes))
    writer = subprocess.Popen(
        [sys.executable, "-m", "tests.bridge.seqlock_writer", shm.name, str(payload_bytes), "3.0"],
        cwd=h.REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    lock = Seqlock(shm.buf, payload_bytes)
    try:
        h.wait_line(writer, "writing")
        out = np.zeros(payload_bytes, dtype=np.uint8)
        frames = out.view(np.float64)
        accepted, torn_raw, seqs = 0, 0, []
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            seq = lock.read(out)
            if seq is not None:
                assert frames[0] == frames[-1] and (frames == frames[0]).all(), (
                    f"torn frame accepted at seq {seq}"
                )
                accepted += 1
                seqs.append(seq)
            out[:] = lock._payload  # noqa: SLF001 the same copy without the protocol
            torn_raw += not (frames == frames[0]).all()
        print(
            f"seqlock: {accepted} frames accepted, {torn_raw} raw copies torn, "
            f"{lock.read_retries} retries"
        )
        assert accepted > 20 and seqs == sorted(seqs)
        if (os.cpu_count() or 1) >= 2:
            assert torn_raw > 0  # the test can see tearing: the check above is not vacuous
    finally:
        writer.wait(10)
        del lock
        shm.close()
        shm.unlink()


@pytest.fixture()
def wip_loop():
    robot = load_robot("wip7")
    layout = TelemetryLayout(robot.pin_model.nq, robot.pin_model.nv, robot.mj_model.nu)
    segment = TelemetrySegment.create(layout)
    loop = ControlLoop(
        robot,
        make_backend("sim", robot),
        HoldController(robot),
        SafetySupervisor(),
        fall_pitch_rad=100.0,
        telemetry=segment,
    )
    loop._reset()
    yield loop, segment
    loop.telemetry = loop.profile = None
    segment.close()


def test_io_process_death_is_an_operator_loss_balanced_stop(wip_loop):
    loop, segment = wip_loop
    r, w = os.pipe()
    loop.inbox = RecordReader(r)
    now = time.monotonic()
    os.write(
        w,
        encode_record(REC_ALIVE, code=1, rx_s=now, text="op")
        + _record("arm", 1, now)
        + _record("drive", 2, now),
    )
    loop.tick()
    assert loop.safety.mode == "armed" and loop.safety.operator == "op"
    assert loop.safety.effective_targets().drive == Drive(0.4, -0.2)
    os.close(w)  # the I/O child is gone (its write end closed with it)
    loop.tick()
    safety = loop.safety
    assert safety.mode == "stopping" and safety.stop_reason == "io_lost"
    assert safety.effective_targets().drive == Drive(0.0, 0.0)  # the balanced stop
    assert safety.effective_targets().goal is None and safety.operator is None
    assert loop.inbox is None and loop.stats.io_losses == 1  # the main thread respawns
    for _ in range(3):
        loop.tick()
    # a fresh child: the operator must be seen again and re-arm (latched meanwhile)
    r, w = os.pipe()
    loop.inbox = RecordReader(r)
    os.write(w, _record("drive", 3, time.monotonic()))
    segment.request[0] = 1  # what the I/O child does before it publishes
    loop.tick()
    assert safety.mode == "stopping" and safety.rejected["not_leaseholder"] == 1
    assert segment.request[0] == 0  # served
    os.close(w)
    # the shared frame says the same, as the I/O child would publish it
    frame = TelemetryFrame(segment.layout)
    assert segment.seqlock.read(frame.raw) is not None
    assert proto.MODES[int(frame.scalar("mode"))] == "stopping"
    assert frame.text(1) == "io_lost" and frame.text(0) == ""
    assert frame.scalar("io_losses") == 1 and frame.scalar("ticks") == 0  # ticks: _run counts
    assert np.array_equal(frame.f[segment.layout.q], loop.latest.state.q)
    assert frame.f[segment.layout.rejects][3] == 1  # not_leaseholder, via the frame


def _io_pid(proc) -> int:
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if "wheelie bridge:" in line:
            return int(line.rsplit("io pid", 1)[1].split(",")[0])
    raise AssertionError("bridge never printed its banner")


@pytest.mark.skipif(not h.hierarchical_available(), reason="needs controllers.hierarchical")
@pytest.mark.e2e
def test_sigkill_of_the_io_process_mid_drive_stops_balanced_and_respawns():
    port = h.free_port()
    robot_id = "wip-io"
    proc = h.start_bridge(
        port, robot_id, controller="controllers.hierarchical:HierarchicalController"
    )
    io_pid = _io_pid(proc)
    endpoint = f"tcp/127.0.0.1:{port}"
    w = h.Watcher(robot_id, endpoint)
    op = None
    try:
        w.wait(lambda s: s["mode"] == "idle", timeout_s=30.0)
        op = h.start_operator(endpoint, robot_id, hz=50.0, v=0.3)
        h.wait_line(op, "armed")
        moving = w.wait(lambda s: s["mode"] == "armed" and (s["v"] or 0.0) > 0.1, timeout_s=30.0)
        t_kill = time.monotonic()
        os.kill(io_pid, signal.SIGKILL)
        # the next status comes from a fresh I/O child (same boot: the robot never restarted)
        halted = w.wait(lambda s: s.get("io_restarts", 0) >= 1, timeout_s=30.0)
        assert halted["stop_reason"] == "io_lost" and halted["io_losses"] == 1
        assert halted["boot_id"] == moving["boot_id"] and halted["stop_since"] >= t_kill
        assert halted["mode"] in ("stopping", "stopped")
        stopped = w.wait(lambda s: s["mode"] in ("stopped", "fallen"), timeout_s=30.0)
        assert stopped["mode"] == "stopped", stopped
        assert abs(stopped["v"]) < 0.03 and abs(stopped["pitch"]) < 0.5
        # the operator reconnected and keeps driving: latched, counted, nothing moves
        w.wait(lambda s: s["rejected"].get("not_leaseholder", 0) > 0)
        assert w.status["mode"] == "stopped" and w.status["operator"] is None
    finally:
        if op is not None:
            op.kill()
            op.wait()
        w.close()
        h.stop(proc)


def test_late_streaks_are_attributed_to_the_tick_that_began_them(wip_loop):
    loop, _ = wip_loop
    ticks = [
        (1.0, True),
        (0.0, True),
        (0.0, False),  # MPC tick put it behind: 2 misses
        (0.0, True),
        (1.0, True),
        (0.0, False),
    ]  # behind before the MPC tick: other
    for mpc, late in ticks:
        loop._tick_mpc = mpc
        if late:
            loop._count_miss(1e-4)
        else:
            loop._late_streak_mpc = None  # what _run does on an on-time tick
    assert loop.stats.deadline_misses == 4 and loop.stats.deadline_misses_mpc == 2


def test_records_before_ready_are_kept_for_the_loop():
    """An operator's liveliness token the child replays before (or with) `ready` is not lost
    in `wait_ready`: the loop's first drain returns it, in order, with what came after."""
    r, w = os.pipe()
    reader = RecordReader(r)
    os.write(w, encode_record(REC_ALIVE, code=1, rx_s=1.0, text="op-a"))
    os.write(
        w,
        encode_record(REC_READY, text="zid-1")
        + encode_record(REC_ALIVE, code=1, rx_s=2.0, text="op-b"),
    )
    ready = reader.wait_ready(1.0)
    assert ready == ReadyRecord("zid-1")
    os.write(w, encode_record(REC_ALIVE, code=0, rx_s=3.0, text="op-a"))
    assert reader.drain() == [
        AliveRecord("op-a", True, 1.0),
        AliveRecord("op-b", True, 2.0),
        AliveRecord("op-a", False, 3.0),
    ]
    assert reader.drain() == []
    os.close(w)


def test_gate_passes_estops_and_the_leaseholder_only():
    """The flood defence, from the key and the size alone (docs/protocol.md "Flood")."""
    gate = CommandGate()
    assert gate.admit("ghost", "estop", 80, 0.0) is None  # no token, no lease: still passes
    assert gate.admit("ghost", "drive", 80, 0.0) == "no_liveliness"
    gate.on_token("alice", True)
    gate.on_token("bob", True)
    assert gate.admit("alice", "arm", 80, 0.0) is None  # lease free: the control side judges
    gate.leaseholder = "alice"
    assert gate.admit("alice", "drive", 80, 0.0) is None
    assert gate.admit("bob", "drive", 80, 0.0) == "not_leaseholder"
    assert gate.admit("bob", "arm", 80, 0.0) == "lease_held"
    assert gate.admit("bob", "estop", 80, 0.0) is None
    assert gate.admit("alice", "drive", proto.MAX_PAYLOAD_BYTES + 1, 0.0) == "too_large"
    assert gate.admit("bob", "estop", proto.BARE_MAX_BYTES + 1, 0.0) == "too_large"
    gate.on_token("alice", False)
    assert gate.admit("alice", "drive", 80, 0.0) == "no_liveliness"


def test_gate_rate_limits_each_sender_on_its_own():
    gate = CommandGate(rate_hz=100.0, burst=10.0)
    for name in ("alice", "bob"):
        gate.on_token(name, True)
    passed = [gate.admit("bob", "heartbeat", 80, 0.0) for _ in range(50)]
    assert passed.count(None) == 10 and passed.count("rate_limited") == 40
    assert gate.admit("alice", "heartbeat", 80, 0.0) is None  # bob's flood is bob's alone
    assert gate.admit("bob", "estop", 80, 0.0) is None  # e-stops are never rate-limited
    assert gate.admit("bob", "heartbeat", 80, 0.05) is None  # 0.05 s refills 5


def test_token_bucket_refills_at_its_rate_up_to_its_burst():
    bucket = TokenBucket(rate_hz=10.0, burst=3.0, now_s=0.0)
    assert [bucket.take(0.0) for _ in range(4)] == [True, True, True, False]
    assert bucket.take(0.1) and not bucket.take(0.1)
    assert [bucket.take(100.0) for _ in range(4)] == [True, True, True, False]


def test_gate_memory_is_bounded():
    gate = CommandGate(max_senders=16)
    accepted = [gate.on_token(f"op{i}", True) for i in range(1000)]
    assert accepted.count(True) == 16  # later tokens ignored: they cannot command
    for i in range(1000):
        gate.admit(f"op{i}", "heartbeat", 80, 0.0)
    assert len(gate._buckets) <= 16  # noqa: SLF001
    gate.on_token("op0", False)
    assert gate.on_token("late", True)  # room again
