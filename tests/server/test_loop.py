"""SimLoop with a real MuJoCo sim: commands change what they should, bad ones are counted."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from serverkit import HoldPostureController, hold_factory, wait_for

from server import commands as cmds
from server.loop import SimLoop, Snapshot, rpy_to_matrix

pytestmark = pytest.mark.e2e


def paused_at(loop: SimLoop, t_s: float, after_seq: int = -1) -> Snapshot:
    """The first snapshot newer than after_seq that is paused at t_s."""
    return wait_for(
        lambda: (
            (s := loop.snapshot()).seq > after_seq and s.paused and abs(s.t_s - t_s) < 1e-6 and s
        )
    )


def test_time_advances_and_subscribers_get_snapshots(loop):
    seen: list[Snapshot] = []
    event = threading.Event()

    def on_snapshot(snap: Snapshot) -> None:
        seen.append(snap)
        if len(seen) >= 5:
            event.set()

    unsubscribe = loop.subscribe(on_snapshot)
    assert event.wait(5), "no snapshots published"
    unsubscribe()
    assert seen[-1].t_s > seen[0].t_s
    assert [s.seq for s in seen] == sorted(s.seq for s in seen)
    snap = loop.snapshot()
    assert snap.qpos.shape == (loop.robot.mj_model.nq,)
    assert not snap.qpos.flags.writeable  # shared with every reader: read-only
    assert snap.tick_us_p50 > 0 and snap.diagnostics["qp_status"] == "ok"
    assert snap.to_dict()["qpos"] == snap.qpos.tolist()


def test_pause_resume_step_reset(loop):
    loop.submit(cmds.Pause())
    snap = wait_for(lambda: (s := loop.snapshot()).paused and s)
    t_paused = snap.t_s
    time.sleep(0.05)
    assert loop.snapshot().t_s == pytest.approx(t_paused)  # paused: sim time stands still
    loop.submit(cmds.Step(n=25))
    paused_at(loop, t_paused + 0.025, snap.seq)
    loop.submit(cmds.Resume())
    wait_for(lambda: not loop.snapshot().paused and loop.snapshot().t_s > t_paused + 0.1)
    controller = loop._main.controller
    resets = controller.resets
    seq = loop.snapshot().seq
    loop.submit(cmds.Pause())
    loop.submit(cmds.Reset())
    paused_at(loop, 0.0, seq)
    assert controller.resets == resets + 1
    assert np.allclose(loop.snapshot().qpos, loop.robot.initial_qpos())


def test_push_changes_velocity(loop):
    """Same start, same ticks: only the push differs, so the forward velocity differs."""

    def run(push: bool) -> np.ndarray:
        seq = loop.snapshot().seq
        loop.submit(cmds.Pause())
        loop.submit(cmds.Reset())
        if push:
            loop.submit(cmds.Push(body="torso", force=(300.0, 0.0, 0.0), duration_s=0.05))
        loop.submit(cmds.Step(n=50))
        return paused_at(loop, 0.05, seq).qvel.copy()

    still, pushed = run(False), run(True)
    # wip7's qvel = [root_x, root_z, root_pitch, ...]: a forward push on the torso tips the
    # pendulum forward (positive pitch leans forward, docs/architecture.md)
    assert pushed[2] - still[2] > 0.05
    # the push ended: xfrc_applied is cleared again
    seq = loop.snapshot().seq
    loop.submit(cmds.Step(n=100))
    paused_at(loop, 0.15, seq)
    assert not loop._main.backend.data.xfrc_applied.any()


def test_targets_task_and_mpc_params(loop):
    loop.submit(cmds.SetGoal(x=2.0, y=0.5, heading=0.1))
    wait_for(lambda: loop.snapshot().targets["goal"] == {"x": 2.0, "y": 0.5, "heading": 0.1})
    assert loop.snapshot().targets["drive"] is None
    loop.submit(cmds.SetDrive(v=0.4, omega=-0.3))
    wait_for(lambda: loop.snapshot().targets["drive"] == {"v": 0.4, "omega": -0.3})
    loop.submit(cmds.SetEeTarget(name="ee", position=(0.3, 0.0, 1.2), rpy=(0.0, 0.2, 0.0)))
    ee = wait_for(lambda: loop.snapshot().targets["ee"].get("ee"))
    assert np.allclose(ee["rotation"], rpy_to_matrix((0.0, 0.2, 0.0)))
    loop.submit(cmds.SetTask(name="posture", kp=50.0, enabled=False))
    wait_for(lambda: loop.snapshot().task_params["posture"]["kp"] == 50.0)
    posture = loop.snapshot().task_params["posture"]
    assert posture == {"weight": 1.0, "kp": 50.0, "kv": 20.0, "enabled": False}
    loop.submit(cmds.SetMpc(horizon_steps=20, weights={"w_theta": 3.0, "Q": [1.0, 2.0]}))
    wait_for(lambda: loop.snapshot().mpc_params["horizon_steps"] == 20)
    assert loop.snapshot().mpc_params["w_theta"] == 3.0
    assert loop.snapshot().mpc_params["Q"] == [1.0, 2.0]
    loop.submit(cmds.SetMpc(weights={"R": 0.5}))  # a scalar sets every entry of a diagonal
    wait_for(lambda: loop.snapshot().mpc_params["R"] == [0.5])
    assert loop.snapshot().rejected_commands == 0


@pytest.mark.parametrize(
    ("cmd", "reason"),
    [
        (cmds.SetTask(name="no_such_task", weight=1.0), "unknown task"),
        (cmds.SetEeTarget(name="left", position=(0.0, 0.0, 1.0)), "unknown end-effector"),
        (cmds.Push(body="nobody", force=(1.0, 0.0, 0.0), duration_s=0.1), "no body"),
        (cmds.SetMpc(weights={"w_nope": 1.0}), "unknown MPC parameter"),
        (cmds.SetMpc(weights={"Q": [1.0, 2.0, 3.0]}), "shape [3] != [2]"),
        (cmds.SetMpc(weights={"w_x": [1.0]}), "is a scalar"),
        # the model refuses dt too; model_construct skips it to reach the loop's own check
        (cmds.SetMpc.model_construct(weights={"dt": 0.02}), "dt is fixed"),
        (cmds.Seek(t_s=1.0), "not supported"),
        ("not a command", "not a server.commands command"),
    ],
)
def test_bad_commands_are_rejected_counted_and_the_loop_goes_on(loop, cmd, reason):
    before = loop.snapshot()
    loop.submit(cmd)
    snap = wait_for(lambda: (s := loop.snapshot()).rejected_commands == 1 and s)
    assert reason in snap.last_rejection
    wait_for(lambda: loop.snapshot().tick_count > snap.tick_count)
    assert loop.snapshot().task_params == before.task_params


def test_controller_switch_and_compare_ghost(robot):
    made: list[str] = []

    def factory(robot_, kind):
        made.append(kind)
        return hold_factory(robot_, kind)

    loop = SimLoop(robot, factory)
    loop.start()
    try:
        loop.submit(cmds.SetTask(name="posture", kp=77.0))
        loop.submit(cmds.SetController(kind="decoupled"))
        snap = wait_for(lambda: (s := loop.snapshot()).controller_kind == "decoupled" and s)
        assert snap.task_params["posture"]["kp"] == 77.0  # tuned values carried over
        loop.submit(cmds.SetCompare(enabled=True))
        snap = wait_for(lambda: (s := loop.snapshot()).ghost_qpos is not None and s)
        assert snap.compare and snap.ghost_qpos.shape == snap.qpos.shape
        loop.submit(cmds.SetCompare(enabled=False))
        wait_for(lambda: loop.snapshot().ghost_qpos is None)
        assert made == ["hierarchical", "decoupled", "decoupled"]
    finally:
        loop.stop()


def test_missing_controller_is_a_rejection_not_a_crash(robot):
    def factory(robot_, kind):
        if kind == "decoupled":
            from server.loop import ControllerUnavailableError

            raise ControllerUnavailableError(kind, "not built")
        return HoldPostureController(robot_)

    loop = SimLoop(robot, factory)
    loop.start()
    try:
        loop.submit(cmds.SetCompare(enabled=True))
        snap = wait_for(lambda: (s := loop.snapshot()).rejected_commands == 1 and s)
        assert "not built" in snap.last_rejection and snap.ghost_qpos is None
    finally:
        loop.stop()


def test_robot_without_wheel_torque_is_detected_fallen(loop):
    """The test controller leaves the wheels unactuated: the pendulum falls within seconds."""
    seq = loop.snapshot().seq
    loop.submit(cmds.Pause())
    loop.submit(cmds.Reset())
    loop.submit(cmds.Step(n=4000))
    snap = paused_at(loop, 4.0, seq)
    assert snap.fallen
    loop.submit(cmds.Reset())
    wait_for(lambda: not loop.snapshot().fallen and loop.snapshot().t_s == 0.0)


def test_speed_factor(loop):
    loop.submit(cmds.SetSpeed(factor=2.5))
    wait_for(lambda: loop.snapshot().speed == 2.5)
    assert loop.speed == 2.5
    t0 = loop.snapshot().t_s
    wait_for(lambda: loop.snapshot().t_s > t0 + 0.2)


def test_submit_from_many_threads_never_blocks(loop):
    def spam():
        for i in range(200):
            loop.submit(cmds.SetDrive(v=0.001 * (i % 100), omega=0.0))

    threads = [threading.Thread(target=spam) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5)
    wait_for(lambda: loop.snapshot().accepted_commands == 800)
    assert loop.snapshot().rejected_commands == 0


def test_the_real_hierarchical_controller_in_the_loop():
    """The product's factory and controller on Krang's cup-tray scenario: it balances."""
    from robots import load_robot
    from server.loop import make_controller
    from server.scenarios import load_scenario

    scenario = load_scenario("krang", "cup-tray")
    krang = load_robot("krang", tray=scenario.tray, cup=scenario.cup)
    loop = SimLoop(krang, make_controller, scenario=scenario)
    loop.start()
    try:
        snap = wait_for(lambda: (s := loop.snapshot()).t_s > 0.5 and s, timeout_s=30)
        assert not snap.fallen and snap.diagnostics.get("controller_error") is None
        assert snap.targets["goal"]["x"] == scenario.goal.x_m
        name = next(iter(snap.task_params))
        loop.submit(cmds.SetTask(name=name, weight=snap.task_params[name]["weight"] + 1.0))
        wait_for(
            lambda: (
                loop.snapshot().task_params[name]["weight"]
                == snap.task_params[name]["weight"] + 1.0
            )
        )
        assert loop.snapshot().rejected_commands == 0
    finally:
        loop.stop()


def test_a_raising_controller_gets_zero_torque_and_the_loop_goes_on(robot):
    class Broken(HoldPostureController):
        def step(self, state, targets):
            raise RuntimeError("boom")

    loop = SimLoop(robot, lambda robot_, kind: Broken(robot_))
    loop.start()
    try:
        snap = wait_for(lambda: (s := loop.snapshot()).tick_count > 20 and s)
        assert "RuntimeError: boom" in snap.diagnostics["controller_error"]
        assert not loop._main.backend.data.ctrl.any()
        wait_for(lambda: loop.snapshot().tick_count > snap.tick_count)
    finally:
        loop.stop()


# --- views for the UI, teleop timeout, scenario switch (issue 5) ---------------------------
def test_snapshot_views_of_the_real_controller_on_wip7():
    """The product's controller on wip7's goal scenario: plan and MPC paths, x vs plan, torques
    and their limits, CoM — and the path arrays are shared until a new plan / MPC result."""
    from robots import load_robot
    from server.loop import MAX_PATH_POINTS, make_controller
    from server.scenarios import load_scenario

    scenario = load_scenario("wip7", "goal")
    wip7 = load_robot("wip7", tray=scenario.tray, cup=scenario.cup)
    loop = SimLoop(wip7, make_controller, scenario=scenario)
    loop.submit(cmds.Pause())
    loop.submit(cmds.Step(n=105))
    loop.start()
    try:
        snap = paused_at(loop, 0.105)
        plan = snap.plan_xy
        assert plan is not None and plan.shape[1] == 2 and 2 <= len(plan) <= MAX_PATH_POINTS + 1
        assert not plan.flags.writeable
        assert np.all(plan[:, 1] == 0.0)  # planar: y = 0
        assert plan[-1, 0] == pytest.approx(scenario.goal.x_m, abs=0.05)  # the plan ends at goal
        mpc = snap.mpc_pred_xy
        assert mpc is not None and mpc.shape == (
            loop._main.controller.mpc_params.horizon_steps + 1,
            2,
        )
        np.testing.assert_allclose(mpc[:, 0], loop._main.controller.last_mpc.X_pred[:, 2])
        assert snap.x_m is not None and snap.x_plan_m is not None
        assert snap.x_m == pytest.approx(snap.x_plan_m, abs=0.05)  # 0.1 s in: on the plan
        assert snap.tau_nm.shape == snap.tau_limit_nm.shape == (wip7.mj_model.nu,)
        assert np.all(np.abs(snap.tau_nm) <= snap.tau_limit_nm)
        assert snap.com_world_m.shape == (3,) and snap.com_world_m[2] > wip7.wheel_radius_m
        assert snap.cup_on_tray is None  # no cup in this scene
        # one more tick without a new MPC result: the same arrays (no rebuild)
        loop.submit(cmds.Step(n=1))
        again = paused_at(loop, 0.106, snap.seq)
        assert again.plan_xy is snap.plan_xy
        json_state = again.to_dict()
        assert isinstance(json_state["plan_xy"], list)
        assert len(json_state["tau_nm"]) == wip7.mj_model.nu
        assert json_state["plan_xy"][0] == list(plan[0])
    finally:
        loop.stop()


def test_a_drive_not_refreshed_brakes_to_a_stop(robot, tmp_path):
    from server.recording import Recorder, read_recording

    rec = Recorder(tmp_path / "drive.mcap", {"robot": "wip7"})
    loop = SimLoop(robot, hold_factory, recorder=rec, drive_timeout_s=0.2)
    loop.start()
    try:
        loop.submit(cmds.SetDrive(v=0.3, omega=0.1))
        wait_for(lambda: loop.snapshot().targets["drive"] == {"v": 0.3, "omega": 0.1})
        snap = wait_for(lambda: (s := loop.snapshot()).drive_timeouts == 1 and s)
        assert snap.targets["drive"] == {"v": 0.0, "omega": 0.0}  # balanced stop, not "none"
        assert snap.drive_timeout_s == 0.2
        # refreshed faster than the timeout: it holds
        deadline = time.monotonic() + 0.6
        while time.monotonic() < deadline:
            loop.submit(cmds.SetDrive(v=0.2, omega=0.0))
            time.sleep(0.05)
            assert loop.snapshot().drive_timeouts == 1
        # a zero drive is the safe state: it never expires
        loop.submit(cmds.SetDrive(v=0.0, omega=0.0))
        time.sleep(0.4)
        assert loop.snapshot().drive_timeouts == 1
    finally:
        loop.stop()
        rec.close()
    expired = [
        m[2]["command"]
        for m in read_recording(rec.path)
        if m[0] == "/commands" and m[2]["command"].get("source") == "drive_timeout"
    ]
    assert expired == [{"type": "set_drive", "v": 0.0, "omega": 0.0, "source": "drive_timeout"}]


def test_load_scenario_rebuilds_robot_backend_controller_and_rotates_the_recording(robot, tmp_path):
    from server.recording import Recorder, read_recording

    made: list[tuple[str, str]] = []

    def factory(robot_, kind):
        made.append((robot_.name, kind))
        return hold_factory(robot_, kind)

    first = Recorder.open_session(
        "wip7", None, tmp_path, tray=robot.scene.tray, cup=robot.scene.cup
    )
    loop = SimLoop(robot, factory, recorder=first)
    loop.start()
    try:
        loop.submit(cmds.LoadScenario(robot="wip7", scenario="nope"))
        snap = wait_for(lambda: (s := loop.snapshot()).rejected_commands == 1 and s)
        assert "unknown scenario 'nope'" in snap.last_rejection
        loop.submit(cmds.LoadScenario(robot="r2d2", scenario=None))
        snap = wait_for(lambda: (s := loop.snapshot()).rejected_commands == 2 and s)
        assert "unknown robot 'r2d2'" in snap.last_rejection and snap.scene_version == 0
        loop.submit(cmds.SetCompare(enabled=True))
        loop.submit(cmds.LoadScenario(robot="krang", scenario="cup-tray"))
        snap = wait_for(lambda: (s := loop.snapshot()).scene_version == 1 and s, timeout_s=30)
        assert loop.robot.name == snap.robot == "krang" and snap.scenario == "cup-tray"
        krang_nq = loop.robot.mj_model.nq
        assert snap.qpos.shape == (krang_nq,) and loop.robot.scene.cup
        assert snap.targets["goal"]["x"] == loop.scenario.goal.x_m
        assert snap.ghost_qpos is not None and snap.ghost_qpos.shape == snap.qpos.shape
        assert snap.cup_on_tray is True
        wait_for(lambda: loop.snapshot().t_s > 0.05)  # the new sim runs
        assert loop.recorder is not first and loop.recorder.path != first.path
        loop.submit(cmds.LoadScenario(robot="wip7"))  # a free session: hold position
        snap = wait_for(lambda: (s := loop.snapshot()).scene_version == 2 and s, timeout_s=30)
        assert snap.scenario is None and snap.targets["drive"] == {"v": 0.0, "omega": 0.0}
        assert snap.rejected_commands == 2
    finally:
        loop.stop()
    # main + ghost (compare stays on across the switches)
    assert [name for name, _ in made] == ["wip7", "wip7", "krang", "krang", "wip7", "wip7"]
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 3
    metas = [next(m[2] for m in read_recording(f) if m[0] == "/meta") for f in files]
    assert [(m["robot"], m["scenario"]) for m in metas] == [
        ("wip7", None),
        ("krang", "cup-tray"),
        ("wip7", None),
    ]
    krang_states = [m[2] for m in read_recording(files[1]) if m[0] == "/state"]
    assert krang_states and len(krang_states[0]["qpos"]) == krang_nq
