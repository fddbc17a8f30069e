"""Issue 5 gaps in the UI: robot / scenario dropdowns rebuild the scene and panels, the teleop
refresh keeps a held speed alive (and a vanished client's drive expires), a busy UI port is
reported (or refused), never silently wrong."""

from __future__ import annotations

import socket
import time

import pytest
from webkit import WireClient, free_port, wait_for

pytestmark = pytest.mark.e2e


def _connect(ui) -> tuple[WireClient, int]:
    client = WireClient(ui.url)
    assert wait_for(lambda: len(ui.ui.client_ids()) == 1, 10), "client not registered"
    return client, ui.ui.client_ids()[0]


def test_teleop_refresh_holds_the_drive_and_a_dropped_client_stops(ui, sim_loop):
    wire, client_id = _connect(ui)
    try:
        panel = ui.ui.panels[client_id]
        assert wait_for(lambda: ui.ui.roles.operator == client_id, 5)
        wire.set_gui_value(panel.v_slider._impl.uuid, 0.3)
        assert wait_for(lambda: sim_loop.snapshot().targets["drive"] == {"v": 0.3, "omega": 0.0}, 5)
        time.sleep(1.5)  # three drive timeouts long: the UI's refresh keeps it alive
        snap = sim_loop.snapshot()
        assert snap.targets["drive"] == {"v": 0.3, "omega": 0.0} and snap.drive_timeouts == 0
        assert panel.teleop_active
    finally:
        wire.drop()  # the tab vanishes: no more refreshes
    snap = wait_for(lambda: (s := sim_loop.snapshot()).drive_timeouts == 1 and s, 10)
    assert snap, "the drive never expired"
    assert snap.targets["drive"] == {"v": 0.0, "omega": 0.0}


def test_robot_dropdown_rebuilds_scene_gizmos_and_panels(ui, sim_loop):
    wire, client_id = _connect(ui)
    try:
        old_panel = ui.ui.panels[client_id]
        assert wait_for(lambda: ui.ui.roles.operator == client_id, 5)
        wire.set_gui_value(old_panel.robot_dropdown._impl.uuid, "krang")
        assert wait_for(lambda: ui.ui.robot.name == "krang" and ui.ui.scene_version == 1, 30)
        krang = sim_loop.robot
        assert sim_loop.scenario.name == "cup-tray"  # krang's default scenario
        assert len(ui.ui.robot_scene.body_frames) == krang.mj_model.nbody - 1
        assert set(ui.ui.gizmos.ee) == set(krang.frames["end_effectors"])
        assert ui.ui.gizmos.gaze is not None  # krang has a gaze site, wip7 has none
        panel = wait_for(lambda: (p := ui.ui.panels[client_id]) is not old_panel and p, 10)
        assert panel.robot_dropdown.value == "krang"
        assert panel.scenario_dropdown.value == "cup-tray"
        assert not panel.robot_dropdown.disabled  # still the operator
        # the scenario dropdown reloads the same robot with another scenario
        wire.set_gui_value(panel.scenario_dropdown._impl.uuid, "push")
        assert wait_for(lambda: ui.ui.scene_version == 2 and sim_loop.scenario.name == "push", 30)
        assert sim_loop.snapshot().rejected_commands == 0, sim_loop.snapshot().last_rejection
    finally:
        wire.close()


def test_a_busy_ui_port_is_reported_or_refused(sim_loop, tmp_path):
    from web.ui import UiPortBusyError, start_ui

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(UiPortBusyError, match=str(port)):
            start_ui(sim_loop, "127.0.0.1", port, presets_dir=tmp_path, strict_port=True)
        handle = start_ui(sim_loop, "127.0.0.1", port, presets_dir=tmp_path)
        try:
            assert handle.moved and handle.port != port
            assert handle.url == f"http://127.0.0.1:{handle.port}"
        finally:
            handle.stop()
    free = free_port()
    handle = start_ui(sim_loop, "127.0.0.1", free, presets_dir=tmp_path, strict_port=True)
    try:
        assert not handle.moved and handle.url.endswith(f":{free}")
    finally:
        handle.stop()
