"""The random-priority scheduler: slots drawn without replacement with probabilities
proportional to the squared errors (docs/semantics.md, §2.3).

Kinds of test here: the exponentials against numpy's logarithm; the top K of the keys
against the exact probabilities of the sequential draw, by enumeration (Monte-Carlo with
k-sigma tolerances); the rule for zero errors; the draws common to every policy and both
engines bit for bit, in both kernels; the registered kind in a scenario.
"""

from __future__ import annotations

import itertools
import tomllib

import numpy as np
import pytest
from conftest import needs_numba, small_scenario

import commsched as cs
from commsched._fast import driver
from commsched.experiments.scenario import build_policies
from commsched.policies import (
    Aloha,
    MaxAge,
    RandomPriority,
    TopK,
    exponentials,
    make_policy,
    priority_keys,
)

KEYS = np.array([11, 12, 0x9E3779B97F4A7C15], dtype=np.uint64)


def sequential_draw(weights, slots):
    """Exact probability of every set of ``slots`` systems under the draw one after the
    other, each with probability proportional to its weight among those left."""
    weights = np.asarray(weights, dtype=float)
    sets = {}
    for order in itertools.permutations(range(weights.size), slots):
        probability, left = 1.0, weights.sum()
        for i in order:
            probability *= weights[i] / left
            left -= weights[i]
        key = tuple(sorted(order))
        sets[key] = sets.get(key, 0.0) + probability
    return sets


def test_exponentials_are_minus_log_one_minus_u():
    rng = np.random.default_rng(0)
    u = np.concatenate([rng.integers(0, 2**53, 200_000), [0, 1, 2**52, 2**53 - 1]]) * 2.0**-53
    e = exponentials(u)
    assert e[-4] == 0.0 and e[-1] == pytest.approx(53 * np.log(2.0), rel=1e-15)
    np.testing.assert_allclose(e, -np.log1p(-u), rtol=4e-16, atol=0.0)


@pytest.mark.parametrize(("weights", "slots"), [([1.0, 2.0, 3.0, 4.0, 0.5], 2),
                                                ([5.0, 1.0, 1.0, 0.2, 3.0, 0.01], 3)])
def test_the_top_k_of_the_keys_is_the_sequential_draw(helpers, weights, slots):
    """Efraimidis-Spirakis: the K largest w / E are a draw without replacement with
    probabilities proportional to w; every set's frequency against its exact probability."""
    runs, steps = 2000, 25
    shape = TopK(slots, "random_priority")
    squared = np.tile(np.asarray(weights), (runs, 1))
    frequency = {}
    for step in range(steps):
        holders = shape.holders(squared, None, step, KEYS)
        assert np.all(holders.sum(axis=1) == slots)
        for row in holders:
            key = tuple(np.flatnonzero(row))
            frequency[key] = frequency.get(key, 0) + 1
    exact = sequential_draw(weights, slots)
    assert set(frequency) <= set(exact)
    samples = runs * steps
    p = np.array(list(exact.values()))
    observed = np.array([frequency.get(key, 0) / samples for key in exact])
    helpers.assert_within(observed, p, np.sqrt(p * (1 - p) / samples) + 1e-12,
                          what="frequency of a set of slot holders")


def test_zero_errors_are_drawn_last_lowest_index_first():
    squared = np.array([[0.0, 3.0, 0.0, 1.0, 0.0, 0.0],
                        [0.0, 0.0, 0.0, 0.0, 0.0, 2.0]])
    shape = TopK(4, "random_priority")
    for step in range(30):
        holders = shape.holders(squared, None, step, KEYS)
        np.testing.assert_array_equal(holders, [[1, 1, 1, 1, 0, 0], [1, 1, 1, 0, 0, 1]])
    keys = priority_keys(squared, 0, KEYS[2])
    assert np.all((keys > 0) == (squared > 0))


def _fleet(systems, seed):
    rng = np.random.default_rng(seed)
    return cs.LinearFleet(0.95 * np.eye(4), covariance=rng.uniform(0.01, 0.5, systems),
                          changes=[cs.Change(step=25, systems=list(range(systems // 3)),
                                             variance=5.0)])


@needs_numba
@pytest.mark.parametrize("systems", [12, 6000])
def test_draws_are_common_to_every_policy_and_the_engines_agree(systems):
    """Two random-priority policies of one simulation see the same draws, whatever else
    runs beside them; both engines (both kernels: 6000 systems is a large fleet) give the
    same decisions bit for bit, without loss (the small fleet) and under loss, with either
    reset. (Beside them every kind of stage: the kernels of the schedulers' agreement
    tests under loss.)"""
    fleet = _fleet(systems, 1)
    K = max(1, systems // 6)
    runs, steps = (60, 40) if systems < 100 else (1, 40)
    policies = [RandomPriority(K, 0.0, name="a"), cs.Predictive(K, 0.05),
                RandomPriority(K, 0.0, name="b"), RandomPriority(K, 0.3, name="c"),
                cs.RoundRobin(2 * K, 0.05), MaxAge(K, 0.05), Aloha(K, 0.05, 0.5)]
    first = None if systems < 100 else cs.Bernoulli(0.1)
    for reset, channel in (("noise", first), ("zero", cs.Bernoulli(0.2))):
        options = dict(runs=runs, steps=steps, seed=7, channel=channel, reset=reset,
                       per_system=True)
        fast = cs.simulate(fleet, policies, backend="numba", **options)
        if systems > 100:
            assert driver.last_tally()[0] > 0          # the look-ahead selection did run
        reference = cs.simulate(fleet, policies, backend="numpy", **options)
        np.testing.assert_array_equal(fast.transmissions, reference.transmissions)
        np.testing.assert_allclose(fast.phase_run_mean, reference.phase_run_mean, rtol=1e-12)
        if runs == 1:
            np.testing.assert_array_equal(fast.system_mean, reference.system_mean)
        np.testing.assert_array_equal(fast.transmissions[0], fast.transmissions[2])
        np.testing.assert_array_equal(fast.mean[0], fast.mean[2])
        # Alone, on the reference engine (the compiled one gives its decisions, above).
        alone = cs.simulate(fleet, policies[:1], backend="numpy", **options)
        np.testing.assert_array_equal(alone.transmissions[0], fast.transmissions[0])
        np.testing.assert_array_equal(alone.mean[0], reference.mean[0])


def test_it_serves_the_large_errors_more_often_than_their_share():
    """One slot among a fleet where one system's noise is 100 times the others': that
    system is drawn far more often than 1 / N of the steps, but less often than predictive
    triggering, which always serves the largest error, gives it the slot."""
    variance = np.full(8, 0.01)
    variance[3] = 1.0
    fleet = cs.LinearFleet(0.5 * np.eye(2), covariance=variance)
    result = cs.simulate(fleet, [RandomPriority(1, 0.0), cs.Predictive(1, 0.0)], runs=200,
                         steps=60, seed=2, traces=True)
    share = result.transmit[:, :, 10:, 3].mean(axis=(1, 2))
    assert 0.5 < share[0] < share[1] - 0.05


def test_registered_kind_takes_the_predictive_slots_in_scenarios():
    policy = make_policy("random-priority", slots_periodic=4, slots_predictive=2, delta=0.1)
    assert isinstance(policy, RandomPriority) and policy.slots == 2
    assert policy.name == "random-priority" and policy.delta == 0.1
    text = small_scenario(
        steps=30, runs=4, changes=[], slots=(3, 2),
        policies=("random-priority", {"kind": "random-priority", "name": "rp-1", "slots": 1}))
    scenario = cs.Scenario.from_dict(tomllib.loads(text))
    assert [p.slots for p in build_policies(scenario)] == [2, 1]
    summary = cs.run(scenario, runs=4).summary()
    assert set(summary["transmissions_per_step"]) == {"random-priority", "rp-1"}
    with pytest.raises(cs.ConfigError, match=r"policy\[0\]\.slots: expected at most "
                                             r"network\.slots_periodic = 3"):
        cs.Scenario.from_dict(tomllib.loads(text.replace(
            'kind = "random-priority"\n[[policy]]', 'kind = "random-priority"\nslots = 4\n'
            '[[policy]]', 1)))
