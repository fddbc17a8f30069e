"""`wheelie sweep`: many headless runs of one scenario, each with some parameters changed.

A spec (TOML, docs/sweeps.md) names a robot, scenario and controller, the parameters to vary
(`[params]`: task weights/gains/enabled, MPC settings and weights, the push, friction, masses, the
goal), a design (`[design]`: a grid, random or quasi-random (Halton) points) and the metrics to
keep. Each point is one run as `wheelie run` makes it (`server.runner.simulate` with the point's
`server.runner.Overrides`: no recording, no plots).

The engine (`ProcessEngine`, `RayEngine`) runs points in worker processes, or as Ray tasks: a
point that raises, kills its worker or outlives its time limit is recorded as failed and the
sweep goes on. `wheelie stress` (server/stress.py) and `wheelie tune` (server/tune.py) run their
runs through it too.

Each finished point is appended to OUT/points.jsonl and fsynced before the next is recorded, so
a sweep killed even with SIGKILL loses only the points in flight; `--resume` runs only the points
that file lacks. At the end: OUT/results.csv, OUT/results.json (one row per point: parameters,
metrics, wall time, status) and OUT/plots/*.png (success maps over parameter pairs, margin curves).

Exit status 0 when every point ran (whether or not it met the scenario's criteria), 1 when some
point failed (raised, crashed, timed out), 2 on bad usage (the message names the bad key).
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import itertools
import json
import math
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
import tomllib
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from datetime import datetime
from functools import lru_cache
from multiprocessing.connection import wait as wait_any
from pathlib import Path
from typing import Annotated, Any, Literal

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from controllers.interface import Goal
from robots import ROBOTS_DIR, RobotError, list_robots
from server import commands as cmds
from server.loop import ControllerUnavailableError
from server.runner import Overrides, prepare_scenario, simulate, success
from server.scenarios import Push, ScenarioError

MAX_POINTS = 100_000  # a spec's design; the API allows fewer (MAX_API_POINTS)
MAX_API_POINTS = 1_000
MAX_PARAMS = 16
PUSH_T_S = 2.0  # a push parameter on a scenario without a push of its own: when, how long
PUSH_DURATION_S = 0.2
MAX_PUSH_N = 1e5
MAX_FRICTION = 10.0
MAX_MASS_KG = 1e4
MAX_MEAN_SPEED_MPS = 10.0
TIMEOUT_BASE_S, TIMEOUT_PER_SIM_S = 60.0, 10.0  # default point limit: 60 s + 10 × sim time
# every metric `simulate` returns but the three names the spec already fixes
METRICS = (
    "success",
    "fell",
    "goal_error_m",
    "time_to_goal_s",
    "heading_error_rad",
    "ee_pos_err_max_m",
    "ee_ori_err_max_rad",
    "tray_tilt_max_rad",
    "cup_on_tray",
    "cup_slip_max_m",
    "theta_track_err_rms_rad",
    "qp_failures",
    "sim_time_s",
    "wall_time_s",
    "realtime_factor",
    "ll_tick_us_p50",
    "ll_tick_us_p99",
    "mpc_solve_ms_p50",
    "mpc_solve_ms_p99",
)
# metrics that measure the machine, not the run (they differ between two runs of one point)
TIMING_METRICS = frozenset(
    {
        "wall_time_s",
        "realtime_factor",
        "ll_tick_us_p50",
        "ll_tick_us_p99",
        "mpc_solve_ms_p50",
        "mpc_solve_ms_p99",
    }
)
STATUSES = ("ok", "failed", "timeout")  # a point's: ran to its metrics | raised/crashed | killed
POINTS_FILE, SPEC_FILE = "points.jsonl", "sweep.json"


# --- errors (server package: each module its own tree) ----------------------------------------
class SweepError(Exception):
    """Base of the sweep errors."""


class SpecError(SweepError):
    """A spec that cannot be run. `loc`: the path to the bad key ("params", "tasks.x.kp"),
    `key` the same as written in TOML (params."tasks.x.kp"); a dotted string is split."""

    def __init__(self, key: str | tuple, why: str, value: Any = None):
        self.loc = tuple(key) if isinstance(key, tuple) else tuple(key.split("."))
        self.key, self.why, self.value = _toml_key(self.loc), why, value
        super().__init__(f"{self.key}: {why}")


class OutDirError(SweepError):
    """An output folder holding another sweep, or none to resume."""


class EngineUnavailableError(SweepError):
    """Ray asked for but not installed or not reachable."""


# --- the spec's shape (pydantic: strict types, no unknown keys) --------------------------------
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True, frozen=True)


Scalar = bool | int | float | Annotated[str, Field(max_length=64)]
Number = int | float
Name = Annotated[str, Field(pattern=cmds.NAME_PATTERN)]
ParamKey = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.\-]{1,128}$")]


class ParamSpec(_Strict):
    """One varied parameter: `values`, or `low`..`high` (`steps` of them on a grid; `log`:
    spaced or sampled evenly in log)."""

    values: list[Scalar] | None = Field(None, min_length=1, max_length=MAX_POINTS)
    low: Number | None = None
    high: Number | None = None
    steps: int | None = Field(None, ge=2, le=MAX_POINTS)
    log: bool = False

    @model_validator(mode="after")
    def _values_or_range(self) -> ParamSpec:
        low, high = self.low, self.high
        ranged = low is not None or high is not None
        if (self.values is None) == (not ranged):
            raise ValueError("give either `values` or `low` and `high`")
        if ranged and (low is None or high is None):
            raise ValueError("give both `low` and `high`")
        if low is not None and high is not None and not low < high:
            raise ValueError(f"low = {low!r} must be below high = {high!r}")
        if self.values is not None and (self.steps is not None or self.log):
            raise ValueError("`steps` and `log` go with `low`/`high`, not with `values`")
        if self.log and low is not None and not low > 0:  # (log without values: ranged)
            raise ValueError(f"log spacing needs low > 0, not {low!r}")
        return self

    @property
    def bounds(self) -> tuple[Number, Number]:
        """(low, high) of a ranged parameter: one without `values` (the validator sets both)."""
        if self.low is None or self.high is None:
            raise ValueError("a parameter given by `values` has no low..high range")
        return self.low, self.high


class DesignSpec(_Strict):
    """grid: every combination; random: `samples` uniform points; halton: `samples` points of
    a Halton sequence (quasi-random: they fill the box more evenly than random ones)."""

    kind: Literal["grid", "random", "halton"] = "grid"
    samples: int | None = Field(None, ge=1, le=MAX_POINTS)
    seed: int = Field(0, ge=0, le=2**32 - 1)


class BaseSpec(_Strict):
    """What a sweep, a tune and the API's sweep request share."""

    name: Name = "sweep"
    robot: Name
    scenario: Name
    controller: Literal["hierarchical", "decoupled"] = "hierarchical"
    duration_s: float | None = Field(None, gt=0.0, le=3600.0)
    timeout_s: float | None = Field(None, gt=0.0, le=86_400.0)
    metrics: list[Name] | None = Field(None, min_length=1, max_length=len(METRICS))
    # a point's `success`: these criteria (a scenario's [success] format) instead of the scenario's
    criteria: dict[Name, Scalar] | None = Field(None, max_length=len(METRICS))
    fixed: dict[ParamKey, Scalar] = Field(default_factory=dict, max_length=64)
    params: dict[ParamKey, ParamSpec] = Field(min_length=1, max_length=MAX_PARAMS)


class TuneSpec(_Strict):
    """`wheelie tune`'s table (server/tune.py): trials, objective, constraints, where to save."""

    trials: int = Field(ge=1, le=100_000)
    minimize: dict[Name, Number] | None = Field(None, min_length=1, max_length=len(METRICS))
    maximize: dict[Name, Number] | None = Field(None, min_length=1, max_length=len(METRICS))
    require: dict[Name, Scalar] = Field(default_factory=dict, max_length=len(METRICS))
    sampler: Literal["tpe", "random"] = "tpe"
    seed: int = Field(0, ge=0, le=2**32 - 1)
    preset: str | None = Field(None, pattern=r"^[A-Za-z0-9_\-]{1,64}$")

    @model_validator(mode="after")
    def _one_direction(self) -> TuneSpec:
        if (self.minimize is None) == (self.maximize is None):
            raise ValueError("give one of `minimize` or `maximize` (metric = weight)")
        return self


class Spec(BaseSpec):
    """A spec file: a `[design]` for `wheelie sweep`, a `[tune]` table for `wheelie tune`."""

    design: DesignSpec = Field(default_factory=DesignSpec)
    tune: TuneSpec | None = None


def load_spec(path: str | Path) -> Spec:
    """The spec in a TOML file (its name defaults to the file's stem)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise SpecError(str(path), "no such file") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SpecError(str(path), f"not TOML: {exc}") from exc
    raw.setdefault("name", re.sub(r"[^A-Za-z0-9_.\-]", "-", path.stem)[:64] or "sweep")
    return parse_spec(raw, Spec)


def parse_spec(raw: dict, model: type[BaseSpec] = Spec) -> Any:
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        errors = exc.errors()
        first = errors[0]
        why = "; ".join(
            f"{_toml_key(e['loc'])}: {e['msg']} (got {e.get('input')!r:.80})" for e in errors[:5]
        )
        raise SpecError(tuple(str(p) for p in first["loc"]), why, first.get("input")) from exc


def _toml_key(loc: Iterable[Any]) -> str:
    """('params', 'tasks.posture.weight', 'low') -> params."tasks.posture.weight".low"""
    parts = [str(p) for p in loc]
    return ".".join(f'"{p}"' if "." in p else p for p in parts) or "(spec)"


# --- what a parameter key sets ---------------------------------------------------------------
@dataclass(frozen=True)
class SpecContext:
    """What the keys are checked against: the scenario's rig as `prepare_scenario` builds it."""

    robot: str
    scenario: str
    controller: str
    duration_s: float
    task_names: tuple[str, ...]
    mpc_defaults: dict[str, Any]  # name -> int | float | tuple (arrays); {} without an MPC
    bodies: tuple[str, ...]
    tray_body: str | None  # in this scene, else None
    cup_body: str | None
    push: Push  # what push.* parameters change: the scenario's first push, or a 0 N one
    other_pushes: tuple[Push, ...]
    push_axis: tuple[float, float, float]  # the start heading, world frame, unit
    goal: Goal


@lru_cache(maxsize=16)
def spec_context(robot: str, scenario: str, controller: str) -> SpecContext:
    """Loads the robot and builds its controller once per (robot, scenario, controller): no
    thread starts (the MPC worker starts at the first solve), so workers can be forked after."""
    if robot not in list_robots():  # (else the scenario's loader would answer first)
        raise SpecError("robot", f"unknown robot {robot!r}; known: {', '.join(list_robots())}")
    try:
        rig = prepare_scenario(robot, scenario, controller)
    except RobotError as exc:
        raise SpecError("robot", str(exc), robot) from exc
    except ScenarioError as exc:
        raise SpecError("scenario", str(exc), scenario) from exc
    except ControllerUnavailableError as exc:
        raise SpecError("controller", str(exc), controller) from exc
    m, frames, sc = rig.backend.model, rig.robot.frames, rig.scenario
    bodies = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(1, m.nbody))
    first = sc.pushes[0] if sc.pushes else None
    push_body = frames.get("push_body") or frames["base_body"]
    return SpecContext(
        robot=robot,
        scenario=scenario,
        controller=controller,
        duration_s=sc.duration_s,
        task_names=tuple(getattr(rig.controller, "task_params", {})),
        mpc_defaults=_mpc_defaults(getattr(rig.controller, "mpc_params", None)),
        bodies=bodies,
        tray_body=frames.get("tray_body") if frames.get("tray_body") in bodies else None,
        cup_body=frames.get("cup_body") if frames.get("cup_body") in bodies else None,
        push=first or Push(PUSH_T_S, PUSH_DURATION_S, (0.0, 0.0, 0.0), push_body),
        other_pushes=tuple(sc.pushes[1:]),
        push_axis=heading_axis(start_heading_rad(rig.robot)),
        goal=sc.goal,
    )


def _mpc_defaults(mpc: Any) -> dict[str, Any]:
    if mpc is None:
        return {}
    out: dict[str, tuple[float, ...] | int | float] = {}
    for name, value in vars(mpc).items():
        if name.startswith("_") or name in cmds.MPC_FIXED:
            continue
        if isinstance(value, np.ndarray) and value.ndim == 1:
            out[name] = tuple(float(v) for v in value)
        elif isinstance(value, int | float) and not isinstance(value, bool):
            out[name] = value
    return out


def start_heading_rad(robot) -> float:
    """The base's heading at the initial keyframe (as `RunMonitor` measures it)."""
    d = robot.make_mj_data()
    base = mujoco.mj_name2id(robot.mj_model, mujoco.mjtObj.mjOBJ_BODY, robot.frames["base_body"])
    R = d.xmat[base].reshape(3, 3)
    return math.atan2(-R[0, 1], R[1, 1])


def heading_axis(heading_rad: float) -> tuple[float, float, float]:
    return (math.cos(heading_rad), math.sin(heading_rad), 0.0)


@dataclass(frozen=True)
class ParamKind:
    """The values one key takes: `type` float, int, bool or str; numbers within [low, high]
    (`positive`: above low, not at it); strings among `choices`."""

    type: type
    low: float = -math.inf
    high: float = math.inf
    positive: bool = False
    choices: tuple[str, ...] = ()

    def problem(self, value: Any) -> str | None:
        """Why value does not fit (None: it does). No coercion: a bool is no number."""
        if self.type is bool or self.type is str:
            if not isinstance(value, self.type):
                return f"must be a {self.type.__name__}, not {value!r}"
            if self.choices and value not in self.choices:
                return f"{value!r} is not one of: {', '.join(self.choices)}"
            return None
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or (self.type is int and not isinstance(value, int)):
            return f"must be {'an integer' if self.type is int else 'a number'}, not {value!r}"
        if not math.isfinite(value):
            return f"must be finite, not {value!r}"
        if value < self.low or value > self.high or (self.positive and value <= self.low):
            lo = "(" if self.positive else "["
            return f"{value!r} outside {lo}{self.low:g}, {self.high:g}]"
        return None


def param_kind(key: str, ctx: SpecContext) -> ParamKind:
    """The kind of a parameter key, or SpecError saying which keys exist."""
    head, _, rest = key.partition(".")
    kinds = {
        "tasks": _task_kind,
        "mpc": _mpc_kind,
        "push": _push_kind,
        "friction": _friction_kind,
        "mass": _mass_kind,
        "payload": _payload_kind,
        "goal": _goal_kind,
    }
    if head not in kinds:
        raise SpecError(key, f"unknown parameter kind {head!r}; kinds: {', '.join(kinds)}")
    return kinds[head](key, rest, ctx)


def _task_kind(key: str, rest: str, ctx: SpecContext) -> ParamKind:
    task, _, attr = rest.rpartition(".")
    if task not in ctx.task_names:
        raise SpecError(
            key,
            f"no task {task!r} in the {ctx.controller} controller of {ctx.robot}; "
            f"tasks: {', '.join(ctx.task_names)}",
        )
    if attr == "enabled":
        return ParamKind(bool)
    if attr not in ("weight", "kp", "kv"):
        raise SpecError(key, f"a task has weight, kp, kv and enabled, not {attr!r}")
    return ParamKind(float, 0.0, cmds.MAX_GAIN)


def _mpc_kind(key: str, rest: str, ctx: SpecContext) -> ParamKind:
    name, _, index = rest.partition(".")
    if not ctx.mpc_defaults:
        raise SpecError(key, f"the {ctx.controller} controller has no MPC")
    if name in cmds.MPC_FIXED:
        raise SpecError(key, cmds.MPC_FIXED[name])
    if name not in ctx.mpc_defaults:
        raise SpecError(key, f"no MPC parameter {name!r}; known: {', '.join(ctx.mpc_defaults)}")
    default = ctx.mpc_defaults[name]
    if isinstance(default, tuple):
        if index and not (index.isdigit() and int(index) < len(default)):
            raise SpecError(key, f"{name} has entries 0..{len(default) - 1}, not {index!r}")
        return ParamKind(float, 0.0, cmds.MAX_GAIN)
    if index:
        raise SpecError(key, f"{name} is a scalar: no entry {index!r}")
    if name in cmds.MPC_SETTING_RANGES:
        integer, lo, hi = cmds.MPC_SETTING_RANGES[name]
        return ParamKind(int if integer else float, lo, hi)
    return ParamKind(int if isinstance(default, int) else float, 0.0, cmds.MAX_GAIN)


def _push_kind(key: str, rest: str, ctx: SpecContext) -> ParamKind:
    kinds = {
        "force_n": ParamKind(float, -MAX_PUSH_N, MAX_PUSH_N),  # along the start heading
        "duration_s": ParamKind(float, 0.0, 10.0, positive=True),
        "t_s": ParamKind(float, 0.0, 3600.0),
        "body": ParamKind(str, choices=ctx.bodies),
    }
    if rest not in kinds:
        raise SpecError(key, f"a push has {', '.join(kinds)}, not {rest!r}")
    return kinds[rest]


def _friction_kind(key: str, rest: str, ctx: SpecContext) -> ParamKind:
    if rest == "tray_cup" and not (ctx.tray_body and ctx.cup_body):
        raise SpecError(key, f"scenario {ctx.scenario!r} of {ctx.robot} has no cup on a tray")
    if rest != "tray_cup" and rest not in ctx.bodies:
        raise SpecError(key, f"no body {rest!r}; tray_cup or a body: {', '.join(ctx.bodies)}")
    return ParamKind(float, 0.0, MAX_FRICTION)


def _mass_kind(key: str, rest: str, ctx: SpecContext) -> ParamKind:
    if rest not in ctx.bodies:
        raise SpecError(key, f"no body {rest!r}; bodies: {', '.join(ctx.bodies)}")
    return ParamKind(float, 0.0, MAX_MASS_KG, positive=True)


def _payload_kind(key: str, rest: str, ctx: SpecContext) -> ParamKind:
    if rest != "mass_kg":
        raise SpecError(key, f"the payload has mass_kg, not {rest!r}")
    if not ctx.cup_body:
        raise SpecError(key, f"scenario {ctx.scenario!r} of {ctx.robot} carries no cup")
    return ParamKind(float, 0.0, MAX_MASS_KG, positive=True)


def _goal_kind(key: str, rest: str, ctx: SpecContext) -> ParamKind:
    far = cmds.MAX_GOAL_DISTANCE_M
    kinds = {
        "x_m": ParamKind(float, -far, far),
        "y_m": ParamKind(float, -far, far),
        "heading_rad": ParamKind(float, -4 * math.pi, 4 * math.pi),
        "mean_speed_mps": ParamKind(float, 0.0, MAX_MEAN_SPEED_MPS, positive=True),
    }
    if rest not in kinds:
        raise SpecError(key, f"the goal has {', '.join(kinds)}, not {rest!r}")
    return kinds[rest]


def check_params(spec: BaseSpec, ctx: SpecContext) -> dict[str, ParamKind]:
    """Every fixed and varied key known, every value of the right type and in range."""
    kinds = {}
    for key, value in spec.fixed.items():
        kind = _kind_at(("fixed", key), key, ctx)
        _check_value(("fixed", key), kind, value)
        if key in spec.params:
            raise SpecError(("fixed", key), "is varied in [params] too", key)
    for key, p in spec.params.items():
        where = ("params", key)
        kind = kinds[key] = _kind_at(where, key, ctx)
        for value in p.values or p.bounds:
            _check_value(where, kind, value)
        if p.values is None and kind.type not in (int, float):
            raise SpecError(where, f"takes {kind.type.__name__} values: give `values`", key)
    for name in spec.metrics or ():
        if name not in METRICS:
            raise SpecError("metrics", f"no metric {name!r}; metrics: {', '.join(METRICS)}", name)
    check_criteria(("criteria",), spec.criteria or {})
    return kinds


def check_criteria(table: tuple, criteria: dict[str, Any]) -> None:
    """Criteria as in a scenario's [success]: `<metric>_max` bounds a number, `<metric>` must
    equal the value."""
    for key, bound in criteria.items():
        name = key[:-4] if key.endswith("_max") else key
        if name not in METRICS:
            raise SpecError((*table, key), f"no metric {name!r}; metrics: {', '.join(METRICS)}")
        if key.endswith("_max") and (isinstance(bound, bool) or not isinstance(bound, int | float)):
            raise SpecError((*table, key), f"a bound must be a number, not {bound!r}", bound)


def judged(metrics: dict, criteria: dict[str, Any] | None) -> dict:
    """The metrics with `success` by the spec's criteria, where it has its own."""
    return metrics if criteria is None else {**metrics, "success": success(metrics, criteria)}


def _kind_at(where: tuple, key: str, ctx: SpecContext) -> ParamKind:
    try:
        return param_kind(key, ctx)
    except SpecError as exc:
        raise SpecError(where, exc.why, key) from exc


def _check_value(where: tuple, kind: ParamKind, value: Any) -> None:
    why = kind.problem(value)
    if why is not None:
        raise SpecError(where, why, value)


# --- designs ---------------------------------------------------------------------------------
def design_points(
    spec: Spec | SweepRequest, kinds: dict[str, ParamKind], limit: int = MAX_POINTS
) -> list[dict]:
    """The points of the spec's design, in order: {key: value} of the varied parameters."""
    design = spec.design
    if design.kind == "grid":
        if design.samples is not None:
            raise SpecError("design.samples", "a grid has every combination: no `samples`")
        axes = [grid_values(key, p, kinds[key]) for key, p in spec.params.items()]
        n = math.prod(len(a) for a in axes)
        if n > limit:
            raise SpecError("design", f"a grid of {n} points; at most {limit}")
        return [dict(zip(spec.params, combo, strict=True)) for combo in itertools.product(*axes)]
    if design.samples is None:
        raise SpecError("design.samples", f"a {design.kind} design needs `samples`")
    if design.samples > limit:
        raise SpecError("design.samples", f"{design.samples} points; at most {limit}")
    for key, p in spec.params.items():
        if p.steps is not None:
            raise SpecError(("params", key, "steps"), "`steps` makes a grid axis only")
    d = len(spec.params)
    if design.kind == "random":
        unit = np.random.default_rng(design.seed).random((design.samples, d))
    else:
        unit = halton(design.samples, d, skip=1 + design.seed)
    return [
        {
            key: sample_value(p, kinds[key], float(u))
            for (key, p), u in zip(spec.params.items(), row, strict=True)
        }
        for row in unit
    ]


def grid_values(key: str, p: ParamSpec, kind: ParamKind) -> list:
    if p.values is not None:
        return list(p.values)
    if p.steps is None:
        raise SpecError(("params", key), "a grid axis needs `values` or `steps`")
    space = np.geomspace if p.log else np.linspace
    xs = space(*p.bounds, p.steps)
    if kind.type is int:  # rounded, repeats dropped: an integer axis may have fewer steps
        return list(dict.fromkeys(int(round(x)) for x in xs))
    return [float(x) for x in xs]


def sample_value(p: ParamSpec, kind: ParamKind, u: float) -> Any:
    """The value at u in [0, 1) of a parameter's range (or list)."""
    if p.values is not None:
        return p.values[min(int(u * len(p.values)), len(p.values) - 1)]
    low, high = p.bounds
    if kind.type is int:
        return min(int(low + math.floor(u * (high - low + 1))), int(high))
    if p.log:
        return float(math.exp(math.log(low) + u * (math.log(high) - math.log(low))))
    return float(low + u * (high - low))


def halton(n: int, d: int, skip: int = 1) -> np.ndarray:
    """n points of the d-dimensional Halton sequence (radical inverses in the first d primes),
    from index `skip` (index 0 is the corner at the origin)."""
    primes = _primes(d)
    out = np.empty((n, d))
    for j, base in enumerate(primes):
        for i in range(n):
            k, f, x = i + skip, 1.0, 0.0
            while k > 0:
                f /= base
                x += f * (k % base)
                k //= base
            out[i, j] = x
    return out


def _primes(count: int) -> list[int]:
    primes: list[int] = []
    k = 2
    while len(primes) < count:
        if all(k % p for p in primes):
            primes.append(k)
        k += 1
    return primes


# --- a point as a run ------------------------------------------------------------------------
@dataclass(frozen=True)
class Point:
    """One run of a sweep: its index, its varied parameters, and the overrides they make."""

    index: int
    params: dict[str, Any]
    overrides: Overrides


def point_overrides(ctx: SpecContext, values: dict[str, Any]) -> Overrides:
    """The runner's Overrides for fixed + varied parameter values (keys checked already)."""
    tasks: dict[str, dict] = {}
    mpc: dict[str, Any] = {}
    friction: dict[str, float] = {}
    mass: dict[str, float] = {}
    push: dict[str, Any] = {}
    goal: dict[str, Any] = {}
    for key, value in values.items():
        head, _, rest = key.partition(".")
        if head == "tasks":
            task, _, attr = rest.rpartition(".")
            tasks.setdefault(task, {})[attr] = value if attr == "enabled" else float(value)
        elif head == "mpc":
            _set_mpc(mpc, rest, value, ctx)
        elif head == "friction":
            bodies: tuple[str, ...] = (rest,)
            if rest == "tray_cup":
                assert ctx.tray_body and ctx.cup_body  # (check_params: tray_cup needs both)
                bodies = (ctx.tray_body, ctx.cup_body)
            friction.update(dict.fromkeys(bodies, float(value)))  # MuJoCo takes the larger
        elif head == "mass":
            mass[rest] = float(value)
        elif head == "payload":
            assert ctx.cup_body  # (check_params: a payload needs a cup)
            mass[ctx.cup_body] = float(value)
        elif head == "push":
            push[rest] = value
        elif head == "goal":
            goal[rest] = float(value)
    return Overrides(
        pushes=_pushes(ctx, push) if push else None,
        sliding_friction=friction,
        body_mass_kg=mass,
        tasks=tasks,
        mpc=mpc,
        goal=Goal(**{**asdict(ctx.goal), **goal}) if goal else None,
    )


def _set_mpc(mpc: dict[str, Any], rest: str, value: Any, ctx: SpecContext) -> None:
    name, _, index = rest.partition(".")
    default = ctx.mpc_defaults[name]
    if not index:
        mpc[name] = value if isinstance(default, int) else float(value)  # an array: filled
        return
    entries = list(mpc.get(name, default))  # one entry of a diagonal, the others as they are
    entries[int(index)] = float(value)
    mpc[name] = tuple(entries)


def _pushes(ctx: SpecContext, fields: dict[str, Any]) -> tuple[Push, ...]:
    """The first push with the given fields changed; force_n is along the start heading."""
    base = ctx.push
    force = base.force_n
    if "force_n" in fields:
        f_n, (ax, ay, az) = float(fields["force_n"]), ctx.push_axis
        force = (f_n * ax, f_n * ay, f_n * az)
    push = Push(
        float(fields.get("t_s", base.t_s)),
        float(fields.get("duration_s", base.duration_s)),
        force,
        str(fields.get("body", base.body)),
    )
    return (push, *ctx.other_pushes)


@dataclass(frozen=True)
class PointRun:
    """What a worker does with a point (picklable: module level, plain fields). mpc_thread:
    `simulate`'s, False by default: the MPC inline in each run's ticks, so that a run takes one
    core (a worker per core: the thread would only take one from another run; ~1.9× the
    points per second of one worker with 2 workers on 2 cores, bench/sweep_bench.py) and its
    plans never depend on the machine's load (on a loaded machine the thread can miss its
    0.5 s deadline, and the controller then keeps its last plan: server/mpc_thread.py)."""

    robot: str
    scenario: str
    controller: str
    duration_s: float | None
    mpc_thread: bool = False

    def __call__(self, point: Point) -> dict:
        metrics = simulate(
            self.robot,
            self.scenario,
            self.controller,
            point.overrides,
            self.duration_s,
            mpc_thread=self.mpc_thread,
        )
        return {k: metrics.get(k) for k in METRICS}


# --- the engine --------------------------------------------------------------------------------
@dataclass
class Outcome:
    """A finished item: `value` what the function returned (status "ok"), else `error`."""

    index: int
    status: str
    value: Any = None
    error: str | None = None
    wall_s: float = 0.0


class Engine:
    """Runs `fn(item)` for (index, item) pairs, yielding an Outcome per item as each finishes.
    Items are pulled from the iterable only when a worker is free (a tuner asks for its next
    trial after it has been told the last results)."""

    slots: int = 1

    def run(self, fn: Callable[[Any], Any], items: Iterable[tuple[int, Any]]) -> Iterator[Outcome]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class _Worker:
    process: Any = None
    conn: Any = None
    index: int | None = None  # the item it runs
    started: float = 0.0  # time.monotonic() when given it


class ProcessEngine(Engine):
    """`jobs` worker processes, each running one item at a time, started now: forked on Linux
    (they inherit the loaded modules and the numba kernels; the parent must have started no
    thread: the caller starts its progress bar after this), the platform's default elsewhere.
    A worker that dies or outlives `timeout_s` on an item is killed and replaced."""

    def __init__(self, jobs: int = 1, timeout_s: float | None = None):
        if jobs < 1:
            raise SweepError(f"jobs must be at least 1, not {jobs}")
        linux = sys.platform.startswith("linux")
        self._ctx = multiprocessing.get_context("fork" if linux else None)
        self.slots, self.timeout_s = jobs, timeout_s
        self._workers = [self._spawn() for _ in range(jobs)]

    def _spawn(self) -> _Worker:
        parent_end, child_end = self._ctx.Pipe()
        process = self._ctx.Process(
            target=_worker_main,
            args=(child_end, parent_end, os.getpid()),
            daemon=True,
            name="sweep-worker",
        )
        process.start()
        child_end.close()  # else a dead worker's pipe never reads EOF here
        return _Worker(process, parent_end)

    def run(self, fn: Callable[[Any], Any], items: Iterable[tuple[int, Any]]) -> Iterator[Outcome]:
        source = iter(items)
        more = True
        try:
            while True:
                for w in self._workers:
                    if more and w.index is None:
                        more = self._give(w, fn, source)
                busy = [w for w in self._workers if w.index is not None]
                if not busy:
                    return
                yield from self._collect(busy)
        finally:  # abandoned (an error, Ctrl-C): the items in flight are lost; their workers
            for w in self._workers:  # are killed, and replaced when next given an item
                if w.index is not None:
                    _kill(w)
                    w.index = None

    def _give(self, w: _Worker, fn: Callable, source: Iterator) -> bool:
        nxt = next(source, None)
        if nxt is None:
            return False
        index, item = nxt
        if not w.process.is_alive():
            self._replace(w)
        w.conn.send((index, fn, item))
        w.index, w.started = index, time.monotonic()
        return True

    def _collect(self, busy: list[_Worker]) -> Iterator[Outcome]:
        waits = [w.conn for w in busy] + [w.process.sentinel for w in busy]
        wait_any(waits, timeout=self._next_deadline_s(busy))
        now = time.monotonic()
        for w in busy:
            index, wall_s = w.index, now - w.started
            assert index is not None  # (busy: given an item)
            if w.conn.poll():  # a result first: a worker may have sent one and then died
                outcome = self._receive(w)
                if outcome is not None:
                    yield outcome
                    continue
            if not w.process.is_alive():
                code = w.process.exitcode
                self._replace(w)
                yield Outcome(
                    index, "failed", error=f"worker died: {_exit_text(code)}", wall_s=wall_s
                )
            elif self.timeout_s is not None and wall_s >= self.timeout_s:
                self._replace(w)
                why = f"no result within {self.timeout_s:g} s: killed"
                yield Outcome(index, "timeout", error=why, wall_s=wall_s)

    def _receive(self, w: _Worker) -> Outcome | None:
        try:
            index, status, value, error, wall_s = w.conn.recv()
        except (EOFError, OSError):
            return None  # died mid-message: the caller sees it dead
        w.index = None
        return Outcome(index, status, value, error, wall_s)

    def _next_deadline_s(self, busy: list[_Worker]) -> float | None:
        if self.timeout_s is None:
            return None
        first = min(w.started for w in busy) + self.timeout_s
        return max(0.0, first - time.monotonic())

    def _replace(self, w: _Worker) -> None:
        """Kill w's process (if alive) and put a fresh one in its place."""
        _kill(w)
        fresh = self._spawn()
        w.process, w.conn, w.index = fresh.process, fresh.conn, None

    def close(self) -> None:
        for w in self._workers:
            if w.index is None and w.process.is_alive():
                with contextlib.suppress(OSError):
                    w.conn.send(None)  # idle: let it return
                w.process.join(1.0)
            _kill(w)
        self._workers = []


def _kill(w: _Worker) -> None:
    if w.process.is_alive():
        w.process.kill()
    w.process.join(5.0)
    w.conn.close()


def _exit_text(code: int | None) -> str:
    if code is not None and code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit code {code}"


def _worker_main(conn: Any, parent_end: Any, parent_pid: int) -> None:
    """A worker process: items in, (index, status, value, error, wall_s) out, until None."""
    parent_end.close()
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it kills us
    while True:
        try:
            message = conn.recv()
        except EOFError:
            return
        if message is None:
            return
        index, fn, item = message
        t0 = time.perf_counter()
        try:
            value, status, error = fn(item), "ok", None
        except Exception as exc:  # noqa: BLE001 — the sweep records it and goes on
            value, status, error = None, "failed", _describe(exc)
        wall_s = time.perf_counter() - t0
        try:
            conn.send((index, status, value, error, wall_s))
        except Exception as exc:  # noqa: BLE001 — e.g. a result that does not pickle
            conn.send((index, "failed", None, f"result not sendable: {_describe(exc)}", wall_s))


def _describe(exc: BaseException) -> str:
    tail = "".join(traceback.format_exception(exc, limit=-3))
    return f"{type(exc).__name__}: {exc}\n{tail}"[:4000]


def _die_with_parent(parent_pid: int) -> None:
    """Linux: SIGKILL this process when its parent dies (a killed sweep leaves no worker
    running its point on)."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:  # it died before prctl: nobody would collect our results
        os._exit(0)


def _ray_call(fn: Callable[[Any], Any], item: Any) -> tuple[Any, float]:
    """A Ray task: fn(item) and its wall time."""
    t0 = time.perf_counter()
    value = fn(item)
    return value, time.perf_counter() - t0


class RayEngine(Engine):
    """The same items as Ray tasks (one CPU each, no retries). address "auto": a local Ray
    started here with `jobs` CPUs (and stopped at close); else the address of a running
    cluster. The robots package (robot folders: MJCF, robot.toml, scenarios) ships to the
    workers (runtime_env py_modules), the rest of wheelie must be installed there."""

    def __init__(self, address: str, jobs: int | None = None, timeout_s: float | None = None):
        try:
            import ray
        except ImportError as exc:
            raise EngineUnavailableError("--ray needs ray: pip install -e '.[cluster]'") from exc
        self._ray, self.timeout_s = ray, timeout_s
        self._owned = not ray.is_initialized()
        if self._owned:
            self._init(address, jobs)
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.slots = min(cpus, jobs) if jobs else cpus
        self._task = ray.remote(num_cpus=1, max_retries=0)(_ray_call)

    def _init(self, address: str, jobs: int | None) -> None:
        env = {"py_modules": [str(ROBOTS_DIR)], "excludes": ["__pycache__", "*.pyc"]}
        common: dict[str, Any] = dict(runtime_env=env, include_dashboard=False, log_to_driver=False)
        try:
            if address == "auto":
                # workers at the pool's priority, not Ray's default nice 15 (which makes a
                # sweep yield every core to whatever else runs on the machine)
                system = {"worker_niceness": 0}
                cpus = jobs or _cores()
                self._ray.init(address="local", num_cpus=cpus, _system_config=system, **common)
            else:
                self._ray.init(address=address, **common)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise EngineUnavailableError(f"--ray {address}: {exc}") from exc

    def run(self, fn: Callable[[Any], Any], items: Iterable[tuple[int, Any]]) -> Iterator[Outcome]:
        ray = self._ray
        source, more = iter(items), True
        flying: dict[Any, tuple[int, float]] = {}  # ref -> (index, submitted at)
        try:
            while True:
                while more and len(flying) < self.slots:
                    nxt = next(source, None)
                    if nxt is None:
                        more = False
                        break
                    flying[self._task.remote(fn, nxt[1])] = (nxt[0], time.monotonic())
                if not flying:
                    return
                done, _ = ray.wait(list(flying), num_returns=1, timeout=self._wait_s(flying))
                for ref in done:
                    yield self._outcome(ref, *flying.pop(ref))
                yield from self._expire(flying)
        finally:
            for ref in flying:
                ray.cancel(ref, force=True)

    def _outcome(self, ref: Any, index: int, started: float) -> Outcome:
        try:
            value, wall_s = self._ray.get(ref)
        except self._ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None) or exc
            return Outcome(index, "failed", error=_describe(cause), wall_s=_since(started))
        except self._ray.exceptions.RayError as exc:  # the worker died, the node went away
            why = f"{type(exc).__name__}: {exc}"[:4000]
            return Outcome(index, "failed", error=why, wall_s=_since(started))
        return Outcome(index, "ok", value, None, wall_s)

    def _expire(self, flying: dict[Any, tuple[int, float]]) -> Iterator[Outcome]:
        if self.timeout_s is None:
            return
        for ref, (index, started) in list(flying.items()):
            if _since(started) >= self.timeout_s:
                self._ray.cancel(ref, force=True)
                del flying[ref]
                why = f"no result within {self.timeout_s:g} s: cancelled"
                yield Outcome(index, "timeout", error=why, wall_s=_since(started))

    def _wait_s(self, flying: dict[Any, tuple[int, float]]) -> float | None:
        if self.timeout_s is None:
            return None
        first = min(started for _, started in flying.values()) + self.timeout_s
        return max(0.0, first - time.monotonic())

    def close(self) -> None:
        if self._owned and self._ray.is_initialized():
            self._ray.shutdown()


def _since(t0: float) -> float:
    return time.monotonic() - t0


def _cores() -> int:
    with contextlib.suppress(AttributeError):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def make_engine(
    jobs: int | None, ray: str | None, timeout_s: float | None, items: int | None = None
) -> Engine:
    """A process pool of `jobs` (default: every core), or Ray at `ray` ("auto": a local one of
    `jobs` CPUs, default every core; a cluster: `jobs` tasks at a time, default its CPUs); never
    more workers or tasks in flight than `items` to run."""
    cap = math.inf if items is None else items
    if ray is not None:
        engine = RayEngine(ray, jobs, timeout_s)
        engine.slots = max(1, int(min(engine.slots, cap)))
        return engine
    return ProcessEngine(max(1, int(min(jobs or _cores(), cap))), timeout_s)


# --- a sweep -----------------------------------------------------------------------------------
@dataclass
class SweepPlan:
    """A checked spec with its points, and which of them an earlier run already finished
    (resume); `doc` is what OUT/sweep.json holds."""

    spec: BaseSpec
    ctx: SpecContext
    points: list[Point]
    out_dir: Path
    doc: dict
    resume: bool = False
    done: set[int] = field(default_factory=set)

    @property
    def todo(self) -> list[Point]:
        return [p for p in self.points if p.index not in self.done]

    @property
    def timeout_s(self) -> float:
        if self.spec.timeout_s is not None:
            return self.spec.timeout_s
        sim_s = self.spec.duration_s or self.ctx.duration_s
        return TIMEOUT_BASE_S + TIMEOUT_PER_SIM_S * sim_s


def check_spec(
    spec: Spec | SweepRequest, limit: int = MAX_POINTS
) -> tuple[SpecContext, list[Point]]:
    """The spec checked against its robot and scenario, and its points."""
    ctx = spec_context(spec.robot, spec.scenario, spec.controller)
    kinds = check_params(spec, ctx)
    values = design_points(spec, kinds, limit)
    fixed = dict(spec.fixed)
    points = [Point(i, v, point_overrides(ctx, {**fixed, **v})) for i, v in enumerate(values)]
    return ctx, points


def plan_sweep(
    spec: Spec | SweepRequest, out_dir: str | Path | None, resume: bool = False
) -> SweepPlan:
    """Check the spec and its output folder (free, or with resume the same sweep's); nothing is
    written until `run_sweep` (a failed start leaves no folder to --resume)."""
    ctx, points = check_spec(spec)
    out = Path(out_dir) if out_dir else default_out(spec.name)
    doc = {"spec": spec.model_dump(mode="json"), "points": [p.params for p in points]}
    plan = SweepPlan(spec, ctx, points, out, doc, resume)
    store = ResultStore(out)
    if resume:
        store.check_same(doc)
        plan.done = set(store.read_rows())
    else:
        store.check_free()
    return plan


def default_out(name: str) -> Path:
    return Path("runs") / f"sweep-{time.strftime('%Y%m%d-%H%M%S')}-{name}"


class ResultStore:
    """OUT/sweep.json (spec and points, written once) and OUT/points.jsonl (a row per finished
    point, appended and fsynced as each finishes)."""

    def __init__(self, out_dir: Path):
        self.out = Path(out_dir)
        self.spec_path, self.rows_path = self.out / SPEC_FILE, self.out / POINTS_FILE

    def check_free(self) -> None:
        if self.rows_path.exists() or self.spec_path.exists():
            raise OutDirError(
                f"{self.out} holds a sweep already: --resume it or pick another --out"
            )

    def create(self, doc: dict) -> None:
        self.check_free()
        self.out.mkdir(parents=True, exist_ok=True)
        tmp = self.spec_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        tmp.replace(self.spec_path)
        self.rows_path.touch()

    def check_same(self, doc: dict) -> None:
        if not self.spec_path.is_file():
            raise OutDirError(f"nothing to resume: no {self.spec_path}")
        old = json.loads(self.spec_path.read_text())
        if old == doc:
            return
        keys = sorted(
            k
            for k in set(old["spec"]) | set(doc["spec"])
            if old["spec"].get(k) != doc["spec"].get(k)
        )
        raise OutDirError(
            f"{self.spec_path} was made by another spec (differs in: "
            f"{', '.join(keys) or 'points'}); use another --out"
        )

    def read_rows(self) -> dict[int, dict]:
        """Finished rows by index. A line cut short by a kill is dropped (and cut off the
        file, so that the next row starts on a line of its own)."""
        if not self.rows_path.exists():
            return {}
        data = self.rows_path.read_bytes()
        whole = data[: data.rfind(b"\n") + 1]
        if len(whole) != len(data):
            with open(self.rows_path, "r+b") as f:
                f.truncate(len(whole))
        rows = {}
        for line in whole.splitlines():
            with contextlib.suppress(json.JSONDecodeError, KeyError, TypeError):
                row = json.loads(line)
                rows[int(row["index"])] = row
        return rows

    def append(self, row: dict) -> None:
        with open(self.rows_path, "a") as f:
            f.write(json.dumps(row, allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())


def make_row(point: Point, outcome: Outcome, spec: BaseSpec) -> dict:
    """points.jsonl's row: what the point was, how it ended, what it measured."""
    value = judged(outcome.value, spec.criteria) if outcome.status == "ok" else None
    keep = spec.metrics or list(METRICS)
    if "success" not in keep:
        keep = ["success", *keep]
    return {
        "index": point.index,
        "params": point.params,
        "status": outcome.status,
        "wall_s": round(outcome.wall_s, 3),
        "metrics": {k: _finite(value.get(k)) for k in keep} if value else {},
        "error": outcome.error,
    }


def _finite(value: Any) -> Any:
    return None if isinstance(value, float) and not math.isfinite(value) else value


ProgressFn = Callable[[int, int, int], None]  # (done, failed, total of this run)


def run_sweep(
    plan: SweepPlan,
    engine: Engine,
    progress: ProgressFn | None = None,
    point_fn: Callable[[Point], dict] | None = None,
) -> dict:
    """Run the plan's unfinished points; write results and plots; the summary."""
    spec, store = plan.spec, ResultStore(plan.out_dir)
    if not plan.resume:
        store.create(plan.doc)
    fn = point_fn or PointRun(spec.robot, spec.scenario, spec.controller, spec.duration_s)
    todo = plan.todo
    by_index = {p.index: p for p in todo}
    t0, failed = time.perf_counter(), 0
    outcomes = engine.run(fn, ((p.index, p) for p in todo))
    for done, outcome in enumerate(outcomes, start=1):
        store.append(make_row(by_index[outcome.index], outcome, spec))
        failed += outcome.status != "ok"
        if progress is not None:
            progress(done, failed, len(todo))
    rows = [row for _, row in sorted(store.read_rows().items())]
    files = write_results(plan.out_dir, rows, spec)
    files += write_sweep_plots(plan.out_dir / "plots", rows, list(spec.params))
    return summarize(plan, rows, len(todo), time.perf_counter() - t0, files)


def summarize(plan: SweepPlan, rows: list[dict], ran: int, wall_s: float, files: list) -> dict:
    ok = [r for r in rows if r["status"] == "ok"]
    return {
        "name": plan.spec.name,
        "robot": plan.spec.robot,
        "scenario": plan.spec.scenario,
        "controller": plan.spec.controller,
        "points": len(plan.points),
        "ran": ran,
        "skipped": len(plan.points) - ran,
        "ok": len(ok),
        "failed": len(rows) - len(ok),
        "success": sum(r["metrics"].get("success") is True for r in ok),
        "wall_s": round(wall_s, 3),
        "out_dir": str(plan.out_dir),
        "files": [str(f) for f in files],
    }


# --- results -----------------------------------------------------------------------------------
def flat_row(row: dict, param_keys: list[str], metric_keys: list[str]) -> dict:
    out = {"index": row["index"], "status": row["status"], "wall_s": row["wall_s"]}
    out.update({k: row["params"].get(k) for k in param_keys})
    out.update({k: row["metrics"].get(k) for k in metric_keys})
    out["error"] = (row.get("error") or "").splitlines()[0] if row.get("error") else None
    return out


def write_results(out: Path, rows: list[dict], spec: BaseSpec) -> list[Path]:
    """results.json (the rows as recorded) and results.csv (one flat row per point)."""
    metric_keys = list(dict.fromkeys(k for r in rows for k in r["metrics"]))
    param_keys = list(spec.params)
    (out / "results.json").write_text(json.dumps(rows, indent=1) + "\n")
    with open(out / "results.csv", "w", newline="") as f:
        fields = ["index", "status", "wall_s", *param_keys, *metric_keys, "error"]
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(flat_row(r, param_keys, metric_keys) for r in rows)
    return [out / "results.json", out / "results.csv"]


# --- plots -------------------------------------------------------------------------------------
def write_sweep_plots(folder: Path, rows: list[dict], keys: list[str]) -> list[Path]:
    """A success map for each pair of the first four varied parameters, a margin curve (the
    share of points meeting the criteria at each value, over the other parameters) for each."""
    if not rows:
        return []
    import matplotlib

    matplotlib.use("Agg")  # headless
    folder.mkdir(parents=True, exist_ok=True)
    paths = [margin_curve(folder, rows, key) for key in keys]
    for a, b in itertools.combinations(keys[:4], 2):
        paths.append(success_map(folder, rows, a, b))
    return paths


def _axis(rows: list[dict], key: str) -> tuple[list[float], list[Any]]:
    """Plot positions of a parameter's values: numbers as they are, others by rank."""
    values = [r["params"].get(key) for r in rows]
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return [float(v) for v in values], []
    labels = list(dict.fromkeys(values))
    return [float(labels.index(v)) for v in values], labels


def _passed(row: dict) -> float | None:
    """1 met the criteria, 0 did not, None the point failed to run."""
    return None if row["status"] != "ok" else float(row["metrics"].get("success") is True)


def margin_curve(folder: Path, rows: list[dict], key: str) -> Path:
    import matplotlib.pyplot as plt

    xs, labels = _axis(rows, key)
    groups: dict[float, list] = {}
    for x, row in zip(xs, rows, strict=True):
        groups.setdefault(x, []).append(_passed(row))
    at = sorted(groups)
    share = [np.mean([p for p in groups[x] if p is not None] or [np.nan]) for x in at]
    crashed = [x for x in at if any(p is None for p in groups[x])]
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(at, share, "o-", color="C0", label="share meeting the criteria")
    if crashed:
        ax.plot(crashed, [0.0] * len(crashed), "kx", label="a point failed to run")
    ax.set(xlabel=key, ylabel="success share", ylim=(-0.05, 1.05), title=f"margin: {key}")
    if labels:
        ax.set_xticks(range(len(labels)), [str(v) for v in labels])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    path = folder / f"margin__{_safe(key)}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def success_map(folder: Path, rows: list[dict], a: str, b: str) -> Path:
    import matplotlib.pyplot as plt

    xs, xlabels = _axis(rows, a)
    ys, ylabels = _axis(rows, b)
    cells: dict[tuple[float, float], list] = {}
    for x, y, row in zip(xs, ys, rows, strict=True):
        cells.setdefault((x, y), []).append(_passed(row))
    fig, ax = plt.subplots(figsize=(6, 4.8))
    ran = {c: [p for p in v if p is not None] for c, v in cells.items()}
    pts = [c for c in cells if ran[c]]
    share = [float(np.mean(ran[c])) for c in pts]
    art = ax.scatter(
        [c[0] for c in pts],
        [c[1] for c in pts],
        c=share,
        cmap="RdYlGn",
        vmin=0,
        vmax=1,
        s=140,
        marker="s",
        edgecolors="k",
    )
    failed = [c for c in cells if None in cells[c]]
    if failed:
        ax.scatter([c[0] for c in failed], [c[1] for c in failed], marker="x", c="k", s=60)
    fig.colorbar(art, ax=ax, label="success share (× a point failed to run)")
    ax.set(xlabel=a, ylabel=b, title="success map")
    if xlabels:
        ax.set_xticks(range(len(xlabels)), [str(v) for v in xlabels])
    if ylabels:
        ax.set_yticks(range(len(ylabels)), [str(v) for v in ylabels])
    ax.grid(alpha=0.3)
    path = folder / f"success_map__{_safe(a)}__{_safe(b)}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _safe(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", key)


# --- progress ----------------------------------------------------------------------------------
def progress_bar(desc: str, total: int) -> tuple[ProgressFn, Callable[[], None]]:
    """tqdm bar with points done/failed and its ETA; (update, close)."""
    from tqdm import tqdm

    tqdm.monitor_interval = 0  # no monitor thread: a timed-out worker is replaced by a fork
    bar = tqdm(desc=desc, total=total, unit="pt", file=sys.stderr, leave=False)

    def update(done: int, failed: int, total: int) -> None:
        bar.set_postfix_str(f"failed {failed}", refresh=False)
        bar.update(done - bar.n)

    return update, bar.close


# --- command line ------------------------------------------------------------------------------
def add_engine_arguments(parser) -> None:
    parser.add_argument("spec", help="the spec: a TOML file (docs/sweeps.md)")
    parser.add_argument("--jobs", type=int, default=None, help="parallel runs (default: cores)")
    parser.add_argument(
        "--ray", default=None, metavar="auto|ADDRESS", help="run on Ray (auto: a local one)"
    )
    parser.add_argument("--out", default=None, help="output folder (default runs/<...>)")
    parser.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    parser.add_argument("--no-progress", action="store_true")


def add_arguments(parser) -> None:
    add_engine_arguments(parser)


def main(args) -> int:
    try:
        if args.jobs is not None and args.jobs < 1:
            raise SpecError("--jobs", f"must be at least 1, not {args.jobs}")
        if args.resume and not args.out:
            raise OutDirError("--resume needs the --out folder of the sweep to continue")
        plan = plan_sweep(load_spec(args.spec), args.out, args.resume)
        engine = make_engine(args.jobs, args.ray, plan.timeout_s, len(plan.todo))
    except SweepError as exc:
        print(f"wheelie sweep: {exc}", file=sys.stderr)
        return 2
    bar, close_bar = (
        (None, None) if args.no_progress else progress_bar(plan.spec.name, len(plan.todo))
    )
    try:
        with engine:
            summary = run_sweep(plan, engine, bar)
    except KeyboardInterrupt:
        print(f"wheelie sweep: interrupted; --resume --out {plan.out_dir} goes on", file=sys.stderr)
        return 130
    finally:
        if close_bar is not None:
            close_bar()
    print(json.dumps(summary) if args.json else sweep_text(summary))
    return 1 if summary["failed"] else 0


def sweep_text(s: dict) -> str:
    skipped = f", {s['skipped']} finished before" if s["skipped"] else ""
    return (
        f"{s['name']} ({s['robot']} {s['scenario']} {s['controller']}): {s['points']} points"
        f"{skipped}; {s['ok']} ran ({s['success']} met the criteria), {s['failed']} failed; "
        f"{s['wall_s']:.1f} s; results in {s['out_dir']}"
    )


# --- background sweeps (POST /api/sweeps) ------------------------------------------------------
class SweepRequest(BaseSpec):
    """A sweep as the API takes it: the spec's keys as JSON (no [tune]) and the runs in parallel."""

    design: DesignSpec = Field(default_factory=DesignSpec)
    jobs: int | None = Field(None, ge=1, le=64, description="parallel runs (default: cores)")


class SweepQueueFullError(SweepError):
    """Too many sweeps queued or running; the API answers 429."""

    def __init__(self, pending: int, max_pending: int):
        super().__init__(
            f"{pending} sweeps already queued or running (at most {max_pending}); "
            "wait for one to finish"
        )


class UnknownSweepError(SweepError):
    def __init__(self, sweep_id: str):
        super().__init__(f"no sweep {sweep_id!r}")


@dataclass
class SweepJob:
    id: str
    name: str
    robot: str
    scenario: str
    controller: str
    out_dir: str
    total: int
    status: str = "queued"  # queued | running | done | failed
    done: int = 0
    failed: int = 0
    progress: float = 0.0
    eta_s: float | None = None
    summary: dict | None = None
    error: str | None = None
    created: str = field(default_factory=lambda: datetime.now().isoformat())
    started: str | None = None
    finished: str | None = None


class SweepManager:
    """Sweeps one at a time, each in its own spawned process (it forks its workers there, not
    from the server, whose threads a fork would copy mid-lock); at most `max_pending` queued or
    running."""

    def __init__(
        self, sweeps_dir: Path | str, max_pending: int = 2, max_wall_s: float = 6 * 3600.0
    ):
        self.sweeps_dir, self.max_pending, self.max_wall_s = (
            Path(sweeps_dir),
            max_pending,
            max_wall_s,
        )
        self._jobs: dict[str, SweepJob] = {}
        self._requests: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._ids = itertools.count(1)
        self._ctx = multiprocessing.get_context("spawn")
        self._process: Any = None
        self._closed = False
        self._thread = threading.Thread(target=self._work, name="sweep-jobs", daemon=True)
        self._thread.start()

    def submit(self, request: SweepRequest) -> str:
        """Queue a checked sweep; raises SpecError (bad keys) or SweepQueueFullError."""
        _, points = check_spec(request, MAX_API_POINTS)
        sweep_id = f"{datetime.now():%Y%m%d-%H%M%S}-{next(self._ids)}"
        out = self.sweeps_dir / f"{sweep_id}-{request.name}"
        job = SweepJob(
            sweep_id,
            request.name,
            request.robot,
            request.scenario,
            request.controller,
            str(out),
            len(points),
        )
        with self._lock:  # count and insert under one lock: concurrent submits can't overshoot
            pending = sum(j.status in ("queued", "running") for j in self._jobs.values())
            if pending >= self.max_pending:
                raise SweepQueueFullError(pending, self.max_pending)
            self._jobs[sweep_id] = job
            self._requests[sweep_id] = request.model_dump(mode="json")
            self._wake.notify()
        return sweep_id

    def get(self, sweep_id: str) -> dict[str, Any]:
        with self._lock:
            job = self._jobs.get(sweep_id)
            if job is None:
                raise UnknownSweepError(sweep_id)
            return asdict(job)

    def list(self) -> list[dict[str, Any]]:
        with self._lock:
            return [asdict(j) for j in self._jobs.values()]

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._wake.notify()
        if self._process is not None and self._process.is_alive():
            self._process.kill()  # its workers die with it (PR_SET_PDEATHSIG)
        self._thread.join(5)

    def _work(self) -> None:
        while True:
            with self._lock:
                while not self._closed and not self._requests:
                    self._wake.wait()
                if self._closed:
                    return
                sweep_id = next(iter(self._requests))
                request = self._requests.pop(sweep_id)
            self._run(sweep_id, request)

    def _update(self, sweep_id: str, **changes: Any) -> None:
        with self._lock:
            job = self._jobs[sweep_id]
            for key, value in changes.items():
                setattr(job, key, value)

    def _run(self, sweep_id: str, request: dict) -> None:
        out = self.get(sweep_id)["out_dir"]
        t0 = time.monotonic()
        self._update(sweep_id, status="running", started=datetime.now().isoformat())
        reader, writer = self._ctx.Pipe(duplex=False)  # a pipe: no feeder thread in the child
        self._process = self._ctx.Process(
            target=_sweep_child,
            args=(request, out, writer, os.getpid()),
            name="sweep",
            daemon=False,
        )
        self._process.start()
        writer.close()
        status, payload = self._follow(sweep_id, reader, t0)
        self._process.join(5)
        changes: dict[str, Any] = {"status": status, "finished": datetime.now().isoformat()}
        changes.update(
            {"summary": payload, "eta_s": 0.0} if status == "done" else {"error": payload}
        )
        self._update(sweep_id, **changes)

    def _follow(self, sweep_id: str, reader: Any, t0: float) -> tuple[str, Any]:
        while time.monotonic() - t0 < self.max_wall_s:
            if not reader.poll(0.2):
                continue
            try:
                kind, payload = reader.recv()
            except EOFError:
                return "failed", f"sweep process exited with code {self._process.exitcode}"
            if kind != "progress":
                return kind, payload
            done, failed, total = payload
            elapsed_s = time.monotonic() - t0
            eta = elapsed_s / done * (total - done) if done else None
            self._update(
                sweep_id, done=done, failed=failed, progress=done / max(total, 1), eta_s=eta
            )
        self._process.kill()
        return "failed", f"sweep exceeded {self.max_wall_s:.0f} s of wall time"


def _sweep_child(request: dict, out_dir: str, writer: Any, parent_pid: int) -> None:
    """The spawned sweep process: ("progress", (done, failed, total))..., then ("done", summary)
    or ("failed", why)."""
    _die_with_parent(parent_pid)
    try:
        req = SweepRequest.model_validate(request)
        plan = plan_sweep(req, out_dir)
        with ProcessEngine(req.jobs or _cores(), plan.timeout_s) as engine:
            summary = run_sweep(plan, engine, lambda d, f, t: writer.send(("progress", (d, f, t))))
        writer.send(("done", summary))
    except Exception as exc:  # noqa: BLE001 — the server gets the evidence instead of a dead pipe
        writer.send(("failed", _describe(exc)))
