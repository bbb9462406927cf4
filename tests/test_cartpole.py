"""The MuJoCo cart-pole fleet: physics, controller, mass change, holds, identification,
balance check, and the two cart-pole experiments end to end on small sizes."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import scipy.linalg
from conftest import scenario_text

from commsched import ConfigError, Plant
from commsched.systems.cartpole import CartHold, CartPoleConstants, CartPoleFleet, MassChange
from commsched.systems.cartpole.model import CartPolePhysics
from commsched.systems.cartpole.report import PoleFellWarning

#: Small identification logs: these tests check behaviour, not identification accuracy.
SMALL = {"identification_runs": 2, "identification_steps": 200, "settle_steps": 50}


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.Generator(np.random.SFC64(seed))


# -- the physics -------------------------------------------------------------------------

def test_one_model_holds_every_cart_and_has_no_contacts():
    import mujoco
    physics = CartPolePhysics(5, CartPoleConstants(), 0.002)
    assert (physics.model.nq, physics.model.nv, physics.model.nu) == (10, 10, 5)
    assert physics.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    state = np.zeros((5, 4))
    state[:, 1] = np.linspace(-0.3, 0.3, 5)
    physics.set_state(state)
    physics.step(50)
    assert physics.data.ncon == 0


def test_named_accessors_read_back_the_state():
    physics = CartPolePhysics(3, CartPoleConstants(), 0.002)
    state = np.random.default_rng(0).normal(size=(3, 4))
    physics.set_state(state)
    np.testing.assert_array_equal(physics.state(), state)
    np.testing.assert_array_equal(physics.cart_position(), state[:, 0])
    np.testing.assert_array_equal(physics.pole_angle(), state[:, 1])
    np.testing.assert_array_equal(physics.cart_velocity(), state[:, 2])
    np.testing.assert_array_equal(physics.pole_angular_velocity(), state[:, 3])
    np.testing.assert_allclose(physics.cart_mass(), 1.0)


def test_linearisation_matches_the_analytic_cart_pole():
    # Lagrange's equations of a cart (M) with a uniform rod (m, centre of mass at l,
    # inertia I) linearised upright: [[M+m, m l], [m l, m l^2 + I]] [x'', th''] =
    # [F, m g l th]; discretised exactly with a zero-order hold over the controller period.
    fleet = CartPoleFleet(systems=1)
    c = fleet.constants
    M, m, half, inertia, g = (c.cart_mass, c.pole_mass, c.pole_half_length, c.pole_inertia,
                              c.gravity)
    mass_matrix = np.array([[M + m, m * half], [m * half, m * half * half + inertia]])
    inverse = np.linalg.inv(mass_matrix)
    Ac = np.zeros((4, 4))
    Ac[0, 2] = Ac[1, 3] = 1.0
    Ac[2:, 1] = inverse @ [0.0, m * g * half]
    Bc = np.zeros((4, 1))
    Bc[2:, 0] = inverse @ [1.0, 0.0]
    block = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((1, 5))]])
                              * fleet.controller_period)
    A, B = fleet.linearised_model()
    # MuJoCo's semi-implicit Euler differs from the exact flow by O(dt) per unit time.
    np.testing.assert_allclose(A, block[:4, :4], atol=1e-3)
    np.testing.assert_allclose(B, block[:4, 4:], atol=1e-4)


def test_lqr_gain_matches_python_control_and_stabilises():
    control = pytest.importorskip("control")
    fleet = CartPoleFleet(systems=1)
    A, B = fleet.linearised_model()
    K, _, _ = control.dlqr(A, B, np.diag(fleet.state_cost), fleet.input_cost)
    np.testing.assert_allclose(fleet.gain, np.asarray(K)[0], rtol=1e-8)
    for mass in (fleet.constants.cart_mass, fleet.constants.cart_mass / 3):
        assert np.abs(np.linalg.eigvals(fleet.closed_loop_matrix(mass))).max() < 1


def test_the_controller_balances_every_pole():
    fleet = CartPoleFleet(systems=4, **SMALL)
    states, balance = fleet.simulate_states(3, 300, _rng())
    assert states.shape == (3, 301, 4, 4)
    assert balance.all_balanced and balance.fallen == []
    assert balance.max_abs_angle.max() < fleet.angle_bound
    assert np.abs(states[..., 0]).max() < 1.0  # the carts stay near their set point


def test_small_motions_follow_the_linearised_closed_loop():
    fleet = CartPoleFleet(systems=2, sine_amplitude=0.0, input_noise_std=0.0,
                          settle_steps=0, initial_state_std=(0.01, 0.005, 0.01, 0.01))
    states, _ = fleet.simulate_states(1, 100, _rng(1))
    closed_loop = fleet.closed_loop_matrix()
    predicted = np.empty_like(states)
    predicted[:, 0] = states[:, 0]
    for k in range(100):
        predicted[:, k + 1] = predicted[:, k] @ closed_loop.T
    scale = np.abs(states).max()
    assert np.abs(states - predicted).max() < 1e-2 * scale


# -- the mass change ---------------------------------------------------------------------

def test_changing_body_mass_equals_compiling_the_new_mass():
    constants = CartPoleConstants()
    changed = CartPolePhysics(2, constants, 0.002)
    changed.set_cart_mass([1], 1 / 3)
    compiled = CartPolePhysics(2, constants, 0.002, cart_masses=[1.0, 1 / 3])
    unchanged = CartPolePhysics(2, constants, 0.002)
    np.testing.assert_allclose(changed.model.body_subtreemass,
                               compiled.model.body_subtreemass, rtol=1e-12)
    start = np.array([[0.1, 0.05, 0.0, -0.1], [0.1, 0.05, 0.0, -0.1]])
    forces = np.sin(0.05 * np.arange(300))[:, None] * np.array([1.0, 1.0])
    for physics in (changed, compiled, unchanged):
        physics.set_state(start)
        for force in forces:
            physics.set_motor_force(force)
            physics.step()
    np.testing.assert_allclose(changed.state(), compiled.state(), rtol=0, atol=1e-12)
    assert np.abs(changed.state()[1] - unchanged.state()[1]).max() > 1e-2
    np.testing.assert_array_equal(changed.state()[0], unchanged.state()[0])


def test_a_fleet_mass_change_acts_from_its_step_on_and_only_on_its_carts():
    change = MassChange(step=20, systems=[1], factor=3.0)
    with_change = CartPoleFleet(systems=2, mass_changes=[change], **SMALL)
    without = CartPoleFleet(systems=2, **SMALL)
    assert with_change.change_steps == (20,)
    a, _ = with_change.simulate_states(2, 40, _rng(3))
    b, _ = without.simulate_states(2, 40, _rng(3))
    np.testing.assert_array_equal(a[:, :21], b[:, :21])   # x(step) is not affected yet
    assert np.abs(a[:, 21:, 1] - b[:, 21:, 1]).max() > 1e-6
    np.testing.assert_array_equal(a[:, :, 0], b[:, :, 0])  # carts never interact


# -- identification and residuals --------------------------------------------------------

def test_identification_recovers_the_linearised_closed_loop_before_and_after():
    # Without the sine the closed loop is linear up to small-angle terms, so least squares
    # on noisy logs must find the linearisation (a few per cent: sampling error).
    fleet = CartPoleFleet(systems=3, sine_amplitude=0.0, identification_runs=4,
                          identification_steps=500, settle_steps=50,
                          mass_changes=[MassChange(10, [2], 3.0)])
    report = fleet.identification_report()
    before, after = report["phases"]
    assert max(before["distance_to_linearised_closed_loop"]) < 0.1
    assert max(after["distance_to_linearised_closed_loop"]) < 0.1
    light = fleet.parameters(10).A[2]
    nominal = fleet.closed_loop_matrix()
    assert np.linalg.norm(light - nominal, 2) > 5 * np.linalg.norm(
        light - fleet.closed_loop_matrix(1 / 3), 2)
    json.dumps(report)


def test_residuals_are_the_one_step_errors_of_the_identified_model():
    fleet = CartPoleFleet(systems=3, mass_changes=[MassChange(15, [0], 3.0)], **SMALL)
    assert isinstance(fleet, Plant)
    residuals = np.stack(list(fleet.residuals(2, 30, _rng(5))), axis=1)
    states, _ = fleet.simulate_states(2, 30, _rng(5))
    for k in range(30):
        A = fleet.parameters(k).A
        expected = states[:, k + 1] - np.einsum("nij,rnj->rni", A, states[:, k])
        np.testing.assert_allclose(residuals[:, k], expected, rtol=0, atol=1e-12)
    again = np.stack(list(fleet.residuals(2, 30, _rng(5))), axis=1)
    np.testing.assert_array_equal(residuals, again)
    other = np.stack(list(fleet.residuals(2, 30, _rng(6))), axis=1)
    assert not np.allclose(residuals, other)


def test_the_identified_model_is_deterministic_under_its_seed():
    first = CartPoleFleet(systems=2, identification_seed=4, **SMALL).parameters(0)
    second = CartPoleFleet(systems=2, identification_seed=4, **SMALL).parameters(0)
    third = CartPoleFleet(systems=2, identification_seed=5, **SMALL).parameters(0)
    np.testing.assert_array_equal(first.A, second.A)
    assert not np.array_equal(first.A, third.A)


# -- the held cart -----------------------------------------------------------------------

def test_a_held_cart_stays_at_its_position_and_its_estimator_keeps_the_free_model():
    hold = CartHold(system=2, position=0.8)
    held = CartPoleFleet(systems=3, holds=[hold], **SMALL)
    free = CartPoleFleet(systems=3, **SMALL)
    for _ in held.residuals(4, 200, _rng(7)):
        pass
    observed = held.balance_report().held_positions()
    assert observed[2]["mean_position_m"] == pytest.approx(0.8, abs=0.05)
    assert held.balance_report().all_balanced
    parameters = held.parameters(0)
    np.testing.assert_array_equal(parameters.A, free.parameters(0).A)
    mean_norm = np.linalg.norm(parameters.mean, axis=1)
    assert mean_norm[2] > 10 * mean_norm[:2].max()  # the non-zero-mean load disturbance
    report = held.report()
    assert report["holds"][0]["observed"]["mean_position_m"] == pytest.approx(0.8, abs=0.05)
    json.dumps(report)


def test_a_pole_that_falls_is_reported_not_averaged():
    # A 57 N load switched on at step 5 (holding the cart 20 m away) topples the pole.
    fleet = CartPoleFleet(systems=3, holds=[CartHold(2, 20.0, step=5)], **SMALL)
    with pytest.warns(PoleFellWarning, match=r"left the angle bound.*cart 2"):
        for _ in fleet.residuals(2, 60, _rng(8)):
            pass
    balance = fleet.balance_report()
    assert not balance.all_balanced
    assert balance.fallen == [(0, 2), (1, 2)]
    entries = balance.to_dict()["fallen"]
    assert all(e["first_step"] > 5 and e["max_abs_angle_rad"] > 0.5 for e in entries)
    assert fleet.report()["warnings"]


def test_poles_falling_while_identifying_raise_a_config_error():
    fleet = CartPoleFleet(systems=2, input_noise_std=60.0, **SMALL)
    with pytest.raises(ConfigError, match="identification runs.*input_noise_std"):
        fleet.parameters(0)


# -- validation --------------------------------------------------------------------------

@pytest.mark.parametrize("options, message", [
    ({"controller_period": 0.015}, r"controller_period: expected an integer multiple"),
    ({"sine_amplitude": [1.0, 2.0]}, r"sine_amplitude: expected a number or a list of 3"),
    ({"state_cost": [1.0, 1.0]}, r"state_cost: expected 4 finite numbers"),
    ({"angle_bound": 4.0}, r"angle_bound: expected a bound below pi"),
    ({"mass_changes": [MassChange(5, [3], 3.0)]}, r"mass_changes\[0\]\.systems\[0\]"),
    ({"mass_changes": [MassChange(5, [0], 0.0)]}, r"mass_changes\[0\]\.factor"),
    ({"holds": [CartHold(0, 1.0), CartHold(0, 2.0)]}, r"holds: expected each cart held"),
    ({"constants": CartPoleConstants(cart_mass=1.0), "input_noise_std": -1.0},
     r"input_noise_std: expected a number >= 0"),
])
def test_invalid_settings_name_their_field(options, message):
    with pytest.raises(ConfigError, match=message):
        CartPoleFleet(systems=3, **options)


def test_invalid_constants_name_their_field():
    with pytest.raises(ConfigError, match=r"constants\.pole_mass: expected a number > 0"):
        CartPoleConstants(pole_mass=0.0)


# -- the experiments ---------------------------------------------------------------------

def _small(name: str, **updates):
    from commsched.experiments import get_experiment
    return get_experiment(name).replace({
        "scenario.runs": 3, "scenario.steps": 60, "dynamics.identification_runs": 2,
        "dynamics.identification_steps": 200, "dynamics.settle_steps": 50, **updates})


def test_paper_cartpole_runs_end_to_end():
    from commsched.experiments import run
    scenario = _small("paper-cartpole", **{"change.0.step": 30})
    with warnings.catch_warnings():
        warnings.simplefilter("error", PoleFellWarning)
        summary = run(scenario).summary()
    assert summary["experiment"] == "paper-cartpole"
    assert summary["policies"] == ["round-robin", "predictive", "adaptive-bound",
                                   "adaptive-simulation", "adaptive-detected"]
    assert [(p["start"], p["stop"]) for p in summary["phases"]] == [(0, 30), (30, 60)]
    plant = summary["plant"]
    assert plant["balance"]["all_balanced"] and plant["warnings"] == []
    assert len(plant["identification"]["phases"]) == 2
    assert plant["state"][0] == "cart position [m]"
    assert summary["reproduces_paper"] in (True, False)
    json.dumps(summary)


def test_mager_disturbance_runs_from_a_scenario_file(tmp_path):
    from commsched.cli import main
    config = tmp_path / "held.toml"
    config.write_text(scenario_text({
        "scenario": {"name": "held-small", "systems": 6, "state_dim": 4, "steps": 40,
                     "runs": 2, "delta": 0.01},
        "dynamics": {"kind": "cartpole", "identification_runs": 2,
                     "identification_steps": 200, "settle_steps": 50,
                     "hold": [{"system": 5, "position": 1.0}]},
        "noise": {"input_std": 0.3},
        "network": {"slots_periodic": 3, "slots_predictive": 2},
        "policy": [{"kind": "round-robin"}, {"kind": "predictive"}]}))
    out = tmp_path / "out"
    assert main(["run", "--config", str(config), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["plant"]["holds"][0]["system"] == 5
    assert (out / "figure.png").exists() and (out / "timeseries.parquet").exists()


def test_mager_disturbance_experiment_is_registered_and_runs():
    from commsched.experiments import run
    summary = run(_small("mager-disturbance")).summary()
    assert summary["config"]["dynamics"]["hold"] == [{"system": 19, "position": 1.0}]
    assert summary["config"]["network"] == {"slots_periodic": 3, "slots_predictive": 2}
    assert summary["plant"]["holds"][0]["observed"]["mean_position_m"] == pytest.approx(
        1.0, abs=0.1)


@pytest.mark.parametrize("updates, message", [
    ({"scenario.state_dim": 3}, r"scenario\.state_dim: expected 4"),
    ({"dynamics.wheel_radius": 1.0}, r"dynamics\.wheel_radius: unknown field"),
    ({"dynamics.sine_amplitude": -1.0, "dynamics.controller_period": 0.015},
     r"dynamics\.controller_period"),
    ({"noise.input_std": -1.0}, r"noise\.input_std: expected a number >= 0"),
    ({"change.0.hold_position": 1.0}, r"change\[0\]: expected exactly one of"),
    ({"change.0.systems": [25]}, r"change\[0\]\.systems\[0\]: expected an integer <= 19"),
])
def test_invalid_cartpole_scenarios_name_their_field(updates, message):
    from commsched.experiments import get_experiment
    with pytest.raises(ConfigError, match=message):
        get_experiment("paper-cartpole").replace(updates)


def test_measured_cart_poles_add_their_filters_error_and_report_it():
    """paper-cartpole-measured: the sensors see position and angle only; the cost is the
    known error plus the model's tr Pbar, and the plant reports both the model's and the
    filters' realised error along the MuJoCo trajectories."""
    from commsched.experiments import run
    from commsched.systems.cartpole.measured import MeasuredCartPoles
    scenario = _small("paper-cartpole-measured", **{"change.0.step": 30})
    assert scenario.to_dict()["sensing"]["C"] == [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]
    result = run(scenario)
    summary = result.summary()
    assert summary["policies"] == ["round-robin", "predictive", "adaptive-bound",
                                   "adaptive-simulation"]
    sensing = summary["plant"]["sensing"]
    model = np.array(sensing["filter_error_model"])
    realised = np.array(sensing["filter_error_realised"])
    assert model.shape == (2, 20) and np.all(model > 0)
    assert realised.shape == (20,) and np.all(np.isfinite(realised)) and np.all(realised > 0)
    # The identified model is approximate: its tr Pbar and the realised error agree only in
    # order of magnitude.
    assert 0.1 < realised.mean() / model.mean() < 10
    for phase, trace in zip(summary["phases"], model, strict=True):
        assert phase["sensing"]["filter_error"] == pytest.approx(list(trace))
        for name in ("round-robin", "predictive"):
            assert phase["mean_squared_error"][name]["mean"] > trace.mean()
    # Without [sensing] the experiment is the full-state one.
    plain = _small("paper-cartpole", **{"change.0.step": 30})
    from commsched.experiments.scenario import build_plant
    assert not isinstance(build_plant(plain), MeasuredCartPoles)
    assert isinstance(build_plant(scenario), MeasuredCartPoles)


def test_measured_cart_poles_filter_at_the_sensor_only():
    from commsched.experiments import get_experiment
    from commsched.experiments.scenario import build_plant
    scenario = get_experiment("paper-cartpole-measured").replace(
        {"sensing.filtering": "estimator"})
    with pytest.raises(ConfigError, match=r"^sensing\.filtering: cart-poles filter at the "
                                          r"sensor; expected 'sensor'"):
        build_plant(scenario)
