"""The command models: finite floats only, ranges, no unknown fields, readable errors."""

from __future__ import annotations

import json
import math

import pytest
from pydantic import ValidationError

from server import commands as cmds


@pytest.mark.parametrize(
    ("cls", "good", "bad_field", "bad_values"),
    [
        (cmds.SetDrive, {"v": 0.5, "omega": -0.2}, "v", [math.nan, math.inf, 1.51, -2.0]),
        (cmds.SetDrive, {"v": 0.5, "omega": -0.2}, "omega", [-math.inf, 1.6]),
        (cmds.SetGoal, {"x": 5.0, "y": 0.0, "heading": 0.3}, "x", [math.nan, 1e4]),
        (cmds.SetGoal, {"x": 5.0, "y": 0.0, "heading": 0.3}, "heading", [math.inf, 20.0]),
        (cmds.SetTask, {"name": "balance", "weight": 3.0}, "weight", [math.nan, -1.0, 1e9]),
        (cmds.SetTask, {"name": "balance", "weight": 3.0}, "name", ["", "a b", "x" * 65]),
        (cmds.SetSpeed, {"factor": 2.0}, "factor", [0.01, 11.0, math.nan]),
        (cmds.Step, {"n": 3}, "n", [0, -1, 10**6]),
        (
            cmds.Push,
            {"body": "torso", "force": [100, 0, 0], "duration_s": 0.2},
            "force",
            [[1001, 0, 0], [800, 800, 0], [math.nan, 0, 0], [1, 2]],
        ),
        (
            cmds.Push,
            {"body": "torso", "force": [100, 0, 0], "duration_s": 0.2},
            "duration_s",
            [0.0, 2.5, math.inf],
        ),
        (
            cmds.SetEeTarget,
            {"name": "ee", "position": [0.3, 0, 1.2], "rpy": [0, 0, 0]},
            "position",
            [[math.nan, 0, 0], [10, 0, 0]],
        ),
        (cmds.SetGaze, {"point": [2, 0, 1]}, "point", [[math.inf, 0, 0], [0, 0]]),
        (
            cmds.SetMpc,
            {"horizon_steps": 10, "weights": {"w_x": 1.0}},
            "weights",
            [{"w_x": math.nan}, {"w_x": -1.0}, {"bad name": 1.0}],
        ),
        (cmds.SetController, {"kind": "decoupled"}, "kind", ["lqr"]),
    ],
)
def test_good_accepted_bad_rejected_with_field_and_value(cls, good, bad_field, bad_values):
    cls.model_validate(good)
    for bad in bad_values:
        with pytest.raises(ValidationError) as info:
            cls.model_validate({**good, bad_field: bad})
        message = cmds.describe_error(info.value)
        assert bad_field in message, message


@pytest.mark.parametrize("cls", [cmds.SetDrive, cmds.Reset, cmds.Pause, cmds.SetCompare])
def test_unknown_fields_rejected(cls):
    payload = {"v": 0.1} if cls is cmds.SetDrive else {}
    if cls is cmds.SetCompare:
        payload = {"enabled": True}
    with pytest.raises(ValidationError) as info:
        cls.model_validate({**payload, "surprise": 1})
    assert "surprise" in cmds.describe_error(info.value)


def test_json_nan_and_overflow_tokens_rejected():
    """Python's json accepts NaN / Infinity / 1e999 tokens: the models must refuse them."""
    for text in ('{"v": NaN}', '{"v": Infinity}', '{"v": 1e999}', '{"v": -1e999}'):
        with pytest.raises(ValidationError):
            cmds.SetDrive.model_validate(json.loads(text))
        with pytest.raises(ValidationError):
            cmds.SetDrive.model_validate_json(text)


def test_commands_are_immutable_and_round_trip_by_type_name():
    cmd = cmds.parse_command("set_drive", {"v": 0.3, "omega": 0.1})
    assert cmd == cmds.SetDrive(v=0.3, omega=0.1)
    with pytest.raises(ValidationError):
        cmd.v = 1.0  # frozen
    as_dict = cmds.command_to_dict(cmd)
    assert as_dict == {"type": "set_drive", "v": 0.3, "omega": 0.1}
    kind = as_dict.pop("type")
    assert cmds.parse_command(kind, as_dict) == cmd
    for name, cls in cmds.COMMAND_TYPES.items():
        assert cls.type_name() == name
    with pytest.raises(cmds.UnknownCommandError, match="known"):
        cmds.parse_command("launch", {})


def test_defaults():
    assert cmds.Step().n == 1
    assert cmds.SetGoal(x=1.0).heading is None
    assert cmds.SetEeTarget(name="ee", position=(0.1, 0.0, 1.0)).rpy == (0.0, 0.0, 0.0)


def test_no_coercion_but_ints_for_floats_and_arrays_for_vectors():
    """Strict models (the Zenoh decoder uses them too): `true` / "0.3" are not numbers."""
    for bad in ({"v": True}, {"v": "0.3"}, {"v": 0.1, "omega": None}):
        with pytest.raises(ValidationError):
            cmds.SetDrive.model_validate(bad)
    for bad in ({"n": True}, {"n": "3"}, {"n": 3.0}):
        with pytest.raises(ValidationError):
            cmds.Step.model_validate(bad)
    with pytest.raises(ValidationError):
        cmds.SetTask.model_validate({"name": "balance", "enabled": 1})
    assert cmds.SetDrive.model_validate({"v": 1}).v == 1.0
    ee = cmds.SetEeTarget.model_validate({"name": "ee", "position": [0, 0, 1]})
    assert ee.position == (0.0, 0.0, 1.0)
    with pytest.raises(ValidationError):
        cmds.SetEeTarget.model_validate({"name": "ee", "position": [0, "0", 1]})


def test_mpc_weights_that_name_settings_get_their_ranges():
    good = cmds.SetMpc.model_validate({"weights": {"horizon_steps": 40.0, "max_iter": 3}})
    assert good.weights == {"horizon_steps": 40.0, "max_iter": 3.0}
    for weights in (
        {"horizon_steps": 0},
        {"horizon_steps": cmds.MAX_HORIZON_STEPS + 1},
        {"horizon_steps": 1e6},
        {"horizon_steps": 7.5},
        {"horizon_steps": [10.0]},
        {"max_iter": 0},
        {"stages_per_tick": 1e5},
        {"tol_rel": 1.5},
        {"dt": 0.02},
        {"lean": 1.0},
    ):
        with pytest.raises(ValidationError) as info:
            cmds.SetMpc.model_validate({"weights": weights})
        assert next(iter(weights)) in cmds.describe_error(info.value), weights
    with pytest.raises(ValidationError):
        cmds.SetMpc.model_validate({"horizon_steps": cmds.MAX_HORIZON_STEPS + 1})
