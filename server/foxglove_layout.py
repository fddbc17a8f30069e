"""A Foxglove layout for wheelie's channels (foxglove-sdk's `foxglove.layouts`): the 3D panel
following the robot, θ against θ_ref, the solvers' times, the wheels.

Foxglove's 3D panel renders in its root frame ("world") with the camera fixed there: a robot
that drives 5 m leaves the picture. This layout renders relative to "heading" (the robot's
heading frame, in /tf) with follow-heading: the camera travels with the robot and keeps the
horizon level. Foxglove → Layouts → Import from file → docs/foxglove-layout.json (written by
`python -m server.foxglove_layout`; every recording carries it too, as an attachment).
"""

from __future__ import annotations

import sys
from pathlib import Path

import foxglove.layouts as fl

LAYOUT_PATH = Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"


def _plot(title: str, *paths: str) -> fl.PlotPanel:
    series = [fl.PlotSeries(value=p) for p in paths]
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True))


def layout() -> fl.Layout:
    """3D on the left; θ vs θ_ref, QP / MPC times and the wheels' velocities on the right."""
    view = fl.ThreeDeePanel(
        title="Robot",
        config=fl.ThreeDeeConfig(
            follow_tf="heading", follow_mode="follow-heading", fixed_frame="world"
        ),
    )
    plots = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(
                content=_plot(
                    "CoM lean θ vs θ_ref [rad]", "/diagnostics.theta", "/diagnostics.theta_ref"
                )
            ),
            fl.SplitItem(
                content=_plot(
                    "QP [µs] and MPC [ms] solve times",
                    "/diagnostics.qp_solve_us",
                    "/diagnostics.mpc_solve_ms",
                )
            ),
            fl.SplitItem(
                content=_plot(
                    "Krang's wheel velocities [rad/s]",
                    '/joints.joints[:]{name=="JLWheel"}.velocity',
                    '/joints.joints[:]{name=="JRWheel"}.velocity',
                )
            ),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[fl.SplitItem(proportion=2, content=view), fl.SplitItem(content=plots)],
        )
    )


def layout_json() -> str:
    return layout().to_json() + "\n"


if __name__ == "__main__":
    LAYOUT_PATH.write_text(layout_json())
    print(f"wrote {LAYOUT_PATH}", file=sys.stderr)
