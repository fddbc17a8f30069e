"""Interleaved pairs: the closed-loop tick of two checkouts, side by side in the same minutes.

    python -m bench.ab_pairs BASE_DIR [NEW_DIR] [--pairs 200] [--segment-s 0.5]

The host's speed drifts by up to 2× over minutes (docs/performance.md), more than most changes
move the tick, so two `wheelie bench` runs minutes apart cannot compare code. Here two resident
child processes, one per checkout (each imports its own `bench.loop_bench`, numba caches
loaded before the first segment), run alternate short segments of each robot's closed loop
(`bench.loop_bench.LOOPS`), the order swapped every pair. A pair's segments run seconds
apart, in the same host phase, so the per-pair ratio new / base is the figure, and its median
over the pairs (with the quartiles) is what the docs quote. Measured per segment: the mean tick
(wall / ticks), the tick's p50 and p99, the realtime factor. `BASE_DIR`: a checkout of the base
commit (e.g. `git worktree add /tmp/base <rev>`); `NEW_DIR`: this one by default. A child
prints `ready` once warm, then one JSON line per segment it is asked for.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np

FIGURES = ("mean", "p50", "p99", "rtf")


def child(root: str) -> None:
    """Serve segments (`robot scenario seconds` per stdin line) from the checkout at root."""
    sys.path[0] = root  # (not this file's folder: the checkout's own packages)
    from bench.loop_bench import LOOPS, run_loop

    for robot, scenario in LOOPS:
        run_loop(robot, scenario, 0.05)  # (numba's cache loads out of the segments)
    print("ready", flush=True)
    for line in sys.stdin:
        robot, scenario, seconds = line.split()
        run = run_loop(robot, scenario, float(seconds))
        f = run.figures()
        print(
            json.dumps(
                {
                    "mean": 1e6 * run.wall_s / len(run.tick_us),
                    "p50": f["tick_us_p50"],
                    "p99": f["tick_us_p99"],
                    "rtf": f["realtime_factor"],
                }
            ),
            flush=True,
        )


def _spawn(root: str) -> subprocess.Popen:
    # (this file by its path: the base checkout may predate it; the same interpreter and
    # packages for both sides)
    proc = subprocess.Popen(
        [sys.executable, os.path.abspath(__file__), "--child", root],
        cwd=root,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    if proc.stdout.readline().strip() != "ready":
        raise RuntimeError(f"the child for {root} did not start (exit {proc.poll()})")
    return proc


def pairs(base: str, new: str, n_pairs: int, segment_s: float) -> dict:
    """{robot: {figure: (median ratio new/base, q25, q75, median base, median new)}}."""
    from bench.loop_bench import LOOPS

    kids = {"base": _spawn(base), "new": _spawn(new)}
    got: dict = {(side, robot): [] for side in kids for robot, _ in LOOPS}
    try:
        for i in range(n_pairs):
            for robot, scenario in LOOPS:
                for side in ("base", "new") if i % 2 == 0 else ("new", "base"):
                    kids[side].stdin.write(f"{robot} {scenario} {segment_s}\n")
                    kids[side].stdin.flush()
                    got[(side, robot)].append(json.loads(kids[side].stdout.readline()))
    finally:
        for proc in kids.values():
            proc.stdin.close()
            proc.wait(timeout=30)
    return {
        robot: {
            key: _ratios(
                [s[key] for s in got[("base", robot)]], [s[key] for s in got[("new", robot)]]
            )
            for key in FIGURES
        }
        for robot, _ in LOOPS
    }


def _ratios(base: list, new: list) -> tuple[float, ...]:
    r = np.array(new) / np.array(base)
    return (
        float(np.median(r)),
        float(np.percentile(r, 25)),
        float(np.percentile(r, 75)),
        float(np.median(base)),
        float(np.median(new)),
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.ab_pairs",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("base", help="checkout of the base commit")
    parser.add_argument("new", nargs="?", default=os.getcwd(), help="default: this folder")
    parser.add_argument("--pairs", type=int, default=200)
    parser.add_argument("--segment-s", type=float, default=0.5, help="sim seconds per segment")
    parser.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(args.base)
        return 0
    result = pairs(
        os.path.abspath(args.base), os.path.abspath(args.new), args.pairs, args.segment_s
    )
    if args.json:
        print(json.dumps(result))
        return 0
    for robot, figures in result.items():
        for key, (ratio, q25, q75, base, new) in figures.items():
            print(
                f"{robot:6s} {key:5s} base {base:8.2f} new {new:8.2f}   new/base median "
                f"{ratio:.3f} [{q25:.3f}, {q75:.3f}]"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
