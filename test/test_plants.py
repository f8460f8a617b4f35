"""Plants against facts that could fail: kinematics, energy decay, RK4 order, friction limits, backends."""

import numpy as np
import pytest
import torch

from cert_mppi_ros.core.dynamics import RK4Discretization, rk4_step
from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.plants import BicycleParams, Duffing, KinematicBicycle, make_plant


def test_straight_line_at_constant_speed():
    plant = KinematicBicycle(BicycleParams(drag=0.0))
    heading = 0.3
    x = np.array([[1.0, -2.0, heading, 8.0]])
    u, xi = np.zeros((1, 2)), np.array([[0.9, 0.0]])
    dt, steps = 0.02, 250
    for k in range(steps):
        x = rk4_step(plant, k * dt, x, u, xi, dt)
    t = dt * steps
    expected = [1.0 + 8.0 * t * np.cos(heading), -2.0 + 8.0 * t * np.sin(heading), heading, 8.0]
    np.testing.assert_allclose(x[0], expected, atol=1e-9)


def test_wind_drifts_sideways_by_gain_times_wind():
    plant = KinematicBicycle(BicycleParams(drag=0.0))
    x = np.array([[0.0, 0.0, 0.0, 5.0]])
    for k in range(100):
        x = rk4_step(plant, k * 0.02, x, np.zeros((1, 2)), np.array([[0.9, 6.0]]), 0.02)
    # two seconds of 6 m/s lateral wind at k_w = 0.05 -> 0.6 m to the left, no heading change
    assert x[0, 1] == pytest.approx(2.0 * plant.params.wind_gain * 6.0, abs=1e-9)
    assert x[0, 2] == pytest.approx(0.0, abs=1e-12)


def test_friction_limit_binds_in_hard_turn():
    plant = KinematicBicycle()
    v = 15.0
    state = np.array([[0.0, 0.0, 0.0, v], [0.0, 0.0, 0.0, v]])
    control = np.array([[0.5, 0.0], [0.5, 0.0]])  # full lock at 15 m/s asks for ~49 m/s^2
    xi = np.array([[0.3, 0.0], [0.9, 0.0]])
    yaw_rate = plant.derivative(0.0, state, control, xi)[:, 2]
    lateral = yaw_rate * v
    g = plant.params.gravity
    asked = v**2 * np.tan(0.5) / plant.params.wheelbase
    assert asked > 3 * 0.9 * g
    assert np.all(lateral < xi[:, 0] * g)  # bounded by mu g
    assert lateral[0] > 0.99 * 0.3 * g  # and saturated at the limit
    assert lateral[1] > 2.5 * lateral[0]  # so the friction drop really changes the response


def test_longitudinal_acceleration_limited_by_friction():
    plant = KinematicBicycle(BicycleParams(drag=0.0))
    deriv = plant.derivative(
        0.0, np.array([[0, 0, 0, 10.0]]), np.array([[0.0, -4.0]]), np.array([[0.3, 0.0]])
    )
    # asked for -4 m/s^2, got mu g tanh(-4 / (mu g)) = -2.58 m/s^2, inside the friction limit
    assert -0.3 * 9.81 < deriv[0, 3] < -0.8 * 0.3 * 9.81


def test_controls_are_clipped_to_limits():
    plant = KinematicBicycle()
    s, xi = np.array([[0, 0, 0, 10.0]]), np.array([[0.9, 0.0]])
    np.testing.assert_array_equal(
        plant.derivative(0, s, np.array([[3.0, 10.0]]), xi),
        plant.derivative(0, s, np.array([[0.5, 3.0]]), xi),
    )


def test_duffing_energy_decays_without_forcing():
    plant = Duffing()
    x = np.array([[1.5, 0.0], [-0.7, 1.2]])
    u, xi = np.zeros((2, 1)), np.zeros((2, 1))
    energies = [plant.energy(x)]
    for k in range(1500):
        x = rk4_step(plant, k * 0.02, x, u, xi, 0.02)
        energies.append(plant.energy(x))
    energies = np.array(energies)
    assert np.all(np.diff(energies, axis=0) <= 1e-12)
    assert np.all(energies[-1] < 0.2 * energies[0])


def test_duffing_disturbance_is_harmonic():
    plant = Duffing()
    t = np.array([0.0, 1.0, 2.5])
    np.testing.assert_allclose(plant.disturbance(t, np.full((3, 1), 0.4)), 0.4 * np.cos(1.2 * t))


@pytest.mark.parametrize("benchmark", ["bicycle", "duffing"])
def test_rk4_is_fourth_order(benchmark):
    plant = make_plant(benchmark)
    if benchmark == "bicycle":
        x0, u, xi = np.array([[0.0, 0.0, 0.2, 6.0]]), np.array([[0.15, 0.5]]), np.array([[0.6, 2.0]])
    else:
        x0, u, xi = np.array([[1.0, -0.5]]), np.array([[0.3]]), np.array([[0.8]])
    horizon = 2.0

    def integrate(steps):
        h, x = horizon / steps, x0
        for k in range(steps):
            x = rk4_step(plant, k * h, x, u, xi, h)
        return x

    reference = integrate(4096)
    errors = [np.abs(integrate(n) - reference).max() for n in (16, 32, 64)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders > 3.7), orders


@pytest.mark.parametrize("benchmark", ["bicycle", "duffing"])
def test_numpy_and_torch_give_the_same_derivative(benchmark):
    plant = make_plant(benchmark)
    rng = np.random.default_rng(3)
    x = rng.normal(size=(7, plant.state_dim))
    u = rng.normal(size=(7, plant.control_dim))
    xi = rng.uniform(plant.extrinsic_low, plant.extrinsic_high, size=(7, plant.extrinsic_dim))
    t = rng.uniform(0, 10, size=7)
    ref = plant.derivative(t, x, u, xi)
    got = plant.derivative(*(torch.from_numpy(a) for a in (t, x, u, xi))).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_rk4_discretization_substeps():
    plant = make_plant("duffing")
    x, u, xi = np.array([[1.0, 0.0]]), np.zeros((1, 1)), np.zeros((1, 1))
    one = RK4Discretization(plant, substeps=4).step(0.0, x, u, xi, 0.08)
    four = x
    for k in range(4):
        four = rk4_step(plant, k * 0.02, four, u, xi, 0.02)
    np.testing.assert_allclose(one, four, rtol=1e-14)
    with pytest.raises(ConfigError, match="substeps"):
        RK4Discretization(plant, substeps=0)


def test_unknown_benchmark_and_bad_params_are_named():
    with pytest.raises(ConfigError, match="'car'"):
        make_plant("car")
    with pytest.raises(ConfigError, match="wheelbase"):
        BicycleParams(wheelbase=-1.0)


def test_plant_parameters_are_parameters_with_clear_errors():
    from cert_mppi_ros.plants import parameter_mismatch, plant_parameters

    car = make_plant("bicycle", {"wheelbase": 2.7, "accel_max": 2})
    assert car.params.wheelbase == 2.7 and car.control_high.tolist() == [0.5, 2.0]
    assert plant_parameters(car)["drag"] == BicycleParams().drag
    assert parameter_mismatch(plant_parameters(car), car) == {}
    assert parameter_mismatch(None, car) == {"wheelbase": (2.5, 2.7), "accel_max": (3.0, 2.0)}
    with pytest.raises(ConfigError, match=r"bicycle parameter 'wheel_base' is unknown; expected one of"):
        make_plant("bicycle", {"wheel_base": 2.7})
    with pytest.raises(ConfigError, match=r"wheelbase=nan must be a finite number"):
        make_plant("bicycle", {"wheelbase": float("nan")})
    with pytest.raises(ConfigError, match=r"wheelbase=-1\.0 must be a finite number > 0"):
        make_plant("bicycle", {"wheelbase": -1.0})
    assert make_plant("duffing", {"damping": 0.5}).params.damping == 0.5
