"""Age-based schedulers: max-age and the Whittle index of the age, in both engines."""

from __future__ import annotations

import math

import numpy as np
import pytest

import commsched as cs
from commsched import bounds
from commsched.policies import MaxAge, Whittle, age_costs, whittle_index


def test_whittle_index_by_hand_for_a_scalar_system():
    """f(h) = s sum_{m<h} a^(2m); W(h) = h f(h + 1) - sum_{k<=h} f(k)."""
    a, s = 0.9, 2.0
    f = age_costs(np.array([[a]]), np.array([[[s]]]), 6)[0]
    np.testing.assert_allclose(f[:4], [0.0, s, s * (1 + a**2), s * (1 + a**2 + a**4)])
    W = whittle_index(f)
    np.testing.assert_allclose(W[:4], [0.0, s * a**2, s * (a**2 + 2 * a**4),
                                       s * (a**2 + 2 * a**4 + 3 * a**6)])
    assert np.all(np.diff(W) > 0)                       # increasing in the age


def test_age_costs_match_the_exact_periodic_expectation(helpers):
    """f(T) is the error just before a round-robin slot at delta = 0."""
    rng = np.random.default_rng(5)
    A = helpers.random_matrices(rng, 6, 3, 0.9)
    covariance = helpers.random_covariances(rng, 6, 3)
    f = age_costs(A, covariance, 4)
    np.testing.assert_allclose(f[:, 3], bounds.periodic_expectation(A, covariance, 2),
                               rtol=1e-12)


@pytest.mark.parametrize("policy", [MaxAge(3, 0.0), Whittle(3, 0.0)])
def test_on_identical_systems_age_schedulers_equal_round_robin(helpers, policy):
    """Greedy max-age is optimal for a symmetric network; on identical systems the Whittle
    index ranks by age alone. Both reach round-robin's long-run error."""
    fleet = cs.LinearFleet(0.95 * np.eye(2), covariance=0.05, systems=9,
                           changes=[cs.Change(step=30)])
    result = cs.simulate(fleet, [cs.RoundRobin(3, 0.0), policy], runs=2000, steps=200,
                         seed=3)
    per_run = result.phase_run_mean[:, :, 1]
    difference = per_run[0] - per_run[1]
    helpers.assert_within(difference.mean(), 0.0,
                          difference.std(ddof=1) / math.sqrt(difference.size) + 1e-15,
                          f"round-robin minus {policy.name}")


def test_whittle_serves_the_noisy_system_more_and_engines_agree(helpers):
    variances = np.full(10, 0.01)
    variances[9] = 1.0
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=variances,
                           changes=[cs.Change(step=40, systems=[9], variance=0.01),
                                    cs.Change(step=40, systems=[0], variance=1.0)])
    policies = [cs.RoundRobin(2, 0.0), MaxAge(2, 0.0), Whittle(2, 0.0)]
    numpy = cs.simulate(fleet, policies, runs=300, steps=80, seed=4, backend="numpy")
    numba = cs.simulate(fleet, policies, runs=300, steps=80, seed=4, backend="numba")
    assert numba.engine == "numba"
    np.testing.assert_array_equal(numpy.transmissions, numba.transmissions)
    np.testing.assert_allclose(numpy.phase_run_mean, numba.phase_run_mean, rtol=1e-12)
    for phase in (0, 1):                       # the index follows the change of model
        per_run = numba.phase_run_mean[:, :, phase]
        gain = per_run[0] - per_run[2]
        helpers.assert_at_least(gain.mean(), 0.0, gain.std(ddof=1) / math.sqrt(gain.size),
                                "round-robin minus whittle")
        assert gain.mean() > 0.05 * per_run[0].mean()


def test_age_kinds_are_registered_with_their_options():
    for kind, cls in (("max-age", MaxAge), ("whittle", Whittle)):
        policy = cs.make_policy(kind, slots_periodic=3, slots_predictive=2, delta=0.1)
        assert isinstance(policy, cls) and policy.slots == 3 and policy.name == kind
