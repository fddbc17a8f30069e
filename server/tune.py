"""`wheelie tune`: Optuna over a spec's parameters, the best of them saved as a task preset.

The spec is a sweep's (server/sweep.py, docs/sweeps.md) with a `[tune]` table: how many trials,
the objective (`minimize` or `maximize`: metric = weight, a weighted sum of the run's metrics)
and the constraints (`require`: criteria as in a scenario's `[success]`, e.g. `success = true`,
`cup_slip_max_m_max = 0.01`). `[params]` ranges are sampled (`values`: a categorical choice,
`low`..`high`: a float or, for integer parameters, an int, `log` in log scale); `[design]` is
not used. Each trial is one run as `wheelie run` makes it, through the sweep's engine: a process
pool, or Ray (`--ray`). A trial that raises, crashes or times out is FAIL in the study; one that
breaks a constraint is complete but infeasible (TPE reads its constraint and steers away).

The study lives in OUT/study.db (SQLite): a tune killed at any point resumes with `--resume`
(trials that were running are run again with the same parameters). At the end: OUT/trials.csv and
OUT/trials.json, OUT/plots/history.png and OUT/plots/importances.png, and the best feasible trial's
parameters as a task preset (web/presets.py's TOML, the UI's Presets folder by default: every task
of the controller with the tuned values, the MPC's horizon and tuned weights). Parameters a preset
cannot hold (push, friction, masses, goal) are printed, not saved.

Exit status 0 when a feasible best was found (and saved), 1 when no trial was feasible, 2 on bad
usage.
"""

from __future__ import annotations

import csv
import json
import math
import re
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from server import sweep
from server.runner import apply_overrides, prepare_scenario, success
from server.sweep import METRICS, OutDirError, Point, Spec, SpecError, SweepError, TuneSpec
from web import presets

STUDY_FILE, SPEC_FILE = "study.db", "tune.json"
DEFAULT_PRESETS_DIR = Path("presets")  # the UI's (web.ui.DEFAULT_PRESETS_DIR; not imported: viser)
PRESET_KINDS = ("tasks", "mpc")  # what a preset holds; the other kinds change the scenario


class TuneUnavailableError(SweepError):
    """optuna is not installed."""


def _optuna():
    try:
        import optuna
    except ImportError as exc:
        raise TuneUnavailableError(
            "wheelie tune needs optuna: pip install -e '.[cluster]'"
        ) from exc
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


# --- the spec ----------------------------------------------------------------------------------
def tune_table(spec: Spec) -> TuneSpec:
    """The spec's [tune] table (check_tune has refused a spec without one)."""
    if spec.tune is None:
        raise SpecError("tune", "the spec has no [tune] table (trials, minimize or maximize)")
    return spec.tune


def check_tune(spec: Spec) -> tuple[sweep.SpecContext, dict[str, sweep.ParamKind]]:
    """The sweep checks, and the [tune] table's metrics and criteria."""
    t = tune_table(spec)
    ctx = sweep.spec_context(spec.robot, spec.scenario, spec.controller)
    kinds = sweep.check_params(spec, ctx)
    for key, p in spec.params.items():
        if p.steps is not None:
            raise SpecError(("params", key, "steps"), "a tune samples low..high: no `steps`")
    objective = t.minimize or t.maximize or {}
    table = ("tune", "minimize" if t.minimize else "maximize")
    for name in objective:
        _check_metric(table, name)
    sweep.check_criteria(("tune", "require"), t.require)
    return ctx, kinds


def _check_metric(table: tuple, name: str) -> None:
    if name not in METRICS:
        raise SpecError((*table, name), f"no metric {name!r}; metrics: {', '.join(METRICS)}")


def distributions(spec: Spec, kinds: dict[str, sweep.ParamKind]) -> dict[str, Any]:
    """Optuna's distribution of each parameter."""
    optuna = _optuna()
    dists = {}
    for key, p in spec.params.items():
        if p.values is not None:
            dists[key] = optuna.distributions.CategoricalDistribution(list(p.values))
        elif kinds[key].type is int:
            low, high = p.bounds
            dists[key] = optuna.distributions.IntDistribution(int(low), int(high), log=p.log)
        else:
            low, high = p.bounds
            dists[key] = optuna.distributions.FloatDistribution(float(low), float(high), log=p.log)
    return dists


def objective_value(spec: Spec, metrics: dict) -> tuple[float | None, str | None]:
    """(the weighted sum, None) or (None, why it has none: a metric is null)."""
    t = tune_table(spec)
    weights = t.minimize or t.maximize or {}  # (one of them: TuneSpec's validator)
    total = 0.0
    for name, weight in weights.items():
        value = metrics.get(name)
        if value is None or not math.isfinite(float(value)):
            return None, f"metric {name} is {value!r}"
        total += float(weight) * float(value)
    return total, None


# --- the study ---------------------------------------------------------------------------------
def check_out(spec: Spec, out: Path, resume: bool) -> dict:
    """OUT free, or (resume) holding this spec's study; what OUT/tune.json holds."""
    doc = {"spec": spec.model_dump(mode="json")}
    doc["spec"]["tune"].pop("trials")  # a resumed study may be given more trials
    spec_path, db = out / SPEC_FILE, out / STUDY_FILE
    if resume:
        if not spec_path.is_file():
            raise OutDirError(f"nothing to resume: no {spec_path}")
        if json.loads(spec_path.read_text()) != doc:
            raise OutDirError(f"{spec_path} was made by another spec; use another --out")
    elif spec_path.exists() or db.exists():
        raise OutDirError(f"{out} holds a study already: --resume it or pick another --out")
    return doc


def open_study(spec: Spec, out: Path, resume: bool):
    """The study in OUT/study.db: new, or (resume) the one there, its interrupted trials queued
    again with the same parameters."""
    optuna = _optuna()
    doc = check_out(spec, out, resume)
    spec_path, db = out / SPEC_FILE, out / STUDY_FILE
    out.mkdir(parents=True, exist_ok=True)
    spec_path.write_text(json.dumps(doc, indent=1) + "\n")
    t = tune_table(spec)
    seed = t.seed
    if resume:  # a resumed sampler must not replay the first run's random draws
        seed += _trial_count(f"sqlite:///{db}", spec.name)
    sampler = (
        optuna.samplers.TPESampler(seed=seed)  # reads each trial's set_constraint
        if t.sampler == "tpe"
        else optuna.samplers.RandomSampler(seed=seed)
    )
    study = optuna.create_study(
        storage=f"sqlite:///{db}",
        study_name=spec.name,
        direction="minimize" if t.minimize else "maximize",
        sampler=sampler,
        load_if_exists=resume,
    )
    _requeue_interrupted(study)
    return study


def _trial_count(storage: str, name: str) -> int:
    optuna = _optuna()
    try:
        return len(optuna.load_study(study_name=name, storage=storage).trials)
    except KeyError:  # no such study yet
        return 0


def _requeue_interrupted(study) -> None:
    """Trials left RUNNING by a killed tune: failed, and queued again (same parameters)."""
    optuna = _optuna()
    stale = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,))
    if not stale:
        return
    interrupted = list(study.user_attrs.get("interrupted", []))
    for trial in stale:
        study.enqueue_trial(trial.params, skip_if_exists=False)
        study.tell(trial.number, state=optuna.trial.TrialState.FAIL)
        interrupted.append(trial.number)
    study.set_user_attr("interrupted", interrupted)


def finished_count(study) -> int:
    """Trials that count against the budget: complete, or failed on their own (not killed)."""
    optuna = _optuna()
    states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL)
    interrupted = set(study.user_attrs.get("interrupted", []))
    return sum(t.number not in interrupted for t in study.get_trials(False, states=states))


def tune(
    spec: Spec,
    study,
    engine: sweep.Engine,
    ctx: sweep.SpecContext,
    dists: dict[str, Any],
    progress: sweep.ProgressFn | None = None,
) -> int:
    """Run trials until the study has spec.tune.trials finished; how many ran now."""
    remaining = max(0, tune_table(spec).trials - finished_count(study))
    asked: dict[int, Any] = {}
    fixed = dict(spec.fixed)

    def items():
        for _ in range(remaining):
            trial = study.ask(dists)  # asked when a worker is free: after the last tells
            asked[trial.number] = trial
            params = {k: trial.params[k] for k in spec.params}
            point = Point(trial.number, params, sweep.point_overrides(ctx, {**fixed, **params}))
            yield trial.number, point

    fn = sweep.PointRun(spec.robot, spec.scenario, spec.controller, spec.duration_s)
    failed = 0
    for done, outcome in enumerate(engine.run(fn, items()), start=1):
        failed += not _tell(study, spec, asked.pop(outcome.index), outcome)
        if progress is not None:
            progress(done, failed, remaining)
    return remaining


def _tell(study, spec: Spec, trial, outcome: sweep.Outcome) -> bool:
    """Record one trial's outcome; False when it failed (no objective value)."""
    optuna = _optuna()
    trial.set_user_attr("wall_s", round(outcome.wall_s, 3))
    if outcome.status != "ok":
        trial.set_user_attr("error", f"{outcome.status}: {outcome.error}"[:2000])
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        return False
    metrics = sweep.judged({k: sweep._finite(v) for k, v in outcome.value.items()}, spec.criteria)
    trial.set_user_attr("metrics", metrics)
    value, why = objective_value(spec, metrics)
    if value is None:
        trial.set_user_attr("error", why)
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        return False
    feasible = bool(success(metrics, tune_table(spec).require))
    trial.set_user_attr("feasible", feasible)
    trial.set_constraint("require", 0.0 if feasible else 1.0)  # ≤ 0: feasible, for TPE
    study.tell(trial, value)
    return True


def best_trial(study):
    """The best complete feasible trial, or None."""
    optuna = _optuna()
    done = study.get_trials(False, states=(optuna.trial.TrialState.COMPLETE,))
    feasible = [t for t in done if t.user_attrs.get("feasible")]
    if not feasible:
        return None
    sign = 1.0 if study.direction == optuna.study.StudyDirection.MINIMIZE else -1.0
    return min(feasible, key=lambda t: (sign * t.value, t.number))


# --- the preset --------------------------------------------------------------------------------
def save_best_preset(spec: Spec, ctx: sweep.SpecContext, params: dict, folder: Path) -> Path:
    """The controller's task parameters (every task) and MPC settings with the tuned values
    applied, as the UI's preset (web.presets.save_preset)."""
    values = {**spec.fixed, **params}
    rig = prepare_scenario(spec.robot, spec.scenario, spec.controller)
    apply_overrides(rig, sweep.point_overrides(ctx, values))
    ctrl = rig.controller
    tasks = {name: asdict(p) for name, p in ctrl.task_params.items()}
    mpc = getattr(ctrl, "mpc_params", None)
    horizon = {"horizon_steps": int(mpc.horizon_steps)} if mpc is not None else None
    preset = presets.preset_from_snapshot(spec.robot, tasks, horizon)
    weights = _tuned_mpc_weights(mpc, values)
    if weights:
        preset.mpc["weights"] = weights
    name = tune_table(spec).preset or _preset_name(spec.name)
    return presets.save_preset(presets.preset_path(folder, name), preset)


def _tuned_mpc_weights(mpc: Any, values: dict) -> dict[str, Any]:
    """The MPC attributes the tune set (other than the horizon), as SetMpc takes them."""
    names = {k.split(".")[1] for k in values if k.startswith("mpc.")} - {"horizon_steps"}
    out = {}
    for name in sorted(names):
        value = getattr(mpc, name)
        out[name] = [float(v) for v in value] if hasattr(value, "__len__") else value
    return out


def _preset_name(name: str) -> str:
    return (re.sub(r"[^A-Za-z0-9_\-]", "-", name)[:59] or "tuned") + "-best"


# --- results -----------------------------------------------------------------------------------
def trial_rows(study) -> list[dict]:
    return [
        {
            "number": t.number,
            "state": t.state.name,
            "value": t.value,
            "feasible": t.user_attrs.get("feasible"),
            "params": t.params,
            "metrics": t.user_attrs.get("metrics", {}),
            "wall_s": t.user_attrs.get("wall_s"),
            "error": t.user_attrs.get("error"),
        }
        for t in study.get_trials(deepcopy=False)
    ]


def write_trials(out: Path, rows: list[dict], spec: Spec) -> list[Path]:
    (out / "trials.json").write_text(json.dumps(rows, indent=1, default=str) + "\n")
    metric_keys = list(dict.fromkeys(k for r in rows for k in r["metrics"]))
    fields = ["number", "state", "value", "feasible", "wall_s", *spec.params, *metric_keys]
    with open(out / "trials.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*fields, "error"])
        writer.writeheader()
        for r in rows:
            flat = {k: r.get(k) for k in ("number", "state", "value", "feasible", "wall_s")}
            flat.update({k: r["params"].get(k) for k in spec.params})
            flat.update({k: r["metrics"].get(k) for k in metric_keys})
            flat["error"] = (r["error"] or "").splitlines()[0] if r["error"] else None
            writer.writerow(flat)
    return [out / "trials.json", out / "trials.csv"]


def write_tune_plots(folder: Path, study, rows: list[dict]) -> list[Path]:
    """The tuning history (each trial's objective, feasible or not, and the best so far) and
    the parameter importances (Optuna's fANOVA; needs two complete trials and two parameters)."""
    import matplotlib

    matplotlib.use("Agg")  # headless
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    paths = [history_plot(folder / "history.png", study, rows, plt)]
    path = importance_plot(folder / "importances.png", study, plt)
    return paths + ([path] if path else [])


def history_plot(path: Path, study, rows: list[dict], plt) -> Path:
    minimize = study.direction.name == "MINIMIZE"
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ok = [r for r in rows if r["value"] is not None]
    for feasible, style, label in ((True, "o", "feasible"), (False, "x", "infeasible")):
        pts = [r for r in ok if bool(r["feasible"]) is feasible]
        ax.plot([r["number"] for r in pts], [r["value"] for r in pts], style, label=label)
    best, xs, ys = None, [], []
    for r in sorted(ok, key=lambda r: r["number"]):
        if r["feasible"] and (best is None or (r["value"] < best) == minimize):
            best = r["value"]
        if best is not None:
            xs.append(r["number"])
            ys.append(best)
    ax.step(xs, ys, "k-", where="post", label="best feasible")
    failed = [r["number"] for r in rows if r["state"] == "FAIL"]
    if failed:
        ax.plot(failed, [min(ys or [0.0])] * len(failed), "r|", ms=12, label="failed")
    ax.set(xlabel="trial", ylabel="objective", title=f"tuning history: {study.study_name}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def importance_plot(path: Path, study, plt) -> Path | None:
    optuna = _optuna()
    complete = study.get_trials(False, states=(optuna.trial.TrialState.COMPLETE,))
    if len(complete) < 2:  # fANOVA fits a forest to the complete trials
        return None
    try:
        importances = optuna.importance.get_param_importances(study)
    except (RuntimeError, ValueError):  # e.g. every trial the same value
        return None
    fig, ax = plt.subplots(figsize=(6, 0.5 + 0.4 * len(importances)))
    names = list(importances)[::-1]
    ax.barh(names, [importances[n] for n in names], color="C0")
    ax.set(xlabel="importance (fANOVA)", title="parameter importances")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- command line ------------------------------------------------------------------------------
def add_arguments(parser) -> None:
    sweep.add_engine_arguments(parser)
    parser.add_argument("--trials", type=int, default=None, help="override [tune] trials")
    parser.add_argument(
        "--presets-dir",
        default=str(DEFAULT_PRESETS_DIR),
        help="where the best preset goes (default: the UI's presets/)",
    )


def main(args) -> int:
    try:
        spec, ctx, dists, out = _prepare(args)
        timeout_s = sweep_timeout_s(spec, ctx)
        engine = sweep.make_engine(args.jobs, args.ray, timeout_s, spec.tune.trials)
    except SweepError as exc:
        print(f"wheelie tune: {exc}", file=sys.stderr)
        return 2
    study = open_study(spec, out, args.resume)  # (after the engine: a failed start writes none)
    t0 = time.perf_counter()
    remaining = max(0, spec.tune.trials - finished_count(study))
    bar, close_bar = (None, None) if args.no_progress else sweep.progress_bar(spec.name, remaining)
    try:
        with engine:
            ran = tune(spec, study, engine, ctx, dists, bar)
    except KeyboardInterrupt:
        print(f"wheelie tune: interrupted; --resume --out {out} goes on", file=sys.stderr)
        return 130
    finally:
        if close_bar is not None:
            close_bar()
    report = _finish(spec, ctx, study, out, Path(args.presets_dir), ran, time.perf_counter() - t0)
    print(json.dumps(report) if args.json else tune_text(report))
    return 0 if report["best"] is not None else 1


def _prepare(args):
    if args.jobs is not None and args.jobs < 1:
        raise SpecError("--jobs", f"must be at least 1, not {args.jobs}")
    if args.resume and not args.out:
        raise OutDirError("--resume needs the --out folder of the study to continue")
    spec = sweep.load_spec(args.spec)
    if args.trials is not None:
        if args.trials < 1:
            raise SpecError("--trials", f"must be at least 1, not {args.trials}")
        if spec.tune is None:
            raise SpecError("tune", "the spec has no [tune] table")
        spec = spec.model_copy(
            update={"tune": spec.tune.model_copy(update={"trials": args.trials})}
        )
    ctx, kinds = check_tune(spec)
    dists = distributions(spec, kinds)
    out = Path(args.out) if args.out else default_out(spec.name)
    check_out(spec, out, args.resume)
    return spec, ctx, dists, out


def sweep_timeout_s(spec: Spec, ctx: sweep.SpecContext) -> float:
    if spec.timeout_s is not None:
        return spec.timeout_s
    return sweep.TIMEOUT_BASE_S + sweep.TIMEOUT_PER_SIM_S * (spec.duration_s or ctx.duration_s)


def default_out(name: str) -> Path:
    return Path("runs") / f"tune-{time.strftime('%Y%m%d-%H%M%S')}-{name}"


def _finish(spec, ctx, study, out: Path, presets_dir: Path, ran: int, wall_s: float) -> dict:
    rows = trial_rows(study)
    files = write_trials(out, rows, spec) + write_tune_plots(out / "plots", study, rows)
    best = best_trial(study)
    report = {
        "name": spec.name,
        "robot": spec.robot,
        "scenario": spec.scenario,
        "controller": spec.controller,
        "trials": len(rows),
        "ran": ran,
        "failed": sum(r["state"] == "FAIL" for r in rows),
        "feasible": sum(bool(r["feasible"]) for r in rows),
        "best": None,
        "preset": None,
        "not_in_preset": [],
        "wall_s": round(wall_s, 3),
        "out_dir": str(out),
        "study": f"sqlite:///{out / STUDY_FILE}",
        "files": [str(f) for f in files],
    }
    if best is not None:
        report["best"] = {
            "number": best.number,
            "value": best.value,
            "params": best.params,
            "metrics": best.user_attrs.get("metrics", {}),
        }
        report["preset"] = str(save_best_preset(spec, ctx, best.params, presets_dir))
        report["not_in_preset"] = [
            k for k in {**spec.fixed, **best.params} if k.split(".")[0] not in PRESET_KINDS
        ]
    return report


def tune_text(r: dict) -> str:
    head = (
        f"{r['name']} ({r['robot']} {r['scenario']} {r['controller']}): {r['trials']} trials "
        f"({r['ran']} now), {r['feasible']} feasible, {r['failed']} failed; {r['wall_s']:.1f} s; "
        f"study {r['study']}"
    )
    if r["best"] is None:
        return head + "\nno feasible trial: no preset saved"
    params = ", ".join(f"{k} = {v!r}" for k, v in r["best"]["params"].items())
    lines = [
        head,
        f"best: trial {r['best']['number']}, objective {r['best']['value']:.6g}: {params}",
    ]
    lines.append(f"preset: {r['preset']}")
    if r["not_in_preset"]:
        lines.append(f"not in the preset (scenario parameters): {', '.join(r['not_in_preset'])}")
    return "\n".join(lines)
