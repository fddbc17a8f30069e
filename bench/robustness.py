"""Robustness margins, hierarchical vs decoupled, on Krang: the table and plot of
docs/reproduction.md ("Robustness").

    python -m bench.robustness [--out DIR] [--jobs N]      # runs every search (~10 min, 2 cores)
    python -m bench.robustness --push-duration 20           # pushes: back within 0.1 m by 20 s
    python -m bench.robustness --plot-only DIR/robustness.json

Each margin is one `wheelie stress` search (server/stress.py) in a subprocess, as a user runs
it: pushes of 0.2 s on the torso (Bracket) and on the tray, forward and backward (krang/push),
and the smallest tray–cup friction that keeps the cup (krang/cup-tray). Writes DIR/robustness.json
(every search's report), DIR/robustness.md (the table) and DIR/robustness.png (the plot).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CONTROLLERS = ("hierarchical", "decoupled")
PUSHES = [
    (body, direction) for body in ("Bracket", "tray") for direction in ("forward", "backward")
]


def _stress(args: list[str]) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "server.cli",
        "stress",
        "--robot",
        "krang",
        "--json",
        "--no-progress",
        *args,
    ]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out)


def run_all(jobs: int, push_duration_s: float | None = None) -> list[dict]:
    """Every search; push_duration_s: the push runs' length instead of the scenario's 10 s
    (survived = not fallen and back within 0.1 m of the start by then)."""
    reports = []
    duration = [] if push_duration_s is None else ["--duration", f"{push_duration_s:g}"]
    for controller in CONTROLLERS:
        for body, direction in PUSHES:
            reports.append(
                _stress(
                    [
                        "--scenario",
                        "push",
                        "--controller",
                        controller,
                        "--margin",
                        "push",
                        "--body",
                        body,
                        "--direction",
                        direction,
                        "--jobs",
                        str(jobs),
                        *duration,
                    ]
                )
            )
        reports.append(
            _stress(
                [
                    "--scenario",
                    "cup-tray",
                    "--controller",
                    controller,
                    "--margin",
                    "friction",
                    "--tol",
                    "0.005",
                    "--jobs",
                    str(jobs),
                ]
            )
        )
    return reports


def _cases(reports: list[dict]) -> dict[tuple, dict[str, dict]]:
    """{(margin, body, direction): {controller: report}}."""
    cases: dict[tuple, dict[str, dict]] = {}
    for r in reports:
        cases.setdefault((r["margin"], r["body"], r["direction"]), {})[r["controller"]] = r
    return cases


def _label(margin: str, body: str | None, direction: str | None) -> str:
    if margin == "friction":
        return "tray–cup friction keeping the cup (lower is better)"
    return f"push on {'the torso' if body == 'Bracket' else 'the tray'}, {direction} [N]"


def _value(r: dict) -> str:
    v = r["value"]
    if v is None:
        return "none"
    return (f"≥ {v:g}" if r.get("at_bound") else f"{v:.0f}") if r["unit"] == "N" else f"{v:.3f}"


def table(reports: list[dict]) -> str:
    lines = ["| margin | hierarchical | decoupled | ratio |", "|---|---|---|---|"]
    for key, by in _cases(reports).items():
        h, d = by.get("hierarchical"), by.get("decoupled")
        ratio = (
            "" if not (h and d and h["value"] and d["value"]) else f"{h['value'] / d['value']:.2f}"
        )
        lines.append(
            f"| {_label(*key)} | {_value(h) if h else ''} | {_value(d) if d else ''} | {ratio} |"
        )
    return "\n".join(lines) + "\n"


def plot(reports: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = _cases(reports)
    pushes = [k for k in cases if k[0] == "push"]
    friction = [k for k in cases if k[0] == "friction"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8), width_ratios=(3, 1))
    for ax, keys, unit in (
        (ax1, pushes, "largest push survived, 0.2 s [N]"),
        (ax2, friction, "smallest friction keeping the cup"),
    ):
        for i, controller in enumerate(CONTROLLERS):
            values = [cases[k].get(controller, {}).get("value") or 0.0 for k in keys]
            xs = [j + 0.38 * (i - 0.5) for j in range(len(keys))]
            ax.bar(xs, values, width=0.36, label=controller)
        ax.set_xticks(range(len(keys)))
        ax.set_xticklabels(
            [
                f"{'torso' if b == 'Bracket' else 'tray'}\n{d}" if m == "push" else "cup-tray"
                for m, b, d in keys
            ]
        )
        ax.set_ylabel(unit)
        ax.grid(axis="y", alpha=0.3)
    ax1.legend()
    fig.suptitle("Krang: hierarchical vs decoupled (wheelie stress)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/robustness")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--plot-only", default=None, help="a robustness.json to draw again")
    parser.add_argument("--push-duration", type=float, default=None, help="push runs' length [s]")
    args = parser.parse_args(argv)
    if args.plot_only:
        reports, out = json.loads(Path(args.plot_only).read_text()), Path(args.plot_only).parent
    else:
        reports, out = run_all(args.jobs, args.push_duration), Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "robustness.json").write_text(json.dumps(reports, indent=1) + "\n")
    (out / "robustness.md").write_text(table(reports))
    plot(reports, out / "robustness.png")
    print(table(reports), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
