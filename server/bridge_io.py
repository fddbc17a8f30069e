"""The bridge's I/O process: every Zenoh session, decode, encode and status build, out of the
control process (docs/protocol.md "Processes").

Why a process: in one Python process the Zenoh callbacks and the status/state publisher share
the GIL with the 1 kHz loop; a 20 Hz status build held it for up to ~4 ms and the controller ran
~40 % slower inside the bridge than alone. Now the control process (server/bridge.py) runs only
the loop; this child owns the zenoh.Session, subscribers, liveliness, queryable and publishers.

IPC, one direction each:

- commands, child → control: a pipe of compact binary *records* (`RECORD`): a command already
  validated by `server.protocol.decode_command`, with its receive time on CLOCK_MONOTONIC (one
  clock for every process on the host: the bridge still measures command age on its own clock),
  operator and seq; liveliness token events; `ready` once the session is up. Writes of at most
  PIPE_BUF bytes are atomic, so records never interleave. The control loop drains the pipe once
  per tick without blocking (`RecordReader`); EOF means the child died: operator lost.
- telemetry, control → child: one shared-memory segment. A *seqlock* frame (`Seqlock`) holds the
  state, torques, body figures, safety mode and loop counters of a recent tick: the child sets a
  request flag at its publish rates, the loop writes the frame at its next tick (and every 100
  ticks anyway), so ~130 frames/s are written, not 1000. The child never sees a torn frame
  (odd sequence = write in progress, sequence changed = overwritten, and a CRC32 of the payload
  catches the rest on weakly ordered CPUs).
  The per-tick phase ring (`TickProfile`) sits next to it unlocked: it feeds percentiles only.

Decode rejects (malformed, invalid, too_large, unknown_kind) are counted here and never reach
the control process; the judge's rejects (lease, stale, not_armed...) arrive in the frame; the
status shows their sum, as before.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
import zlib
from collections import Counter
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path
from typing import Any, cast

import numpy as np

from server import commands as sc
from server import protocol as proto

REPO = Path(__file__).resolve().parent.parent
DEFAULT_ZENOH_CONFIG = REPO / "config" / "zenoh" / "default.json5"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class BridgeIoError(Exception):
    """Base of the I/O process's errors (server package)."""


IDENTITY_TRANSPORT = "transport"  # names in keys are vouched for by credentials + the router ACL
IDENTITY_ADVISORY = "advisory"  # the open profile: any session may use any name


def identity_mode(config) -> str:
    """What an operator's name is worth with this profile: `transport` when this node shows
    credentials (a client certificate with mutual TLS, or a user/password) to a router, whose
    ACL then binds each identity to its own key namespace (config/zenoh/secure-router.json5);
    `advisory` otherwise (the development profile: names are claims, not identities)."""

    def get(key: str):
        return json.loads(config.get_json(key))  # get_json answers JSON text

    mtls = get("transport/link/tls/enable_mtls") is True and bool(
        get("transport/link/tls/connect_certificate")
    )
    return IDENTITY_TRANSPORT if mtls or get("transport/auth/usrpwd/user") else IDENTITY_ADVISORY


def zenoh_config(
    path: str | Path | None,
    *,
    mode: str | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
):
    """Load a JSON5 profile and override mode/endpoints (tests use free ports)."""
    import zenoh  # the control process never opens a session: import only where used

    config = zenoh.Config.from_file(str(path or DEFAULT_ZENOH_CONFIG))
    if mode is not None:
        config.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect is not None:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    return config


# --- records: child → control -------------------------------------------------------------
# total_len, type, kind code, n_floats, seq, t_sender_s, rx_s; then n_floats f64, then text
RECORD = struct.Struct("<HBBHQdd")
REC_COMMAND, REC_ALIVE, REC_READY = 1, 2, 3
KIND_CODES = {kind: i for i, kind in enumerate(proto.CMD_KINDS)}
TEXT_SEP = "\x1f"  # unit separator: never in a valid name (sc.NAME_PATTERN)
PIPE_ATOMIC_BYTES = 4096  # POSIX PIPE_BUF minimum on Linux: one write, one record


@dataclass(frozen=True)
class CommandRecord:
    """A validated command as the control loop sees it. `floats`/`names` carry the body:
    drive [v, omega]; goal [x, y, heading or NaN]; gaze point[3]; ee-target names [name],
    floats position[3] + rpy[3]; tasks names [task...], floats 4 per task
    (weight, kp, kv, enabled: NaN = unchanged)."""

    kind: str
    operator: str
    seq: int
    t_sender_s: float
    rx_s: float
    floats: tuple[float, ...] = ()
    names: tuple[str, ...] = ()


@dataclass(frozen=True)
class AliveRecord:
    operator: str
    alive: bool
    rx_s: float


@dataclass(frozen=True)
class ReadyRecord:
    zid: str
    identity: str = ""  # identity_mode() of the child's profile


def _opt(x) -> float:
    return math.nan if x is None else float(x)


def command_body(cmd: proto.WireCommand) -> tuple[list[float], list[str]]:
    """The body of a validated command as floats and names (see CommandRecord). Its type is
    its kind's (decode_command validated it with proto.BODY_MODELS[kind])."""
    b = cmd.body
    if cmd.kind == "drive":
        drive = cast(sc.SetDrive, b)
        return [drive.v, drive.omega], []
    if cmd.kind == "goal":
        goal = cast(sc.SetGoal, b)
        return [goal.x, goal.y, _opt(goal.heading)], []
    if cmd.kind == "gaze":
        return list(cast(sc.SetGaze, b).point), []
    if cmd.kind == "ee-target":
        ee = cast(sc.SetEeTarget, b)
        return [*ee.position, *ee.rpy], [ee.name]
    if cmd.kind == "tasks":
        tasks = cast(proto.TasksBody, b).tasks
        floats: list[float] = []
        for t in tasks:
            floats += [_opt(t.weight), _opt(t.kp), _opt(t.kv), _opt(t.enabled)]
        return floats, [t.name for t in tasks]
    return [], []


def encode_record(
    rec_type: int,
    *,
    code: int = 0,
    seq: int = 0,
    t_sender_s: float = 0.0,
    rx_s: float = 0.0,
    floats=(),
    text: str = "",
) -> bytes:
    """`code`: the command kind (KIND_CODES) of a command, 1/0 (put/delete) of a token event."""
    raw = text.encode()
    n = RECORD.size + 8 * len(floats) + len(raw)
    if n > PIPE_ATOMIC_BYTES:
        raise BridgeIoError(f"record of {n} bytes > {PIPE_ATOMIC_BYTES} (pipe writes stay atomic)")
    return (
        RECORD.pack(n, rec_type, code, len(floats), seq, t_sender_s, rx_s)
        + struct.pack(f"<{len(floats)}d", *floats)
        + raw
    )


def encode_command_record(cmd: proto.WireCommand, rx_s: float) -> bytes:
    floats, names = command_body(cmd)
    env = cmd.envelope
    assert env.operator is not None  # (decode_command refuses a command naming no operator)
    return encode_record(
        REC_COMMAND,
        code=KIND_CODES[cmd.kind],
        seq=env.seq,
        t_sender_s=env.t,
        rx_s=rx_s,
        floats=floats,
        text=TEXT_SEP.join([env.operator, *names]),
    )


def decode_records(buf: bytes | bytearray, out: list) -> int:
    """Append the complete records in `buf` to `out`; returns the bytes consumed."""
    pos, end = 0, len(buf)
    while end - pos >= RECORD.size:
        n, rec_type, kind_code, nf, seq, t_sender, rx_s = RECORD.unpack_from(buf, pos)
        if end - pos < n:
            break
        floats = struct.unpack_from(f"<{nf}d", buf, pos + RECORD.size)
        text = bytes(buf[pos + RECORD.size + 8 * nf : pos + n]).decode()
        pos += n
        if rec_type == REC_COMMAND:
            operator, *names = text.split(TEXT_SEP)
            out.append(
                CommandRecord(
                    proto.CMD_KINDS[kind_code], operator, seq, t_sender, rx_s, floats, tuple(names)
                )
            )
        elif rec_type == REC_ALIVE:
            out.append(AliveRecord(text, bool(kind_code), rx_s))
        elif rec_type == REC_READY:
            out.append(ReadyRecord(*text.split(TEXT_SEP)[:2]))
    return pos


class RecordReader:
    """The control side of the pipe: `drain()` never blocks; `eof` once the writer is gone."""

    def __init__(self, fd: int):
        self.fd = fd
        os.set_blocking(fd, False)
        self.eof = False
        self._pending = b""
        self._early: list = []  # records that came with or before `ready` (wait_ready)
        self._poll = select.poll()  # poll(0) on an idle pipe: ~0.3 µs; a failed read: ~2 µs
        self._poll.register(fd, select.POLLIN)

    def drain(self) -> list:
        """Every complete record waiting now ([] most ticks: one poll, no read)."""
        out, self._early = self._early, []
        if self.eof or not self._poll.poll(0):
            return out
        while True:
            try:
                chunk = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            if not chunk:
                self.eof = True
                os.close(self.fd)
                break
            data = self._pending + chunk
            used = decode_records(data, out)
            self._pending = data[used:]
            if len(chunk) < 65536:
                break
        return out

    def wait_ready(self, timeout_s: float) -> ReadyRecord | None:
        """Block (the main thread, before the loop owns the pipe) until `ready` or EOF. The
        other records read meanwhile (an operator's liveliness token, replayed by the child's
        subscriber before it is ready) stay queued for the loop's next `drain`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.eof:
            records = self.drain()
            for i, rec in enumerate(records):
                if isinstance(rec, ReadyRecord):
                    self._early = records[:i] + records[i + 1 :]
                    return rec
            self._early = records
            time.sleep(0.01)
        return None


# --- the seqlock frame --------------------------------------------------------------------
class Seqlock:
    """One writer, any readers, no locks: [u64 seq | u64 crc32 | payload]. The writer makes seq
    odd, copies the payload in one memcpy, stores the CRC, makes seq even again. A reader
    accepts a copy only if seq was even and unchanged around it and the CRC matches."""

    HEADER_BYTES = 16

    def __init__(self, buf: memoryview, payload_bytes: int):
        self._hdr = np.ndarray((2,), dtype=np.uint64, buffer=buf)
        self._payload = np.ndarray(
            (payload_bytes,), dtype=np.uint8, buffer=buf, offset=self.HEADER_BYTES
        )
        self.payload_bytes = payload_bytes
        self.read_retries = 0

    @classmethod
    def nbytes(cls, payload_bytes: int) -> int:
        return cls.HEADER_BYTES + payload_bytes

    def write(self, staged: np.ndarray) -> None:
        """`staged`: the payload as uint8 (a view of the writer's staging buffer)."""
        # before the odd window: keep it one memcpy long. (ignore: an ndarray has the buffer
        # protocol, but numpy's stubs declare its __buffer__ for Python >= 3.12 only)
        crc = zlib.crc32(staged)  # type: ignore[arg-type]
        hdr = self._hdr
        seq = int(hdr[0])
        hdr[0] = seq + 1  # odd: readers back off
        self._payload[:] = staged
        hdr[1] = crc
        hdr[0] = seq + 2

    def try_read(self, out: np.ndarray) -> int | None:
        """Copy the payload into `out` (uint8); the frame's sequence number, or None if torn."""
        hdr = self._hdr
        s1 = int(hdr[0])
        if s1 & 1 or s1 == 0:
            return None
        out[:] = self._payload
        crc = int(hdr[1])
        if int(hdr[0]) != s1 or zlib.crc32(out) != crc:  # type: ignore[arg-type]  # (as in write)
            return None
        return s1

    def read(self, out: np.ndarray, attempts: int = 200) -> int | None:
        for _ in range(attempts):
            seq = self.try_read(out)
            if seq is not None:
                return seq
            self.read_retries += 1
            time.sleep(20e-6)
        return None


# --- the telemetry frame ------------------------------------------------------------------
SCALARS = (
    "t_sim_s",
    "t_tick_s",
    "mode",
    "leased",
    "last_rx_s",
    "stop_since_s",
    "accepted",
    "x",
    "y",
    "psi",
    "v",
    "omega",
    "pitch",
    "theta",
    "theta_ref",
    "qp_status",
    "qp_solve_us",
    "mpc_solve_ms",
    "ticks",
    "deadline_misses",
    "deadline_misses_mpc",
    "mpc_ticks",
    "max_late_us",
    "tick_us",
    "tick_us_max",
    "resyncs",
    "overruns",
    "overrun_streak_max",
    "overrun_stops",
    "controller_errors",
    "max_applied_delay_s",
    "io_losses",
    "estops",
    "last_seq",
)
# the judge's reject reasons (server.safety, the bridge's unknown_task); anything else: other
CONTROL_REJECTS = (
    "fallen",
    "no_liveliness",
    "lease_held",
    "not_leaseholder",
    "stale_seq",
    "stale_time",
    "not_armed",
    "unknown_task",
    "other",
)
FRAME_LEAD_S = 0.0015  # request a frame this long before a publish: one tick and a margin
TEXT_BYTES = 64  # operator names are <= 64 ASCII characters (sc.NAME_PATTERN)
TEXTS = ("operator", "stop_reason", "estop_by")  # estop_by: the last e-stop's sender
MAX_SENDERS_SHOWN = 8  # status lists the senders with the most rejects, this many


class TelemetryLayout:
    """Where each figure sits in the payload: float64 scalars, rejects, q, v, tau; then texts
    (u8 length + TEXT_BYTES each)."""

    def __init__(self, nq: int, nv: int, nu: int):
        self.nq, self.nv, self.nu = nq, nv, nu
        self.index = {name: i for i, name in enumerate(SCALARS)}
        k = len(SCALARS)
        self.rejects = slice(k, k + len(CONTROL_REJECTS))
        k = self.rejects.stop
        self.q, self.v, self.tau = (
            slice(k, k + nq),
            slice(k + nq, k + nq + nv),
            slice(k + nq + nv, k + nq + nv + nu),
        )
        self.n_floats = self.tau.stop
        self.text_offset = 8 * self.n_floats
        self.payload_bytes = self.text_offset + len(TEXTS) * (1 + TEXT_BYTES)


class TelemetryFrame:
    """A staging buffer with float64 and text views of one payload (writer and reader side)."""

    def __init__(self, layout: TelemetryLayout):
        self.layout = layout
        self.raw = np.zeros(layout.payload_bytes, dtype=np.uint8)
        self.f = self.raw[: layout.text_offset].view(np.float64)

    def set_text(self, which: int, text: str) -> None:
        raw = text.encode()[:TEXT_BYTES]
        at = self.layout.text_offset + which * (1 + TEXT_BYTES)
        self.raw[at] = len(raw)
        self.raw[at + 1 : at + 1 + len(raw)] = np.frombuffer(raw, dtype=np.uint8)

    def text(self, which: int) -> str:
        at = self.layout.text_offset + which * (1 + TEXT_BYTES)
        return self.raw[at + 1 : at + 1 + int(self.raw[at])].tobytes().decode(errors="replace")

    def scalar(self, name: str) -> float:
        return float(self.f[self.layout.index[name]])


PHASES = ("read", "io", "safety", "control", "step", "tick")  # tick = the whole of one tick
PROFILE_ROWS = (*PHASES, "mpc")  # mpc: 1 if the controller ran its MPC in that tick, NaN unknown


class TickProfile:
    """Where one tick's time goes: per-phase µs of the last `n` ticks in a preallocated ring
    (written by the 1 kHz loop without allocating; summarised by the I/O child at 20 Hz from the
    same shared memory). Unlocked: a sample being written while read skews one percentile
    input, never a frame."""

    def __init__(self, n: int = 1000, buf: memoryview | None = None):
        self._n = n
        shape = (1 + len(PROFILE_ROWS) * n,)
        arr = np.zeros(shape) if buf is None else np.ndarray(shape, dtype=np.float64, buffer=buf)
        self._filled = arr[:1]
        self._us = arr[1:].reshape(len(PROFILE_ROWS), n)
        self._i = 0

    @staticmethod
    def nbytes(n: int = 1000) -> int:
        return 8 * (1 + len(PROFILE_ROWS) * n)

    def record(
        self,
        t0: float,
        t1: float,
        t2: float,
        t3: float,
        t4: float,
        t5: float,
        t6: float,
        mpc: float,
    ) -> None:
        """perf_counter stamps: start, after read, after the pipe drain, after safety, after
        control, after step, after the telemetry write; `mpc` 1/0/NaN."""
        i, us = self._i, self._us
        us[0, i] = (t1 - t0) * 1e6
        us[1, i] = (t2 - t1 + t6 - t5) * 1e6
        us[2, i] = (t3 - t2) * 1e6
        us[3, i] = (t4 - t3) * 1e6
        us[4, i] = (t5 - t4) * 1e6
        us[5, i] = (t6 - t0) * 1e6
        us[6, i] = mpc
        self._i = (i + 1) % self._n
        if self._filled[0] < self._n:
            self._filled[0] += 1

    def summary(self) -> dict[str, dict[str, float]]:
        filled = int(self._filled[0])
        window = self._us[:, :filled].copy()  # the loop keeps writing meanwhile
        if window.shape[1] == 0:
            return {}
        phases = window[: len(PHASES)]
        p50, p99 = np.percentile(phases, [50, 99], axis=1)
        peak = phases.max(axis=1)
        out = {name: _pct(p50[k], p99[k], peak[k]) for k, name in enumerate(PHASES)}
        mpc = window[len(PHASES)]
        control = phases[PHASES.index("control")]
        for name, mask in (("control_mpc", mpc == 1.0), ("control_no_mpc", mpc == 0.0)):
            if mask.any():
                values = control[mask]
                a, b = np.percentile(values, [50, 99])
                out[name] = _pct(a, b, values.max())
        return out


def _pct(p50: float, p99: float, peak: float) -> dict[str, float]:
    return {"p50": round(float(p50), 1), "p99": round(float(p99), 1), "max": round(float(peak), 1)}


class TelemetrySegment:
    """The shared-memory segment: the seqlock frame, then the tick profile ring."""

    REQUEST_BYTES = 8  # u64 at the start: the reader asks for a fresh frame (1), the loop clears

    def __init__(self, shm: shared_memory.SharedMemory, layout: TelemetryLayout, owner: bool):
        self.shm, self.layout, self.owner = shm, layout, owner
        buf = shm.buf
        assert buf is not None  # (None once closed)
        self.request = np.ndarray((1,), dtype=np.uint64, buffer=buf[: self.REQUEST_BYTES])
        a = self.REQUEST_BYTES
        n_frame = Seqlock.nbytes(layout.payload_bytes)
        n_frame += -n_frame % 8
        self.seqlock = Seqlock(buf[a : a + n_frame], layout.payload_bytes)
        self.profile = TickProfile(buf=buf[a + n_frame : a + n_frame + TickProfile.nbytes()])

    @classmethod
    def size(cls, layout: TelemetryLayout) -> int:
        n_frame = Seqlock.nbytes(layout.payload_bytes)
        return cls.REQUEST_BYTES + n_frame + (-n_frame % 8) + TickProfile.nbytes()

    def request_frame(self) -> None:
        """Ask the loop for a frame: it writes one at its next tick (~1 ms)."""
        self.request[0] = 1

    @classmethod
    def create(cls, layout: TelemetryLayout) -> TelemetrySegment:
        return cls(shared_memory.SharedMemory(create=True, size=cls.size(layout)), layout, True)

    @classmethod
    def attach(cls, name: str, layout: TelemetryLayout) -> TelemetrySegment:
        shm = shared_memory.SharedMemory(name=name)
        # Python < 3.13 registers attached segments with this process's resource tracker, which
        # would unlink the parent's segment when this child exits (or is killed)
        # (_name, the name as registered: with its leading "/"; private, so not in typeshed)
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
        return cls(shm, layout, False)

    @property
    def name(self) -> str:
        return self.shm.name

    def close(self) -> None:
        with contextlib.suppress(AttributeError):  # (closed already)
            del self.seqlock, self.profile, self.request  # views go before the mmap closes
        with contextlib.suppress(BufferError):  # a view still alive: the mapping dies with us
            self.shm.close()
        if self.owner:
            self.shm.unlink()


# --- the control side's handle on the child -------------------------------------------------
class IoProcess:
    """Spawns `python -m server.bridge_io` with a spec on stdin and a pipe for records."""

    def __init__(self, spec: dict[str, Any]):
        self.spec = spec
        self.proc: subprocess.Popen | None = None
        self.reader: RecordReader | None = None
        self.zid = ""
        self.identity = ""

    def spawn(self, timeout_s: float = 60.0) -> bool:
        """Start one child and wait for its `ready` (session open, everything declared)."""
        read_fd, write_fd = os.pipe()
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join(
                p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p
            ),
        }
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "server.bridge_io", "--fd", str(write_fd)],
                stdin=subprocess.PIPE,
                pass_fds=(write_fd,),
                env=env,
                text=True,
            )
        finally:
            os.close(write_fd)  # ours closed: EOF on the pipe == the child is gone
        stdin = self.proc.stdin
        assert stdin is not None  # (stdin=PIPE)
        try:
            stdin.write(json.dumps({**self.spec, "parent_pid": os.getpid()}))
            stdin.close()
        except BrokenPipeError:  # died at once: wait_ready sees EOF
            pass
        self.reader = RecordReader(read_fd)
        ready = self.reader.wait_ready(timeout_s)
        if ready is None:
            self.kill()
            return False
        self.zid, self.identity = ready.zid, ready.identity
        return True

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def terminate(self, timeout_s: float = 5.0) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


# --- the gate: who gets decoded --------------------------------------------------------------
class TokenBucket:
    """`rate_hz` commands per second on average, `burst` at once (explicit clock: testable)."""

    __slots__ = ("rate_hz", "burst", "level", "t_s")

    def __init__(self, rate_hz: float, burst: float, now_s: float):
        self.rate_hz, self.burst, self.level, self.t_s = rate_hz, burst, burst, now_s

    def take(self, now_s: float) -> bool:
        self.level = min(self.burst, self.level + (now_s - self.t_s) * self.rate_hz)
        self.t_s = now_s
        if self.level < 1.0:
            return False
        self.level -= 1.0
        return True


class CommandGate:
    """The I/O process's first look at a command, from its key and size alone (no JSON): the
    flood defence of docs/protocol.md. Pure: the callback passes its receive time.

    - `cmd/estop` passes always (size aside): stopping is never refused.
    - senders without a liveliness token are dropped (`no_liveliness`): no lease without one;
    - while someone holds the lease, everyone else's commands are dropped (`not_leaseholder`,
      `lease_held` for an arm): the control process would refuse them anyway;
    - then a token bucket per sender (`rate_limited`): even the leaseholder's own name (forged
      in the open profile) cannot flood the pipe; the watchdog then stops the robot balanced.

    `leaseholder` is set by the publish loop from the loop's telemetry (at most ~10 ms old):
    a command racing a lease change is judged again, exactly, by the control process."""

    def __init__(self, rate_hz: float = 500.0, burst: float = 250.0, max_senders: int = 256):
        self.rate_hz, self.burst, self.max_senders = rate_hz, burst, max_senders
        self.leaseholder = ""
        self._alive: set[str] = set()
        self._buckets: dict[str, TokenBucket] = {}

    def on_token(self, operator: str, alive: bool) -> bool:
        """False: a new token beyond `max_senders` live ones, ignored (bounded memory here and
        in the control process, which is not told)."""
        if not alive:
            self._alive.discard(operator)
            self._buckets.pop(operator, None)
            return True
        if operator not in self._alive and len(self._alive) >= self.max_senders:
            return False
        self._alive.add(operator)
        return True

    def admit(self, operator: str, kind: str, n_bytes: int, now_s: float) -> str | None:
        """None: decode it; otherwise the reject reason."""
        try:
            proto.check_size(kind, n_bytes)
        except proto.ProtocolError as exc:
            return exc.reason
        if kind == "estop":
            return None
        if operator not in self._alive:
            return "no_liveliness"
        holder = self.leaseholder
        if holder and holder != operator:
            return "lease_held" if kind == "arm" else "not_leaseholder"
        return None if self._bucket(operator, now_s).take(now_s) else "rate_limited"

    def _bucket(self, operator: str, now_s: float) -> TokenBucket:
        bucket = self._buckets.get(operator)
        if bucket is None:
            if len(self._buckets) >= self.max_senders:
                del self._buckets[next(iter(self._buckets))]  # the oldest: bounded memory
            bucket = self._buckets[operator] = TokenBucket(self.rate_hz, self.burst, now_s)
        return bucket


# --- the child ------------------------------------------------------------------------------
# the telemetry scalar behind each entry of the state frame's diag (proto.DIAG_NAMES; its
# rejected_total is the sum of the reject counters)
_DIAG_SCALARS = {
    "theta_rad": "theta",
    "theta_ref_rad": "theta_ref",
    "pitch_rad": "pitch",
    "psi_rad": "psi",
    "v_mps": "v",
    "omega_radps": "omega",
    "qp_status": "qp_status",
    "qp_solve_us": "qp_solve_us",
    "mpc_solve_ms": "mpc_solve_ms",
    "tick_us": "tick_us",
    "deadline_misses": "deadline_misses",
}


class StatusBuilder:
    """Status JSON and state frames from a telemetry frame (the formats of docs/protocol.md)."""

    def __init__(self, spec: dict[str, Any], frame: TelemetryFrame, profile: TickProfile):
        import pinocchio as pin

        from robots import load_robot  # the child's own model copy: CoM for the state frame

        self._pin = pin
        self.robot = load_robot(spec["robot"], tray=spec["tray"])
        self._pin_data = self.robot.pin_model.createData()
        self.boot_id = spec["boot_id"]
        self.frame, self.profile = frame, profile
        lay = frame.layout
        self._encoder = proto.StateEncoder(lay.nq, lay.nv, lay.nu)
        self.decode_rejects: Counter = Counter()  # zenoh callback threads count, we read
        self.rejects_by_sender: Counter = Counter()  # the I/O side's, per sender (bounded)
        self._rejects_lock = threading.Lock()
        self.publish_us = {"publish_state": 0.0, "publish_status": 0.0}
        self.publish_us_max = dict(self.publish_us)
        self.io_restarts = int(spec.get("io_restarts", 0))
        self._seq = 0

    def _s(self, name: str) -> float:
        return self.frame.scalar(name)

    def count_reject(self, reason: str, sender: str | None = None) -> None:
        with self._rejects_lock:
            self.decode_rejects[reason] += 1
            if sender is not None:
                by = self.rejects_by_sender
                by[sender if sender in by or len(by) < MAX_SENDERS_SHOWN * 8 else "*"] += 1

    def _top_senders(self) -> dict[str, int]:
        with self._rejects_lock:
            return dict(self.rejects_by_sender.most_common(MAX_SENDERS_SHOWN))

    def _rejected(self) -> dict[str, int]:
        control = self.frame.f[self.frame.layout.rejects]
        out = Counter({r: int(n) for r, n in zip(CONTROL_REJECTS, control, strict=True) if n})
        with self._rejects_lock:
            out.update(self.decode_rejects)
        return dict(out)

    def status(self) -> dict[str, Any]:
        now_s = time.monotonic()
        s = self._s
        last_rx, since = s("last_rx_s"), s("stop_since_s")
        rejected = self._rejected()
        op = self.frame.text(0)
        return {
            "t": now_s,
            "t_sim": s("t_sim_s"),
            "mode": proto.MODES[int(s("mode"))],
            # how old the loop's last frame is: a stalled loop shows here, not as silence
            "loop_age_ms": (now_s - s("t_tick_s")) * 1e3,
            **{k: proto.finite_or_none(s(k)) for k in ("x", "y", "psi", "v", "omega", "pitch")},
            "operator": op or None,
            "last_cmd_age_ms": None if math.isnan(last_rx) else (now_s - last_rx) * 1e3,
            "last_cmd_rx": None if math.isnan(last_rx) else last_rx,
            # the seq of that command (the leaseholder's): with last_cmd_age_ms, a sender can
            # time its own round trip on its own clock (server/remote.py, "Figures")
            "last_cmd_seq": None if math.isnan(last_seq := s("last_seq")) else int(last_seq),
            "rejected": rejected,
            "rejected_total": sum(rejected.values()),
            "rejected_by_sender": self._top_senders(),
            "accepted": int(s("accepted")),
            "stop_reason": self.frame.text(1),
            "stop_since": None if math.isnan(since) else since,
            "boot_id": self.boot_id,
            **{
                k: int(s(k))
                for k in (
                    "ticks",
                    "deadline_misses",
                    "deadline_misses_mpc",
                    "mpc_ticks",
                    "resyncs",
                    "controller_errors",
                    "overruns",
                    "overrun_streak_max",
                    "overrun_stops",
                    "io_losses",
                    "estops",
                )
            },
            "estop_by": self.frame.text(2) or None,
            "max_late_us": s("max_late_us"),
            "tick_us_max": s("tick_us_max"),
            "max_applied_delay_ms": s("max_applied_delay_s") * 1e3,
            "io_restarts": self.io_restarts,
            "tick_profile_us": {
                **self.profile.summary(),
                **{
                    name: {"last": round(us, 1), "max": round(self.publish_us_max[name], 1)}
                    for name, us in self.publish_us.items()
                },
            },
        }

    def state(self) -> bytes:
        f, lay = self.frame.f, self.frame.layout
        q = f[lay.q].copy()
        com = self._pin.centerOfMass(self.robot.pin_model, self._pin_data, q)
        self._seq += 1
        mode = proto.MODES[int(self._s("mode"))]
        flags = (proto.FLAG_FALLEN if mode == "fallen" else 0) | (
            proto.FLAG_LEASED if self._s("leased") else 0
        )
        rejected_total = float(sum(self._rejected().values()))
        diag = np.array(
            [
                rejected_total if name == "rejected_total" else self._s(_DIAG_SCALARS[name])
                for name in proto.DIAG_NAMES
            ]
        )
        frame = proto.StateFrame(
            self._seq,
            self._s("t_sim_s"),
            time.monotonic(),
            mode,
            flags,
            q,
            f[lay.v].copy(),
            f[lay.tau].copy(),
            np.asarray(com),
            diag,
        )
        return self._encoder.encode(frame)


class IoChild:
    """The I/O process: Zenoh in, records out; telemetry in, status/state out."""

    def __init__(self, spec: dict[str, Any], fd: int):
        self.spec, self.fd = spec, fd
        self.keys = proto.Keys(spec["robot_id"])
        self.layout = TelemetryLayout(*spec["sizes"])
        self.segment = TelemetrySegment.attach(spec["shm"], self.layout)
        self.frame = TelemetryFrame(self.layout)
        self.builder = StatusBuilder(spec, self.frame, self.segment.profile)
        self.parent_pid = int(spec["parent_pid"])
        self.info = spec["info"]
        self.stop = threading.Event()
        self.gate = CommandGate()
        # the robot's end-effectors: a target for any other name is refused here (never a new
        # entry in the controller's targets)
        self.ee_names = sorted(self.builder.robot.frames.get("end_effectors", {}))
        self._write_lock = threading.Lock()  # zenoh may call back from several threads
        self._have_frame = False

    # --- inputs ---------------------------------------------------------------------------
    def _send(self, record: bytes) -> None:
        try:
            with self._write_lock:
                os.write(self.fd, record)
        except BlockingIOError:  # the control loop stopped draining: drop, count
            self.builder.count_reject("io_overflow")
        except (BrokenPipeError, OSError):
            self.stop.set()  # the control process is gone

    def on_command(self, sample) -> None:
        """Sort first, decode last: a flood from anyone but the leaseholder is dropped here
        with a few string operations, before JSON, before the pipe (docs/protocol.md
        "Flood")."""
        rx_s = time.monotonic()  # CLOCK_MONOTONIC, taken first: the control side judges age
        try:
            operator, kind = self.keys.cmd_of(str(sample.key_expr))
        except proto.ProtocolError as exc:
            self.builder.count_reject(exc.reason)
            return
        reason = self.gate.admit(operator, kind, len(sample.payload), rx_s)
        if reason is not None:
            self.builder.count_reject(reason, operator)
            return
        try:
            cmd = proto.decode_command(kind, sample.payload.to_bytes(), operator)
            ee = cast(sc.SetEeTarget, cmd.body) if kind == "ee-target" else None
            if ee is not None and ee.name not in self.ee_names:
                raise proto.ProtocolError("unknown_ee", f"{ee.name!r}: {self.ee_names}")
            record = encode_command_record(cmd, rx_s)
        except proto.ProtocolError as exc:
            self.builder.count_reject(exc.reason, operator)
            return
        except BridgeIoError:
            self.builder.count_reject("too_large", operator)
            return
        self._send(record)

    def on_operator_token(self, sample) -> None:
        import zenoh

        try:
            name = self.keys.operator_of(str(sample.key_expr))
        except proto.ProtocolError:
            return
        if not proto.valid_name(name):
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        if not self.gate.on_token(name, alive):
            self.builder.count_reject("too_many_senders", name)
            return
        self._send(encode_record(REC_ALIVE, code=int(alive), rx_s=time.monotonic(), text=name))

    def on_query(self, query) -> None:
        query.reply(self.keys.config, json.dumps({**self.info, "boot_id": self.builder.boot_id}))

    # --- run ------------------------------------------------------------------------------
    def run(self) -> int:
        import zenoh

        spec, k = self.spec, self.keys
        config = zenoh_config(spec["zenoh_config"], listen=spec["listen"], connect=spec["connect"])
        self.info = {**self.info, "identity": identity_mode(config)}
        session = zenoh.open(config)
        drop = zenoh.CongestionControl.DROP
        self._status_pub = session.declare_publisher(k.status, congestion_control=drop)
        self._state_pub = session.declare_publisher(k.state, congestion_control=drop, express=True)
        entities = [
            session.liveliness().declare_subscriber(
                k.alive_operator_all, self.on_operator_token, history=True
            ),
            session.declare_subscriber(k.cmd_all, self.on_command),
            session.declare_queryable(k.config, self.on_query),
        ]
        token = session.liveliness().declare_token(k.alive_bridge)
        ready = TEXT_SEP.join([str(session.zid()), self.info["identity"]])
        self._send(encode_record(REC_READY, text=ready))
        try:
            self._publish_loop()
        finally:
            token.undeclare()
            del entities
            session.close()
            self.segment.close()
        return 0

    def _parent_alive(self) -> bool:
        return os.getppid() == self.parent_pid

    def _publish_loop(self) -> None:
        """State at state_hz, status at status_hz. A frame is requested FRAME_LEAD_S before
        each publish and read at it: two wakeups per publish, no polling; a loop that did not
        answer (stalled) leaves the previous frame, which `loop_age_ms` shows."""
        status_period_s = 1.0 / self.spec["status_hz"]
        state_period_s = 1.0 / self.spec["state_hz"]
        next_state = next_status = time.monotonic() + FRAME_LEAD_S
        while not self.stop.is_set() and self._parent_alive():
            due = min(next_state, next_status)
            _sleep_until(due - FRAME_LEAD_S)
            self.segment.request_frame()
            _sleep_until(due)
            if self.segment.seqlock.read(self.frame.raw) is not None:
                self._have_frame = True  # a failed read keeps the previous frame
                self.gate.leaseholder = self.frame.text(0)
            now = time.monotonic()
            if now >= next_state:
                next_state = max(next_state + state_period_s, now)
                if self._have_frame:
                    self._timed("publish_state", lambda: self._state_pub.put(self.builder.state()))
            if now >= next_status:
                next_status = max(next_status + status_period_s, now)
                if self._have_frame:
                    self._timed(
                        "publish_status",
                        lambda: self._status_pub.put(proto.encode_status(self.builder.status())),
                    )

    def _timed(self, name: str, publish) -> None:
        start = time.perf_counter()
        publish()
        us = (time.perf_counter() - start) * 1e6
        b = self.builder
        b.publish_us[name] = us
        b.publish_us_max[name] = max(b.publish_us_max[name], us)


def _sleep_until(t_s: float) -> None:
    time.sleep(max(0.0, t_s - time.monotonic()))


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(description="the bridge's I/O process (spawned by it)")
    parser.add_argument("--fd", type=int, required=True, help="write end of the record pipe")
    args = parser.parse_args(argv)
    spec = json.loads(sys.stdin.read())
    if spec.get("cpus"):
        os.sched_setaffinity(0, spec["cpus"])  # before zenoh starts its threads: they inherit
    os.set_blocking(args.fd, False)
    child = IoChild(spec, args.fd)
    signal.signal(signal.SIGTERM, lambda *_: child.stop.set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the bridge, which stops us
    return child.run()


if __name__ == "__main__":
    sys.exit(main())
