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


@pytest.mark.parametrize("p", [0.1, 0.4, 0.7])
def test_lossy_index_is_kadotas_for_the_linear_age_cost(p):
    """f(h) = h on a channel losing each message with probability p: W(h) = (s h / 2)
    (h + 2/s - 1), s = 1 - p (Kadota et al. 2018); p = 0 gives the reliable index."""
    ages = np.arange(400, dtype=float)        # f(0..399); the series needs the long tail
    s = 1 - p
    W = whittle_index(ages, p)
    h = np.arange(1, 40)
    np.testing.assert_allclose(W[h], s * h / 2 * (h + 2 / s - 1), rtol=1e-9)
    np.testing.assert_array_equal(whittle_index(ages, 0.0), whittle_index(ages))


def test_lossy_index_is_the_charge_of_indifference_by_monte_carlo():
    """At the charge C = W(h), transmitting from age h on and from age h + 1 on have the
    same long-run cost per step (cost of the age plus C per attempt): a renewal argument
    checked against a direct simulation of the single source over lossy attempts."""
    a, variance, p, h = 0.95, 1.0, 0.3, 3
    f = age_costs(np.array([[a]]), np.array([[[variance]]]), 600)[0]
    charge = whittle_index(f, p)[h]
    rng = np.random.default_rng(8)
    lost = rng.random(400_000) < p

    def average_cost(threshold: int) -> float:
        age, total = 1, 0.0
        for loss in lost:
            total += f[age]
            if age >= threshold:
                total += charge
                age = age + 1 if loss else 1
            else:
                age += 1
        return total / lost.size

    first, second = average_cost(h), average_cost(h + 1)
    assert first == pytest.approx(second, rel=3e-3)
    # Away from the indifference charge the two thresholds differ clearly.
    assert abs(average_cost(h + 3) - first) > 10 * abs(first - second)


def test_whittle_uses_the_channel_in_force_and_engines_agree():
    """Under Bernoulli loss the index is the lossy one (it differs from the reliable one),
    and both engines still agree bit for bit."""
    variances = np.linspace(0.01, 0.5, 8)
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=variances)
    channel = cs.Bernoulli(0.4)
    # (Round-robin beside it: the kernels of the guide's schedulers under loss.)
    policies = [Whittle(2, 0.0), cs.RoundRobin(2, 0.0)]
    lossy = policies[0].segments(cs.PolicyContext(fleet, 1, 50, channel=((0, channel),)))
    reliable = policies[0].segments(cs.PolicyContext(fleet, 1, 50))
    assert not np.allclose(lossy[0].shape.lookup[:, 1:20], reliable[0].shape.lookup[:, 1:20])
    numpy = cs.simulate(fleet, policies, runs=50, steps=60, seed=2, backend="numpy",
                        channel=channel)
    numba = cs.simulate(fleet, policies, runs=50, steps=60, seed=2, backend="numba",
                        channel=channel)
    assert numba.engine == "numba"
    np.testing.assert_array_equal(numpy.transmissions, numba.transmissions)
    np.testing.assert_allclose(numpy.phase_run_mean, numba.phase_run_mean, rtol=1e-12)
