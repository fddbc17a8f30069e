"""`wheelie warmup` through the CLI: it drives each controller of a robot (real MuJoCo,
Pinocchio, PIQP, numba) without an error, and refuses an unknown robot."""

from __future__ import annotations

import pytest

from server.cli import main as cli_main

pytestmark = pytest.mark.e2e


def test_warmup_ticks_every_controller_of_a_robot(capsys):
    assert cli_main(["warmup", "--robot", "wip7"]) == 0
    err = capsys.readouterr().err
    assert "wip7 / hierarchical" in err and "wip7 / decoupled" in err


def test_warmup_refuses_an_unknown_robot(capsys):
    assert cli_main(["warmup", "--robot", "nope"]) == 2
    assert "unknown robot" in capsys.readouterr().err
