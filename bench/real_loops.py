"""The product's real loops against the bench loop, measured in the same run (issue 23 item 1).

    .venv/bin/python -m bench.real_loops [--quick] [--json] [--run-s 15] [--pairs 3]
        [--serve-s 10] [--clients 3] [--no-baseline] [--bridge-s 60]

The bench loop is bench/loop_bench.py's Krang cup-tray loop (read → controller.step → write →
mj_step, back to back, nothing else). Each real loop is set against that loop run in the same
process, next to it in time (the host's speed drifts by up to 1.7x between phases: a ratio
to a figure taken a minute earlier would carry that drift):

- `run_rtf_over_bench_rtf`: `wheelie run`'s loop, `server.runner.run_scenario` as a user runs
  it (recorder on at its default 100 Hz, the metrics monitor, the views), Krang cup-tray for
  the bench loop's duration, over the bench loop's realtime factor; `pairs` interleaved pairs
  (bench, run), after one warm-up of each (numba's cache load, the recorder's first use); the
  median of the pairs' ratios. The run's plots are not written (they come after its wall
  time is taken: `write_plots` only costs the harness time). Its wall time is run_scenario's
  own (`metrics.wall_time_s`, the controller's reset and its 20 s DDP plan included, ~10 ms).
  Not under `--quick` / `--no-baseline`: each pair also runs `server.runner.simulate` (the same
  loop and monitor, no recorder): `run.no_recorder_*`.
- `serve_tick_over_bench_tick`: `wheelie serve --robot krang` as `server.app` builds it (the
  session recorder, the SimLoop paced at real time, the API on uvicorn, the recording tap,
  the viser UI), with `clients` browsers connected to the UI: viser's wire protocol from
  another process (tests/web/webkit.py's WireClient: it sends the camera report a page sends
  on load, then receives and drops every frame, as an idle tab), over the bench loop's tick
  p50. The serve tick is the SimLoop's own (`Snapshot.tick_us_p50`: the rolling median of
  the last 1000 ticks, pushes + read + controller.step + write + mj_step, what the UI shows),
  sampled once a second after the clients are connected and 1 s has passed; the figure is
  the median of the samples. The bench reference: the bench loop run just before and just
  after the serve session (the mean of their p50s). `serve.no_clients`: the same session
  without any client (the UI served), which splits the ratio into what the paced loop
  costs and what the clients add.
- `bridge_late_tick_fraction`: `wheelie bridge` as shipped (Krang, the hierarchical
  controller, the MuJoCo twin, `--wait spin`) in its own process, an operator process
  (tests/bridge/operator_proc.py) arming it and driving at 0.3 m/s, 50 Hz; from 1 s after the
  robot moves (> 0.1 m/s), `bridge_s` of the bridge's own counters: Δdeadline_misses / Δticks
  (ticks that ended after their 1 ms slot); `bridge.late_tick_fraction_armed`: over the
  status intervals (20 Hz) that began armed (a watchdog stop holds the robot for the rest of
  the window: the operator process does not re-arm). Not run by `--quick` (None, and why: the
  bridge takes ~6 s to start).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from unittest import mock

REPO = Path(__file__).resolve().parent.parent
ROBOT, SCENARIO = "krang", "cup-tray"  # the bench's Krang loop (loop_bench.LOOPS[0])
BRIDGE_CONTROLLER = "controllers.hierarchical:HierarchicalController"  # the bridge's default
OPERATOR_HZ, OPERATOR_V = 50.0, 0.3
SKIP_BRIDGE = (
    "not run by --quick (or --bridge-s 0): the bridge takes ~6 s to start; "
    "python -m bench.real_loops runs its 60 s soak"
)

FULL = {
    "run_s": 15.0,
    "pairs": 3,
    "serve_s": 10.0,
    "clients": 3,
    "serve_warmup_s": 1.0,
    "baseline": True,
    "bridge_s": 60.0,
}
QUICK = {
    "run_s": 0.3,
    "pairs": 1,
    "serve_s": 1.0,
    "clients": 3,
    "serve_warmup_s": 0.3,
    "baseline": False,
    "bridge_s": None,
}


def run_all(cfg: dict, log=lambda msg: None) -> dict:
    """The three figures (top level) and what they are made of (`real_loops`)."""
    log(f"`wheelie run` loop vs the bench loop ({cfg['pairs']} pairs) ...")
    run = run_vs_bench(cfg["run_s"], cfg["pairs"], cfg["baseline"])
    log(f"`wheelie serve` with {cfg['clients']} browser clients vs the bench loop ...")
    serve = serve_vs_bench(
        cfg["serve_s"], cfg["clients"], cfg["run_s"], cfg["baseline"], cfg["serve_warmup_s"]
    )
    if cfg["bridge_s"]:
        log(f"`wheelie bridge` soak, an operator driving, {cfg['bridge_s']:g} s ...")
        bridge = bridge_soak(cfg["bridge_s"])
    else:
        bridge = {"late_tick_fraction": None, "skipped": SKIP_BRIDGE}
    return {
        "run_rtf_over_bench_rtf": run["rtf_over_bench_rtf"],
        "serve_tick_over_bench_tick": serve["tick_over_bench_tick"],
        "bridge_late_tick_fraction": bridge["late_tick_fraction"],
        "real_loops": {"run": run, "serve": serve, "bridge": bridge},
    }


# --- `wheelie run` ----------------------------------------------------------------------------
def run_vs_bench(duration_s: float, pairs: int, breakdown: bool = False) -> dict:
    """(bench loop, run_scenario) pairs on Krang cup-tray for duration_s each, after a warm-up
    of each (numba's cache loads; the recorder's first use: its writer, schemas, imports).
    `breakdown`: each pair also runs `server.runner.simulate` (run_scenario's loop and metrics
    monitor, no recorder, no views)."""
    from bench import loop_bench
    from server.runner import simulate

    loop_bench.run_loop(ROBOT, SCENARIO, 0.05)
    warm = _run_scenario(0.05)
    bench_rtf, run_rtf, bare_rtf, fell = [], [], [], []
    load0 = os.getloadavg()[0]
    for _ in range(pairs):
        bench = loop_bench.run_loop(ROBOT, SCENARIO, duration_s).figures()
        metrics = _run_scenario(duration_s)
        bench_rtf.append(bench["realtime_factor"])
        run_rtf.append(metrics["sim_time_s"] / metrics["wall_time_s"])
        fell.append(bool(metrics["fell"] or bench["fell"]))
        if breakdown:  # the same loop and monitor without the recorder: what recording costs
            bare = simulate(ROBOT, SCENARIO, duration_s=duration_s)
            bare_rtf.append(bare["sim_time_s"] / bare["wall_time_s"])
    ratios = [r / b for r, b in zip(run_rtf, bench_rtf, strict=True)]
    out = {
        "rtf_over_bench_rtf": statistics.median(ratios),
        "ratios": ratios,
        "run_realtime_factor": run_rtf,
        "bench_realtime_factor": bench_rtf,
        "duration_s": duration_s,
        "load_avg_1m": [load0, os.getloadavg()[0]],
        "warmup_realtime_factor": warm["sim_time_s"] / max(warm["wall_time_s"], 1e-3),
        "fell": any(fell),
    }
    if breakdown:
        out["no_recorder_realtime_factor"] = bare_rtf
        out["no_recorder_rtf_over_bench_rtf"] = statistics.median(
            [r / b for r, b in zip(bare_rtf, bench_rtf, strict=True)]
        )
    return out


def _run_scenario(duration_s: float) -> dict:
    """`wheelie run --robot krang --scenario cup-tray --duration D`'s metrics (its files in a
    temporary folder, no plots)."""
    from server.runner import run_scenario

    with tempfile.TemporaryDirectory() as out, _no_plots():
        return run_scenario(ROBOT, SCENARIO, duration_s=duration_s, out_dir=out)


@contextlib.contextmanager
def _no_plots():
    """run_scenario without its PNGs (written after the loop's wall time is taken)."""
    with mock.patch("server.plots.write_plots", lambda *args, **kwargs: None):
        yield


# --- `wheelie serve` --------------------------------------------------------------------------
def serve_vs_bench(
    duration_s: float, clients: int, bench_s: float, baseline: bool, warmup_s: float = 1.0
) -> dict:
    """The serve session with `clients` browsers between two bench loops; with `baseline`, the
    same session without clients (then two more bench loops around it)."""
    from bench import loop_bench

    loop_bench.run_loop(ROBOT, SCENARIO, 0.05)  # numba's cache loads
    with_clients = _serve_pair(duration_s, clients, bench_s, warmup_s)
    out = {
        "tick_over_bench_tick": with_clients["tick_over_bench_tick"],
        "clients": clients,
        **{k: v for k, v in with_clients.items() if k != "tick_over_bench_tick"},
    }
    if baseline:
        out["no_clients"] = _serve_pair(duration_s, 0, bench_s, warmup_s)
    return out


def _serve_pair(duration_s: float, clients: int, bench_s: float, warmup_s: float) -> dict:
    from bench import loop_bench

    before = loop_bench.run_loop(ROBOT, SCENARIO, bench_s).figures()["tick_us_p50"]
    serve = serve_session(duration_s, clients, warmup_s)
    after = loop_bench.run_loop(ROBOT, SCENARIO, bench_s).figures()["tick_us_p50"]
    bench = 0.5 * (before + after)
    return {
        "tick_over_bench_tick": serve["tick_us_p50"] / bench,
        "bench_tick_us_p50": bench,
        "bench_tick_us_p50_before_after": [before, after],
        **serve,
    }


def serve_session(duration_s: float, clients: int, warmup_s: float = 1.0) -> dict:
    """`wheelie serve --robot krang` (cup-tray, recorded, API and UI on free loopback ports)
    built and started as server.app's `main` does, `clients` browsers connected from another
    process (started first: its imports overlap the server's start); the SimLoop's tick p50
    sampled once a second for duration_s, from warmup_s after they connected."""
    from server import app as serve_app
    from server import foxglove_live

    parser = argparse.ArgumentParser()
    serve_app.add_arguments(parser)
    load0 = os.getloadavg()[0]
    browsers = _spawn_browsers(clients) if clients else None
    # viser prints its banner: stdout stays the bench's (one JSON object under --json)
    with tempfile.TemporaryDirectory() as runs, contextlib.redirect_stdout(sys.stderr):
        argv = ["--robot", ROBOT, "--scenario", SCENARIO, "--runs-dir", runs]
        argv += ["--ui-port", str(free_port()), "--api-port", str(free_port())]
        args = parser.parse_args(argv)
        parts = serve_app._build(args)
        loop, recorder = parts["loop"], parts["recorder"]
        api_server, api_thread = serve_app._start_api(parts["app"], args.host, args.api_port)
        loop.start()
        tap = foxglove_live.start(args, loop, recorder)
        ui = serve_app._start_ui(loop, args.host, args.ui_port, parts["policy"])
        try:
            if ui is None:
                raise RuntimeError("the browser UI did not start (viser missing?)")
            if browsers is not None:
                _connect_browsers(browsers, ui.url)
                _wait(lambda: len(ui.ui.client_ids()) >= clients, 60.0, "clients connected")
            time.sleep(warmup_s)  # the connections' panels built (1 s: a full tick window)
            start = loop.snapshot()
            samples = []
            for _ in range(max(1, int(round(duration_s)))):
                time.sleep(min(1.0, duration_s))
                samples.append(loop.snapshot().tick_us_p50)
            end = loop.snapshot()
            connected = len(ui.ui.client_ids())
        finally:
            received = None if browsers is None else _received_bytes(_stop(browsers))
            tap.stop()
            serve_app._shutdown(ui, api_server, api_thread, loop, parts["jobs"], recorder)
    wall = max(end.t_s - start.t_s, 1e-9)
    return {
        "tick_us_p50": statistics.median(samples),
        "tick_us_p50_samples": samples,
        "clients_connected": connected,
        # what the clients were sent, all together, over the whole session
        "clients_received_bytes": received,
        "ticks": end.tick_count - start.tick_count,
        "overruns": end.overruns - start.overruns,
        "realtime_factor": end.realtime_factor,
        "sim_s": wall,
        "fallen": end.fallen,
        "load_avg_1m": [load0, os.getloadavg()[0]],
    }


def _spawn_browsers(n: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "bench.real_loops", "--browsers", str(n)],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )


def _connect_browsers(proc: subprocess.Popen, url: str) -> None:
    proc.stdin.write(url + "\n")
    proc.stdin.flush()
    for line in proc.stdout:
        if line.startswith("connected"):
            return
    raise RuntimeError(f"the browser clients did not connect (rc={proc.poll()})")


def browsers_main(n: int) -> int:
    """The browsers' process: n wire clients on the URL read from stdin, until stdin closes."""
    sys.path.insert(0, str(REPO / "tests" / "web"))
    from webkit import WireClient

    url = sys.stdin.readline().strip()
    if not url:
        return 0
    clients = [WireClient(url) for _ in range(n)]
    print("connected", flush=True)
    sys.stdin.read()  # until the parent closes it (or kills us)
    received = sum(c.received_bytes for c in clients)
    for c in clients:
        with contextlib.suppress(Exception):
            c.close()
    print(f"received {received} bytes", flush=True)
    return 0


# --- `wheelie bridge` -------------------------------------------------------------------------
def bridge_soak(soak_s: float) -> dict:
    """The shipped bridge (Krang, hierarchical, sim) with an operator process driving; the
    bridge's deadline counters over soak_s from 1 s after the robot moves."""
    sys.path.insert(0, str(REPO))  # tests.bridge.* (as bench/remote_deadman.py imports it)
    from tests.bridge import bridge_harness as h

    port, robot_id = h.free_port(), "bench-soak"
    endpoint = f"tcp/127.0.0.1:{port}"
    bridge = h.start_bridge(port, robot_id, robot=ROBOT, controller=BRIDGE_CONTROLLER)
    procs, watcher = [bridge], None
    try:
        h.wait_line(bridge, "wheelie bridge:", timeout_s=120.0)
        _drain(bridge)
        watcher = h.Watcher(robot_id, endpoint)
        watcher.wait(lambda s: True, timeout_s=30.0)
        op = h.start_operator(endpoint, robot_id, name="bench", hz=OPERATOR_HZ, v=OPERATOR_V)
        procs.append(op)
        h.wait_line(op, "armed", timeout_s=60.0)
        _drain(op)
        watcher.wait(lambda s: (s["v"] or 0.0) > 0.1, timeout_s=120.0)
        time.sleep(1.0)
        load0 = os.getloadavg()[0]
        first = len(watcher.statuses)
        before = dict(watcher.status)
        time.sleep(soak_s)
        after = dict(watcher.status)
        window = [before, *watcher.statuses[first : len(watcher.statuses)]]
    finally:
        if watcher is not None:
            watcher.close()
        for proc in reversed(procs):
            h.stop(proc)
    keys = ("ticks", "deadline_misses", "deadline_misses_mpc", "mpc_ticks", "overruns")
    delta = {k: after[k] - before[k] for k in (*keys, "resyncs", "accepted", "rejected_total")}
    ticks = max(delta["ticks"], 1)
    profile = after.get("tick_profile_us", {})
    # the ticks of the window's status intervals that began armed (the operator driving): a
    # stop (the watchdog's, say) leaves the robot held while the operator's drives are refused
    armed = [(a, b) for a, b in zip(window, window[1:], strict=False) if a["mode"] == "armed"]
    armed_ticks = sum(b["ticks"] - a["ticks"] for a, b in armed)
    armed_late = sum(b["deadline_misses"] - a["deadline_misses"] for a, b in armed)
    return {
        "late_tick_fraction": delta["deadline_misses"] / ticks,
        "late_tick_fraction_armed": armed_late / armed_ticks if armed_ticks else None,
        "armed_ticks": armed_ticks,
        "modes": sorted({(s["mode"], s["stop_reason"]) for s in window}),
        "late_tick_fraction_mpc_streaks": delta["deadline_misses_mpc"] / ticks,
        "overrun_fraction": delta["overruns"] / ticks,
        **delta,
        "seconds": after["t"] - before["t"],
        "tick_rate_hz": delta["ticks"] / max(after["t"] - before["t"], 1e-9),
        "mode_end": after["mode"],
        "v_end": after["v"],
        "stop_reason": after["stop_reason"],
        "max_late_us": after["max_late_us"],  # since the bridge started
        "load_avg_1m": [load0, os.getloadavg()[0]],
        "tick_profile_us": profile,  # the last 1000 ticks, at the window's end
    }


def _drain(proc: subprocess.Popen) -> None:
    """Read a child's output in a thread (a full pipe would block its writes)."""

    def run() -> None:
        with contextlib.suppress(Exception):
            for _ in proc.stdout:
                pass

    threading.Thread(target=run, daemon=True).start()


# --- helpers ----------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _stop(proc: subprocess.Popen) -> str:
    """Close the child's stdin (its signal to end), wait; its remaining output."""
    try:
        rest, _ = proc.communicate(input="", timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        rest, _ = proc.communicate()
    return rest or ""


def _received_bytes(output: str) -> int | None:
    for line in output.splitlines():
        if line.startswith("received "):
            return int(line.split()[1])
    return None


def table(results: dict) -> str:
    run, serve, bridge = (results["real_loops"][k] for k in ("run", "serve", "bridge"))
    rows = [
        f"run_rtf_over_bench_rtf     {_f(results['run_rtf_over_bench_rtf'])}  (>= 0.8)  "
        f"run RTF {_fl(run['run_realtime_factor'])} / bench {_fl(run['bench_realtime_factor'])}",
        f"serve_tick_over_bench_tick {_f(results['serve_tick_over_bench_tick'])}  (<= 1.3)  "
        f"serve tick p50 {_f(serve['tick_us_p50'])} µs ({serve['clients']} clients) / bench "
        f"{_f(serve['bench_tick_us_p50'])} µs",
    ]
    if "no_clients" in serve:
        nc = serve["no_clients"]
        rows.append(
            f"  no clients: serve tick p50 {_f(nc['tick_us_p50'])} µs / bench "
            f"{_f(nc['bench_tick_us_p50'])} µs = {_f(nc['tick_over_bench_tick'])}"
        )
    if bridge["late_tick_fraction"] is None:
        rows.append(f"bridge_late_tick_fraction  None  (<= 0.001)  {bridge['skipped']}")
    else:
        rows.append(
            f"bridge_late_tick_fraction  {bridge['late_tick_fraction']:.3%}  (<= 0.1 %)  "
            f"{bridge['deadline_misses']} / {bridge['ticks']} ticks late "
            f"({bridge['deadline_misses_mpc']} in MPC streaks), {bridge['resyncs']} resyncs, "
            f"{bridge['tick_rate_hz']:.1f} ticks/s, mode {bridge['mode_end']}"
        )
    return "\n".join(rows)


def _f(value) -> str:
    return "None" if value is None else f"{value:.4g}"


def _fl(values) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny counts, no bridge")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--run-s", type=float, default=None, help="sim time of each loop")
    parser.add_argument("--pairs", type=int, default=None, help="(bench, run) pairs")
    parser.add_argument("--serve-s", type=float, default=None, help="serve's sampled seconds")
    parser.add_argument("--clients", type=int, default=None, help="browser clients")
    parser.add_argument(
        "--no-baseline", action="store_true", help="skip the serve session without clients"
    )
    parser.add_argument("--bridge-s", type=float, default=None, help="soak (0: skip)")
    parser.add_argument("--browsers", type=int, metavar="N", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.browsers:
        return browsers_main(args.browsers)
    cfg = dict(QUICK if args.quick else FULL)
    for key in ("run_s", "pairs", "serve_s", "clients", "bridge_s"):
        if getattr(args, key) is not None:
            cfg[key] = getattr(args, key)
    if args.no_baseline:
        cfg["baseline"] = False
    results = run_all(cfg, log=lambda msg: print(msg, file=sys.stderr))
    if args.json:
        from server.loop import jsonable

        print(json.dumps(jsonable(results), indent=2))
    else:
        print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
