"""The variance-based scheduler: top K_per by the remote estimator's error covariance."""

from __future__ import annotations

import numpy as np
import pytest

import commsched as cs
from commsched.bounds import age_costs
from commsched.policies import VarianceBased, make_policy
from commsched.policies.variance import remote_covariance_traces

A = np.array([[0.95, 0.2], [-0.2, 0.9]])


def test_the_table_is_the_remote_covariance_by_age():
    covariance = np.stack([0.01 * np.eye(2), 0.3 * np.eye(2)])
    table = remote_covariance_traces(A, covariance, 5, filter_error=np.array([0.1, 0.2]))
    np.testing.assert_allclose(table, age_costs(A, covariance, 5) + [[0.1], [0.2]])
    # A measuring fleet: the remote covariance at age h, from its definition.
    fleet = cs.LinearFleet(A, covariance=0.05, systems=2, C=[[1.0, 0.0]], R=[0.01, 1.0])
    kalman, sigma = fleet.sensor_filter(0), fleet.process(0).covariance[0]
    parameters = fleet.parameters(0)
    table = remote_covariance_traces(A, parameters.covariance, 4, parameters.filter_error)
    for i in range(2):
        # Age h: the remote predicted h steps from the sensor's estimate, whose error has
        # covariance Pbar; P(h) = A P(h - 1) A^T + Sigma.
        covariance = kalman.per_system("posterior")[i]
        assert table[i, 0] == pytest.approx(np.trace(covariance), rel=1e-12)
        for h in range(1, 5):
            covariance = A @ covariance @ A.T + sigma
            assert table[i, h] == pytest.approx(np.trace(covariance), rel=1e-10)


def test_alike_systems_at_delta_zero_are_served_in_turn():
    """Alike systems: after the first two steps (all ages start equal) every system holds
    exactly one slot in every T_per = 4 consecutive steps, as under round-robin."""
    fleet = cs.LinearFleet(A, covariance=0.1, systems=8)
    result = cs.simulate(fleet, [VarianceBased(2, 0.0)], runs=3, steps=30, seed=1,
                         backend="numpy", traces=True)
    sent = result.transmit[0]                                  # (R, T, N)
    for k in range(2, 26):
        assert np.all(sent[:, k:k + 4].sum(axis=1) == 1)


def test_it_beats_round_robin_on_a_fleet_of_unequal_noise():
    """15 quiet systems and 5 noisy ones, K_per = 5, delta = 0: round-robin serves every
    system every fourth step, the variance-based scheduler serves the noisy ones more often
    (paired 95% interval of the difference below zero)."""
    fleet = cs.LinearFleet(A, covariance=np.array([0.01] * 15 + [0.3] * 5))
    result = cs.simulate(fleet, [cs.RoundRobin(5, 0.0), VarianceBased(5, 0.0)], runs=60,
                         steps=200, seed=1, backend="numpy")
    difference = result.phase_run_mean[1, :, 0] - result.phase_run_mean[0, :, 0]
    upper = difference.mean() + 1.96 * difference.std(ddof=1) / np.sqrt(difference.size)
    assert upper < 0
    assert difference.mean() / result.phase_run_mean[0, :, 0].mean() < -0.15


def _paired_upper(result, p, q):
    difference = result.phase_run_mean[p, :, 0] - result.phase_run_mean[q, :, 0]
    return difference.mean() + 1.96 * difference.std(ddof=1) / np.sqrt(difference.size)


def test_it_beats_round_robin_with_measuring_sensors_on_unequal_noise():
    """Measuring sensors (the first state, R = 0.01) of 15 quiet and 5 noisy systems."""
    fleet = cs.LinearFleet(A, covariance=np.array([0.01] * 15 + [0.3] * 5), C=[[1.0, 0.0]],
                           R=0.01)
    result = cs.simulate(fleet, [cs.RoundRobin(5, 0.0), VarianceBased(5, 0.0)], runs=60,
                         steps=200, seed=2, backend="numpy")
    assert _paired_upper(result, 1, 0) < 0
    assert result.phase_run_mean[1, :, 0].mean() < 0.92 * result.phase_run_mean[0, :, 0].mean()


def test_the_reducible_score_where_filters_differ():
    """Filters of unequal error: ranking by the whole remote covariance gives the slots to
    the systems whose filters are worst (their tr Pbar dominates), and loses to round-robin;
    ranking by the part a message removes beats both."""
    fleet = cs.LinearFleet(np.array([[1.0, 0.1], [0.0, 0.95]]), covariance=np.array(
        [0.002] * 10 + [0.05] * 10), C=[[1.0, 0.0]], R=0.05)
    policies = [cs.RoundRobin(5, 0.0), VarianceBased(5, 0.0),
                VarianceBased(5, 0.0, name="reducible", score="reducible")]
    result = cs.simulate(fleet, policies, runs=60, steps=200, seed=2, backend="numpy")
    assert _paired_upper(result, 0, 1) < 0          # round-robin below the remote score
    assert _paired_upper(result, 2, 0) < 0          # the reducible score below round-robin


def test_engines_agree_and_the_kind_is_registered():
    policy = make_policy("variance-based", slots_periodic=3, slots_predictive=1,
                         delta=0.05)
    assert isinstance(policy, VarianceBased) and policy.slots == 3
    assert policy.budget == ("slots_periodic",)
    fleet = cs.LinearFleet(A, covariance=np.linspace(0.01, 0.2, 9), C=[[1.0, 0.0]], R=0.02,
                           changes=[cs.Change(step=20, systems=[0], variance=0.5)])
    a = cs.simulate(fleet, [policy], runs=8, steps=40, seed=3, backend="numpy",
                    per_system=True)
    b = cs.simulate(fleet, [policy], runs=8, steps=40, seed=3, backend="numba",
                    per_system=True)
    assert b.engine == "numba"
    np.testing.assert_array_equal(a.transmissions, b.transmissions)
    np.testing.assert_array_equal(a.system_mean, b.system_mean)
