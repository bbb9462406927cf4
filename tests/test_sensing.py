"""Sensors that measure: the Kalman filter at each sensor, the error it knows, the true cost."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from conftest import K_SIGMA

import commsched as cs
from commsched.errors import ConfigError
from commsched.policies import Whittle


def _stable(rng, n, radius=0.9):
    A = rng.uniform(-1.0, 1.0, (n, n))
    return A * radius / np.abs(np.linalg.eigvals(A)).max()


def _fleets():
    """Two fleets with partial measurements: a shared 4 x 4 A seen through two of its four
    states, and per-system 2 x 2 matrices (one slightly unstable) seen through their first
    state with per-system measurement variances."""
    rng = np.random.default_rng(7)
    shared = cs.LinearFleet(_stable(rng, 4), covariance=0.02, systems=6,
                            C=[[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]], R=0.05)
    A = np.stack([[[1.02, 0.2], [0.0, 0.7]], [[0.9, 0.3], [-0.2, 0.8]]] * 3)
    per_system = cs.LinearFleet(A, covariance=np.diag([0.01, 0.04]), C=[[1.0, 0.0]],
                                R=np.array([0.01, 0.01, 0.1, 0.1, 0.5, 0.5]))
    return {"shared": shared, "per-system": per_system}


def _explicit(fleet, slots, delta, runs, steps, seed, kind):
    """x, y, the sensors' filters and the remote estimates, written out (numpy): per step
    the true squared error ||x - x_remote||^2 and the one the sensor knows ||xs - x_remote||^2,
    averaged over systems, shape (runs, steps) each."""
    rng = np.random.default_rng(seed)
    N, n = fleet.systems, fleet.state_dim
    A = np.broadcast_to(fleet.A, (N, n, n))
    kalman = fleet.sensor_filter(0)
    K, Pbar = kalman.per_system("gain"), kalman.per_system("posterior")
    C = np.broadcast_to(fleet.C, (N, *fleet.C.shape[-2:]))
    p = C.shape[1]
    L_v = np.linalg.cholesky(fleet.covariance)
    L_r = np.linalg.cholesky(fleet.R)
    # The filter has run forever: x(0) - xs(0) ~ N(0, Pbar); the remote starts at xs(0).
    x = np.einsum("nij,rnj->rni", np.linalg.cholesky(Pbar), rng.standard_normal((runs, N, n)))
    xs = np.zeros((runs, N, n))
    xr = np.zeros((runs, N, n))
    true = np.zeros((runs, steps))
    known = np.zeros((runs, steps))
    period = -(-N // slots)
    for k in range(steps):
        true[:, k] = ((x - xr) ** 2).sum(-1).mean(-1)
        eps = ((xs - xr) ** 2).sum(-1)
        known[:, k] = eps.mean(-1)
        if kind == "round-robin":
            block = k % period
            slot = np.zeros(N, dtype=bool)
            slot[block * slots:(block + 1) * slots] = True
            slot = np.broadcast_to(slot, (runs, N))
        else:                       # top-K of the known error, ties to the lowest index
            order = np.argsort(-eps, axis=1, kind="stable")[:, :slots]
            slot = np.zeros((runs, N), dtype=bool)
            np.put_along_axis(slot, order, True, axis=1)
        sent = slot & (eps >= delta)
        xr = np.where(sent[..., None], np.einsum("nij,rnj->rni", A, xs),
                      np.einsum("nij,rnj->rni", A, xr))
        x = np.einsum("nij,rnj->rni", A, x) + np.einsum(
            "nij,rnj->rni", L_v, rng.standard_normal((runs, N, n)))
        y = np.einsum("npi,rni->rnp", C, x) + np.einsum(
            "npq,rnq->rnp", L_r, rng.standard_normal((runs, N, p)))
        predicted = np.einsum("nij,rnj->rni", A, xs)
        xs = predicted + np.einsum("nip,rnp->rni", K,
                                   y - np.einsum("npi,rni->rnp", C, predicted))
    return true, known


def test_the_steady_state_filter_solves_the_riccati_equation():
    fleet = _fleets()["shared"]
    f = fleet.sensor_filter(0)
    A, Sigma, C, R = fleet.A, fleet.covariance[0], fleet.C, fleet.R[0]
    P = f.prior[0]
    S = C @ P @ C.T + R
    K = P @ C.T @ np.linalg.inv(S)
    np.testing.assert_allclose(A @ (P - K @ S @ K.T) @ A.T + Sigma, P, atol=1e-12)
    np.testing.assert_allclose(f.gain[0], K, atol=1e-12)
    np.testing.assert_allclose(f.posterior[0], P - K @ S @ K.T, atol=1e-12)
    # The residual's factor reproduces K S K^T, a singular covariance (rank p = 2).
    L = fleet._factors[0][0][0]
    np.testing.assert_allclose(L @ L.T, K @ S @ K.T, atol=1e-14)
    np.testing.assert_allclose(fleet.parameters(0).covariance[0], K @ S @ K.T, atol=1e-14)
    assert np.linalg.matrix_rank(fleet.parameters(0).covariance[0], tol=1e-12) == 2
    np.testing.assert_allclose(fleet.parameters(0).filter_error, np.trace(P - K @ S @ K.T))
    # Telescoping: Pbar + K S K^T = A Pbar A^T + Sigma (the prior).
    np.testing.assert_allclose(f.posterior[0] + K @ S @ K.T,
                               A @ f.posterior[0] @ A.T + Sigma, atol=1e-12)
    # scipy's DARE, as python-control's dlqe would give it.
    np.testing.assert_allclose(P, scipy.linalg.solve_discrete_are(A.T, C.T, Sigma, R))


@pytest.mark.parametrize("name", ["shared", "per-system"])
@pytest.mark.parametrize("kind", ["round-robin", "predictive"])
def test_true_cost_is_the_known_error_plus_the_filters_error(name, kind):
    """E||x - x_remote||^2 = E||eps||^2 + tr Pbar against an explicit simulation of x, y,
    the filters and the remote estimates; the product's numbers agree with it."""
    fleet = _fleets()[name]
    runs, steps, slots, delta = 400, 60, 2, 0.02
    true, known = _explicit(fleet, slots, delta, runs, steps, seed=11, kind=kind)
    offset = fleet.parameters(0).filter_error.mean()
    # The identity, on the same samples (paired).
    difference = (true - known).mean(axis=1)
    assert abs(difference.mean() - offset) < K_SIGMA * difference.std(ddof=1) / np.sqrt(runs)
    # The product's simulation (its own noise) against the explicit one.
    policy = cs.RoundRobin(slots, delta) if kind == "round-robin" else cs.Predictive(slots,
                                                                                     delta)
    result = cs.simulate(fleet, [policy], runs=runs, steps=steps, seed=5, backend="numpy")
    ours = result.phase_run_mean[0, :, 0]
    theirs = true.mean(axis=1)
    spread = np.sqrt(ours.var(ddof=1) / runs + theirs.var(ddof=1) / runs)
    assert abs(ours.mean() - theirs.mean()) < K_SIGMA * spread


def test_identity_sensors_with_vanishing_noise_are_the_full_state_fleet():
    rng = np.random.default_rng(3)
    A = _stable(rng, 4)
    policies = lambda: [cs.RoundRobin(5, 0.1), cs.Predictive(2, 0.1)]  # noqa: E731
    full = cs.simulate(cs.LinearFleet(A, covariance=0.01, systems=20), policies(), runs=100,
                       steps=100, seed=1, backend="numpy")
    measured = cs.simulate(cs.LinearFleet(A, covariance=0.01, systems=20, C=np.eye(4),
                                          R=1e-10), policies(), runs=100, steps=100, seed=1,
                           backend="numpy")
    a, b = full.phase_run_mean[:, :, 0], measured.phase_run_mean[:, :, 0]
    assert np.all(np.abs(a.mean(1) - b.mean(1)) < K_SIGMA * a.std(1, ddof=1) / 10)
    np.testing.assert_allclose(b, a, rtol=1e-6)


def test_engines_agree_bit_for_bit_on_the_known_error():
    fleet = _fleets()["shared"]
    policies = lambda: [cs.RoundRobin(2, 0.02), Whittle(2, 0.02)]  # noqa: E731
    a = cs.simulate(fleet, policies(), runs=30, steps=50, seed=3, backend="numpy",
                    per_system=True)
    b = cs.simulate(fleet, policies(), runs=30, steps=50, seed=3, backend="numba",
                    per_system=True)
    assert b.engine == "numba"
    np.testing.assert_array_equal(a.transmissions, b.transmissions)
    np.testing.assert_array_equal(a.system_mean, b.system_mean)
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-13, atol=0)


def test_without_sensing_nothing_changes():
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    fleet = cs.LinearFleet(A, covariance=0.1, systems=6)
    assert not fleet.measuring and fleet.sensor_filter(0) is None
    assert fleet.parameters(0).filter_error is None
    assert fleet.process(0) is fleet.parameters(0)


@pytest.mark.parametrize("kwargs, field", [
    ({"C": [[1.0, 0.0]]}, "R"),
    ({"C": [[1.0, 0.0, 0.0]], "R": 0.1}, "C"),
    ({"C": [[1.0, 0.0]], "R": -0.1}, "R"),
    ({"C": [[1.0, 0.0]], "R": [[0.1, 0.0], [0.0, 0.1]]}, "R"),
    ({"C": [[0.0, 1.0]], "R": 0.1, "A": [[1.1, 0.0], [0.0, 0.5]]}, "C"),
    ({"C": [[1.0, 0.0]], "R": 0.1, "mean": 0.1}, "mean"),
])
def test_bad_sensing_names_its_field(kwargs, field):
    arguments = {"A": [[0.9, 0.1], [0.0, 0.8]], "covariance": 0.1, "systems": 3, **kwargs}
    with pytest.raises(ConfigError, match=rf"^{field}"):
        cs.LinearFleet(np.asarray(arguments.pop("A")), **arguments)


# -- bounds, exact expectations and criteria -------------------------------------------------

def test_exact_periodic_expectations_add_the_filters_error():
    """advise's exact round-robin numbers at delta = 0 for measuring sensors: just before a
    slot (age T) it is tr(A^T Pbar A^T') + sum_{j<T} tr(A^j Sigma A^j') (the telescoped
    form), and the long-run mean matches the simulation."""
    from commsched.experiments.runner import analyse_model
    fleet = _fleets()["per-system"]
    parameters = fleet.parameters(0)
    report = analyse_model(parameters, 0.0, 2, 1, simulate_schemes=False)
    kalman, sigma = fleet.sensor_filter(0), fleet.process(0).covariance
    period = 3
    for i, row in enumerate(report["systems"]):
        A = fleet.A[i]
        power = np.linalg.matrix_power(A, period)
        expected = np.trace(power @ kalman.per_system("posterior")[i] @ power.T) + sum(
            np.trace(np.linalg.matrix_power(A, j) @ sigma[i] @ np.linalg.matrix_power(A, j).T)
            for j in range(period))
        assert row["periodic_expectation_delta0"] == pytest.approx(expected, rel=1e-10)
        assert row["filter_error"] == pytest.approx(parameters.filter_error[i])
        assert row["periodic_bound"] >= row["periodic_expectation_delta0"] * (1 - 1e-12)
    result = cs.simulate(fleet, [cs.RoundRobin(2, 0.0)], runs=400, steps=120, seed=2,
                         backend="numpy", traces=True)
    per_run = result.squared_error[0][:, 21:, :].mean(axis=1)      # (R, N), after a start
    exact = np.array([row["periodic_mean_delta0"] for row in report["systems"]])
    error = per_run.std(axis=0, ddof=1) / np.sqrt(per_run.shape[0])
    assert np.all(np.abs(per_run.mean(axis=0) - exact) < K_SIGMA * error)


def test_bounds_and_criteria_of_measuring_sensors_add_the_filters_error():
    from commsched.bounds import bound_criterion
    from commsched.criteria import phase_bounds, simulation_criterion
    from commsched.systems import SystemParameters
    fleet = _fleets()["shared"]
    measured = fleet.parameters(0)
    known = SystemParameters(measured.A, measured.covariance, measured.mean)
    with_filter = phase_bounds(measured, 0.02, 2, 1)
    without = phase_bounds(known, 0.02, 2, 1)
    top = measured.filter_error.max()
    assert with_filter["periodic_worst"] == pytest.approx(without["periodic_worst"] + top)
    for key in ("predictive", "predictive_printed", "predictive_group_max"):
        assert with_filter[key] == pytest.approx(without[key] + top)
    _, values = bound_criterion(measured.A, measured.covariance, 0.02, 2, 1,
                                filter_error=measured.filter_error)
    assert values["predictive"] == pytest.approx(with_filter["predictive"])
    # The simulation criterion's numbers are the true errors of the measuring fleet.
    _, details = simulation_criterion(measured, 0.02, 2, 1, horizon=80, runs=50, seed=4)
    _, plain = simulation_criterion(known, 0.02, 2, 1, horizon=80, runs=50, seed=4)
    for name in ("round-robin", "predictive"):
        assert details[name]["mean"] == pytest.approx(plain[name]["mean"] + top)


# -- scenario files --------------------------------------------------------------------------

def _measured_scenario(sensing: dict, noise: dict | None = None) -> dict:
    return {"scenario": {"systems": 6, "state_dim": 2, "steps": 40, "runs": 10,
                         "delta": 0.05},
            "dynamics": {"kind": "matrices", "A": [[0.9, 0.1], [0.0, 0.8]]},
            "noise": noise or {"variance": 0.1}, "sensing": sensing,
            "network": {"slots_periodic": 2, "slots_predictive": 1},
            "policy": [{"kind": "round-robin"}, {"kind": "predictive"}]}


def test_a_scenario_with_sensing_runs_and_reports_the_filters_error():
    from commsched.experiments.scenario import Scenario, build_plant
    scenario = Scenario.from_dict(_measured_scenario({"C": [[1.0, 0.0]], "R": 0.05}))
    plant = build_plant(scenario)
    assert plant.measuring
    assert scenario.to_dict()["sensing"] == {"C": [[1.0, 0.0]], "R": 0.05,
                                             "filtering": "sensor"}
    result = cs.run(scenario)
    phase = result.summary()["phases"][0]
    assert phase["sensing"]["filter_error"] == pytest.approx(
        list(plant.parameters(0).filter_error))
    # Without [sensing] the resolved configuration has no such section.
    plain = _measured_scenario({})
    del plain["sensing"]
    assert "sensing" not in Scenario.from_dict(plain).to_dict()


@pytest.mark.parametrize("sensing, noise, message", [
    ({"C": [[1.0, 0.0]]}, None, r"^sensing\.R: expected"),
    ({"C": [[1.0, 0.0, 0.0]], "R": 0.1}, None, r"^sensing\.C: expected"),
    ({"C": [[1.0, 0.0]], "R": [0.1, 0.2]}, None, r"^sensing\.R: expected"),
    ({"R": 0.1, "gain": 2}, None, r"^sensing\.gain"),
    ({"C": [[1.0, 0.0]], "R": 0.1}, {"variance": 0.1, "mean": 0.5}, r"^noise\.mean"),
])
def test_bad_sensing_tables_name_their_field(sensing, noise, message):
    from commsched.experiments.scenario import Scenario, build_plant
    with pytest.raises(ConfigError, match=message):
        build_plant(Scenario.from_dict(_measured_scenario(sensing, noise)))


# -- the estimator's filter with intermittent observations ------------------------------------

def _scalar(loss_free: bool = False, **kwargs):
    return cs.LinearFleet(np.array([[1.1]]), covariance=1.0, systems=4, C=[[1.0]], R=0.5,
                          filtering="estimator", **kwargs)


def test_critical_loss_of_the_estimators_filter():
    """A = 1.1 and round-robin with T = 2 under Bernoulli loss p: the exact expectation
    (advise's) is finite iff p * 1.1^4 < 1 (p_c = 0.683), and the simulation matches it at
    p = 0.4."""
    from commsched.channels import Bernoulli
    from commsched.experiments.runner import analyse_model
    fleet = _scalar()
    parameters = fleet.parameters(0)
    means = {}
    for loss in (0.4, 0.6, 0.75):
        report = analyse_model(parameters, 0.0, 2, 1, simulate_schemes=False,
                               channel=Bernoulli(loss))
        means[loss] = np.array([row["periodic_mean_delta0"] for row in report["systems"]])
    assert np.all(np.isfinite(means[0.6])) and np.all(means[0.6] > means[0.4])
    assert np.all(np.isinf(means[0.75]))
    result = cs.simulate(fleet, [cs.RoundRobin(2, 0.0)], runs=1500, steps=300, seed=3,
                         channel=Bernoulli(0.4), traces=True)
    assert result.engine == "numpy"
    per_run = result.squared_error[0][:, 50:, :].mean(axis=(1, 2))
    error = per_run.std(ddof=1) / np.sqrt(per_run.size)
    assert abs(per_run.mean() - means[0.4].mean()) < K_SIGMA * error


def test_estimators_filter_of_a_partial_measurement_matches_its_expectation():
    from commsched.channels import Bernoulli
    from commsched.filtering import intermittent_filter_expectation
    A = np.array([[1.0, 0.1], [0.0, 0.95]])
    fleet = cs.LinearFleet(A, covariance=0.01, systems=6, C=[[1.0, 0.0]], R=0.05,
                           filtering="estimator")
    _, exact = intermittent_filter_expectation(A, fleet.process(0).covariance, fleet.C,
                                               fleet.R, 3, 0.3)
    result = cs.simulate(fleet, [cs.RoundRobin(2, 0.0)], runs=300, steps=200, seed=4,
                         channel=Bernoulli(0.3), traces=True)
    per_run = result.squared_error[0][:, 50:, :].mean(axis=(1, 2))
    error = per_run.std(ddof=1) / np.sqrt(per_run.size)
    assert abs(per_run.mean() - exact.mean()) < K_SIGMA * error


def test_estimators_filter_with_exact_measurements_is_the_full_state_fleet():
    from commsched.channels import Bernoulli
    full = cs.LinearFleet(np.array([[1.1]]), covariance=1.0, systems=4)
    exact = cs.LinearFleet(np.array([[1.1]]), covariance=1.0, systems=4, C=[[1.0]], R=1e-12,
                           filtering="estimator")
    policies = [cs.RoundRobin(2, 0.0), cs.Predictive(1, 0.5)]
    a = cs.simulate(full, policies, runs=50, steps=60, seed=1, channel=Bernoulli(0.2),
                    backend="numpy")
    b = cs.simulate(exact, policies, runs=50, steps=60, seed=1, channel=Bernoulli(0.2))
    np.testing.assert_allclose(b.mean[0], a.mean[0], rtol=1e-6)
    with pytest.raises(ConfigError, match="^reset"):
        cs.simulate(exact, policies, runs=2, steps=5, reset="zero")
    with pytest.raises(ConfigError, match="^filtering"):
        cs.LinearFleet(np.array([[1.1]]), covariance=1.0, systems=4, filtering="estimator")
