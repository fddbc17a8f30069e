"""`wheelie bench [--json] [--quick]`: the control loop and its parts, with peers side by side.

Figures (docs/performance.md explains each and records dated runs):
- krang.* / wip7.*: closed loop (MuJoCo 1 kHz + hierarchical controller, each MPC re-solve
  spread over ticks as the robots' default `stages_per_tick = 1` does) on the cup-tray / goal
  scenarios: realtime_factor = sim time / wall time, tick_us_p50/p99 (read → controller → write
  → mj_step), mjstep_us_p50 (bare mj_step of the same model, same run), tick_over_mjstep.
  The spread solves run on the product's worker thread (server/mpc_thread.py: the same plans
  at the same ticks); krang_inline_stages.*: the same Krang loop with those stages inside the
  ticks; krang_mpc_one_tick.*: with each re-solve inside one tick (the paper's timing,
  `stages_per_tick = 0`); all measured in the same run.
- qp_*: PIQP (the controller's path) vs scipy SLSQP on QPs recorded from a Krang cup-tray run.
- qp_peers.*: the controller's QP path vs DAQP, ProxQP, OSQP and PIQP cold/warm on QPs recorded
  from Krang cup-tray-fast and wip7 goal, limits binding in some (bench/qp_peers.py).
- ocp_peers.*: the DDP vs Crocoddyl's FDDP on the MPC's LQ problem (8 states, 2 controls,
  100 steps; bench/ocp_peers.py). Peer packages not installed are listed in `missing`.
- mpc_resolve_ms_p50/p99: the MPC's warm re-solves (8-state WIPM, 1 s horizon) in the
  one-tick Krang run.
- ddp_full_ms: the controller's 20 s / 2000-step plan; ddp_speedup_vs_ipopt, ddp_cost_rel_diff:
  the same OCP with CasADi + IPOPT.
- krang.floor_*_us: the compiled calls of one tick timed alone (bench/floor.py); their sum
  over mj_step is the best tick_over_mjstep Python glue could reach.
- krang.profile_*_us / wip7.profile_*_us: the mean µs per tick of each stage of the loop
  (bench/tick_profile.py): where the time above the floor goes.
- krang.same_tick_* / krang.fixed_work_*: the floor of the tick's p99/p50 (bench/floor.py:
  the same tick repeated on the same inputs; a compiled loop of its length), and
  mjstep_p99_over_p50: the bare mj_step's own spread.
- startup_s: process start to the first control tick (numba cache warm); startup_cold_cache_s:
  the same with an empty numba cache (JIT compilation included).
- run_rtf_over_bench_rtf, serve_tick_over_bench_tick, bridge_late_tick_fraction (real_loops.*):
  the product's loops against the Krang bench loop run next to them (bench/real_loops.py):
  `wheelie run`'s realtime factor over the bench loop's, `wheelie serve`'s tick p50 with 3
  browser clients over the bench loop's, the late ticks of a `wheelie bridge` soak with an
  operator driving (not run by --quick: None and why).
`--quick` shrinks every count (CI smoke test of the harness, < ~60 s); its figures are not the
record. Exit status 0 (figures are reported, not judged).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import (
    floor,
    loop_bench,
    ocp_bench,
    ocp_peers,
    qp_bench,
    qp_peers,
    real_loops,
    tick_profile,
)
from controllers.hierarchical import HierarchicalController
from controllers.interface import Targets
from server.loop import jsonable
from server.runner import prepare_scenario

REPO = Path(__file__).resolve().parent.parent

FULL = {
    "krang_s": 15.0,
    "wip7_s": 12.0,
    "qp_record_s": 3.0,
    "qp_every": 10,
    "ddp_repeats": 5,
    "ocp_t_f": 20.0,
    "startup_runs": 3,
    "cold": True,
    "profile_s": 4.0,
    "floor_settle_s": 1.0,
    "floor_calls": 2000,
    "jitter_calls": 5000,
    "qp_peer_record_s": 3.0,
    "qp_peer_passes": 3,
    "ocp_peer_repeats": 200,
    "real_loops": real_loops.FULL,
}
QUICK = {
    "krang_s": 0.5,
    "wip7_s": 0.5,
    "qp_record_s": 0.2,
    "qp_every": 10,
    "ddp_repeats": 1,
    "ocp_t_f": 0.5,
    "startup_runs": 1,
    "cold": False,
    "profile_s": 0.2,
    "floor_settle_s": 0.2,
    "floor_calls": 200,
    "jitter_calls": 200,
    "qp_peer_record_s": 0.2,
    "qp_peer_passes": 1,
    "ocp_peer_repeats": 5,
    "real_loops": real_loops.QUICK,
}

# (key, target, "min" | "max") of the table; ratios are checked against their figure.
TARGETS = [
    ("krang.realtime_factor", 10.0, "min"),
    ("krang.tick_over_mjstep", 5.5, "max"),
    ("wip7.realtime_factor", 20.0, "min"),
    ("mpc_resolve_ms_p50", 0.5, "max"),
    ("ddp_full_ms", 50.0, "max"),
    ("qp_speedup_vs_slsqp", 20.0, "min"),
    ("qp_max_abs_diff", 1e-6, "max"),
    ("ddp_speedup_vs_ipopt", 20.0, "min"),
    ("ddp_cost_rel_diff", 1e-3, "max"),
    # issue 23: the controller's QP path and its DDP against the strongest peers (ratios >= 1
    # are the controller faster; `None` where a peer package is missing)
    ("qp_peers.krang.speedup_vs_fastest_peer", 1.0, "min"),
    ("qp_peers.krang.constrained_speedup_vs_fastest_peer", 1.0, "min"),
    ("qp_peers.krang.controller_max_abs_diff", 1e-6, "max"),
    ("qp_peers.wip7.speedup_vs_fastest_peer", 1.0, "min"),
    ("qp_peers.wip7.constrained_speedup_vs_fastest_peer", 1.0, "min"),
    ("qp_peers.wip7.controller_max_abs_diff", 1e-6, "max"),
    ("ocp_peers.ddp_speedup_vs_crocoddyl_per_iteration", 1.0, "min"),
    # issue 23 item 1: the product's loops against the bench loop, in the same run
    ("run_rtf_over_bench_rtf", 0.8, "min"),
    ("serve_tick_over_bench_tick", 1.3, "max"),
    ("bridge_late_tick_fraction", 0.001, "max"),
]


def add_arguments(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true", help="small counts (CI smoke test)")


def main(args) -> int:
    results = run_all(quick=bool(args.quick), log=lambda msg: print(msg, file=sys.stderr))
    if args.json:
        print(json.dumps(jsonable(results), indent=2))
    else:
        print(table(results))
    return 0


def run_all(quick: bool = False, log=lambda msg: None) -> dict:
    cfg = QUICK if quick else FULL
    out: dict = {
        "quick": quick,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "machine": machine(),
    }
    log("startup ...")
    out.update(startup(cfg["startup_runs"], cfg["cold"]))
    for robot, scenario in loop_bench.LOOPS:
        log(f"{robot} {scenario} loop, floor, profile ...")
        # numba's cache loads (~0.1 s in a process's first ticks) out of the loop's figures:
        # `startup_s` counts them
        loop_bench.run_loop(robot, scenario, 0.05)
        out[robot] = loop_bench.run_loop(robot, scenario, cfg[f"{robot}_s"]).figures()
        out[robot].update(
            floor.tick_floor(robot, scenario, cfg["floor_settle_s"], cfg["floor_calls"])
        )
        out[robot].update(tick_profile.tick_profile(robot, scenario, cfg["profile_s"]))
    out["krang"].update(
        floor.tick_jitter("krang", "cup-tray", cfg["floor_settle_s"], cfg["jitter_calls"])
    )
    log("krang cup-tray loop with the MPC's stages in the ticks ...")
    staged = loop_bench.run_loop("krang", "cup-tray", cfg["krang_s"], inline_stages=True)
    out["krang_inline_stages"] = {
        k: v
        for k, v in staged.figures().items()
        if k in ("realtime_factor", "tick_us_p50", "tick_us_p99")
    }
    log("krang cup-tray loop with each MPC solve in one tick ...")
    inline = loop_bench.run_loop("krang", "cup-tray", cfg["krang_s"], mpc_stages_per_tick=0)
    out["krang_mpc_one_tick"] = {
        k: v
        for k, v in inline.figures().items()
        if k in ("realtime_factor", "tick_us_p50", "tick_us_p99")
    }
    out["mpc_resolve_ms_p50"] = loop_bench.pct(inline.mpc_ms, 50)  # each solve in one piece
    out["mpc_resolve_ms_p99"] = loop_bench.pct(inline.mpc_ms, 99)
    out["mpc_solves"] = int(len(inline.mpc_ms))
    log("QPs: record, PIQP, SLSQP ...")
    rec = loop_bench.run_loop(
        "krang", "cup-tray", cfg["qp_record_s"], record_qp_every=cfg["qp_every"]
    )
    ctrl, goal = _krang_controller()
    out.update(qp_bench.compare(ctrl.qp, rec.qp_problems))
    log("DDP full plan, DDP vs IPOPT ...")
    ocp_bench.time_full_plan(ctrl, goal, 1)  # numba cache load / JIT out of the timing
    plan_ms = ocp_bench.time_full_plan(ctrl, goal, cfg["ddp_repeats"])
    out["ddp_full_ms"] = float(np.median(plan_ms))
    out.update(ocp_bench.compare(ocp_bench.controller_ocp(ctrl, goal, cfg["ocp_t_f"])))
    log("QP peers (DAQP, ProxQP, OSQP, PIQP) on recorded Krang and wip7 QPs ...")
    out["qp_peers"] = qp_peers.run(cfg["qp_peer_passes"], cfg["qp_peer_record_s"])
    log("the MPC's OCP: DDP vs Crocoddyl FDDP ...")
    out["ocp_peers"] = ocp_peers.compare(*_krang_controller(), cfg["ocp_peer_repeats"])
    out.update(real_loops.run_all(cfg["real_loops"], log))
    out["targets"] = check_targets(out)
    out["machine"]["load_avg_1m_end"] = os.getloadavg()[0]
    return out


def _krang_controller() -> tuple[HierarchicalController, object]:
    """A Krang cup-tray controller at the initial state (no plan yet) and the scenario goal."""
    rig = prepare_scenario("krang", "cup-tray")
    rig.controller.reset(rig.backend.read(), Targets())
    return rig.controller, rig.scenario.goal


def startup(runs: int, cold: bool) -> dict:
    """Process start → first control tick, median of `runs` (numba cache as it is), and once
    with an empty numba cache (NUMBA_CACHE_DIR pointed at a new folder)."""
    warm = [_startup_once({}) for _ in range(runs)]
    result = {"startup_s": float(np.median(warm)), "startup_cold_cache_s": None}
    if cold:
        with tempfile.TemporaryDirectory() as cache:
            result["startup_cold_cache_s"] = _startup_once({"NUMBA_CACHE_DIR": cache})
    return result


def _startup_once(extra_env: dict) -> float:
    env = {**os.environ, **extra_env}
    t0 = time.time()
    done = subprocess.run(
        [sys.executable, "-m", "bench.startup_probe"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    )
    return float(done.stdout.strip().splitlines()[-1]) - t0


def machine() -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    # other work on the machine shows up in every wall-clock figure: keep the load with them
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_avg_1m_start": os.getloadavg()[0],
    }


def check_targets(results: dict) -> dict:
    out = {}
    for key, target, kind in TARGETS:
        value = _get(results, key)
        ok = None if value is None else (value >= target if kind == "min" else value <= target)
        out[key] = {"value": value, "target": target, "kind": kind, "met": ok}
    p50, p99 = _get(results, "krang.tick_us_p50"), _get(results, "krang.tick_us_p99")
    out["krang.tick_us_p99"] = {
        "value": p99,
        "target": 2.0 * p50,
        "kind": "max",
        "met": p99 <= 2.0 * p50,
    }
    return out


def table(results: dict) -> str:
    rows = [
        f"wheelie bench ({'quick' if results['quick'] else 'full'}) {results['date']}",
        f"machine: {results['machine']['cpu']}, {results['machine']['cores']} cores, load "
        f"{results['machine']['load_avg_1m_start']:.2f} → "
        f"{results['machine'].get('load_avg_1m_end', float('nan')):.2f}",
        f"{'figure':52s} {'value':>14s}  target",
    ]
    targets = results["targets"]
    for key in _flat_keys(results):
        value = _get(results, key)
        t = targets.get(key)
        mark = (
            ""
            if t is None
            else (
                f"{'>=' if t['kind'] == 'min' else '<='} {t['target']:.3g}"
                f"  {'n/a' if t['met'] is None else 'ok' if t['met'] else 'MISSED'}"
            )
        )
        rows.append(f"{key:52s} {_fmt(value):>14s}  {mark}")
    if "qp_peers" in results:
        rows.append(qp_peers.table(results["qp_peers"]))
    return "\n".join(rows)


def _flat_keys(results: dict, prefix: str = "") -> list[str]:
    """Dotted keys of every figure (nested dicts flattened; `qp_peers`' per-solver rows are
    the table's own section, `qp_peers.table`)."""
    keys = []
    for k, v in results.items():
        if not prefix and k in ("targets", "machine", "date", "quick"):
            continue
        if k == "solvers" and prefix.startswith("qp_peers."):
            continue
        if isinstance(v, dict):
            keys += _flat_keys(v, f"{prefix}{k}.")
        else:
            keys.append(f"{prefix}{k}")
    return keys


def _get(results: dict, key: str):
    node = results
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list) and all(isinstance(v, float) for v in value):
        return "[" + ", ".join(f"{v:.4g}" for v in value) + "]"
    return str(value)
