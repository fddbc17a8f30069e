"""One model, two engines: MuJoCo and Pinocchio from the same MJCF agree (100 random states)."""

import pytest

from controllers.dynamics import WipModel
from robots import engine_agreement, load_robot


@pytest.mark.parametrize("name", ["krang", "wip7"])
def test_mass_matrix_and_bias_agree_on_100_random_states(name):
    robot = load_robot(name, cup=False)
    assert engine_agreement(robot, n_states=100, seed=1) <= 1e-8


@pytest.mark.parametrize("name", ["krang", "wip7"])
def test_wheel_torque_map_round_trips(name):
    """eq 5 and its inverse: (τL, τR) → (τ0, τ1) → (τL, τR)."""
    wip = WipModel.from_robot(load_robot(name, cup=False))
    wheels = [37.0, -12.0][: len(wip.act_wheels)]
    tau0, tau1 = wip.tau01_from_wheels(wheels)
    assert list(wip.wheels_from_tau01(tau0, tau1)) == pytest.approx(wheels)
    assert tau1 == pytest.approx(-sum(wheels))
