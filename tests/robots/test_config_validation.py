"""robot.toml is checked against robots/schema.py: a key that no code reads is an error.

A robot folder is copied to a tmp robots dir, its robot.toml edited, and `robots.ROBOTS_DIR`
pointed there; `load_robot` (and the `wheelie` subcommands on top of it) must then refuse it
with a message naming the file, the section and the valid names.
"""

from __future__ import annotations

import copy
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import robots
from robots import RobotConfigError, list_robots, load_robot, read_config, schema

REPO = Path(__file__).resolve().parents[2]
REAL_ROBOTS = robots.ROBOTS_DIR


def _config(name: str) -> dict:
    return tomllib.loads((REAL_ROBOTS / name / "robot.toml").read_text())


def _bad_robot(tmp_path: Path, monkeypatch, name: str, old: str, new: str) -> Path:
    """A copy of robots/<name> under tmp_path with `old` replaced by `new` in robot.toml;
    robots.ROBOTS_DIR points at tmp_path. Returns the copy's robot.toml."""
    folder = tmp_path / name
    shutil.copytree(REAL_ROBOTS / name, folder, ignore=shutil.ignore_patterns("__pycache__"))
    toml = folder / "robot.toml"
    text = toml.read_text()
    assert old in text, f"test fixture: {old!r} not in {name}/robot.toml"
    toml.write_text(text.replace(old, new, 1))
    monkeypatch.setattr(robots, "ROBOTS_DIR", tmp_path)
    return toml


def _error(toml: Path, name: str) -> str:
    with pytest.raises(RobotConfigError) as info:
        load_robot(name)
    message = str(info.value)
    assert str(toml) in message
    return message


@pytest.mark.parametrize("name", ["krang", "wip7"])
def test_real_robot_toml_is_valid(name: str) -> None:
    assert name in list_robots()
    read_config(REAL_ROBOTS / name / "robot.toml")
    robot = load_robot(name)
    assert robot.config["controller"]["tasks"]  # the task gains are written out


@pytest.mark.parametrize("name", ["krang", "wip7"])
def test_task_sections_are_the_controller_tasks(name: str) -> None:
    config = _config(name)
    assert set(config["controller"]["tasks"]) <= set(schema.task_names(config["frames"]))


def test_unknown_task_name(tmp_path, monkeypatch) -> None:
    toml = _bad_robot(
        tmp_path,
        monkeypatch,
        "krang",
        "[controller.tasks.ee_left_position]",
        "[controller.tasks.ee_left_pos]",
    )
    message = _error(toml, "krang")
    assert "[controller.tasks.ee_left_pos]" in message
    for valid in (
        "com_angle",
        "ee_left_position",
        "ee_right_orientation",
        "gaze",
        "posture",
        "regularization",
    ):
        assert valid in message


def test_unknown_key_in_task(tmp_path, monkeypatch) -> None:
    toml = _bad_robot(
        tmp_path,
        monkeypatch,
        "wip7",
        "[controller.tasks.posture]\n",
        "[controller.tasks.posture]\njoint_weights = [1.0, 2.0]\n",
    )
    message = _error(toml, "wip7")
    assert "[controller.tasks.posture] joint_weights: unknown key" in message
    assert "weight, kp, kv, enabled" in message


@pytest.mark.parametrize(("value", "shown"), [('"400"', "str '400'"), ("true", "bool True")])
def test_wrong_type_for_a_float(tmp_path, monkeypatch, value: str, shown: str) -> None:
    toml = _bad_robot(
        tmp_path,
        monkeypatch,
        "wip7",
        "[controller.tasks.posture]\nweight = 1.0",
        f"[controller.tasks.posture]\nweight = {value}",
    )
    message = _error(toml, "wip7")
    assert "[controller.tasks.posture] weight: expected a number" in message
    assert shown in message


def test_unknown_section(tmp_path, monkeypatch) -> None:
    toml = _bad_robot(
        tmp_path,
        monkeypatch,
        "wip7",
        "[initial]",
        "[friction]\njoint_viscous_nms = 0.5\n\n[initial]",
    )
    message = _error(toml, "wip7")
    assert "[friction]: unknown section" in message
    for valid in ("geometry", "frames", "controller", "limits"):
        assert valid in message


def test_unknown_top_level_key(tmp_path, monkeypatch) -> None:
    toml = _bad_robot(tmp_path, monkeypatch, "wip7", "planar = true", "planar = true\nmass = 3")
    assert "top level mass: unknown key" in _error(toml, "wip7")


def test_unknown_actuator_limit(tmp_path, monkeypatch) -> None:
    toml = _bad_robot(tmp_path, monkeypatch, "wip7", "j6 = 30.0", "j6 = 30.0, j7 = 1.0")
    message = _error(toml, "wip7")
    assert "[actuators] torque_limit_nm" in message and "j7" in message and "j6" in message


def test_bad_toml_and_missing_key(tmp_path, monkeypatch) -> None:
    toml = _bad_robot(tmp_path, monkeypatch, "wip7", 'mjcf = "wip7.xml"\n', "")
    assert "top level: missing key mjcf" in _error(toml, "wip7")
    toml.write_text(toml.read_text() + "\n[geometry\n")
    assert "not valid TOML" in _error(toml, "wip7")


def test_every_problem_is_listed() -> None:
    config = _config("krang")
    config["controller"]["tasks"]["speed_reg"] = {"kv": 10.0}
    config["controller"]["mpc"] = {"horizon_steps": 10.0, "state_weights": [1.0] * 7}
    with pytest.raises(RobotConfigError) as info:
        schema.validate(config, "krang.toml")
    lines = str(info.value).splitlines()
    assert lines[0] == "krang.toml:" and len(lines) == 4
    assert any(
        re.search(r"\[controller\.mpc\] horizon_steps: expected an integer", x) for x in lines
    )
    assert any("[controller.mpc] state_weights: expected a list of 8 numbers" in x for x in lines)


def test_ints_are_numbers_and_limits_are_accepted() -> None:
    config = _config("wip7")
    config["controller"]["tasks"]["posture"]["weight"] = 1
    config["limits"] = {key: 1 for key in schema.LIMITS}
    config["controller"]["plan"] = {"ramp": False, "ramp_min_s": 2, "state_weights": [0] * 8}
    schema.validate(config, "wip7.toml")


def test_robot_dependent_names() -> None:
    krang, wip7 = _config("krang"), _config("wip7")
    for config, ok, bad in ((krang, "spin_pd", None), (wip7, "wheel_lqr", "spin_pd")):
        config["controller"]["decoupled"] = {ok: {"kp": 1.0}}
        schema.validate(config, "robot.toml")
        if bad:
            config["controller"]["decoupled"] = {bad: {"kp": 1.0}}
            with pytest.raises(RobotConfigError, match=r"\[controller\.decoupled\.spin_pd\]"):
                schema.validate(config, "robot.toml")
    wip7["controller"]["tasks"]["gaze"] = {"weight": 1.0}  # wip7 has no gaze_site
    with pytest.raises(RobotConfigError, match="gaze"):
        schema.validate(wip7, "robot.toml")
    tray = copy.deepcopy(krang)
    del tray["frames"]["tray_ee"]
    tray["controller"]["tasks"] = {"waiter": {"weight": 1.0, "enabled": True}}
    with pytest.raises(RobotConfigError, match="waiter"):  # no [frames] tray_ee: no waiter task
        schema.validate(tray, "robot.toml")
    tray["frames"]["tray_ee"] = "left"
    schema.validate(tray, "robot.toml")
    tray["frames"]["tray_ee"] = "tray"
    with pytest.raises(RobotConfigError, match=r"tray_ee: 'tray' is not .*valid: left, right"):
        schema.validate(tray, "robot.toml")


def test_joint_pd_weight_is_not_a_key() -> None:
    """The decoupled controller reads `weight` of joint_pd / spin_pd but never uses it."""
    config = _config("krang")
    config["controller"]["decoupled"] = {"joint_pd": {"weight": 2.0}}
    with pytest.raises(RobotConfigError, match="joint_pd. weight: unknown key"):
        schema.validate(config, "robot.toml")


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--scenario", "goal", "--no-progress"],
        ["serve", "--no-record", "--scenario", "none"],
    ],
)
def test_run_and_serve_exit_2(tmp_path, monkeypatch, capsys, argv: list[str]) -> None:
    from server.cli import main

    toml = _bad_robot(
        tmp_path, monkeypatch, "wip7", "[controller.tasks.posture]", "[controller.tasks.postur]"
    )
    out = ["--out", str(tmp_path / "out")] if argv[0] == "run" else []
    assert main([*argv, "--robot", "wip7", *out]) == 2
    err = capsys.readouterr().err
    assert str(toml) in err and "[controller.tasks.postur]" in err


def test_model_exits_2_without_traceback(tmp_path) -> None:
    folder = tmp_path / "bad"
    shutil.copytree(REAL_ROBOTS / "wip7", folder, ignore=shutil.ignore_patterns("__pycache__"))
    toml = folder / "robot.toml"
    toml.write_text(toml.read_text().replace("weight = 0.1", 'weight = "low"'))
    code = (
        "import sys, pathlib, robots; robots.ROBOTS_DIR = pathlib.Path(sys.argv[1]); "
        "from server.cli import main; sys.exit(main(['model', '--robot', 'bad']))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.startswith(f"wheelie model: {toml}:")
    assert "[controller.tasks.regularization] weight: expected a number" in proc.stderr


def test_model_exits_2_on_a_model_error(tmp_path, monkeypatch, capsys) -> None:
    """A robot.toml that passes the schema but not the controllers' model (planar robot marked
    3D) is reported the same way."""
    import argparse

    from server import model_cmd

    _bad_robot(tmp_path, monkeypatch, "wip7", "planar = true", "planar = false")
    assert model_cmd.main(argparse.Namespace(robot="wip7", json=True)) == 2
    assert "wheelie model: wip7: planar=False but free root=False" in capsys.readouterr().err
