"""Policies of docs/semantics.md: the slot rules, the threshold, conformance, the adaptive scheme.

Kinds of test here (STYLE point 10): property tests (hypothesis) of ``top_k_mask``,
``Predictive`` and ``RoundRobin`` against brute-force references; the conformance check run
over every registered policy kind; error paths; the adaptive policy's decisions on the
paper's synthetic scenario (docs/semantics.md) and its global round-robin clock.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from commsched import (
    Adaptive,
    Change,
    ConfigError,
    LinearFleet,
    Predictive,
    RoundRobin,
    bounds,
    check_policy,
    make_policy,
    simulate,
)
from commsched.policies import PolicyContext, policy_kinds, round_robin_block, top_k_mask


def _field_id(value):
    """Test ids of error-path cases: the expected field pattern."""
    return value.strip("^").split(":")[0].replace("\\", "") if isinstance(value, str) else "case"


# -- brute-force references ----------------------------------------------------------------


def reference_top_k(values: np.ndarray, k: int) -> np.ndarray:
    """The ``k`` largest of each row, ties to the lowest index: a stable sort, row by row."""
    mask = np.zeros(values.shape, dtype=bool)
    for r, row in enumerate(values):
        mask[r, np.argsort(-row, kind="stable")[:k]] = True
    return mask


# Values with many exact ties (including 0.0 against -0.0) and the odd infinity.
_VALUES = st.one_of(st.sampled_from([0.0, -0.0, 0.25, 1.0, 2.0, 1e300, np.inf]),
                    st.floats(-10.0, 10.0, allow_nan=False, width=64))


@st.composite
def error_matrices(draw, min_systems=1, max_systems=12, elements=_VALUES):
    runs = draw(st.integers(1, 4))
    systems = draw(st.integers(min_systems, max_systems))
    return draw(arrays(np.float64, (runs, systems), elements=elements))


# -- top-K ---------------------------------------------------------------------------------

@given(values=error_matrices(), k=st.integers(1, 14))
@settings(max_examples=300, deadline=None)
def test_top_k_mask_is_a_stable_top_k(values, k):
    mask = top_k_mask(values, k)
    assert mask.dtype == bool and mask.shape == values.shape
    assert np.all(mask.sum(axis=1) == min(k, values.shape[1]))
    np.testing.assert_array_equal(mask, reference_top_k(values, k))


def test_top_k_mask_ties_go_to_the_lowest_index():
    values = np.array([[1.0, 3.0, 3.0, 3.0, 0.0],
                       [2.0, 2.0, 2.0, 2.0, 2.0]])
    np.testing.assert_array_equal(top_k_mask(values, 2),
                                  [[False, True, True, False, False],
                                   [True, True, False, False, False]])


def test_top_k_mask_never_exceeds_k_with_nan():
    # A diverged system (NaN) must not break the slot budget.
    values = np.array([[np.nan, 1.0, 2.0, np.nan], [np.nan] * 4])
    assert np.all(top_k_mask(values, 2).sum(axis=1) <= 2)


# -- predictive triggering -----------------------------------------------------------------

_SQUARED = st.one_of(st.sampled_from([0.0, 0.25, 0.5, 1.0, 4.0]),
                     st.floats(0.0, 8.0, allow_nan=False))


@given(squared=error_matrices(elements=_SQUARED), slots=st.integers(1, 6),
       delta=st.sampled_from([0.0, 0.25, 0.5, 1.0, 3.0]))
@settings(max_examples=300, deadline=None)
def test_predictive_awards_at_most_k_slots_to_the_largest_errors(squared, slots, delta):
    mask, _ = Predictive(slots, delta).transmit(0, squared, None)
    np.testing.assert_array_equal(mask, reference_top_k(squared, slots) & (squared >= delta))
    assert np.all(mask.sum(axis=1) <= slots)
    assert np.all(squared[mask] >= delta)                          # the threshold (eq. 4)
    for row, sent in zip(squared, mask, strict=True):
        if sent.any() and (~sent).any():
            # Every transmitting system has an error at least as large as every other one;
            # among equal errors, the transmitting ones have the lower indices.
            assert row[sent].min() >= row[~sent].max()
            level = row[sent].min()
            assert np.flatnonzero(sent & (row == level)).max(initial=-1) < \
                np.flatnonzero(~sent & (row == level)).min(initial=row.size)
        if sent.sum() < slots:
            assert np.all(sent[row >= delta])                      # no usable slot left idle


def test_predictive_threshold_is_inclusive():
    squared = np.array([[0.25, 0.2499999, 0.0]])
    mask, _ = Predictive(3, 0.25).transmit(0, squared, None)
    np.testing.assert_array_equal(mask, [[True, False, False]])


def test_predictive_in_the_engine_awards_the_largest_errors():
    """In a real simulation, every step's mask is the stable top-K of that step's errors."""
    rng = np.random.default_rng(3)
    fleet = LinearFleet(rng.uniform(0.5, 1.2, 9)[:, None, None] * np.eye(2),
                        covariance=rng.uniform(0.01, 1.0, 9))
    result = simulate(fleet, [Predictive(2, 0.3)], runs=20, steps=60, seed=3, traces=True)
    squared, transmit = result.squared_error[0], result.transmit[0]     # (R, T, N)
    for k in range(result.steps):
        expected = reference_top_k(squared[:, k], 2) & (squared[:, k] >= 0.3)
        np.testing.assert_array_equal(transmit[:, k], expected)
    assert 0 < transmit.sum() <= 2 * 20 * 60


# -- round-robin ---------------------------------------------------------------------------

@given(systems=st.integers(1, 40), data=st.data())
@settings(max_examples=200, deadline=None)
def test_round_robin_visits_every_system_once_per_period(systems, data):
    slots = data.draw(st.integers(1, systems), label="slots")
    start = data.draw(st.integers(0, 500), label="start")
    period = bounds.periodic_period(systems, slots)
    policy = RoundRobin(slots, 0.5)
    squared = np.ones((2, systems))
    visits = np.zeros((2, systems), dtype=int)
    for step in range(start, start + period):
        mask, _ = policy.transmit(step, squared, None)
        assert np.all(mask.sum(axis=1) <= slots)
        first, stop = round_robin_block(step, systems, slots)
        # Block b = step mod T holds the systems b K .. b K + K - 1 (docs/semantics.md).
        assert first == (step % period) * slots and stop == min(first + slots, systems)
        np.testing.assert_array_equal(np.flatnonzero(mask[0]), np.arange(first, stop))
        visits += mask
    assert np.all(visits == 1)


def test_round_robin_last_block_is_partly_empty():
    # N = 7, K = 3: T = 3, blocks {0, 1, 2}, {3, 4, 5}, {6}.
    assert [round_robin_block(k, 7, 3) for k in range(4)] == [(0, 3), (3, 6), (6, 7), (0, 3)]


def test_round_robin_threshold():
    squared = np.array([[0.3, 0.1, 0.2, 5.0]])
    mask, _ = RoundRobin(3, 0.2).transmit(0, squared, None)
    # Slots for systems 0..2; system 1 is below delta and system 3 has no slot.
    np.testing.assert_array_equal(mask, [[True, False, True, False]])


def test_round_robin_in_the_engine_visits_every_system_once_per_period():
    fleet = LinearFleet(0.9 * np.eye(2), covariance=0.1, systems=11)    # K = 4: T = 3
    result = simulate(fleet, [RoundRobin(4, 0.0)], runs=3, steps=30, seed=1, traces=True)
    transmit = result.transmit[0]                                  # (R, T, N)
    for start in range(0, 28):
        np.testing.assert_array_equal(transmit[:, start:start + 3].sum(axis=1), 1)


# -- conformance over the registry ---------------------------------------------------------

_OPTIONS = {"adaptive": [{"criterion": "bound"},
                         {"criterion": "simulation", "horizon": 40, "runs": 8},
                         {"criterion": "simulation", "horizon": 40, "runs": 8, "candidates": [
                             "round-robin", "optimised-periodic", "max-age", "aloha"]}],
            "optimised-periodic": [{}, {"objective": "worst", "cycle": 6}]}
_CONFORMANCE = [pytest.param(kind, options, id=f"{kind}-{i}")
                for kind in policy_kinds() for i, options in enumerate(_OPTIONS.get(kind, [{}]))]


@pytest.fixture(scope="module")
def conformance_context():
    fleet = LinearFleet(0.8 * np.eye(2), covariance=np.linspace(0.05, 1.0, 8),
                        changes=[Change(step=20, systems=[7], variance=5.0)])
    return PolicyContext(plant=fleet, runs=3, steps=50, seed=np.random.SeedSequence(4))


def test_registry_holds_the_papers_policies():
    assert {"round-robin", "predictive", "adaptive"} <= set(policy_kinds())


@pytest.mark.parametrize(("kind", "options"), _CONFORMANCE)
@pytest.mark.parametrize("delta", [0.0, 0.3])
def test_every_registered_policy_conforms(kind, options, delta, conformance_context):
    policy = make_policy(kind, slots_periodic=3, slots_predictive=2, delta=delta, **options)
    assert policy.delta == delta
    check_policy(policy, conformance_context, steps=50)


def test_make_policy_names():
    common = {"slots_periodic": 3, "slots_predictive": 2, "delta": 0.1}
    assert make_policy("round-robin", **common).name == "round-robin"
    assert make_policy("predictive", **common).name == "predictive"
    assert make_policy("adaptive", criterion="bound", **common).name == "adaptive-bound"
    assert make_policy("adaptive", **common).name == "adaptive-simulation"
    assert make_policy("adaptive", name="mine", **common).name == "mine"
    assert make_policy("round-robin", **common).slots == 3
    assert make_policy("predictive", **common).slots == 2


class _OverBudget(RoundRobin):
    def transmit(self, step, squared_error, state):
        return np.ones(squared_error.shape, dtype=bool), state


class _BelowThreshold(Predictive):
    def transmit(self, step, squared_error, state):
        return top_k_mask(squared_error, self.slots), state


class _Random(Predictive):
    def init(self, context):
        return np.random.default_rng()

    def transmit(self, step, squared_error, state):
        mask = np.zeros(squared_error.shape, dtype=bool)
        mask[:, state.integers(squared_error.shape[1])] = True
        return mask & (squared_error >= self.delta), state


@pytest.mark.parametrize(("policy", "message"), [
    (_OverBudget(2, 0.0), "budget"),
    (_BelowThreshold(2, 0.5), "threshold"),
    (_Random(1, 0.0), "deterministic"),
])
def test_check_policy_catches_broken_policies(policy, message, conformance_context):
    with pytest.raises(AssertionError, match=message):
        check_policy(policy, conformance_context)


# -- error paths ---------------------------------------------------------------------------

@pytest.mark.parametrize(("build", "field"), [
    (lambda: RoundRobin(0, 0.1), "slots_periodic"),
    (lambda: RoundRobin(2.5, 0.1), "slots_periodic"),
    (lambda: Predictive(0, 0.1), "slots_predictive"),
    (lambda: Predictive(2, -0.1), "delta"),
    (lambda: RoundRobin(2, float("nan")), "delta"),
    (lambda: Adaptive(3, 2, 0.1, criterion="oracle"), "policy.criterion"),
    (lambda: Adaptive(3, 2, 0.1, variant="loose"), "policy.variant"),
    (lambda: Adaptive(3, 2, 0.1, objective="median"), "policy.objective"),
    (lambda: Adaptive(3, 2, 0.1, horizon=1), "policy.horizon"),
    (lambda: make_policy("lottery", slots_periodic=3, slots_predictive=2, delta=0.1),
     "policy.kind"),
    (lambda: make_policy("adaptive", slots_periodic=3, slots_predictive=2, delta=0.1,
                         patience=3), "policy.patience"),
    (lambda: make_policy("round-robin", slots_periodic=3, slots_predictive=2, delta=0.1,
                         patience=3), "policy"),
], ids=_field_id)
def test_bad_policy_configuration_names_the_field(build, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        build()


# -- the adaptive policy -------------------------------------------------------------------

def synthetic_fleet(A: np.ndarray) -> LinearFleet:
    """docs/semantics.md, reproducing reading: variance 0.01, system 19 -> 0.5 at step 100,
    systems 5..19 -> 0.2 at step 200, one shared stable A."""
    return LinearFleet(A, covariance=0.01, systems=20, changes=[
        Change(step=100, systems=[19], variance=0.5),
        Change(step=200, systems=list(range(5, 20)), variance=0.2)])


@pytest.mark.parametrize("criterion_seed", [0, 1, 2])
def test_adaptive_simulation_criterion_on_the_synthetic_scenario(helpers, criterion_seed):
    """Round-robin, then predictive (one noisy system), then round-robin (fifteen).

    Phase 1 is close (docs/semantics.md: "round-robin and predictive close") and its winner
    depends on the draw of A: for this draw round-robin is lower by about 7% (0.130 against
    0.139), for others predictive is lower by a few percent, and the criterion follows.
    """
    fleet = synthetic_fleet(helpers.stable_uniform_matrix(1))
    policy = Adaptive(5, 2, 0.1, criterion="simulation")
    state = policy.init(PolicyContext(plant=fleet, runs=1, steps=300,
                                      seed=np.random.SeedSequence(criterion_seed)))
    assert state.steps.tolist() == [0, 100, 200]
    assert state.choices == ("round-robin", "predictive", "round-robin")
    for choice, decision in zip(state.choices, state.details, strict=True):
        means = {name: decision[name]["mean"] for name in ("round-robin", "predictive")}
        assert choice == min(means, key=means.get)
        for name in means:
            low, high = decision[name]["ci95"]
            assert low <= means[name] <= high


@pytest.mark.parametrize("draw", [0, 2, 3])
def test_adaptive_simulation_criterion_phases_2_and_3_over_draws_of_A(helpers, draw):
    fleet = synthetic_fleet(helpers.stable_uniform_matrix(draw))
    state = Adaptive(5, 2, 0.1, criterion="simulation").init(
        PolicyContext(plant=fleet, runs=1, steps=300))
    assert state.choices[1:] == ("predictive", "round-robin")


@pytest.mark.parametrize("variant", ["precise", "printed", "group-max"])
def test_adaptive_bound_criterion_equals_bound_criterion_on_phase_models(helpers, variant):
    fleet = synthetic_fleet(helpers.stable_uniform_matrix(1))
    policy = Adaptive(5, 2, 0.1, criterion="bound", variant=variant)
    state = policy.init(PolicyContext(plant=fleet, runs=1, steps=300))
    for step, choice, details in zip(state.steps, state.choices, state.details,
                                     strict=True):
        params = fleet.parameters(int(step))
        assert (choice, details) == bounds.bound_criterion(params.A, params.covariance, 0.1,
                                                           5, 2, variant)
    description = policy.describe(state)
    assert description["criterion"] == "bound"
    assert [d["step"] for d in description["decisions"]] == [0, 100, 200]


def test_adaptive_round_robin_clock_is_global_across_switches():
    """Predictive first (at delta = 0, Lemma 1's 10 * 0.04 = 0.4 against a worst Prop. 1
    bound of 4 * 4 = 16), round-robin from step 7 on, when the noisy system calms down (0.4
    against 4 * 0.04 = 0.16). Round-robin then continues the global rotation: at step 7
    the slots go to block 7 mod 4 = 3, not to block 0."""
    variances = np.full(20, 0.01)
    variances[19] = 1.0
    fleet = LinearFleet(np.eye(4), covariance=variances,
                        changes=[Change(step=7, systems=[19], variance=0.01)])
    adaptive = Adaptive(5, 2, 0.0, criterion="bound")
    result = simulate(fleet, [RoundRobin(5, 0.0), adaptive], runs=4, steps=30, seed=2,
                      traces=True)
    decisions = result.policy_details[1]["decisions"]
    assert [(d["step"], d["choice"]) for d in decisions] == [(0, "predictive"),
                                                             (7, "round-robin")]
    assert [d["details"] for d in decisions] == [
        pytest.approx({"periodic_worst": 16.0, "predictive": 0.4}),
        pytest.approx({"periodic_worst": 0.16, "predictive": 0.4})]
    round_robin, switched = result.transmit[0], result.transmit[1]       # (R, T, N)
    assert np.all(switched[:, :7].sum(axis=2) == 2)                 # K_pred slots, all used
    # At delta = 0 every awarded slot is used, so the masks show the blocks themselves.
    np.testing.assert_array_equal(switched[:, 7:], round_robin[:, 7:])
    np.testing.assert_array_equal(np.flatnonzero(switched[0, 7]), np.arange(15, 20))


def test_adaptive_decisions_are_deterministic():
    fleet = synthetic_fleet(np.diag([0.9, 0.5, -0.3, 0.1]))
    policy = Adaptive(5, 2, 0.1, criterion="simulation", horizon=60, runs=10)
    context = PolicyContext(plant=fleet, runs=1, steps=300, seed=np.random.SeedSequence(9))
    first, second = policy.init(context), policy.init(context)
    assert first.choices == second.choices
    assert first.details == second.details
