"""Teleop stop latency: operator fault → bridge `stopping`, p50/p99 over N trials.

    .venv/bin/python -m bench.teleop_stop_latency [--trials 20] [--fault kill|freeze]
        [--robot wip7] [--controller module:Class] [--hz 50] [--drive-s 0.25] [--soak-s 0]
        [--bridge-args "--control-cpus 1 --io-cpus 0"]

One bridge process (the MuJoCo twin) on a free loopback port. Each trial starts an operator
process that arms and drives at --hz, then injects the fault: `kill` = SIGKILL (its TCP link
closes: the bridge sees the liveliness token go), `freeze` = SIGSTOP (the link stays up, only
the bridge's 200 ms watchdog can notice). Times are CLOCK_MONOTONIC, shared by all processes
on the host: `fault→stop` = bridge's stop time − fault time; `cmd→stop` = bridge's stop time
− its receive time of the operator's last accepted command (both on the bridge's clock).

It also reports the bridge's 1 kHz loop over the whole run (from its last status): deadline
misses (ticks that ended after their slot; `_mpc`: those in a late streak begun by a tick that
ran the MPC), overruns (ticks whose compute exceeded 1 ms), resyncs, and where a tick's time
goes (`tick_profile_us`: read, io, safety, control, step, tick p50/p99/max over the last 1000
ticks, control split into MPC / other ticks; publish_state/publish_status of the I/O process),
plus the final mode of every trial (a balancing controller must never reach `fallen`).
Trials spawn operator processes, which load the CPU; `--soak-s S` first measures the loop alone
with one operator driving for S seconds (`soak`: the deltas over that window) — the figure
for deadline misses.
"""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from server import protocol as proto
from server.bridge import zenoh_config

REPO = Path(__file__).resolve().parent.parent
STAND_IN = "tests.bridge.dev_controller:HoldController"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _client(endpoint: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(None, mode="client", listen=[], connect=[endpoint]))


class _Status:
    def __init__(self, session: zenoh.Session, keys: proto.Keys):
        self.latest: dict = {}
        self._sub = session.declare_subscriber(keys.status, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.latest = proto.decode_status(sample.payload.to_bytes())

    def wait(self, pred, timeout_s: float = 20.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.latest and pred(self.latest):
                return self.latest
            time.sleep(0.002)
        raise TimeoutError(f"status never matched; last {self.latest}")


def run_operator(endpoint: str, robot_id: str, hz: float) -> None:
    """The operator process: token, arm until armed, then drive at hz; prints 'armed'."""
    session, keys = _client(endpoint), proto.Keys(robot_id)
    status = _Status(session, keys)
    _token = session.liveliness().declare_token(keys.alive_operator("bench"))
    time.sleep(0.2)
    seq, announced = 0, False
    while True:
        seq += 1
        armed = status.latest.get("mode") == "armed" and status.latest.get("operator") == "bench"
        kind = "drive" if armed else "arm"
        body = {"v": 0.3, "omega": 0.0} if armed else {}
        session.put(
            keys.cmd(kind, "bench"), proto.encode_command(kind, "bench", seq, time.time(), **body)
        )
        if armed and not announced:
            print("armed", flush=True)
            announced = True
        time.sleep(1.0 / hz)


def _wait_line(proc: subprocess.Popen, text: str) -> None:
    for line in proc.stdout:
        if text in line:
            return
    raise RuntimeError(f"process exited before printing {text!r}")


def run(args: argparse.Namespace) -> dict:
    port, robot_id = _free_port(), "bench-01"
    endpoint = f"tcp/127.0.0.1:{port}"
    controller = args.controller or STAND_IN
    cmd = [
        sys.executable,
        "-m",
        "server.cli",
        "bridge",
        "--robot",
        args.robot,
        "--robot-id",
        robot_id,
        "--controller",
        controller,
        "--listen",
        endpoint,
    ]
    if controller == STAND_IN:
        cmd += ["--fall-pitch-rad", "100"]  # the stand-in does not balance
    cmd += shlex.split(args.bridge_args)
    bridge = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True)
    figures = {"fault_to_stop_ms": [], "cmd_to_stop_ms": [], "reasons": []}
    try:
        _wait_line(bridge, "wheelie bridge:")
        session = _client(endpoint)
        status = _Status(session, proto.Keys(robot_id))
        status.wait(lambda s: True)
        soak = _soak(args, endpoint, robot_id, status) if args.soak_s > 0 else None
        for _ in range(args.trials):
            _trial(args, endpoint, robot_id, status, figures)
        misses = dict(status.latest)
        session.close()
    finally:
        bridge.send_signal(signal.SIGTERM)
        bridge.wait(10)
    return {**_summary(args, figures, misses), "soak": soak}


def _armed_operator(args, endpoint: str, robot_id: str, status: _Status) -> subprocess.Popen:
    """An operator process (this module with --operator) that has armed the bridge."""
    op = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bench.teleop_stop_latency",
            "--operator",
            endpoint,
            "--robot-id",
            robot_id,
            "--hz",
            str(args.hz),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_line(op, "armed")
        status.wait(lambda s: s["mode"] == "armed")
    except BaseException:
        op.kill()
        op.wait()
        raise
    return op


def _soak(args, endpoint, robot_id, status: _Status) -> dict:
    """One operator driving for soak_s: the loop's deadline figures over that window only."""
    op = _armed_operator(args, endpoint, robot_id, status)
    try:
        # a balancing controller moving: past its first MPC solves with a drive target (JIT
        # compiles, caches), which can stall the loop for seconds and must not land in the window
        if args.controller:  # the stand-in never drives
            status.wait(lambda s: (s["v"] or 0.0) > 0.1, timeout_s=120.0)
        time.sleep(1.0)
        before = dict(status.latest)
        time.sleep(args.soak_s)
        after = dict(status.latest)
    finally:
        op.kill()
        op.wait()
    status.wait(lambda s: s["mode"] != "armed")
    delta = {
        k: after.get(k, 0) - before.get(k, 0)
        for k in (
            "ticks",
            "deadline_misses",
            "deadline_misses_mpc",
            "mpc_ticks",
            "overruns",
            "resyncs",
            "accepted",
            "rejected_total",
        )
    }
    wall_s = after["t"] - before["t"]
    ticks = max(delta["ticks"], 1)
    return {
        "seconds": wall_s,
        **delta,
        "tick_rate_hz": delta["ticks"] / wall_s,
        "mode": after["mode"],
        "v": after["v"],
        "miss_fraction": delta["deadline_misses"] / ticks,
        # late ticks in a late streak begun by an MPC tick vs the others
        "miss_fraction_mpc": delta["deadline_misses_mpc"] / ticks,
        "miss_fraction_other": (delta["deadline_misses"] - delta["deadline_misses_mpc"]) / ticks,
        "overrun_fraction": delta["overruns"] / ticks,
        "tick_us_max": after["tick_us_max"],
        "tick_profile_us": after["tick_profile_us"],
    }


def _trial(args, endpoint, robot_id, status: _Status, figures: dict) -> None:
    op = _armed_operator(args, endpoint, robot_id, status)
    try:
        time.sleep(args.drive_s)
        t_fault = time.monotonic()
        op.send_signal(signal.SIGKILL if args.fault == "kill" else signal.SIGSTOP)
        s = status.wait(
            lambda s: (
                s["mode"] in ("stopping", "stopped", "fallen")
                and (s["stop_since"] or 0) > t_fault - 1.0
            )
        )
        figures["fault_to_stop_ms"].append((s["stop_since"] - t_fault) * 1e3)
        figures["cmd_to_stop_ms"].append((s["stop_since"] - s["last_cmd_rx"]) * 1e3)
        figures["reasons"].append(s["stop_reason"])
        if args.controller:  # a balancing controller: wait for the stop to finish, not fall
            end = status.wait(lambda s: s["mode"] in ("stopped", "fallen"))
            figures.setdefault("final_modes", []).append(end["mode"])
    finally:
        op.kill()
        op.wait()


def _summary(args, figures: dict, misses) -> dict:
    out = {
        "trials": args.trials,
        "fault": args.fault,
        "robot": args.robot,
        "controller": args.controller or STAND_IN,
        "operator_hz": args.hz,
        "reasons": {r: figures["reasons"].count(r) for r in set(figures["reasons"])},
        "final_modes": {
            m: figures.get("final_modes", []).count(m) for m in set(figures.get("final_modes", []))
        },
        "rejected": misses.get("rejected"),
        **{
            k: misses.get(k)
            for k in (
                "ticks",
                "deadline_misses",
                "deadline_misses_mpc",
                "mpc_ticks",
                "overruns",
                "resyncs",
                "io_losses",
                "overrun_streak_max",
                "max_late_us",
                "tick_us_max",
                "controller_errors",
                "tick_profile_us",
            )
        },
    }
    for name in ("fault_to_stop_ms", "cmd_to_stop_ms"):
        values = np.array(figures[name])
        if values.size == 0:
            continue
        out[name] = {
            "p50": float(np.percentile(values, 50)),
            "p99": float(np.percentile(values, 99)),
            "max": float(values.max()),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--fault", choices=("kill", "freeze"), default="kill")
    parser.add_argument("--robot", default="wip7")
    parser.add_argument("--controller", default=None, help="module:Class (default: stand-in)")
    parser.add_argument("--hz", type=float, default=50.0, help="operator command rate")
    parser.add_argument("--drive-s", type=float, default=0.25, help="driving before the fault")
    parser.add_argument(
        "--soak-s",
        type=float,
        default=0.0,
        help="first drive this long and report the loop's deadline figures",
    )
    parser.add_argument(
        "--bridge-args",
        default="",
        help='extra `wheelie bridge` arguments, e.g. "--control-cpus 1"',
    )
    parser.add_argument("--operator", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--robot-id", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.operator:
        run_operator(args.operator, args.robot_id, args.hz)
        return 0
    summary = run(args)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
