"""Bounds of docs/semantics.md: closed forms by hand, theory against simulation.

Kinds of test here (STYLE point 10):

* closed forms: hand-computed values of every formula in ``commsched.bounds``, and the exact
  periodic expectation against a brute-force computation;
* theory against simulation: the engine's round-robin error at ``delta = 0`` equals the
  exact expectation; Prop. 1 (squared form) holds in Monte-Carlo with ``delta > 0``;
  Lemma 1 ``"precise"`` *fails* on the counterexample of docs/semantics.md and ``"group-max"``
  holds there.

Monte-Carlo checks are k-sigma checks (``K_SIGMA`` in conftest) with fixed seeds.
"""

from __future__ import annotations

import numpy as np
import pytest

from commsched import ConfigError, LinearFleet, Predictive, RoundRobin, bounds, simulate
from commsched.policies import round_robin_block

# -- closed forms, by hand ---------------------------------------------------------------


def test_gain_by_hand():
    # zeta = ||A||^2 delta + Tr Sigma with A = diag(2, 0.5): ||A|| = 2.
    A = np.diag([2.0, 0.5])
    covariance = np.diag([0.1, 0.3])[None]
    assert bounds.gain(A, covariance, 0.2) == pytest.approx([4 * 0.2 + 0.4])


def test_assumption1_by_hand():
    A = np.array([[[2.0]], [[0.5]], [[2.0]], [[1.0]]])
    covariance = np.array([[[0.1]], [[0.1]], [[0.0]], [[0.1]]])
    # ||A|| >= 1 with Tr Sigma > 0 holds; a contraction or noiseless system does not.
    assert bounds.assumption1_holds(A, covariance).tolist() == [True, False, False, True]


def test_periodic_bound_diagonal_by_hand():
    # N = 3, K_per = 1: T = 3. ||A^m||^2 = 4^m for A = diag(2, 0.5); Tr Sigma = 0.4.
    A = np.diag([2.0, 0.5])
    covariance = np.broadcast_to(np.diag([0.1, 0.3]), (3, 2, 2))
    expected = 4.0 ** 3 * 0.2 + (1 + 4 + 16) * 0.4                  # 12.8 + 8.4 = 21.2
    np.testing.assert_allclose(bounds.periodic_bound(A, covariance, 0.2, 1), expected,
                               rtol=1e-12)
    # Exact at delta = 0: sum_m (4^m 0.1 + 0.25^m 0.3) = 2.1 + 0.39375.
    np.testing.assert_allclose(bounds.periodic_expectation(A, covariance, 1), 2.49375,
                               rtol=1e-12)


def test_periodic_bound_uses_norms_of_powers_not_powers_of_norms():
    # Nilpotent A: ||A|| = 1 but A^2 = 0, so with T = 2 the delta term vanishes.
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    covariance = np.broadcast_to(np.eye(2), (4, 2, 2))            # Tr Sigma = 2
    np.testing.assert_allclose(bounds.periodic_bound(A, covariance, 0.5, 2), 0 * 0.5 + 2 * 2,
                               atol=1e-12)
    # Exact: Tr Sigma + Tr(A Sigma A') = 2 + 1.
    np.testing.assert_allclose(bounds.periodic_expectation(A, covariance, 2), 3.0, rtol=1e-12)


# Four scalar systems, K = 2 (T = 2), delta = 1.
SCALAR_A = np.array([2.0, 1.0, 3.0, 0.5])[:, None, None]
SCALAR_SIGMA = np.array([0.1, 0.2, 0.3, 0.4])[:, None, None]


def test_periodic_bound_and_expectation_scalar_by_hand():
    # B = a^4 delta + (1 + a^2) s; E = (1 + a^2) s + ((1 + a) mu)^2.
    np.testing.assert_allclose(bounds.periodic_bound(SCALAR_A, SCALAR_SIGMA, 1.0, 2),
                               [16.5, 1.4, 84.0, 0.5625], rtol=1e-12)
    np.testing.assert_allclose(bounds.periodic_expectation(SCALAR_A, SCALAR_SIGMA, 2),
                               [0.5, 0.4, 3.0, 0.5], rtol=1e-12)
    mean = np.array([[0.1], [0.0], [-0.2], [1.0]])
    np.testing.assert_allclose(bounds.periodic_expectation(SCALAR_A, SCALAR_SIGMA, 2, mean),
                               [0.59, 0.4, 3.64, 2.75], rtol=1e-12)


def test_predictive_bound_variants_scalar_by_hand():
    # Gains a^2 delta + s: 4.1, 1.2, 9.3, 0.65 -> sorted order (3, 1, 0, 2) with
    # ||A||^2 = (0.25, 1, 4, 9) and Tr Sigma = (0.4, 0.2, 0.1, 0.3); T_pred = 2.
    # precise, representatives 0 and 2: b1 = 0.25 * 1 + 0.4 = 0.65, b2 = 4 * 0.65 + 0.1.
    assert bounds.predictive_bound(SCALAR_A, SCALAR_SIGMA, 1.0, 2) == pytest.approx(2.7)
    # group-max, representatives 1 and 3: b1 = 1 * 1 + 0.2, b2 = 9 * 1.2 + 0.3.
    assert bounds.predictive_bound(SCALAR_A, SCALAR_SIGMA, 1.0, 2, "group-max") == \
        pytest.approx(11.1)
    # printed eq. (7): prod_j a_j delta + sum_j prod_{s>=j} a_s Tr Sigma_(j) with
    # a = (0.25, 4): 1 * 1 + (1 * 0.4 + 4 * 0.2).
    assert bounds.predictive_bound(SCALAR_A, SCALAR_SIGMA, 1.0, 2, "printed") == \
        pytest.approx(2.2)


def test_predictive_bound_rejects_unknown_variant():
    with pytest.raises(ConfigError, match="variant"):
        bounds.predictive_bound(SCALAR_A, SCALAR_SIGMA, 1.0, 2, "exact")


def test_bound_criterion_by_hand():
    choice, numbers = bounds.bound_criterion(SCALAR_A, SCALAR_SIGMA, 1.0, 2, 2)
    assert choice == "predictive"
    assert numbers == pytest.approx({"periodic_worst": 84.0, "predictive": 2.7})


def test_bound_criterion_tie_goes_to_round_robin():
    # Homogeneous with T_pred = T_per: both bounds are a^4 delta + (1 + a^2) s = 9.25
    # (paper Sec. 3.3); the numbers are exact in binary, so this is a true tie.
    A = np.array([[2.0]])
    covariance = np.full((2, 1, 1), 0.25)
    choice, numbers = bounds.bound_criterion(A, covariance, 0.5, 1, 1)
    assert numbers == {"periodic_worst": 9.25, "predictive": 9.25}
    assert choice == "round-robin"


def test_prop1_as_printed_without_the_square_is_not_a_bound():
    """The printed Prop. 1 has ``||A^m||`` where its proof has ``||A^m||^2`` (docs/semantics.md).

    For ``A = 1.5 I`` the exact expectation at ``delta = 0`` exceeds the printed form, while
    the squared form implemented in ``periodic_bound`` equals it.
    """
    A = 1.5 * np.eye(2)
    covariance = np.broadcast_to(np.eye(2), (4, 2, 2))
    period = bounds.periodic_period(4, 1)
    printed = sum(np.linalg.norm(np.linalg.matrix_power(A, m), 2) for m in range(period)) * 2
    exact = bounds.periodic_expectation(A, covariance, 1)
    assert np.all(exact > printed)
    np.testing.assert_allclose(bounds.periodic_bound(A, covariance, 0.0, 1), exact,
                               rtol=1e-12)


@pytest.mark.parametrize("shared", [True, False])
def test_periodic_expectation_equals_brute_force(helpers, shared):
    rng = np.random.default_rng(11)
    N, n, K = 9, 3, 4                                              # T = 3
    A = helpers.random_matrices(rng, 1 if shared else N, n, 1.2)
    A = A[0] if shared else A
    covariance = helpers.random_covariances(rng, N, n)
    mean = rng.normal(size=(N, n))
    expected, _ = helpers.squared_error_moments(A, covariance, mean, 3)
    np.testing.assert_allclose(bounds.periodic_expectation(A, covariance, K, mean), expected,
                               rtol=1e-10)


def test_periodic_bound_dominates_expectation(helpers):
    # sum ||A^m||^2 Tr Sigma >= sum Tr(A^m Sigma A^m'), for any A and Sigma.
    rng = np.random.default_rng(12)
    A = helpers.random_matrices(rng, 30, 4, rng.uniform(0.2, 1.5, 30))
    covariance = helpers.random_covariances(rng, 30, 4)
    assert np.all(bounds.periodic_bound(A, covariance, 0.0, 7)
                  >= bounds.periodic_expectation(A, covariance, 7) * (1 - 1e-12))


# -- theory against simulation: the exact periodic expectation at delta = 0 ----------------

# (systems N, slots K_per, state dim n, spectral radii, shared A, covariance kind, mean kind)
EXPECTATION_CASES = {
    # K_per does not divide N: the last block holds one system; two systems unstable.
    "per-system-A, K-not-dividing-N, unstable, mean": (
        7, 3, 3, [0.3, 0.6, 0.8, 0.95, 0.9, 1.2, 1.4], False, "random", "per-system"),
    # Shared unstable A, isotropic variances per system, zero mean.
    "shared-unstable-A, K-not-dividing-N": (11, 3, 2, 1.1, True, "variances", None),
    "per-system-A, K-dividing-N, shared-covariance, mean-vector": (
        8, 2, 4, [0.5, 0.7, 0.9, 0.99, 0.4, 0.8, 0.6, 0.95], False, "shared", "vector"),
}


def _expectation_case(helpers, name):
    N, K, n, radius, shared, covariance_kind, mean_kind = EXPECTATION_CASES[name]
    rng = np.random.default_rng(sum(map(ord, name)))
    A = helpers.random_matrices(rng, 1 if shared else N, n, radius)
    A = A[0] if shared else A
    covariance = {"random": lambda: helpers.random_covariances(rng, N, n, 0.5),
                  "variances": lambda: rng.uniform(0.1, 2.0, N),
                  "shared": lambda: helpers.random_covariances(rng, 1, n, 0.5)[0]
                  }[covariance_kind]()
    mean = {None: None, "per-system": lambda: rng.normal(0.0, 0.3, (N, n)),
            "vector": lambda: rng.normal(0.0, 0.3, n)}[mean_kind]
    fleet = LinearFleet(A, covariance=covariance, mean=None if mean is None else mean(),
                        systems=N)
    return fleet, K


@pytest.mark.parametrize("name", list(EXPECTATION_CASES))
def test_engine_matches_periodic_expectation_at_delta_zero(helpers, name):
    """Round-robin at delta = 0: the mean error just before each slot is ``E_per`` exactly.

    System ``i``'s slots are at steps ``k`` with ``k mod T_per == i // K_per``; from the
    second slot on (``k >= T_per``) the error is the sum of the last ``T_per`` noise terms.
    Slot steps of one system use disjoint noise, so their per-step means are independent and
    the standard error of their average is ``sqrt(Var / (R S))`` with the exact variance
    ``Var||e||^2 = 2 Tr C^2 + 4 m' C m``.
    """
    fleet, K = _expectation_case(helpers, name)
    N, runs = fleet.systems, 4000
    period = bounds.periodic_period(N, K)
    steps = 8 * period + 1
    result = simulate(fleet, [RoundRobin(K, 0.0)], runs=runs, steps=steps, seed=5,
                      per_system=True)
    system_mean = result.system_mean[0]                            # (T, N)
    params = fleet.parameters(0)
    expected = bounds.periodic_expectation(params.A, params.covariance, K, params.mean)
    _, variance = helpers.squared_error_moments(params.A, params.covariance, params.mean,
                                                period)
    estimate, count = np.empty(N), np.empty(N)
    for i in range(N):
        slots = [k for k in range(period, steps) if k % period == i // K]
        estimate[i], count[i] = system_mean[slots, i].mean(), len(slots)
    helpers.assert_within(estimate, expected, np.sqrt(variance / (runs * count)),
                          what=f"{name}: mean squared error before a slot")


@pytest.mark.parametrize("name", list(EXPECTATION_CASES))
def test_engine_matches_exact_error_at_every_step_at_delta_zero(helpers, name):
    """Beyond the slot steps: at step ``k >= T`` system ``i`` last transmitted ``w`` steps
    ago, ``w = ((k - i // K - 1) mod T) + 1``, so its error is a sum of ``w`` noise terms."""
    fleet, K = _expectation_case(helpers, name)
    N, runs = fleet.systems, 4000
    period = bounds.periodic_period(N, K)
    steps = 6 * period
    result = simulate(fleet, [RoundRobin(K, 0.0)], runs=runs, steps=steps, seed=6,
                      per_system=True)
    params = fleet.parameters(0)
    moments = {w: helpers.squared_error_moments(params.A, params.covariance, params.mean, w)
               for w in range(1, period + 1)}
    for i in range(N):
        for w in range(1, period + 1):
            ks = [k for k in range(period, steps) if (k - i // K - 1) % period + 1 == w]
            expectation, variance = moments[w][0][i], moments[w][1][i]
            helpers.assert_within(result.system_mean[0, ks, i].mean(), expectation,
                                  np.sqrt(variance / (runs * len(ks))),
                                  what=f"{name}: system {i}, {w} steps after its slot")


# -- theory against simulation: Prop. 1 with delta > 0 -------------------------------------

PROP1_CASES = {
    "per-system-A, K-dividing-N": (6, 2, 3, [0.5, 0.9, 1.05, 1.3, 0.7, 1.0], False, 0.5),
    "shared-A, K-not-dividing-N": (7, 3, 2, 1.15, True, 1.0),
    "per-system-A, small-delta": (5, 2, 4, [0.4, 0.8, 0.95, 1.1, 1.2], False, 0.05),
}


@pytest.mark.parametrize("name", list(PROP1_CASES))
def test_prop1_holds_in_monte_carlo(helpers, name):
    """Prop. 1 (squared form): ``E||e_i(k)||^2 <= B_per_i`` at every slot step ``k >= T``;
    and the exact delta-0 expectation ``E_per_i`` is a lower bound there.

    Per slot step the standard error comes from the spread over the independent runs.
    """
    N, K, n, radius, shared, delta = PROP1_CASES[name]
    rng = np.random.default_rng(sum(map(ord, name)))
    A = helpers.random_matrices(rng, 1 if shared else N, n, radius)
    A = A[0] if shared else A
    covariance = helpers.random_covariances(rng, N, n, 0.1)
    fleet = LinearFleet(A, covariance=covariance, systems=N)
    runs, period = 2000, bounds.periodic_period(N, K)
    steps = 8 * period
    result = simulate(fleet, [RoundRobin(K, delta)], runs=runs, steps=steps, seed=7,
                      traces=True)
    squared = result.squared_error[0]                               # (R, T, N)
    upper = bounds.periodic_bound(A, covariance, delta, K)
    lower = bounds.periodic_expectation(A, covariance, K)
    assert np.all(lower < upper)
    for i in range(N):
        slots = [k for k in range(period, steps) if k % period == i // K]
        samples = squared[:, slots, i]
        mean = samples.mean(axis=0)
        standard_error = samples.std(axis=0, ddof=1) / np.sqrt(runs)
        helpers.assert_at_most(mean, upper[i], standard_error,
                               what=f"{name}: Prop. 1 bound, system {i}")
        helpers.assert_at_least(mean, lower[i], standard_error,
                                what=f"{name}: E_per lower bound, system {i}")
    # delta matters in these cases: some awarded slots go unused.
    awarded = sum(np.subtract(*reversed(round_robin_block(k, N, K))) for k in range(steps))
    assert 0 < result.transmit[0].sum() < runs * awarded


# -- Lemma 1: the counterexample of docs/semantics.md ------------------------------------------

def _counterexample():
    """A = I (n = 4), variance 0.01 for systems 0..18 and 1 for system 19."""
    variances = np.full(20, 0.01)
    variances[19] = 1.0
    return LinearFleet(np.eye(4), covariance=variances), 0.1, 2


def test_lemma1_bounds_on_the_counterexample_by_hand():
    fleet, delta, K = _counterexample()
    params = fleet.parameters(0)
    # Gains 0.14 (x19) and 4.1; T_pred = 10. precise: representatives are the sorted
    # systems 0, 2, .., 18, all quiet: b = 0.1 + 10 * 0.04 = 0.5. printed: the same here.
    assert bounds.predictive_bound(params.A, params.covariance, delta, K) == \
        pytest.approx(0.5, rel=1e-12)
    assert bounds.predictive_bound(params.A, params.covariance, delta, K, "printed") == \
        pytest.approx(0.5, rel=1e-12)
    # group-max: representatives 1, 3, .., 19; the last is the noisy system: 0.46 + 4.
    assert bounds.predictive_bound(params.A, params.covariance, delta, K, "group-max") == \
        pytest.approx(4.46, rel=1e-12)


@pytest.fixture(scope="module")
def counterexample_run():
    fleet, delta, K = _counterexample()
    runs = 1000
    result = simulate(fleet, [Predictive(K, delta)], runs=runs, steps=60, seed=8,
                      traces=True)
    squared = result.squared_error[0]                               # (R, T, N)
    # Per run, the mean over the steps after a burn-in of 2 T_pred = 20 steps: runs are
    # independent, so these give the standard error of a time average.
    steady = squared[:, 20:].mean(axis=1)                           # (R, N)
    return {"mean": squared.mean(axis=0),
            "standard_error": squared.std(axis=0, ddof=1) / np.sqrt(runs),
            "steady_mean": steady.mean(axis=0),
            "steady_standard_error": steady.std(axis=0, ddof=1) / np.sqrt(runs)}


def test_lemma1_precise_fails_on_counterexample_documented_failure_of_the_papers_lemma(
        helpers, counterexample_run):
    """Documents a FAILURE of the paper's Lemma 1: it is not a valid bound in general.

    docs/semantics.md: with A_i = I (n = 4), variance 0.01 for 19 systems and 1 for one,
    delta = 0.1, N = 20 and K_pred = 2, the ``"precise"`` bound (the proof idea made exact)
    is 0.5, yet the noisy system's error satisfies E||e(k)||^2 >= Tr Sigma = 4 at every
    step k >= 1, because e(k) = (1 - gamma) e(k-1) + v(k-1) with v independent of the past.
    The simulation shows that expected error, eight times the "bound", at every step.
    """
    fleet, delta, K = _counterexample()
    params = fleet.parameters(0)
    lemma1 = bounds.predictive_bound(params.A, params.covariance, delta, K, "precise")
    noisy = counterexample_run["mean"][1:, 19]
    standard_error = counterexample_run["standard_error"][1:, 19]
    # E||e_19(k)||^2 >= 4 at every k >= 1, within Monte-Carlo error ...
    helpers.assert_at_least(noisy, 4.0, standard_error, what="noisy system")
    # ... so the Lemma 1 "bound" is exceeded, by far, at every step.
    assert np.all(noisy - helpers.K_SIGMA * standard_error > 6 * lemma1)


def test_lemma1_group_max_holds_on_counterexample(helpers, counterexample_run):
    """The ``"group-max"`` variant (unproved) holds for every system at every step here."""
    fleet, delta, K = _counterexample()
    params = fleet.parameters(0)
    bound = bounds.predictive_bound(params.A, params.covariance, delta, K, "group-max")
    # Every system at every step (step 0 has zero error and no spread) ...
    helpers.assert_at_most(counterexample_run["mean"], bound,
                           counterexample_run["standard_error"] + 1e-12,
                           what="group-max bound")
    # ... and, with far smaller standard errors, the time average of every system.
    helpers.assert_at_most(counterexample_run["steady_mean"], bound,
                           counterexample_run["steady_standard_error"],
                           what="group-max bound, steady state")
    assert counterexample_run["steady_mean"].max() < bound - 10 * \
        counterexample_run["steady_standard_error"].max()
