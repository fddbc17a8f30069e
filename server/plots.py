"""Plots of a headless run: the paper's Fig. 3a (WIPM reference vs state, joint torques) and a
Fig. 3b-like strobe of body poses with the CoM (blue) and the tray (red)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: no display on servers and CI
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def write_plots(folder: Path, monitor, robot, ctrl) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    s = monitor.series
    if not s["t"]:
        return []
    return [
        fig3a(folder / "fig3a_wipm_tracking.png", s, robot),
        fig3b(folder / "fig3b_strobe.png", s, robot, monitor.body_edges),
    ]


def fig3a(path: Path, s: dict, robot) -> Path:
    t = np.array(s["t"])
    fig, axes = plt.subplots(1, 5, figsize=(20, 3.6))
    labels = [
        ("theta", "θ [rad]"),
        ("theta_dot", "θ̇ [rad/s]"),
        ("x", "x [m]"),
        ("x_dot", "ẋ [m/s]"),
    ]
    for ax, (key, label) in zip(axes, labels, strict=False):
        ax.plot(t, s[f"{key}_plan"], "k--", lw=1.2, label="DDP reference")
        ax.plot(t, s[key], "C0", lw=1.2, label="state (full robot)")
        ax.set_xlabel("t [s]")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    tau = np.array(s["tau"])
    window = t <= min(4.0, t[-1])
    for j, name in enumerate(robot.actuator_names):
        axes[4].plot(t[window], tau[window, j], lw=0.8, label=name)
    axes[4].set_title("joint torques [N·m], t ∈ (0, 4) s")
    axes[4].set_xlabel("t [s]")
    axes[4].grid(alpha=0.3)
    if len(robot.actuator_names) <= 8:
        axes[4].legend(fontsize=7)
    fig.suptitle(f"{robot.name}: simplified-model reference and state (cf. paper Fig. 3a)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def fig3b(path: Path, s: dict, robot, edges: list[tuple[int, int]]) -> Path:
    """Side view (world x-z) of the kinematic tree at 6 instants spread over the motion (until
    the robot has stopped), each with its 5 most recent poses shaded (paper Fig. 3b)."""
    t = np.array(s["t"])
    speed = np.abs(np.array(s["x_dot"]))
    moving = np.nonzero(speed > 0.05)[0]
    last = min(len(t) - 1, (moving[-1] + 50) if len(moving) else len(t) - 1)
    fig, ax = plt.subplots(figsize=(14, 4))
    for i in np.linspace(0, last, 6).astype(int):
        for back, alpha in zip(range(0, 25, 5), (1.0, 0.45, 0.3, 0.2, 0.1), strict=True):
            pts = s["xpos"][max(i - back, 0)]
            for child, parent in edges:
                ax.plot(
                    pts[[parent, child], 0],
                    pts[[parent, child], 2],
                    "-",
                    color="0.2",
                    alpha=alpha,
                    lw=1.5,
                )
        com = s["com"][i]
        ax.plot(com[0], com[2], "o", color="C0", ms=8)
        if s["tray"][i] is not None:
            tr = s["tray"][i]
            ax.plot([tr[0] - 0.15, tr[0] + 0.15], [tr[2], tr[2]], "-", color="red", lw=3)
        ax.text(s["xpos"][i][0, 0], -0.15, f"t={t[i]:.1f}s", ha="center", fontsize=8)
    ax.axhline(0.0, color="0.5", lw=1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_title(f"{robot.name}: body poses (cf. paper Fig. 3b); blue: CoM, red: tray")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
