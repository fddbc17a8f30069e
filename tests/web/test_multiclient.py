"""Several viser clients on one sim, over the browser's wire format (webkit.WireClient).

One operator, observers read-only; a goal drag sends nothing until it is released; an operator
vanishing mid-drag hands the role to the waiting requester, leaves no gizmo pinned and the loop
running. Values a client sends outside a
slider's range (or non-finite) are rejected by the command models and never reach the loop.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from webkit import WireClient, wait_for

from server import commands as cmds

pytestmark = pytest.mark.e2e


def _connect(ui, n_before: int) -> tuple[WireClient, int]:
    client = WireClient(ui.url)
    assert wait_for(lambda: len(ui.ui.client_ids()) == n_before + 1, 10), "client not registered"
    return client, max(ui.ui.client_ids())


def test_operator_drops_mid_drag(ui, sim_loop):
    a, a_id = _connect(ui, 0)
    b, b_id = _connect(ui, 1)
    try:
        assert ui.ui.roles.operator == a_id
        b_weight = ui.ui.panels[b_id].task_handles["balance"]["weight"]
        assert b_weight.disabled, "an observer's controls must be disabled"
        # The observer's slider edit (sent anyway: viser does not enforce `disabled`) is ignored.
        b.set_gui_value(b_weight._impl.uuid, 55.0)
        time.sleep(0.3)
        assert sim_loop.snapshot().task_params["balance"]["weight"] == 10.0

        b.set_gui_value(ui.ui.panels[b_id].role_button._impl.uuid, True)  # request control
        assert wait_for(lambda: ui.ui.roles.requests() == [b_id], 5)

        goal_x = sim_loop.snapshot().targets["goal"]["x"]
        a.drag_gizmo("/gizmo/goal", (1.5, 0.0, 0.0), end=False)  # grab, move, never release
        assert wait_for(lambda: ui.ui.gizmos.dragged_by(a_id), 5)
        time.sleep(0.3)
        assert sim_loop.snapshot().targets["goal"]["x"] == goal_x, "sent before the release"
        a.drop()
        assert wait_for(lambda: ui.ui.client_ids() == [b_id], 10), ui.ui.client_ids()
        assert ui.ui.roles.operator == b_id, "the requester gets the role when the operator goes"
        assert wait_for(
            lambda: not ui.ui.panels[b_id].task_handles["balance"]["weight"].disabled, 5
        )
        assert wait_for(lambda: not ui.ui.gizmos._dragged("goal"), 5), (
            "a vanished client must not pin the gizmo"
        )

        b.drag_gizmo("/gizmo/goal", (3.0, 0.0, 0.0))
        assert wait_for(lambda: sim_loop.snapshot().targets["goal"]["x"] == 3.0, 5)
        sim_loop.submit(cmds.Resume())
        t0 = sim_loop.snapshot().t_s
        assert wait_for(lambda: sim_loop.snapshot().t_s > t0 + 0.05, 10), "the loop stalled"
        assert sim_loop.snapshot().rejected_commands == 0, sim_loop.snapshot().last_rejection
    finally:
        b.close()


def test_out_of_range_values_are_rejected_before_the_loop(ui, sim_loop):
    a, a_id = _connect(ui, 0)
    try:
        panel = ui.ui.panels[a_id]
        accepted = sim_loop.snapshot().accepted_commands
        for bad in (float("nan"), float("inf"), -5.0, 1e9):
            a.set_gui_value(panel.task_handles["balance"]["weight"]._impl.uuid, bad)
        a.set_gui_value(panel.speed._impl.uuid, 1e6)
        a.set_gui_value(panel.v_slider._impl.uuid, 40.0)
        a.set_gui_value(panel.controller._impl.uuid, "rm -rf")
        a.set_gui_value(panel.push_force._impl.uuid, 5e4)
        time.sleep(0.5)
        snap = sim_loop.snapshot()
        assert snap.task_params["balance"]["weight"] == 10.0
        assert snap.speed == 1.0
        assert snap.targets["drive"] is None
        assert snap.controller_kind == "hierarchical"
        assert snap.accepted_commands == accepted, "a bad value reached the loop"
        # ...and the panel shows the loop's value again.
        assert wait_for(lambda: panel.task_handles["balance"]["weight"].value == 10.0, 5)
        # A valid edit right after still works.
        a.set_gui_value(panel.task_handles["balance"]["weight"]._impl.uuid, 12.5)
        assert wait_for(lambda: sim_loop.snapshot().task_params["balance"]["weight"] == 12.5, 5)
    finally:
        a.close()


def test_end_effector_gizmo_sets_target_in_heading_frame(ui, sim_loop):
    a, _ = _connect(ui, 0)
    try:
        frame = ui.ui.kin.heading_frame()
        target_world = frame.origin_world_m + np.array([0.45, 0.0, 0.55])
        a.drag_gizmo("/gizmo/ee_ee", tuple(target_world))

        def ee_target():
            return sim_loop.snapshot().targets["ee"].get("ee")

        assert wait_for(ee_target, 5)
        p_heading = np.array(ee_target()["position"])
        np.testing.assert_allclose(p_heading, [0.45, 0.0, 0.55], atol=1e-9)
        np.testing.assert_allclose(ee_target()["rotation"], np.eye(3), atol=1e-9)
    finally:
        a.close()
