"""The sweep engine's figures (docs/sweeps.md, "Figures"): one 16-point sweep (wip7 goal, a 4 × 4
grid of the posture weight × a push) run serially, on the process pool and on a local Ray.

    python -m bench.sweep_bench [--duration S] [--jobs N] [--no-ray] [--out DIR]

- serial: the engine with one worker process (what `wheelie sweep --jobs 1` does; a sweep's runs
  solve the MPC inline, server/sweep.py `PointRun`); `serial_thread_s`: the same with the MPC
  on its worker thread, as `wheelie run` (the spare core's help to one run);
- pool: `--jobs N` worker processes (default: every core), speed-up = serial / pool wall time;
- ray: `--ray auto` with N CPUs; its start (ray.init) is timed apart from the sweep, and its
  overhead per point is (ray sweep - pool sweep) / points, cold (fresh Ray workers import
  wheelie and load the numba kernels at their first point; pool workers are forked from a
  parent that has imported them) and warm (the same sweep again on the same workers). Its
  metrics must equal the pool's (every metric but the timings: the sim is deterministic).

The machine's load average is printed beside each figure: other work on the cores makes the
wall-time speed-up unmeasurable (the figure then says so, not the engine).
`speedup_from_cpu_time` is what other work cannot change: the serial sweep's CPU time over the
pool's per worker (the speed-up on idle cores, if the workers do not slow each other down).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from server import sweep

SPEC = {
    "name": "bench16",
    "robot": "wip7",
    "scenario": "goal",
    "fixed": {"push.t_s": 1.0},
    "params": {
        "tasks.posture.weight": {"values": [0.5, 1.0, 2.0, 4.0]},
        "push.force_n": {"values": [0.0, 100.0, 200.0, 300.0]},
    },
}


def run_once(
    engine: sweep.Engine, duration_s: float, out: Path, mpc_thread: bool = False
) -> tuple[float, list[dict]]:
    """(wall time [s] of the sweep, its rows)."""
    spec = sweep.parse_spec({**SPEC, "duration_s": duration_s})
    plan = sweep.plan_sweep(spec, out)
    fn = sweep.PointRun(spec.robot, spec.scenario, spec.controller, duration_s, mpc_thread)
    t0 = time.perf_counter()
    sweep.run_sweep(plan, engine, point_fn=fn)
    wall_s = time.perf_counter() - t0
    return wall_s, sorted(sweep.ResultStore(out).read_rows().values(), key=lambda r: r["index"])


def sim_metrics(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r["metrics"].items() if k not in sweep.TIMING_METRICS} for r in rows]


def children_cpu_s() -> float:
    """CPU time of this process's finished children (the engines' workers, once closed)."""
    t = os.times()
    return t.children_user + t.children_system


def load() -> float:
    return round(os.getloadavg()[0], 2)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4.0, help="sim time per point [s]")
    parser.add_argument("--jobs", type=int, default=None, help="pool size (default: cores)")
    parser.add_argument("--no-ray", action="store_true")
    parser.add_argument("--out", default=None, help="keep the sweeps here (default: a temp dir)")
    args = parser.parse_args(argv)
    jobs = args.jobs or sweep._cores()
    root = Path(args.out or tempfile.mkdtemp(prefix="sweep-bench-"))
    figures: dict = {
        "points": 16,
        "duration_s": args.duration,
        "jobs": jobs,
        "cores": os.cpu_count(),
    }
    sweep.check_spec(sweep.parse_spec({**SPEC, "duration_s": args.duration}))  # warm the context
    cpu0 = children_cpu_s()
    with sweep.ProcessEngine(1) as engine:
        figures["load_before_serial"] = load()
        serial_s, serial_rows = run_once(engine, args.duration, root / "serial")
    cpu1 = children_cpu_s()
    with sweep.ProcessEngine(1) as engine:
        thread_s, thread_rows = run_once(engine, args.duration, root / "thread", mpc_thread=True)
    cpu2 = children_cpu_s()
    with sweep.ProcessEngine(jobs) as engine:
        figures["load_before_pool"] = load()
        pool_s, pool_rows = run_once(engine, args.duration, root / "pool")
    serial_cpu_s, pool_cpu_s = cpu1 - cpu0, children_cpu_s() - cpu2
    figures.update(
        serial_s=round(serial_s, 2),
        pool_s=round(pool_s, 2),
        speedup=round(serial_s / pool_s, 2),
        serial_cpu_s=round(serial_cpu_s, 2),
        pool_cpu_s=round(pool_cpu_s, 2),
        # the speed-up on idle cores: a serial sweep's wall time is its CPU time there, a pool's
        # its CPU time over the workers (what other work on the cores cannot change)
        speedup_from_cpu_time=round(serial_cpu_s / (pool_cpu_s / jobs), 2),
        serial_thread_s=round(thread_s, 2),
        speedup_vs_thread=round(thread_s / pool_s, 2),
        thread_same_metrics=sim_metrics(thread_rows) == sim_metrics(serial_rows),
        pool_same_metrics_as_serial=sim_metrics(pool_rows) == sim_metrics(serial_rows),
        sum_point_wall_s=round(sum(r["wall_s"] for r in serial_rows), 2),
    )
    if not args.no_ray:
        figures.update(ray_figures(jobs, args.duration, root, pool_s, pool_rows))
    figures["load_after"] = load()
    figures["out"] = str(root)
    print(json.dumps(figures, indent=1))
    return 0


def ray_figures(jobs: int, duration_s: float, root: Path, pool_s: float, pool_rows) -> dict:
    t0 = time.perf_counter()
    with sweep.RayEngine("auto", jobs) as engine:
        init_s = time.perf_counter() - t0
        ray_s, ray_rows = run_once(engine, duration_s, root / "ray")
        warm_s, warm_rows = run_once(engine, duration_s, root / "ray-warm")  # workers imported
    return {
        "ray_init_s": round(init_s, 2),
        "ray_s": round(ray_s, 2),
        "ray_overhead_per_point_s": round((ray_s - pool_s) / 16, 3),
        "ray_warm_s": round(warm_s, 2),
        "ray_warm_overhead_per_point_s": round((warm_s - pool_s) / 16, 3),
        "ray_same_metrics_as_pool": sim_metrics(ray_rows) == sim_metrics(pool_rows)
        and sim_metrics(warm_rows) == sim_metrics(pool_rows),
    }


if __name__ == "__main__":
    raise SystemExit(main())
