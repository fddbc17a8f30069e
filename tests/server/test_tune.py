"""`wheelie tune`: a tiny Optuna study on wip7 (1 s runs) that writes its SQLite study, resumes
it, and saves the best trial as a preset the UI's loader reads; trials a kill left running are
run again on resume; bad [tune] tables exit 2 naming the key."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from server import commands as cmds
from server import sweep, tune
from server.cli import main as cli_main
from web import presets

optuna = pytest.importorskip("optuna")
pytestmark = pytest.mark.e2e

TUNE_TOML = """
robot = "wip7"
scenario = "goal"
duration_s = 1.0

[params]
"tasks.posture.weight" = {{ low = 0.1, high = 10.0, log = true }}
"mpc.horizon_steps" = {{ low = 50, high = 150 }}

[tune]
trials = 3
minimize = {{ ee_pos_err_max_m = 1.0, tray_tilt_max_rad = 1.0 }}
require = {{ {require} }}
"""


def write(tmp_path: Path, require: str = "fell = false") -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TUNE_TOML.format(require=require))
    return path


def run_tune(capsys, *argv: str) -> tuple[int, dict]:
    code = cli_main(["tune", *argv, "--json", "--no-progress"])
    out = capsys.readouterr().out
    return code, (json.loads(out) if out.strip() else {})


def test_tune_writes_its_study_resumes_and_saves_a_preset(tmp_path, capsys):
    spec, out, folder = write(tmp_path), tmp_path / "out", tmp_path / "presets"
    common = [str(spec), "--out", str(out), "--jobs", "2", "--presets-dir", str(folder)]
    code, first = run_tune(capsys, *common, "--trials", "2")
    assert code == 0 and first["ran"] == 2 and first["trials"] == 2
    storage = f"sqlite:///{out / 'study.db'}"
    assert len(optuna.load_study(study_name="tiny", storage=storage).trials) == 2
    code, report = run_tune(capsys, *common, "--resume")
    assert code == 0 and (report["ran"], report["trials"], report["failed"]) == (1, 3, 0)
    study = optuna.load_study(study_name="tiny", storage=storage)
    assert [t.state.name for t in study.trials] == ["COMPLETE"] * 3
    best = report["best"]
    assert best["value"] == min(t.value for t in study.trials)
    # the preset: every task of the controller, the tuned values in it, read by the UI's loader
    preset = presets.load_preset(Path(report["preset"]))
    assert Path(report["preset"]).parent == folder and preset.robot == "wip7"
    assert set(preset.tasks) >= {"posture", "com_angle", "regularization"}
    commands = presets.preset_commands(preset)
    tasks = {c.name: c for c in commands if isinstance(c, cmds.SetTask)}
    assert tasks["posture"].weight == best["params"]["tasks.posture.weight"]
    (mpc,) = [c for c in commands if isinstance(c, cmds.SetMpc)]
    assert mpc.horizon_steps == best["params"]["mpc.horizon_steps"]
    assert (out / "plots" / "history.png").is_file() and (
        out / "plots" / "importances.png"
    ).is_file()
    assert len((out / "trials.csv").read_text().splitlines()) == 4


def test_trials_left_running_by_a_kill_run_again_on_resume(tmp_path):
    spec = sweep.load_spec(write(tmp_path, "success = true"))  # 1 s never reaches the goal
    ctx, kinds = tune.check_tune(spec)
    dists = tune.distributions(spec, kinds)
    out = tmp_path / "out"
    killed = tune.open_study(spec, out, resume=False).ask(dists)  # never told: RUNNING
    study = tune.open_study(spec, out, resume=True)
    states = [t.state.name for t in study.trials]
    assert states == ["FAIL", "WAITING"] and tune.finished_count(study) == 0
    assert study.trials[1].system_attrs["fixed_params"] == killed.params  # queued as they were
    spec = spec.model_copy(update={"tune": spec.tune.model_copy(update={"trials": 1})})
    with sweep.ProcessEngine(1) as engine:
        assert tune.tune(spec, study, engine, ctx, dists) == 1
    redone = study.trials[1]
    assert redone.state.name == "COMPLETE" and redone.params == killed.params
    assert redone.user_attrs["feasible"] is False  # and so no best
    assert tune.best_trial(study) is None


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (
            'robot = "wip7"\nscenario = "goal"\n[params]\n"goal.x_m" = { low = 1, high = 2 }\n',
            "[tune]",
        ),
        (TUNE_TOML.format(require="").replace("ee_pos_err_max_m", "nope"), "tune.minimize.nope"),
        (TUNE_TOML.format(require="fell_max = true"), "tune.require.fell_max"),
        (TUNE_TOML.format(require="").replace("log = true", "steps = 3"), "steps"),
    ],
)
def test_a_bad_tune_spec_exits_2(tmp_path, capsys, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert cli_main(["tune", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert needle in capsys.readouterr().err
