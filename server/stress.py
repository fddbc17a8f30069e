"""`wheelie stress`: a controller's robustness margin on a scenario, found by bisection.

Margins: `push`, the largest push [N] (0.2 s on a body, along the robot's start heading) that the
robot survives; `friction`, the smallest tray–cup sliding friction coefficient [1] that keeps the
cup on the tray; `payload`, the heaviest cup [kg] carried to the goal. Each trial is one headless
run of the scenario as `wheelie run` makes it (`server.runner.simulate`: no recording, no plots)
with one value changed.

A margin is the boundary between the values that pass and those that fail, and bisection finds
it with log2(range / tol) runs only because it assumes survival is monotonic in the value: every
push weaker than one survived is survived, every friction above one that kept the cup keeps it,
every payload lighter than one carried is carried. A real closed loop need not be (a push can
happen to excite less than a weaker one); where it is not, the search still returns a value it
saw pass next to one it saw fail, closer than tol, but possibly not the only such boundary. The
search first brackets the boundary (from an untested anchor assumed to pass or fail, outward over
a list of candidates), then narrows the bracket; with --jobs N it evaluates N points a round in
parallel processes (a k-ary search: the bracket split into N + 1 parts). The runs go through the
sweep engine (server/sweep.py `ProcessEngine`: worker processes, a dead one replaced).

Exit status 0 when a margin was measured, 1 when a trial run failed (raised or crashed: no
verdict to bisect on), 2 on bad usage.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial

import mujoco

from robots import RobotError, list_robots, load_robot
from server.loop import ControllerUnavailableError
from server.runner import Overrides, simulate, success
from server.scenarios import Push, Scenario, ScenarioError, load_scenario
from server.sweep import Outcome, ProcessEngine, start_heading_rad

PUSH_T_S = 2.0  # when the scenario has no push of its own
PUSH_DURATION_S = 0.2
GOAL_ERROR_M_MAX = 0.1  # a push survivor's goal error where the scenario sets none
CUP_SLIP_M_MAX = 0.02
FRICTION_MAX = 1.5
MAX_SCAN = 200  # values of one --scan


# --- the search ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Plan:
    """How one margin is searched: the anchor is assumed (not run) to pass when anchor_ok, to
    fail otherwise; the candidates go outward from it, `candidates(jobs)` in order."""

    unit: str
    default_tol: float
    anchor: float
    anchor_ok: bool
    candidates: Callable[[int], list[float]]


@dataclass
class Result:
    """value: the passing end of the final bracket (None: no candidate passed); at_bound: the
    boundary was not bracketed (every candidate agreed with the anchor, or nothing passed)."""

    value: float | None
    at_bound: bool
    trials: list[tuple[float, bool]] = field(default_factory=list)

    @property
    def runs(self) -> int:
        return len(self.trials)


def doubling(start: float, cap: float) -> list[float]:
    """start, 2 start, 4 start, … then cap."""
    values = [start]
    while values[-1] * 2.0 < cap:
        values.append(values[-1] * 2.0)
    return values + [cap] if values[-1] < cap else values


def search(
    evaluate: Callable[[list[float]], list[bool]], plan: Plan, tol: float, jobs: int = 1
) -> Result:
    """Bracket, then narrow to tol. evaluate(points) → pass/fail of each point (one round)."""
    result = Result(None, True)

    def run(points: list[float]) -> list[bool]:
        oks = [bool(ok) for ok in evaluate(points)]
        result.trials.extend(zip(points, oks, strict=True))
        return oks

    same, flip = _bracket(run, plan, jobs)
    if flip is None:  # every candidate agreed with the anchor
        result.value = same if plan.anchor_ok else None
        return result
    good, bad = (same, flip) if plan.anchor_ok else (flip, same)
    result.value = _narrow(run, good, bad, tol, jobs)
    result.at_bound = result.value == plan.anchor and plan.anchor_ok  # nothing run passed
    return result


def scan(evaluate: Callable[[list[float]], list[bool]], plan: Plan, values: list[float]) -> Result:
    """Every value run (one round): the margin every value on the anchor's side of it passed,
    e.g. the largest push with every smaller one scanned survived. For a closed loop whose
    outcome is not monotone in the value, where the bisection's answer depends on the values it
    happens to try."""
    result = Result(None, True)
    result.trials = list(zip(values, [bool(ok) for ok in evaluate(values)], strict=True))
    for value, ok in sorted(result.trials, reverse=not plan.anchor_ok):
        if not ok:
            result.at_bound = False
            break
        result.value = value
    return result


def grid(text: str) -> list[float]:
    """START:STOP:STEP (inclusive, at most MAX_SCAN values) → the values."""
    try:
        start, stop, step = (float(v) for v in text.split(":"))
    except ValueError:
        raise UsageError(f"--scan {text!r}: START:STOP:STEP expected, e.g. 1000:2000:100") from None
    finite = all(map(math.isfinite, (start, stop, step)))
    n = math.floor((stop - start) / step + 1e-9) + 1 if finite and step > 0 else 0
    if not 1 <= n <= MAX_SCAN:
        raise UsageError(f"--scan {text!r}: STEP > 0, START <= STOP, at most {MAX_SCAN} values")
    return [start + k * step for k in range(n)]


def _bracket(run, plan: Plan, jobs: int) -> tuple[float, float | None]:
    """(last point agreeing with the anchor, first point that does not, or None)."""
    same, candidates = plan.anchor, plan.candidates(jobs)
    for i in range(0, len(candidates), jobs):
        points = candidates[i : i + jobs]
        for x, ok in zip(points, run(points), strict=True):
            if ok != plan.anchor_ok:
                return same, x
            same = x
    return same, None


def _narrow(run, good: float, bad: float, tol: float, jobs: int) -> float:
    """k-ary search of (good, bad), jobs points a round from good toward bad; the passing end."""
    while abs(bad - good) > tol:
        points = [good + (bad - good) * k / (jobs + 1) for k in range(1, jobs + 1)]
        for x, ok in zip(points, run(points), strict=True):
            if not ok:
                bad = x
                break
            good = x
    return good


PLANS = {
    "push": Plan("N", 25.0, 0.0, True, lambda jobs: doubling(400.0, 8000.0)),
    "friction": Plan(
        "1", 0.01, 0.0, False, lambda jobs: [FRICTION_MAX * k / jobs for k in range(1, jobs + 1)]
    ),
    "payload": Plan("kg", 0.5, 0.0, True, lambda jobs: doubling(1.0, 200.0)),
}


# --- trials ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trial:
    """What a trial run needs besides its value (picklable: it travels to worker processes)."""

    robot: str
    scenario: str
    controller: str
    margin: str
    duration_s: float | None
    body: str | None = None
    push_t_s: float = PUSH_T_S
    push_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)  # world frame, unit
    tray_body: str | None = None
    cup_body: str | None = None
    goal_error_m_max: float = GOAL_ERROR_M_MAX
    criteria: dict = field(default_factory=dict)

    def overrides(self, value: float) -> Overrides:
        if self.margin == "push":
            assert self.body is not None  # (make_trial names the pushed body)
            ax, ay, az = self.push_axis
            force_n = (value * ax, value * ay, value * az)
            return Overrides(pushes=(Push(self.push_t_s, PUSH_DURATION_S, force_n, self.body),))
        assert self.tray_body is not None and self.cup_body is not None  # (make_trial: a cup)
        if self.margin == "friction":
            return Overrides(sliding_friction={self.tray_body: value, self.cup_body: value})
        return Overrides(body_mass_kg={self.cup_body: value})

    def passed(self, metrics: dict) -> bool:
        if self.margin == "push":
            return success(metrics, {"fell": False, "goal_error_m_max": self.goal_error_m_max})
        if self.margin == "friction":
            return success(
                metrics, {"fell": False, "cup_on_tray": True, "cup_slip_max_m_max": CUP_SLIP_M_MAX}
            )
        return success(metrics, self.criteria) and metrics["cup_on_tray"] is True


def run_trial(trial: Trial, value: float) -> dict:
    """One run at value: {value, ok} and the metrics that decide ok."""
    metrics = simulate(
        trial.robot, trial.scenario, trial.controller, trial.overrides(value), trial.duration_s
    )
    keys = ("fell", "goal_error_m", "cup_on_tray", "cup_slip_max_m", "success", "wall_time_s")
    return {"value": value, "ok": trial.passed(metrics), **{k: metrics[k] for k in keys}}


class TrialFailedError(Exception):
    """A trial run raised or its worker died: it has no pass/fail to bisect on (exit 1)."""

    def __init__(self, value: float, outcome: Outcome):
        super().__init__(f"the trial at {value:.6g} {outcome.status}: {outcome.error}")
        self.value, self.outcome = value, outcome


class Evaluator:
    """evaluate(points) for `search`: run_one(value) → a record with "value" and "ok"
    (picklable: the runs go to `jobs` worker processes of the sweep engine); keeps the records
    and counts them on a bar."""

    def __init__(
        self, run_one: Callable[[float], dict], jobs: int = 1, progress: str | None = None
    ):
        self.run_one = run_one
        self.records: list[dict] = []
        self.engine = ProcessEngine(jobs)
        self.bar = _bar(progress) if progress else None  # after the fork: tqdm has a thread

    def __call__(self, points: list[float]) -> list[bool]:
        records: list[dict] = [{}] * len(points)
        for outcome in self.engine.run(self.run_one, enumerate(points)):
            if outcome.status != "ok":
                raise TrialFailedError(points[outcome.index], outcome)
            records[outcome.index] = self._done(outcome.value)
        self.records.extend(records)
        return [r["ok"] for r in records]

    def _done(self, record: dict) -> dict:
        if self.bar is not None:
            verdict = "ok" if record["ok"] else "fail"
            self.bar.set_postfix_str(f"{record['value']:.4g} {verdict}", refresh=False)
            self.bar.update(1)
        return record

    def close(self) -> None:
        self.engine.close()
        if self.bar is not None:
            self.bar.close()


def _bar(desc: str):
    from tqdm import tqdm

    tqdm.monitor_interval = 0  # no thread: the engine may fork a worker to replace one
    return tqdm(desc=desc, unit="run", file=sys.stderr, leave=False)


# --- command line ------------------------------------------------------------------------------
class UsageError(Exception):
    """Bad arguments for this scenario or robot (exit 2)."""


def add_arguments(parser) -> None:
    parser.add_argument("--robot", required=True, help=f"one of: {', '.join(list_robots())}")
    parser.add_argument("--scenario", required=True)
    parser.add_argument(
        "--controller", default="hierarchical", choices=["hierarchical", "decoupled"]
    )
    parser.add_argument("--margin", required=True, choices=sorted(PLANS))
    parser.add_argument(
        "--body",
        default=None,
        help="push: the pushed body (default: robot.toml [frames] push_body)",
    )
    parser.add_argument(
        "--direction",
        default=None,
        choices=["forward", "backward"],
        help="push: along the robot's start heading (default) or against it",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    parser.add_argument("--jobs", type=int, default=1, help="parallel runs per round")
    parser.add_argument("--duration", type=float, default=None, help="override [s]")
    parser.add_argument(
        "--tol",
        type=float,
        default=None,
        help="bracket width to stop at (default: push 25 N, friction 0.01, payload 0.5 kg)",
    )
    parser.add_argument(
        "--scan",
        metavar="START:STOP:STEP",
        default=None,
        help="run every value of this grid instead of bisecting; the margin is the one every "
        "value on the safe side of it passed (for a closed loop that is not monotone)",
    )
    parser.add_argument("--no-progress", action="store_true")


def main(args) -> int:
    try:
        trial = make_trial(args)
    except (RobotError, ScenarioError, ControllerUnavailableError, UsageError) as exc:
        print(f"wheelie stress: {exc}", file=sys.stderr)
        return 2
    plan = PLANS[args.margin]
    tol = plan.default_tol if args.tol is None else args.tol
    try:
        values = None if args.scan is None else grid(args.scan)
    except UsageError as exc:
        print(f"wheelie stress: {exc}", file=sys.stderr)
        return 2
    progress = None if args.no_progress else f"stress {args.margin}"
    evaluate = Evaluator(partial(run_trial, trial), args.jobs, progress)
    try:
        if values is None:
            result = search(evaluate, plan, tol, args.jobs)
        else:
            result, tol = (
                scan(evaluate, plan, values),
                values[1] - values[0] if len(values) > 1 else 0.0,
            )
    except TrialFailedError as exc:
        print(f"wheelie stress: {exc}", file=sys.stderr)
        return 1
    finally:
        evaluate.close()
    report = make_report(trial, plan, result, evaluate.records, args.direction)
    print(json.dumps(report) if args.json else summary(report, tol))
    return 0


def make_trial(args) -> Trial:
    """Check the arguments against the robot and scenario; the trial they describe."""
    _check_numbers(args)
    scenario = load_scenario(args.robot, args.scenario)
    robot = load_robot(args.robot, tray=scenario.tray, cup=scenario.cup)
    frames = robot.frames
    common = dict(
        robot=args.robot,
        scenario=args.scenario,
        controller=args.controller,
        margin=args.margin,
        duration_s=args.duration,
    )
    if args.margin != "push":
        if args.body is not None or args.direction is not None:
            raise UsageError("--body and --direction apply to --margin push only")
        if not (
            scenario.tray and scenario.cup and frames.get("tray_body") and frames.get("cup_body")
        ):
            raise UsageError(
                f"--margin {args.margin} needs a cup on the tray: scenario {args.scenario!r} of "
                f"{args.robot} has scene = {{ tray = {str(scenario.tray).lower()}, "
                f"cup = {str(scenario.cup).lower()} }}"
            )
        return Trial(
            **common,
            tray_body=frames["tray_body"],
            cup_body=frames["cup_body"],
            criteria=dict(scenario.success),
        )
    body = args.body or frames.get("push_body") or frames["base_body"]
    _check_body(robot.mj_model, body, args.robot)
    sign = -1.0 if args.direction == "backward" else 1.0
    heading_rad = start_heading_rad(robot)
    return Trial(
        **common,
        body=body,
        push_t_s=_push_t_s(scenario),
        push_axis=(sign * math.cos(heading_rad), sign * math.sin(heading_rad), 0.0),
        goal_error_m_max=float(scenario.success.get("goal_error_m_max", GOAL_ERROR_M_MAX)),
    )


def _check_numbers(args) -> None:
    if args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, not {args.jobs}")
    if args.tol is not None and not args.tol > 0.0:
        raise UsageError(f"--tol must be positive, not {args.tol}")
    if args.duration is not None and not args.duration > 0.0:
        raise UsageError(f"--duration must be positive, not {args.duration}")


def _check_body(m: mujoco.MjModel, body: str, robot_name: str) -> None:
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(1, m.nbody)]
    if body not in names:
        raise UsageError(f"no body {body!r} in {robot_name}; bodies: {', '.join(names)}")


def _push_t_s(scenario: Scenario) -> float:
    return scenario.pushes[0].t_s if scenario.pushes else PUSH_T_S


def make_report(
    trial: Trial, plan: Plan, result: Result, records: Sequence[dict], direction: str | None
) -> dict:
    push = trial.margin == "push"
    return {
        "robot": trial.robot,
        "scenario": trial.scenario,
        "controller": trial.controller,
        "margin": trial.margin,
        "value": None if result.value is None else round(result.value, 6),
        "unit": plan.unit,
        "runs": result.runs,
        "body": trial.body if push else None,
        "direction": (direction or "forward") if push else None,
        "at_bound": result.at_bound,
        "trials": list(records),
    }


def summary(report: dict, tol: float) -> str:
    what = {
        "push": "largest push survived",
        "friction": "smallest friction keeping the cup",
        "payload": "heaviest payload carried",
    }[report["margin"]]
    where = f" on {report['body']} ({report['direction']})" if report["body"] else ""
    unit = "" if report["unit"] == "1" else f" {report['unit']}"
    bracket = "" if report["at_bound"] else f" (bracket ≤ {tol:g}{unit})"
    value = (
        "none in the searched range"
        if report["value"] is None
        else (f"{report['value']:.4g}{unit}{bracket}")
    )
    note = ", at the search range's end (not bracketed)" if report["at_bound"] else ""
    runs = report["runs"]
    return (
        f"{report['robot']} {report['scenario']} {report['controller']}: {what}{where}: "
        f"{value}{note}; {runs} run{'' if runs == 1 else 's'}"
    )
