"""One model, two engines: MuJoCo and Pinocchio from the same MJCF agree (100 random states)."""

import numpy as np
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


@pytest.mark.parametrize("name", ["krang", "wip7"])
def test_state_conversion_round_trips_and_matches_the_velocity_map(name):
    """mj_to_pin (compiled for a free root) against pin_to_mj and the numpy velocity map."""
    robot = load_robot(name, cup=False)
    rng = np.random.default_rng(3)
    for _ in range(50):
        qpos = robot.initial_qpos() + rng.uniform(-0.5, 0.5, robot.mj_model.nq)
        if robot.has_free_root:
            qpos[3:7] /= np.linalg.norm(qpos[3:7])
        qvel = rng.normal(size=robot.mj_model.nv)
        q, v = robot.mj_to_pin(qpos, qvel)
        np.testing.assert_allclose(
            v, robot.velocity_map_pin_to_mj(qpos) @ qvel[: len(v)], atol=1e-14
        )
        qpos_back, qvel_back = robot.pin_to_mj(q, v)
        np.testing.assert_allclose(qpos_back, qpos[: len(q)], atol=1e-15)
        np.testing.assert_allclose(qvel_back, qvel[: len(v)], atol=1e-14)
