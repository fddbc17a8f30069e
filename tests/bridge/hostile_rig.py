"""A bridge and hostile peers in one Zenoh profile: shared by tests/bridge/test_hostile.py and
bench/teleop_flood.py (the same scenario, the bench runs it longer).

`open`: the development profile (the bridge is the router). `secure`: a router with mTLS +
user/password + the per-identity ACL (config/zenoh/secure-router.json5), the bridge, operators
`operator` and `operator2` and the `observer` as its clients, certificates from
tools/gen_test_certs.sh.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import bridge_harness as h
import numpy as np

LEASEHOLDER, OTHER, OBSERVER = "operator", "operator2", "observer"
FLOOD_RATE_HZ, FLOOD_BYTES = 5000.0, 16384


class Rig:
    """One bridge and its peers in one profile."""

    def __init__(self, profile: str, work: Path):
        self.profile, self.work = profile, work
        self.robot_id = f"wip-hostile-{profile}"
        self.procs: list[subprocess.Popen] = []
        port = h.free_port()
        if profile == "secure":
            self._start_secure(port)
        else:
            self.endpoint = f"tcp/127.0.0.1:{port}"
            self.bridge = h.start_bridge(port, self.robot_id)
            self.procs.append(self.bridge)
        self.io_pid = io_pid(self.bridge)
        self.watcher = h.Watcher(self.robot_id, config=self.config(OBSERVER))
        self.watcher.wait(lambda s: s["mode"] == "idle", timeout_s=30.0)

    def _start_secure(self, port: int) -> None:
        certs = self.work / "certs"
        subprocess.run(
            ["bash", str(h.REPO / "tools" / "gen_test_certs.sh"), str(certs)],
            check=True,
            capture_output=True,
        )
        self.certs, self.endpoint = certs, f"tls/127.0.0.1:{port}"
        # operator2's profile file for its flooding process: operator's, renamed
        text = (h.CONFIG_DIR / "secure-operator.json5").read_text()
        (self.work / "secure-operator2.json5").write_text(text.replace("operator", OTHER))
        router = self.spawn(
            "server.cli",
            "bridge",
            "--router",
            "--zenoh-config",
            str(h.CONFIG_DIR / "secure-router.json5"),
            "--listen",
            self.endpoint,
        )
        h.wait_line(router, "--router: zenoh")
        self.bridge = self.spawn(
            "server.cli",
            "bridge",
            "--robot",
            "wip7",
            "--robot-id",
            self.robot_id,
            "--controller",
            h.DEV_CONTROLLER,
            "--fall-pitch-rad",
            "100",
            "--zenoh-config",
            str(h.CONFIG_DIR / "secure-bridge.json5"),
            "--connect",
            self.endpoint,
        )

    def spawn(self, *args: str) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, "-m", *args],
            cwd=self.work,
            env={**os.environ, "PYTHONPATH": str(h.REPO)},
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        self.procs.append(proc)
        return proc

    def config(self, who: str):
        if self.profile == "open":
            return h.zenoh_config(None, mode="client", listen=[], connect=[self.endpoint])
        profile = "operator" if who.startswith("operator") else who
        return h.secure_config(who, self.certs, self.endpoint, profile=profile)

    def peer(self, who: str, token: bool = True) -> h.Peer:
        return h.Peer(self.robot_id, who, config=self.config(who), token=token)

    def flood(self, who: str = OTHER) -> subprocess.Popen:
        args = ["--robot-id", self.robot_id, "--name", who, "--connect", self.endpoint]
        args += ["--rate-hz", str(FLOOD_RATE_HZ), "--bytes", str(FLOOD_BYTES), "--token"]
        if self.profile == "secure":
            args += ["--zenoh-config", str(self.work / f"secure-{who}.json5")]
        proc = self.spawn("tests.bridge.flood_proc", *args)
        h.wait_line(proc, "flooding", timeout_s=30.0)
        return proc

    def arm(self, op: h.Peer, v: float = 0.3) -> dict:
        op.drive_v = None
        op.send("arm")
        status = self.watcher.wait(lambda s: s["mode"] == "armed" and s["operator"] == op.name)
        op.drive_v = v
        return status

    def close(self) -> None:
        self.watcher.close()
        for proc in reversed(self.procs):
            h.stop(proc)


def io_pid(proc: subprocess.Popen) -> int:
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if "wheelie bridge:" in line:
            return int(line.split("io pid", 1)[1].split(",")[0])
    raise AssertionError("the bridge never started")


def fed(status: dict) -> bool:
    """Armed and the leaseholder's drives arriving (the stand-in controller does not move)."""
    age = status["last_cmd_age_ms"]
    return status["mode"] == "armed" and age is not None and age < 100.0


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def measure_flood(rig: Rig, duration_s: float) -> dict:
    """Flood from `operator2` for `duration_s` while the leaseholder drives: every (mode, stop
    reason) seen, the loop's ticks/s, the I/O process's RSS before/after (and its peak, sampled
    once a second), the flood's commands dropped."""
    w = rig.watcher
    start = w.wait(fed)
    rss0 = rss_mb(rig.io_pid)
    flood = rig.flood()
    modes, rss_peak, t_end = set(), rss0, time.monotonic() + duration_s
    next_rss = time.monotonic() + 1.0
    try:
        t0 = w.wait(lambda s: True)
        while time.monotonic() < t_end:
            modes.add((w.status["mode"], w.status["stop_reason"]))
            if time.monotonic() >= next_rss:
                rss_peak, next_rss = max(rss_peak, rss_mb(rig.io_pid)), next_rss + 1.0
            time.sleep(0.02)
        t1 = w.wait(lambda s: True)
    finally:
        h.stop(flood)
    dropped = t1["rejected_by_sender"].get(OTHER, 0) - start["rejected_by_sender"].get(OTHER, 0)
    return {
        "profile": rig.profile,
        "duration_s": duration_s,
        "modes": sorted(modes),
        "ticks_per_s": (t1["ticks"] - t0["ticks"]) / (t1["t"] - t0["t"]),
        "io_rss_mb": [rss0, rss_peak, rss_mb(rig.io_pid)],
        "flood_dropped": dropped,
        "flood_dropped_per_s": dropped / duration_s,
        "deadline_misses": t1["deadline_misses"] - t0["deadline_misses"],
    }


def estop_trial(rig: Rig, leaseholder: h.Peer, sender: h.Peer) -> float:
    """Arm, drive, e-stop from `sender`: send → the bridge's `stop_since` [ms]."""
    rig.arm(leaseholder)
    time.sleep(0.05)
    t_send = time.monotonic()
    sender.send("estop")
    status = rig.watcher.wait(
        lambda s: s["mode"] == "estop" and (s["stop_since"] or 0.0) >= t_send, timeout_s=5.0
    )
    return (status["stop_since"] - t_send) * 1e3


def estop_trials(rig: Rig, leaseholder: h.Peer, senders: list[h.Peer], n: int) -> list[float]:
    return [estop_trial(rig, leaseholder, senders[i % len(senders)]) for i in range(n)]


def percentile(values, q: float) -> float:
    return float(np.percentile(np.asarray(values), q))
