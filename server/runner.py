"""`wheelie run`: a scenario headless, MuJoCo at 1 kHz with the controller in the loop.

Writes DIR/metrics.json (keys fixed by the controller issue), DIR/run.mcap (recording) and
DIR/plots/*.png (Fig. 3a-like references vs states and torques; Fig. 3b-like strobe).
Exit status 0 when the scenario's success criteria hold, 1 when not, 2 on bad usage.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import mujoco
import numpy as np

from controllers.errors import ModelError
from controllers.interface import Controller, Goal, Targets
from robots import Robot, RobotError, list_robots, load_robot
from server.backends import SimBackend, SimDivergedError
from server.loop import ControllerUnavailableError, FallDetector, jsonable, make_controller
from server.monitors import CupWatch, cup_in_tray_m
from server.recording import record_rate_hz
from server.scenarios import Push, Scenario, ScenarioError, load_scenario

FALL_THETA_RAD = 1.0
GOAL_TOL_M = 0.05
GOAL_SPEED_TOL_MPS = 0.05
RECORD_EVERY = 10  # ticks: 100 Hz metrics sampling and diagnostics / views recording
RUN_RECORD_RATE_HZ = 100.0  # --record-rate 1000 for the control rate: docs/recordings.md


def add_arguments(parser) -> None:
    parser.add_argument("--robot", required=True, help=f"one of: {', '.join(list_robots())}")
    parser.add_argument("--scenario", required=True)
    parser.add_argument(
        "--controller", default="hierarchical", choices=["hierarchical", "decoupled"]
    )
    parser.add_argument("--duration", type=float, default=None, help="override [s]")
    parser.add_argument("--out", default=None, help="output folder (default runs/<...>)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--record-rate",
        type=record_rate_hz,
        default=RUN_RECORD_RATE_HZ,
        metavar="HZ",
        help="state channels of run.mcap per second of sim time, at most the 1 kHz control "
        f"rate (default {RUN_RECORD_RATE_HZ:g}; docs/recordings.md has the sizes)",
    )


@dataclass
class ScenarioRig:
    """What a scenario run is made of: the scenario, its robot scene, the MuJoCo backend, the
    controller (not reset yet: callers reset it where their timing or hooks need it), targets."""

    scenario: Scenario
    robot: Robot
    backend: SimBackend
    controller: Controller
    targets: Targets


def prepare_scenario(
    robot_name: str, scenario_name: str, controller: str = "hierarchical"
) -> ScenarioRig:
    scenario = load_scenario(robot_name, scenario_name)
    robot = load_robot(robot_name, tray=scenario.tray, cup=scenario.cup)
    ctrl = make_controller(robot, controller)
    scenario.apply_tasks(ctrl)
    return ScenarioRig(scenario, robot, SimBackend(robot), ctrl, Targets(goal=scenario.goal))


def main(args) -> int:
    try:
        metrics = run_scenario(
            args.robot,
            args.scenario,
            args.controller,
            args.duration,
            args.out,
            progress=None if args.no_progress else _bar(),
            record_rate_hz=args.record_rate,
        )
    except (RobotError, ScenarioError, ControllerUnavailableError, ModelError, ValueError) as exc:
        print(f"wheelie run: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(metrics, indent=2))
    print(f"output: {metrics['out_dir']}", file=sys.stderr)
    return 0 if metrics["success"] else 1


def _bar():
    from tqdm import tqdm

    bar = tqdm(total=1000, unit="‰", file=sys.stderr, leave=False)

    def update(fraction: float) -> None:
        bar.n = int(1000 * fraction)
        bar.refresh()

    return update


def run_scenario(
    robot_name: str,
    scenario_name: str,
    controller: str = "hierarchical",
    duration_s: float | None = None,
    out_dir: str | Path | None = None,
    progress: Callable[[float], None] | None = None,
    record_rate_hz: float = RUN_RECORD_RATE_HZ,
) -> dict:
    """Run one scenario; returns the metrics (also written to out_dir/metrics.json and, as the
    `wheelie.metrics` metadata, to the recording)."""
    rig = prepare_scenario(robot_name, scenario_name, controller)
    scenario, robot, backend, ctrl = rig.scenario, rig.robot, rig.backend, rig.controller
    out = (
        Path(out_dir)
        if out_dir
        else Path("runs")
        / (f"{time.strftime('%Y%m%d-%H%M%S')}-{robot_name}-{scenario_name}-{controller}")
    )
    out.mkdir(parents=True, exist_ok=True)
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    monitor = RunMonitor(robot, scenario, backend)
    from server import commands as cmds
    from server.recording import ControllerViews, Recorder, controller_parameters, targets_summary

    meta = {"robot": robot_name, "scenario": scenario_name, "controller": controller}
    with Recorder(out / "run.mcap", meta, robot=robot, rate_hz=record_rate_hz) as rec:
        goal = scenario.goal
        set_goal = cmds.SetGoal(x=goal.x_m, y=goal.y_m, heading=goal.heading_rad)
        rec.record_command(0.0, cmds.command_to_dict(set_goal), None)  # the name live uses
        rec.record_parameters(controller_parameters(ctrl))
        views = ControllerViews()

        def record_tick(output) -> None:  # every tick: the recorder keeps its rate's share
            rec.record_state(backend.t_s, backend.data.qpos, backend.data.qvel, output.tau)

        def record(output) -> None:
            rec.record_diagnostics(backend.t_s, jsonable(output.diagnostics))
            if views.due(backend.t_s):  # at the MPC path's 10 Hz: each update costs ~50 µs
                views.update(ctrl)
                summary = targets_summary(rig.targets)
                rec.record_views(backend.t_s, summary, views.plan_xy, views.mpc_pred_xy)

        wall = _run_loop(
            rig, monitor, duration, on_sample=record, progress=progress, on_tick=record_tick
        )
        metrics = monitor.metrics(controller, wall)
        metrics["success"] = success(metrics, scenario.success)
        rec.record_metrics(metrics)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    from server.plots import write_plots

    write_plots(out / "plots", monitor, robot, ctrl)
    return {**metrics, "out_dir": str(out)}


def _run_loop(
    rig: ScenarioRig,
    monitor: RunMonitor,
    duration_s: float,
    on_sample: Callable[[object], None] | None = None,
    progress: Callable[[float], None] | None = None,
    on_tick: Callable[[object], None] | None = None,
) -> float:
    """Reset the controller and step the closed loop for duration_s (or until a fall); every
    RECORD_EVERY ticks the monitor observes and `on_sample(output)` runs, every tick
    `on_tick(output)` (the recording's state). Returns wall time [s]."""
    backend, ctrl, scenario, targets = rig.backend, rig.controller, rig.scenario, rig.targets
    wall0 = time.perf_counter()
    ctrl.reset(backend.read(), targets)
    n_ticks = int(round(duration_s / backend.dt_s))
    for i in range(n_ticks):
        _apply_pushes(backend, scenario, backend.t_s)
        state = backend.read()
        t_tick = time.perf_counter()
        output = ctrl.step(state, targets)
        monitor.tick_us.append(1e6 * (time.perf_counter() - t_tick))
        backend.write(output.tau)
        try:
            backend.step()
        except SimDivergedError:
            monitor.fell = True
            break
        if on_tick is not None:
            on_tick(output)
        if i % RECORD_EVERY == 0:  # metrics at 100 Hz: per-tick checks cost as much as
            monitor.observe(ctrl, output)  # the controller itself
            if on_sample is not None:
                on_sample(output)
        if progress is not None and i % 100 == 0:
            progress(i / n_ticks)
        if monitor.fell:
            break
    return time.perf_counter() - wall0


@dataclass(frozen=True)
class Overrides:
    """Changes to one scenario run (`simulate`), e.g. a stress trial's (server/stress.py).

    pushes replaces the scenario's pushes when not None; sliding_friction sets column 0 of
    `geom_friction` of every geom of each named body; body_mass_kg sets each named body's mass,
    its inertia scaled by the same factor (a body's shape, so its inertia ellipsoid, is kept).
    tasks: task name -> {weight, kp, kv, enabled} over the scenario's task settings (as the API's
    SetTask edits them); mpc: `controller.mpc_params` attribute -> value (a scalar fills an array
    attribute, a tuple replaces it whole, as the API's SetMpc); goal replaces the scenario's goal
    (the plan's and the metrics' alike). A sweep point's (server/sweep.py)."""

    pushes: tuple[Push, ...] | None = None
    sliding_friction: dict[str, float] = field(default_factory=dict)
    body_mass_kg: dict[str, float] = field(default_factory=dict)
    tasks: dict[str, dict[str, float | bool]] = field(default_factory=dict)
    mpc: dict[str, float | int | tuple[float, ...]] = field(default_factory=dict)
    goal: Goal | None = None


def apply_overrides(rig: ScenarioRig, overrides: Overrides) -> ScenarioRig:
    """The rig with the overrides applied to its scenario and MjModel (each `prepare_scenario`
    loads its own MjModel), its MjData back at the initial keyframe."""
    m = rig.backend.model
    for body, mu in overrides.sliding_friction.items():
        m.geom_friction[m.geom_bodyid == _body_id(m, body), 0] = mu
    for body, mass_kg in overrides.body_mass_kg.items():
        bid = _body_id(m, body)
        m.body_inertia[bid] *= mass_kg / m.body_mass[bid]
        m.body_mass[bid] = mass_kg
    if overrides.body_mass_kg:
        mujoco.mj_setConst(m, rig.backend.data)  # subtree masses, constraint inverse weights
    rig.backend.reset()
    _override_tasks(rig.controller, overrides.tasks)
    _override_mpc(rig.controller, overrides.mpc)
    if overrides.goal is not None:  # the plan (targets) and the metrics (scenario) see one goal
        goal = replace(overrides.goal)
        rig = replace(rig, scenario=replace(rig.scenario, goal=goal), targets=Targets(goal=goal))
    if overrides.pushes is None:
        return rig
    return replace(rig, scenario=replace(rig.scenario, pushes=tuple(overrides.pushes)))


def _override_tasks(ctrl, tasks: dict[str, dict[str, float | bool]]) -> None:
    """New TaskParams objects (the QP rederives its gains when they differ by value)."""
    params = getattr(ctrl, "task_params", {})
    for name, values in tasks.items():
        if name not in params:
            raise ValueError(f"no task {name!r}; tasks: {', '.join(params)}")
        params[name] = replace(params[name], **values)


def _override_mpc(ctrl, values: dict[str, float | int | tuple[float, ...]]) -> None:
    """Attributes of `ctrl.mpc_params` in the type and shape of the current ones."""
    if not values:
        return
    mpc = getattr(ctrl, "mpc_params", None)
    if mpc is None:
        raise ValueError(f"the {type(ctrl).__name__} has no MPC parameters")
    for name, value in values.items():
        if name.startswith("_") or not hasattr(mpc, name):
            raise ValueError(f"no MPC parameter {name!r}")
        current = getattr(mpc, name)
        new: np.ndarray | int | float
        if isinstance(current, np.ndarray):
            arr = np.asarray(value, dtype=float)
            new = np.full(current.shape, float(arr)) if arr.ndim == 0 else arr
            if new.shape != current.shape:
                raise ValueError(f"MPC {name}: shape {new.shape} != {current.shape}")
        elif isinstance(value, tuple):  # (as int() or float() of one would)
            raise TypeError(f"MPC {name} is a scalar, not the tuple {value!r}")
        else:
            new = int(value) if isinstance(current, int) else float(value)
        setattr(mpc, name, new)


def simulate(
    robot_name: str,
    scenario_name: str,
    controller: str = "hierarchical",
    overrides: Overrides | None = None,
    duration_s: float | None = None,
    mpc_thread: bool = True,
) -> dict:
    """One headless run as `wheelie run` makes it, without recording or plots: the metrics
    (`success` per the scenario's criteria). duration_s overrides the scenario's. mpc_thread
    False: the MPC's stages run inline in the ticks, not on a worker thread (the same plans at
    the same ticks, bit for bit: server/mpc_thread.py), for callers that give each run one core
    (a sweep's worker per core, where the thread would only take a core from another run)."""
    rig = prepare_scenario(robot_name, scenario_name, controller)
    if not mpc_thread and hasattr(rig.controller, "stage_runner"):
        from controllers.ddp import InlineStages

        rig.controller.stage_runner = InlineStages()  # the controller's own default
    if overrides is not None:
        rig = apply_overrides(rig, overrides)
    duration = rig.scenario.duration_s if duration_s is None else float(duration_s)
    monitor = RunMonitor(rig.robot, rig.scenario, rig.backend)
    wall = _run_loop(rig, monitor, duration)
    metrics = monitor.metrics(controller, wall)
    metrics["success"] = success(metrics, rig.scenario.success)
    return metrics


def _apply_pushes(backend: SimBackend, scenario: Scenario, t_s: float) -> None:
    for push in scenario.pushes:
        active = push.t_s <= t_s < push.t_s + push.duration_s
        backend.apply_force(push.body, np.array(push.force_n) if active else np.zeros(3))


def success(metrics: dict, criteria: dict) -> bool:
    """Each criterion `<key>_max` bounds a metric; a plain `<key>` must equal it."""
    for key, bound in criteria.items():
        name = key[:-4] if key.endswith("_max") else key
        value = metrics.get(name)
        if key.endswith("_max"):
            if value is None or not value <= bound:
                return False
        elif value != bound:
            return False
    return True


class RunMonitor:
    """Collects what the metrics and plots need, tick by tick (MuJoCo's ground truth)."""

    def __init__(self, robot, scenario: Scenario, backend: SimBackend):
        self.robot, self.scenario, self.backend = robot, scenario, backend
        m, d = backend.model, backend.data
        self.m, self.d = m, d
        self.site_ids = {
            k: _id(m, mujoco.mjtObj.mjOBJ_SITE, s)
            for k, s in robot.frames.get("end_effectors", {}).items()
        }
        self.tray_site = _id(m, mujoco.mjtObj.mjOBJ_SITE, "tray_center")
        self.cup_site = _id(m, mujoco.mjtObj.mjOBJ_SITE, "cup_bottom") if robot.scene.cup else -1
        self.base = _id(m, mujoco.mjtObj.mjOBJ_BODY, robot.frames["base_body"])
        self.robot_bodies = _robot_body_ids(robot)
        order = sorted(self.robot_bodies)
        # Tree edges (child, parent) as indices into the sampled body positions (Fig. 3b).
        self.body_edges = [
            (order.index(b), order.index(int(m.body_parentid[b])))
            for b in order
            if int(m.body_parentid[b]) in self.robot_bodies
        ]
        self._fall = FallDetector(robot)
        self.psi0 = self._heading()
        self.ee0 = {k: self._ee_in_heading(i) for k, i in self.site_ids.items()}
        self.cup = CupWatch(m)
        self.cup0 = cup_in_tray_m(d, self.tray_site, self.cup_site) if self.cup.active else None
        self.tick_us: list[float] = []
        self.mpc_ms: list[float] = []
        self._last_mpc_t = None
        self.qp_failures = 0
        self.fell = False
        self.ee_pos_err_max = 0.0
        self.ee_ori_err_max = 0.0
        self.tray_tilt_max = 0.0
        self.cup_slip_max = 0.0
        self.theta_err_sq: list[float] = []
        self.series: dict[str, list] = {
            k: []
            for k in (
                "t",
                "theta",
                "theta_dot",
                "x",
                "x_dot",
                "theta_plan",
                "theta_dot_plan",
                "x_plan",
                "x_dot_plan",
                "tau",
                "xpos",
                "com",
                "tray",
            )
        }
        self.err_series: list[tuple[float, float, float]] = []  # (t, goal error, |speed|)

    # --- geometry ------------------------------------------------------------------------
    def _heading(self) -> float:
        R = self.d.xmat[self.base].reshape(3, 3)
        return math.atan2(-R[0, 1], R[1, 1])

    def _axle(self) -> np.ndarray:
        return self.d.xpos[self.base].copy()

    def _heading_rot(self) -> np.ndarray:
        c, s = math.cos(self._heading()), math.sin(self._heading())
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def _ee_in_heading(self, site: int) -> tuple[np.ndarray, np.ndarray]:
        Rh = self._heading_rot()
        pos = Rh.T @ (self.d.site_xpos[site] - self._axle())
        return pos, Rh.T @ self.d.site_xmat[site].reshape(3, 3)

    def _touches_floor(self) -> bool:
        """A robot body other than a wheel on the floor (`FallDetector.touches_world`)."""
        return self._fall.touches_world(self.d)

    # --- per tick ------------------------------------------------------------------------
    def observe(self, ctrl, output) -> None:
        diag = output.diagnostics
        t_mpc = getattr(ctrl, "t_last_mpc", None)
        if diag.get("mpc_solve_ms") is not None and t_mpc != self._last_mpc_t:
            self.mpc_ms.append(diag["mpc_solve_ms"])  # once per MPC solve, not per tick
            self._last_mpc_t = t_mpc
        self.qp_failures = int(diag.get("qp_failures", self.qp_failures))
        theta = float(diag.get("theta", ctrl.data.theta))
        if "theta_ref" in diag:
            self.theta_err_sq.append((theta - float(diag["theta_ref"])) ** 2)
        if abs(theta) > FALL_THETA_RAD or self._touches_floor():
            self.fell = True
        for key, site in self.site_ids.items():
            pos, rot = self._ee_in_heading(site)
            pos0, rot0 = self.ee0[key]
            self.ee_pos_err_max = max(self.ee_pos_err_max, float(np.linalg.norm(pos - pos0)))
            self.ee_ori_err_max = max(self.ee_ori_err_max, _angle(rot0.T @ rot))
        if self.tray_site >= 0:
            z = self.d.site_xmat[self.tray_site].reshape(3, 3)[:, 2]
            self.tray_tilt_max = max(self.tray_tilt_max, math.acos(min(1.0, max(-1.0, z[2]))))
        if self.cup0 is not None:
            self._observe_cup(self.cup0)
        x, y = self._axle()[:2]
        goal = self.scenario.goal
        self.err_series.append(
            (self.backend.t_s, math.hypot(x - goal.x_m, y - goal.y_m), abs(ctrl.data.qd_min[0]))
        )
        self._sample(ctrl, output)

    def _observe_cup(self, cup0: np.ndarray) -> None:
        rel = cup_in_tray_m(self.d, self.tray_site, self.cup_site)
        self.cup_slip_max = max(self.cup_slip_max, float(np.linalg.norm(rel[:2] - cup0[:2])))
        self.cup.observe(self.d)

    def _sample(self, ctrl, output) -> None:
        s = self.series
        wipm_x = ctrl.wipm_state()
        plan = ctrl.plan_state_at(self.backend.t_s) if hasattr(ctrl, "plan_state_at") else None
        spatial = len(wipm_x) == 8
        idx = (2, 5, 0, 3) if spatial else (0, 1, 2, 3)  # θ, θ̇, x, ẋ
        s["t"].append(self.backend.t_s)
        for key, i in zip(("theta", "theta_dot", "x", "x_dot"), idx, strict=True):
            s[key].append(float(wipm_x[i]))
            s[f"{key}_plan"].append(float(plan[i]) if plan is not None else math.nan)
        s["tau"].append(np.array(output.tau, dtype=float))
        s["xpos"].append(self.d.xpos[sorted(self.robot_bodies)].copy())
        s["com"].append(self.d.subtree_com[self.base].copy())
        s["tray"].append(self.d.site_xpos[self.tray_site].copy() if self.tray_site >= 0 else None)

    # --- results -------------------------------------------------------------------------
    def time_to_goal(self) -> float | None:
        """First time after which |goal error| <= 5 cm and |ẋ| <= 5 cm/s hold to the end."""
        t_hit = None
        for t, err, speed in self.err_series:
            if err <= GOAL_TOL_M and speed <= GOAL_SPEED_TOL_MPS:
                t_hit = t if t_hit is None else t_hit
            else:
                t_hit = None
        return t_hit

    def metrics(self, controller: str, wall_s: float) -> dict:
        sim_t = self.backend.t_s
        goal = self.scenario.goal
        final_err = self.err_series[-1][1] if self.err_series else math.nan
        heading_goal = self.psi0 if goal.heading_rad is None else goal.heading_rad
        heading_err = abs((self._heading() - heading_goal + math.pi) % (2 * math.pi) - math.pi)
        tick = np.array(self.tick_us) if self.tick_us else np.array([math.nan])
        mpc = np.array(self.mpc_ms) if self.mpc_ms else np.array([math.nan])
        return {
            "robot": self.robot.name,
            "scenario": self.scenario.name,
            "controller": controller,
            "sim_time_s": round(sim_t, 6),
            "wall_time_s": round(wall_s, 3),
            "realtime_factor": round(sim_t / wall_s, 3) if wall_s > 0 else None,
            "success": None,
            "fell": self.fell,
            "goal_error_m": _r(final_err),
            "time_to_goal_s": None if self.fell else _r(self.time_to_goal()),
            "heading_error_rad": _r(heading_err),
            "ee_pos_err_max_m": _r(self.ee_pos_err_max),
            "ee_ori_err_max_rad": _r(self.ee_ori_err_max),
            "tray_tilt_max_rad": _r(self.tray_tilt_max),
            "cup_on_tray": self.cup.on_tray,
            "cup_slip_max_m": None if self.cup0 is None else _r(self.cup_slip_max),
            "theta_track_err_rms_rad": _r(math.sqrt(np.mean(self.theta_err_sq)))
            if self.theta_err_sq
            else None,
            "qp_failures": self.qp_failures,
            "ll_tick_us_p50": _r(float(np.percentile(tick, 50)), 1),
            "ll_tick_us_p99": _r(float(np.percentile(tick, 99)), 1),
            "mpc_solve_ms_p50": _r(float(np.percentile(mpc, 50)), 4),
            "mpc_solve_ms_p99": _r(float(np.percentile(mpc, 99)), 4),
        }


def _robot_body_ids(robot) -> set[int]:
    """Bodies of the robot's tree (everything under the base body, the base included)."""
    m = robot.mj_model
    base = _id(m, mujoco.mjtObj.mjOBJ_BODY, robot.frames["base_body"])
    return {b for b in range(m.nbody) if m.body_rootid[b] == m.body_rootid[base]}


def _body_id(m, name: str) -> int:
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
    if bid < 0:
        raise ValueError(f"no body {name!r} in the model")
    return bid


def _id(m, kind, name: str) -> int:
    return mujoco.mj_name2id(m, kind, name) if name else -1


def _angle(R: np.ndarray) -> float:
    return math.acos(min(1.0, max(-1.0, (np.trace(R) - 1.0) / 2.0)))


def _r(value, digits: int = 6):
    if value is None or not math.isfinite(value):
        return None
    return round(float(value), digits)
