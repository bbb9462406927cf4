"""The engine (docs/semantics.md): step semantics, statistics, seeding, changes, validation.

Kinds of test here (STYLE point 10): a two-system example computed by hand step by step; a
pure-Python reference of the recursion ``e(k+1) = A (1 - gamma) e + v`` on the engine's own
noise; the streaming statistics against full traces; bit-identical seeding; Monte-Carlo
checks (k-sigma) of scheduled changes; error paths; divergence.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from commsched import (
    Adaptive,
    Change,
    ConfigError,
    DivergenceWarning,
    LinearFleet,
    Predictive,
    RoundRobin,
    simulate,
)
from commsched.engine import make_rng


def _field_id(value):
    """Test ids of error-path cases: the expected field pattern."""
    return value.strip("^").split(":")[0].replace("\\", "") if isinstance(value, str) else "case"


# -- a two-system example by hand ----------------------------------------------------------
#
# N = 2, n = 1, A = 2, K = 1, delta = 0.25; all numbers are dyadic, so the arithmetic is
# exact and the ties below are true ties. Residuals w_i(k) for k = 0..5:
W = np.array([[0.5, 0.25], [0.25, 0.5], [-0.25, 0.25], [0.5, -0.75], [0.5, 0.0],
              [0.0, 0.25]])[:, :, None]                            # (steps, N, n)

# Predictive triggering, e(k+1) = 2 (1 - gamma) e(k) + w(k):
#  k  e(k)           ||e||^2        top-1         gamma  e(k+1)
#  0  (0, 0)         (0, 0)         0 (tie)       (0,0)  (0.5, 0.25)
#  1  (0.5, 0.25)    (.25, .0625)   0, .25 >= d   (1,0)  (0.25, 1.0)
#  2  (0.25, 1.0)    (.0625, 1)     1             (0,1)  (0.25, 0.25)
#  3  (0.25, 0.25)   (.0625,.0625)  0 (tie) < d   (0,0)  (1.0, -0.25)
#  4  (1.0, -0.25)   (1, .0625)     0             (1,0)  (0.5, -0.5)
#  5  (0.5, -0.5)    (.25, .25)     0 (tie)       (1,0)
PREDICTIVE_SQUARED = [[0, 0], [0.25, 0.0625], [0.0625, 1], [0.0625, 0.0625], [1, 0.0625],
                      [0.25, 0.25]]
PREDICTIVE_TRANSMIT = [[0, 0], [1, 0], [0, 1], [0, 0], [1, 0], [1, 0]]

# Round-robin: slot of system k mod 2.
#  k  e(k)           ||e||^2          slot  gamma  e(k+1)
#  0  (0, 0)         (0, 0)           0     (0,0)  (0.5, 0.25)
#  1  (0.5, 0.25)    (.25, .0625)     1     (0,0)  (1.25, 1.0)
#  2  (1.25, 1.0)    (1.5625, 1)      0     (1,0)  (-0.25, 2.25)
#  3  (-0.25, 2.25)  (.0625, 5.0625)  1     (0,1)  (0, -0.75)
#  4  (0, -0.75)     (0, .5625)       0     (0,0)  (0.5, -1.5)
#  5  (0.5, -1.5)    (.25, 2.25)      1     (0,1)
ROUND_ROBIN_SQUARED = [[0, 0], [0.25, 0.0625], [1.5625, 1], [0.0625, 5.0625], [0, 0.5625],
                       [0.25, 2.25]]
ROUND_ROBIN_TRANSMIT = [[0, 0], [0, 0], [1, 0], [0, 1], [0, 0], [0, 1]]


def test_two_systems_by_hand(helpers):
    plant = helpers.ScriptedPlant(np.array([[2.0]]), W)
    result = simulate(plant, [Predictive(1, 0.25), RoundRobin(1, 0.25)], runs=2, steps=6,
                      traces=True)
    for p, (squared, transmit) in enumerate([(PREDICTIVE_SQUARED, PREDICTIVE_TRANSMIT),
                                             (ROUND_ROBIN_SQUARED, ROUND_ROBIN_TRANSMIT)]):
        for run in range(2):
            np.testing.assert_array_equal(result.squared_error[p, run], squared)
            np.testing.assert_array_equal(result.transmit[p, run], np.array(transmit, bool))
        np.testing.assert_array_equal(result.mean[p], np.mean(squared, axis=1))
        np.testing.assert_array_equal(result.transmissions[p], np.sum(transmit, axis=1))
        np.testing.assert_array_equal(result.std[p], 0.0)          # identical runs
    assert result.diverged_step.tolist() == [-1, -1]


# -- a pure-Python reference on the engine's own noise -------------------------------------

def reference_simulation(A, residuals, steps, slots_rule, delta):
    """Pure-Python recursion of docs/semantics.md for one run: lists, loops, no numpy tricks.

    ``slots_rule(step, squared)`` returns the systems that hold a slot. Returns the squared
    errors and transmissions, shape (steps, N), and the number of slots left unused.
    """
    systems, n = len(residuals[0]), len(residuals[0][0])
    error = [[0.0] * n for _ in range(systems)]
    squared_trace, transmit_trace, unused = [], [], 0
    for k in range(steps):
        squared = [sum(x * x for x in e) for e in error]
        slots = slots_rule(k, squared)
        transmit = [i in slots and squared[i] >= delta for i in range(systems)]
        unused += len(slots) - sum(transmit)
        squared_trace.append(squared)
        transmit_trace.append(transmit)
        new = []
        for i in range(systems):
            e = [0.0] * n if transmit[i] else error[i]
            Ai = A[i] if len(np.shape(A)) == 3 else A
            new.append([sum(Ai[r][c] * e[c] for c in range(n)) + residuals[k][i][r]
                        for r in range(n)])
        error = new
    return np.array(squared_trace), np.array(transmit_trace), unused


def top_k_rule(slots):
    def rule(step, squared):
        order = sorted(range(len(squared)), key=lambda i: (-squared[i], i))
        return set(order[:slots])
    return rule


def round_robin_rule(systems, slots):
    period = -(-systems // slots)

    def rule(step, squared):
        start = (step % period) * slots
        return set(range(start, min(start + slots, systems)))
    return rule


@pytest.mark.parametrize("shared", [True, False])
def test_engine_matches_pure_python_recursion(helpers, shared):
    """The engine against the recursion, on the very noise the engine draws: the noise
    stream is ``make_rng(SeedSequence(seed).spawn(2)[0])`` fed to ``plant.residuals``."""
    rng = np.random.default_rng(21)
    N, n, runs, steps, seed, delta = 5, 2, 3, 40, 1234, 0.4
    A = helpers.random_matrices(rng, 1 if shared else N, n, 1.05)
    A = A[0] if shared else A
    fleet = LinearFleet(A, covariance=helpers.random_covariances(rng, N, n, 0.3),
                        mean=rng.normal(0.0, 0.2, (N, n)))
    policies = [Predictive(2, delta), RoundRobin(2, delta)]
    result = simulate(fleet, policies, runs=runs, steps=steps, seed=seed, traces=True)
    noise_seed, _ = np.random.SeedSequence(seed).spawn(2)
    residuals = np.stack(list(fleet.residuals(runs, steps, make_rng(noise_seed))))
    rules = [top_k_rule(2), round_robin_rule(N, 2)]
    for p, rule in enumerate(rules):
        for run in range(runs):
            squared, transmit, unused = reference_simulation(
                A.tolist(), residuals[:, run].tolist(), steps, rule, delta)
            np.testing.assert_allclose(result.squared_error[p, run], squared, rtol=1e-12,
                                       atol=1e-300)
            np.testing.assert_array_equal(result.transmit[p, run], transmit)
            assert transmit.any() and unused > 0                   # delta is active


def test_streaming_statistics_equal_the_traces():
    rng = np.random.default_rng(22)
    fleet = LinearFleet(rng.uniform(0.3, 1.1, 6)[:, None, None] * np.eye(3),
                        covariance=rng.uniform(0.05, 1.0, 6),
                        changes=[Change(step=15, systems=[2], variance=4.0),
                                 Change(step=30, A=0.5 * np.eye(3))])
    result = simulate(fleet, [RoundRobin(2, 0.2), Predictive(1, 0.2)], runs=7, steps=45,
                      seed=3, per_system=True, traces=True)
    squared, transmit = result.squared_error, result.transmit      # (P, R, T, N)
    run_mean = squared.mean(axis=3)                                # (P, R, T)
    np.testing.assert_allclose(result.mean, run_mean.mean(axis=1), rtol=1e-12)
    np.testing.assert_allclose(result.std, run_mean.std(axis=1, ddof=1), rtol=1e-7)
    np.testing.assert_allclose(result.system_mean, squared.mean(axis=1), rtol=1e-12)
    np.testing.assert_array_equal(result.transmissions, transmit.sum(axis=3).mean(axis=1))
    assert result.phases == [(0, 15), (15, 30), (30, 45)]
    for j, (start, stop) in enumerate(result.phases):
        np.testing.assert_allclose(result.phase_run_mean[:, :, j],
                                   run_mean[:, :, start:stop].mean(axis=2), rtol=1e-12)
        np.testing.assert_allclose(result.phase_system_mean[:, j],
                                   squared[:, :, start:stop].mean(axis=(1, 2)), rtol=1e-12)


# -- seeding -------------------------------------------------------------------------------

ARRAYS = ("mean", "std", "transmissions", "phase_run_mean", "phase_system_mean",
          "system_mean", "squared_error", "transmit", "diverged_step")


def _seeding_run(seed):
    fleet = LinearFleet(np.diag([1.02, 0.9, 0.5]), covariance=[0.1, 0.2, 0.3, 1.0, 0.05],
                        mean=0.01, changes=[Change(step=20, systems=[0], variance=2.0)])
    policies = [RoundRobin(2, 0.1), Predictive(1, 0.1),
                Adaptive(2, 1, 0.1, criterion="simulation", horizon=30, runs=6)]
    return simulate(fleet, policies, runs=5, steps=40, seed=seed, per_system=True,
                    traces=True)


def test_same_seed_gives_bit_identical_results():
    first, second = _seeding_run(7), _seeding_run(7)
    for name in ARRAYS:
        a, b = getattr(first, name), getattr(second, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), name
    assert first.policy_details == second.policy_details
    from_sequence = _seeding_run(np.random.SeedSequence(7))
    assert from_sequence.mean.tobytes() == first.mean.tobytes()


def test_different_seeds_differ():
    first, second = _seeding_run(7), _seeding_run(8)
    for name in ("mean", "std", "system_mean", "squared_error"):
        assert not np.array_equal(getattr(first, name), getattr(second, name)), name


def test_common_random_numbers_across_policies():
    """Every policy sees the same noise (docs/semantics.md): two copies of one policy under
    different names give identical traces, and so do two policies that never transmit."""
    fleet = LinearFleet(0.9 * np.eye(2), covariance=[0.1, 0.5, 1.0])
    result = simulate(fleet, [RoundRobin(1, 0.1, name="a"), RoundRobin(1, 0.1, name="b"),
                              RoundRobin(1, 1e9, name="c"), Predictive(1, 1e9, name="d")],
                      runs=3, steps=20, seed=4, traces=True)
    assert result.transmit[0].any()
    np.testing.assert_array_equal(result.squared_error[0], result.squared_error[1])
    np.testing.assert_array_equal(result.transmit[0], result.transmit[1])
    assert not result.transmit[2:].any()
    np.testing.assert_array_equal(result.squared_error[2], result.squared_error[3])


# -- scheduled changes ---------------------------------------------------------------------
#
# With A = 0 and a policy that never transmits, e(k+1) = v(k): E||e(k)||^2 is Tr Sigma +
# ||mu||^2 of the transition k - 1 -> k, which makes a change's first effect visible.

SILENT = RoundRobin(1, 1e300, name="silent")
RUNS = 4000


def _mean_and_error(result):
    """Per-step mean over systems and runs, with its standard error."""
    return result.mean[0], result.std[0] / np.sqrt(result.runs)


def test_variance_change_is_visible_from_the_next_step(helpers):
    c, n, N = 5, 2, 4
    fleet = LinearFleet(np.zeros((n, n)), covariance=0.5, systems=N,
                        changes=[Change(step=c, variance=2.0)])
    assert fleet.change_steps == (c,)
    assert fleet.parameters(c - 1).covariance[0, 0, 0] == 0.5
    assert fleet.parameters(c).covariance[0, 0, 0] == 2.0
    result = simulate(fleet, [SILENT], runs=RUNS, steps=10, seed=11)
    mean, error = _mean_and_error(result)
    expected = np.array([0.0] + [n * 0.5] * c + [n * 2.0] * (10 - c - 1))
    assert mean[0] == 0.0
    helpers.assert_within(mean[1:], expected[1:], error[1:], what="variance change")


def test_mean_change_is_visible_from_the_next_step(helpers):
    c, n, N = 4, 2, 3
    fleet = LinearFleet(np.zeros((n, n)), covariance=0.5, systems=N,
                        changes=[Change(step=c, mean=[1.0, -2.0])])
    result = simulate(fleet, [SILENT], runs=RUNS, steps=8, seed=12)
    mean, error = _mean_and_error(result)
    expected = np.array([0.0] + [n * 0.5] * c + [n * 0.5 + 5.0] * (8 - c - 1))
    helpers.assert_within(mean[1:], expected[1:], error[1:], what="mean change")


def test_A_change_acts_on_the_transition_from_the_change_step(helpers):
    # A = 0 before step c, A = I from c on: e(c) = v(c-1), e(c+1) = v(c-1) + v(c), ...
    c, n, N, variance = 3, 2, 3, 0.5
    fleet = LinearFleet(np.zeros((n, n)), covariance=variance, systems=N,
                        changes=[Change(step=c, A=np.eye(n))])
    steps = 8
    result = simulate(fleet, [SILENT], runs=RUNS, steps=steps, seed=13)
    mean, error = _mean_and_error(result)
    expected = np.array([0.0] + [n * variance] * c
                        + [n * variance * (k - c + 1) for k in range(c + 1, steps)])
    helpers.assert_within(mean[1:], expected[1:], error[1:], what="A change")


def test_change_of_some_systems_only(helpers):
    c, n = 3, 2
    fleet = LinearFleet(np.zeros((n, n)), covariance=[0.5, 0.5, 0.5],
                        changes=[Change(step=c, systems=[1], variance=3.0),
                                 Change(step=c, systems=[2], A=np.eye(n))])
    assert fleet.change_steps == (c,)                # two changes at one step: one phase
    params = fleet.parameters(c)
    assert params.covariance[:, 0, 0].tolist() == [0.5, 3.0, 0.5]
    np.testing.assert_array_equal(params.A_per_system[2], np.eye(n))
    np.testing.assert_array_equal(params.A_per_system[:2], 0.0)
    result = simulate(fleet, [SILENT], runs=RUNS, steps=6, seed=14, per_system=True)
    # E||e_i(k)||^2 at k = c + 1: unchanged, new variance, and v(c-1) + v(c).
    expected = np.array([n * 0.5, n * 3.0, 2 * n * 0.5])
    standard_error = np.sqrt(2 * n * np.array([0.5, 3.0, 1.0]) ** 2 / RUNS)
    helpers.assert_within(result.system_mean[0, c + 1], expected, standard_error,
                          what="per-system change")
    helpers.assert_within(result.system_mean[0, c], n * 0.5, np.sqrt(2 * n * 0.25 / RUNS),
                          what="before the change")


def test_shared_A_stays_shared_when_every_system_changes_alike():
    fleet = LinearFleet(np.eye(2), covariance=0.1, systems=3,
                        changes=[Change(step=2, systems=[0, 1, 2], A=0.5 * np.eye(2))])
    assert fleet.parameters(2).shared
    np.testing.assert_array_equal(fleet.parameters(2).A, 0.5 * np.eye(2))


# -- validation ----------------------------------------------------------------------------

@pytest.mark.parametrize(("build", "field"), [
    (lambda: LinearFleet(np.zeros((3, 4)), systems=2), r"^A: .*square"),
    (lambda: LinearFleet(np.zeros((2, 3, 4))), r"^A: .*square"),
    (lambda: LinearFleet(np.eye(2), covariance=np.eye(3), systems=2),
     r"^covariance: .*state dimension"),
    (lambda: LinearFleet(np.eye(2), covariance=-0.1, systems=2),
     r"^covariance: .*positive semi-definite"),
    (lambda: LinearFleet(np.eye(2), covariance=np.diag([1.0, -1.0]), systems=2),
     r"^covariance: .*positive semi-definite"),
    (lambda: LinearFleet(np.eye(2), covariance=[[1.0, 0.5], [0.0, 1.0]], systems=2),
     r"^covariance: .*symmetric"),
    (lambda: LinearFleet(np.eye(2), covariance=[0.1, 0.2, 0.3], systems=2),
     r"^covariance: .*2 variances"),
    (lambda: LinearFleet(np.eye(2), covariance=0.1), r"^systems: "),
    (lambda: LinearFleet(np.stack([np.eye(2)] * 3), systems=4), r"^systems: "),
    (lambda: LinearFleet(np.eye(2), covariance=0.1, systems=2, mean=[1.0, 2.0, 3.0]),
     r"^mean: "),
    (lambda: LinearFleet(np.eye(2), covariance=0.1, systems=3,
                         changes=[Change(step=5, systems=[3], variance=1.0)]),
     r"^changes\[0\]\.systems: "),
    (lambda: LinearFleet(np.eye(2), covariance=0.1, systems=3,
                         changes=[Change(step=5, systems=[-1], variance=1.0)]),
     r"^changes\[0\]\.systems: "),
    (lambda: LinearFleet(np.eye(2), covariance=0.1, systems=3,
                         changes=[Change(step=0, variance=1.0)]), r"^changes\[0\]\.step: "),
    (lambda: LinearFleet(np.eye(2), covariance=0.1, systems=3,
                         changes=[Change(step=5, A=np.eye(3))]), r"^changes\[0\]\.A: "),
    (lambda: LinearFleet(np.eye(2), covariance=0.1, systems=3,
                         changes=[Change(step=5, variance=-1.0)]),
     r"^changes\[0\]\.variance: "),
    (lambda: LinearFleet(np.eye(2), covariance=0.1, systems=3,
                         changes=[Change(step=5, variance=1.0, covariance=np.eye(2))]),
     r"^changes\[0\]: "),
    (lambda: LinearFleet(np.eye(2), covariance=0.1, systems=3,
                         changes=[Change(step=2), Change(step=5, mean=[1.0, 2.0, 3.0])]),
     r"^changes\[1\]\.mean: "),
    # Changes are applied in step order but named by their place in the user's list.
    (lambda: LinearFleet(np.eye(2), covariance=0.1, systems=3,
                         changes=[Change(step=50, systems=[9]), Change(step=10)]),
     r"^changes\[0\]\.systems: "),
    (lambda: LinearFleet(np.eye(2), covariance=0.1, systems=3,
                         changes=[Change(step=10), Change(step="5")]),
     r"^changes\[1\]\.step: "),
], ids=_field_id)
def test_fleet_validation_names_the_field(build, field):
    with pytest.raises(ConfigError, match=field):
        build()


@pytest.mark.parametrize("step", [10, 11])
def test_change_step_outside_the_horizon_is_refused(step):
    fleet = LinearFleet(np.eye(2), covariance=0.1, systems=3, changes=[Change(step=step)])
    with pytest.raises(ConfigError, match=r"^change\.step: .*1\.\.9"):
        simulate(fleet, [RoundRobin(1, 0.1)], runs=1, steps=10)


@pytest.mark.parametrize(("arguments", "field"), [
    ({"runs": 0}, r"^runs: "),
    ({"steps": 0}, r"^steps: "),
    ({"seed": -1}, r"^seed: "),
    ({"seed": 1.5}, r"^seed: "),
    ({"policies": []}, r"^policy: "),
    ({"policies": [RoundRobin(1, 0.1), Predictive(1, 0.1, name="round-robin")]},
     r"^policy\.name: "),
], ids=_field_id)
def test_simulate_validation_names_the_field(arguments, field):
    fleet = LinearFleet(np.eye(2), covariance=0.1, systems=3)
    kwargs = {"policies": [RoundRobin(1, 0.1)], "runs": 2, "steps": 5, **arguments}
    policies = kwargs.pop("policies")
    with pytest.raises(ConfigError, match=field):
        simulate(fleet, policies, **kwargs)


# -- divergence ----------------------------------------------------------------------------

def test_divergence_of_the_starving_policy_is_reported():
    """A = 100: predictive with one slot for 200 systems revisits a system only every 200
    steps and its squared errors overflow near 1e308; round-robin with 50 slots revisits
    every 4 steps (squared errors of order 1e12) and stays finite."""
    fleet = LinearFleet(np.array([[100.0]]), covariance=1.0, systems=200)
    policies = [RoundRobin(50, 0.1), Predictive(1, 0.1)]
    with pytest.warns(DivergenceWarning, match=r"'predictive' diverged .* at step \d+"):
        result = simulate(fleet, policies, runs=3, steps=300, seed=1)
    round_robin, predictive = result.diverged_step.tolist()
    assert round_robin == -1
    assert 0 <= predictive < 300
    assert result.diverged == {"round-robin": False, "predictive": True}
    assert np.all(np.isfinite(result.mean[0]))
    assert np.all(np.isfinite(result.mean[1, :predictive]))
    assert not np.isfinite(result.mean[1, predictive])


def test_no_divergence_warning_for_finite_runs():
    fleet = LinearFleet(np.array([[1.1]]), covariance=1.0, systems=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DivergenceWarning)
        result = simulate(fleet, [RoundRobin(2, 0.1)], runs=2, steps=50)
    assert result.diverged_step.tolist() == [-1]


def test_one_seed_sequence_object_gives_the_same_result_twice():
    """A SeedSequence passed to two simulations is not consumed by the first."""
    import numpy as np

    import commsched as cs
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=0.1, systems=6)
    seed = np.random.SeedSequence(11)
    first = cs.simulate(fleet, [cs.Predictive(2, 0.1)], runs=5, steps=30, seed=seed)
    second = cs.simulate(fleet, [cs.Predictive(2, 0.1)], runs=5, steps=30, seed=seed)
    np.testing.assert_array_equal(first.mean, second.mean)
    by_int = cs.simulate(fleet, [cs.Predictive(2, 0.1)], runs=5, steps=30, seed=11)
    np.testing.assert_array_equal(first.mean, by_int.mean)
