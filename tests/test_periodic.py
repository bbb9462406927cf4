"""The optimised periodic schedule and the adaptive policy's candidates (docs/semantics.md).

Closed forms (the exact long-run mean of a cyclic table against a brute-force series and the
Lyapunov limit), exhaustive search over every cyclic table of small fleets, Monte-Carlo
checks of the reported cost, the paper's synthetic example, both engines, error paths.
"""

from __future__ import annotations

import itertools
import json
import math
import re

import numpy as np
import pytest
from conftest import small_scenario
from scipy.linalg import solve_discrete_lyapunov

import commsched as cs
from commsched import bounds
from commsched.cli import main
from commsched.errors import ConfigError
from commsched.policies import (
    CyclicTable,
    OptimisedPeriodic,
    RoundRobin,
    make_policy,
    optimise_schedule,
)
from commsched.policies.adaptive import Adaptive
from commsched.policies.periodic import default_cycle


def heterogeneous_fleet(seed: int, systems: int, n: int = 2):
    """Per-system A (spectral radii 0.5 .. 1.15: some unstable) and covariances whose
    scales span two decades."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(systems, n, n))
    radius = rng.uniform(0.5, 1.15, systems)
    A *= (radius / np.abs(np.linalg.eigvals(A)).max(-1))[:, None, None]
    W = rng.normal(size=(systems, n, n))
    scale = np.exp(rng.uniform(np.log(0.02), np.log(2.0), systems))
    covariance = scale[:, None, None] * (W @ W.transpose(0, 2, 1) / n + 0.1 * np.eye(n))
    return A, covariance


# -- the exact cost of a cyclic table ---------------------------------------------------------

def _brute_force(A, covariance, slot_steps, cycle, loss, reset, horizon=3000):
    """sum_m (1 - p) p^(m-1) f(d_m(k)) averaged over the cycle, term by term."""
    f = bounds.age_costs(A, covariance[None], horizon)[0]
    total = 0.0
    with np.errstate(invalid="ignore", over="ignore"):
        for k in range(cycle):
            distances = sorted(((k - s) % cycle or cycle) + r * cycle
                               for r in range(horizon // cycle + 1) for s in slot_steps)
            total += sum((1 - loss) * loss ** m * f[d - (reset == "zero")]
                         for m, d in enumerate(distances) if d <= horizon)
    return total / cycle


def test_schedule_expectation_matches_the_series_term_by_term():
    rng = np.random.default_rng(2)
    for trial in range(12):
        systems, n = 5, 2
        A, covariance = heterogeneous_fleet(trial, systems, n)
        cycle = int(rng.integers(2, 6))
        rows = [rng.choice(systems, size=2, replace=False) for _ in range(cycle)]
        table = CyclicTable.from_rows(rows, systems)
        loss = [0.0, 0.2, 0.5][trial % 3]
        reset = ("noise", "zero")[trial % 2]
        exact = bounds.schedule_expectation(A, covariance, table, loss=loss, reset=reset)
        for i in range(systems):
            steps = [k for k in range(cycle) if i in table.row(k)]
            if not steps:
                continue
            expected = _brute_force(A[i], covariance[i], steps, cycle, loss, reset)
            if np.isfinite(expected) and expected < 1e12:
                assert exact[i] == pytest.approx(expected, rel=1e-9), (trial, i)


def test_a_system_without_slots_costs_its_stationary_error():
    """Never reset: the long-run mean is Tr P with P = A P A' + Sigma (finite when stable);
    an unstable system without slots costs inf."""
    A = np.stack([0.8 * np.eye(2), np.array([[0.5, 0.3], [0.0, 0.9]]), 1.05 * np.eye(2)])
    covariance = np.stack([0.1 * np.eye(2), np.array([[0.2, 0.05], [0.05, 0.1]]),
                           0.1 * np.eye(2)])
    table = CyclicTable.from_rows([[2]], 3)                 # only system 2 has a slot
    costs = bounds.schedule_expectation(A, covariance, table)
    for i in (0, 1):
        assert costs[i] == pytest.approx(np.trace(solve_discrete_lyapunov(A[i],
                                                                          covariance[i])))
    assert np.isfinite(costs[2])
    unserved = bounds.schedule_expectation(A, covariance, CyclicTable.from_rows([[0]], 3))
    assert unserved[2] == np.inf
    np.testing.assert_allclose(bounds.stationary_costs(A[:2], covariance[:2]), costs[:2])


def test_alike_systems_cost_the_same_as_one_of_them():
    A = np.array([[0.9, 0.2], [0.0, 0.7]])
    covariance = np.broadcast_to(0.3 * np.eye(2), (12, 2, 2))
    table = RoundRobin(5, 0.0, order="circular").table(12)
    many = bounds.schedule_expectation(A, covariance, table, loss=0.3)
    for i in range(12):
        steps = [k for k in range(table.cycle) if i in table.row(k)]
        assert many[i] == pytest.approx(_brute_force(A, covariance[0], steps, table.cycle,
                                                     0.3, "noise"), rel=1e-9)


# -- the optimiser against every table --------------------------------------------------------

def _exhaustive(A, covariance, slots, cycle, objective, loss):
    """The best objective over every table of L <= cycle rows of exactly ``slots`` systems
    (more slots never hurt at delta = 0), from each system's cost for each set of steps."""
    systems = covariance.shape[0]
    combos = list(itertools.combinations(range(systems), slots))
    member = np.array([[i in c for i in range(systems)] for c in combos], dtype=np.int64)
    best = np.inf
    for length in range(1, cycle + 1):
        subset = np.empty((systems, 2 ** length))
        for mask in range(2 ** length):
            rows = [range(systems) if mask >> k & 1 else [] for k in range(length)]
            subset[:, mask] = bounds.schedule_expectation(
                A, covariance, CyclicTable.from_rows(rows, systems), loss=loss)
        choice = np.array(list(itertools.product(range(len(combos)), repeat=length)))
        masks = np.zeros((choice.shape[0], systems), dtype=np.int64)
        for k in range(length):
            masks |= member[choice[:, k]] << k
        costs = subset[np.arange(systems)[None, :], masks]
        value = costs.mean(axis=1) if objective == "mean" else costs.max(axis=1)
        best = min(best, float(value.min()))
    return best


@pytest.mark.parametrize(("systems", "slots", "cycle", "seed", "loss"), [
    (3, 1, 6, 0, 0.0), (4, 2, 6, 1, 0.0), (4, 1, 6, 2, 0.2), (5, 2, 5, 3, 0.0),
    (5, 2, 5, 4, 0.3), (6, 2, 4, 5, 0.0)])
@pytest.mark.parametrize("objective", ["mean", "worst"])
def test_within_one_percent_of_the_exhaustive_optimum(systems, slots, cycle, seed, loss,
                                                      objective):
    A, covariance = heterogeneous_fleet(seed + 40, systems)
    optimum = _exhaustive(A, covariance, slots, cycle, objective, loss)
    schedule = optimise_schedule(A, covariance, slots, cycle=cycle, objective=objective,
                                 loss=loss)
    assert np.isfinite(optimum)
    assert schedule.table.cycle <= cycle and schedule.table.slots <= slots
    assert schedule.cost <= 1.01 * optimum, (schedule.cost, optimum)
    # The reported cost is the exact one of the table.
    exact = bounds.schedule_expectation(A, covariance, schedule.table, loss=loss)
    assert schedule.cost == pytest.approx(exact.mean() if objective == "mean"
                                          else exact.max(), rel=1e-12)


def test_never_worse_than_round_robin_and_alike_systems_get_round_robin():
    rng = np.random.default_rng(3)
    for trial in range(6):
        A, covariance = heterogeneous_fleet(trial + 90, 9)
        for objective in ("mean", "worst"):
            schedule = optimise_schedule(A, covariance, 3, objective=objective)
            assert schedule.cost <= schedule.round_robin_cost * (1 + 1e-12)
    # Identical systems: the cost of circular round-robin (every slot used), whatever N.
    A = rng.uniform(-0.5, 0.5, (3, 3))
    for systems, slots in ((10, 3), (20_000, 700)):
        covariance = np.broadcast_to(0.1 * np.eye(3), (systems, 3, 3))
        schedule = optimise_schedule(A, covariance, slots)
        circular = bounds.schedule_expectation(
            A, covariance, RoundRobin(slots, 0.0, order="circular").table(systems))
        assert schedule.cost == pytest.approx(circular.mean(), rel=1e-9)
        assert schedule.table.low.size <= 2 * schedule.table.cycle + 4   # few ranges a row


def test_unstable_systems_get_slots_and_a_quiet_one_may_get_none():
    A = np.stack([1.2 * np.eye(2), 1.1 * np.eye(2), 0.3 * np.eye(2), 0.9 * np.eye(2)])
    covariance = np.stack([np.eye(2), np.eye(2), 1e-4 * np.eye(2), np.eye(2)])
    schedule = optimise_schedule(A, covariance, 1, cycle=8)
    assert np.all(np.isfinite(schedule.system_costs))
    slots = np.bincount(bounds.table_slots(schedule.table)[0], minlength=4)
    assert slots[0] >= slots[1] >= 1 and slots[3] >= 1
    assert slots[2] == 0                # its stationary error is below one step of the others
    # With too short a cycle for every unstable system, the cost is infinite, not an error.
    tight = optimise_schedule(np.stack([1.2 * np.eye(2)] * 3), np.stack([np.eye(2)] * 3), 1,
                              cycle=2)
    assert tight.cost == np.inf


def test_the_reported_cost_is_what_both_engines_simulate(helpers):
    """At delta = 0 the long-run mean of the simulated errors is the exact cost, under
    Bernoulli loss and the zero reset; both engines give the same bits."""
    A, covariance = heterogeneous_fleet(7, 6)
    A = A * (0.9 / np.abs(np.linalg.eigvals(A)).max(-1))[:, None, None]    # all stable
    for loss, reset in ((0.0, "noise"), (0.3, "zero")):
        channel = cs.Bernoulli(loss) if loss else None
        fleet = cs.LinearFleet(A, covariance=covariance, changes=[cs.Change(step=80)])
        policy = OptimisedPeriodic(2, 0.0)
        numpy = cs.simulate(fleet, [policy], runs=600, steps=300, seed=4, backend="numpy",
                            channel=channel, reset=reset)
        numba = cs.simulate(fleet, [policy], runs=600, steps=300, seed=4, backend="numba",
                            channel=channel, reset=reset)
        assert numba.engine == "numba"
        np.testing.assert_array_equal(numpy.transmissions, numba.transmissions)
        np.testing.assert_allclose(numpy.phase_run_mean, numba.phase_run_mean, rtol=1e-12)
        schedule = numba.policy_details[0]["phases"][1]["schedule"]
        assert schedule["channel"] == ("bernoulli" if loss else "ideal")
        window = numba.phase_run_mean[0, :, 1]
        helpers.assert_within(window.mean(), schedule["cost"],
                              window.std(ddof=1) / math.sqrt(window.size),
                              f"mean squared error at loss {loss}, {reset} reset")


def test_recomputed_at_changes_and_engines_agree_with_the_trigger():
    variances = np.full(10, 0.01)
    variances[9] = 1.0
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=variances,
                           changes=[cs.Change(step=40, systems=[9], variance=0.01),
                                    cs.Change(step=40, systems=[0, 1], variance=1.0)])
    policies = [RoundRobin(2, 0.05), OptimisedPeriodic(2, 0.05),
                OptimisedPeriodic(2, 0.05, name="worst", objective="worst", cycle=10)]
    numpy = cs.simulate(fleet, policies, runs=200, steps=80, seed=8, backend="numpy")
    numba = cs.simulate(fleet, policies, runs=200, steps=80, seed=8, backend="numba")
    np.testing.assert_array_equal(numpy.transmissions, numba.transmissions)
    np.testing.assert_allclose(numpy.phase_run_mean, numba.phase_run_mean, rtol=1e-12)
    phases = numba.policy_details[1]["phases"]
    assert [p["step"] for p in phases] == [0, 40]
    first, second = (np.array([sum(i in row for row in p["schedule"]["table"])
                               for i in range(10)]) for p in phases)
    assert first[9] == first.max() > first[0] and second[0] == second.max() > second[9]
    assert numba.policy_details[2]["phases"][0]["schedule"]["cycle"] <= 10
    assert numba.summary()["policy_details"]["optimised-periodic"]["objective"] == "mean"


def test_the_paper_synthetic_fleet_gets_a_better_schedule(helpers):
    """Never worse than round-robin beyond Monte-Carlo error (paired over runs, common
    random numbers) in any phase, and lower in phase 2, where system 19 is noisy."""
    scenario = cs.get_experiment("paper-synthetic")
    data = scenario.to_dict()
    data["policy"] = [{"kind": "round-robin"}, {"kind": "optimised-periodic"}]
    data.pop("expect")
    result = cs.run(cs.Scenario.from_dict(data), runs=120)
    per_run = result.phase_run_mean                           # (P, R, phases)
    gain = per_run[0] - per_run[1]                            # round-robin minus optimised
    error = gain.std(axis=0, ddof=1) / math.sqrt(gain.shape[0]) + 1e-12
    helpers.assert_at_least(gain.mean(axis=0), 0.0, error, "round-robin minus optimised")
    assert gain[:, 1].mean() > 0.25 * per_run[0, :, 1].mean()     # phase 2: about 35% lower
    assert gain[:, 1].mean() > 10 * error[1]
    table = result.summary()["policy_details"]["optimised-periodic"]["phases"][1][
        "schedule"]["table"]
    assert all(19 in row for row in table)                   # the noisy system: every step


def test_default_cycle_and_bad_options():
    assert default_cycle(20, 5) == 32 and default_cycle(1000, 5) == 800
    common = {"slots_periodic": 3, "slots_predictive": 2, "delta": 0.1}
    policy = make_policy("optimised-periodic", **common)
    assert isinstance(policy, OptimisedPeriodic) and policy.slots == 3
    assert policy.name == "optimised-periodic"
    with pytest.raises(ConfigError, match=r"^policy\.cycle: expected an integer >= 1, got 0"):
        make_policy("optimised-periodic", cycle=0, **common)
    with pytest.raises(ConfigError, match=r"^policy\.objective: .*'mean', 'worst'"):
        make_policy("optimised-periodic", objective="median", **common)
    with pytest.raises(ConfigError, match=r"policy\.cycle"):
        make_policy("optimised-periodic", cycle=2.5, **common)


_SCENARIO = small_scenario(
    systems=8, seed=3, delta=0.0,
    noise={"variance": [0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 1.0]},
    changes=[{"step": 30, "systems": [0], "variance": 1.0}])


def test_run_and_advise_report_the_schedule(tmp_path, capsys):
    path = tmp_path / "scenario.toml"
    path.write_text(_SCENARIO + '[[policy]]\nkind = "round-robin"\n[[policy]]\n'
                    'kind = "optimised-periodic"\ncycle = 12\n')
    out = tmp_path / "out"
    assert main(["run", "--config", str(path), "--out", str(out), "--no-figure"]) == 0
    console = capsys.readouterr().out
    assert "optimised table: cycle" in console
    summary = json.loads((out / "summary.json").read_text())
    phases = summary["policy_details"]["optimised-periodic"]["phases"]
    assert [p["step"] for p in phases] == [0, 30]
    for phase in phases:
        schedule = phase["schedule"]
        assert schedule["cycle"] <= 12 and schedule["objective"] == "mean"
        assert schedule["cost"] < schedule["round_robin_cost"]
        assert len(schedule["table"]) == schedule["cycle"]
    assert main(["advise", str(path), "--json", "--no-simulation"]) == 0
    report = json.loads(capsys.readouterr().out)
    for entry, phase in zip(report["phases"], phases, strict=True):
        assert entry["optimised_periodic"]["cost"] == pytest.approx(phase["schedule"]["cost"])
        assert entry["optimised_periodic"]["cycle"] == phase["schedule"]["cycle"]
        assert np.mean([s["optimised_periodic_mean_delta0"] for s in entry["systems"]]) == \
            pytest.approx(phase["schedule"]["cost"])
    assert main(["advise", str(path), "--no-simulation"]) == 0
    text = capsys.readouterr().out
    assert "OP mean" in text and "optimised periodic: fleet mean" in text


@pytest.mark.parametrize(("option", "pattern"), [
    ("cycle = 0", r"policy\[0\].*policy\.cycle: expected an integer >= 1, got 0"),
    ('objective = "median"', r"policy\[0\].*policy\.objective: expected one of"),
])
def test_scenario_files_refuse_bad_options(tmp_path, capsys, option, pattern):
    path = tmp_path / "bad.toml"
    path.write_text(_SCENARIO + f'[[policy]]\nkind = "optimised-periodic"\n{option}\n')
    assert main(["run", "--config", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert re.search(pattern, capsys.readouterr().err)


# -- adaptive candidates ----------------------------------------------------------------------

def _skewed_fleet():
    """Three noisy systems among twelve, K_per = 4 but K_pred = 1: predictive triggering
    pays for its priority exchange, round-robin ignores the noise; the optimised table
    serves the noisy systems more often with all four slots."""
    variances = np.full(12, 0.01)
    variances[[2, 6, 10]] = 1.0
    return cs.LinearFleet(0.9 * np.eye(2), covariance=variances,
                          changes=[cs.Change(step=60, systems=[2], variance=0.01),
                                   cs.Change(step=60, systems=[3], variance=1.0)])


def test_a_third_candidate_that_is_clearly_best_is_chosen(helpers):
    fleet = _skewed_fleet()
    adaptive = Adaptive(4, 1, 0.05, name="adaptive-candidates", horizon=60, runs=40,
                        candidates=["round-robin", "predictive", "optimised-periodic",
                                    {"kind": "max-age", "name": "oldest"}])
    policies = [RoundRobin(4, 0.05), cs.Predictive(1, 0.05), OptimisedPeriodic(4, 0.05),
                adaptive, Adaptive(4, 1, 0.05, horizon=60, runs=40)]
    numpy = cs.simulate(fleet, policies, runs=150, steps=120, seed=5, backend="numpy")
    numba = cs.simulate(fleet, policies, runs=150, steps=120, seed=5, backend="numba")
    assert numba.engine == "numba"
    np.testing.assert_array_equal(numpy.transmissions, numba.transmissions)
    np.testing.assert_allclose(numpy.phase_run_mean, numba.phase_run_mean, rtol=1e-12)
    details = numba.policy_details[3]
    assert details["candidates"] == ["round-robin", "predictive", "optimised-periodic",
                                     "oldest"]
    assert [d["choice"] for d in details["decisions"]] == ["optimised-periodic"] * 2
    assert all(d["schedule"]["cycle"] >= 1 for d in details["decisions"])
    # It runs the optimised table of each phase: the same errors as the policy itself.
    np.testing.assert_array_equal(numba.phase_run_mean[3], numba.phase_run_mean[2])
    means = numba.phase_run_mean.mean(axis=1)
    assert np.all(means[3] < 0.8 * np.minimum(means[0], means[1]))
    # The paper's pair is unchanged by the option's existence.
    assert "candidates" not in numba.policy_details[4]
    summary = numba.summary()
    assert summary["policy_details"]["adaptive-candidates"]["decisions"][1]["choice"] == \
        "optimised-periodic"


def test_candidates_as_tables_with_options_and_given_decisions():
    fleet = _skewed_fleet()
    adaptive = Adaptive(4, 1, 0.0, decisions=["op-worst", "round-robin"], candidates=[
        "round-robin", {"kind": "optimised-periodic", "objective": "worst", "name": "op-worst",
                        "cycle": 12}])
    state = adaptive.init(cs.PolicyContext(plant=fleet, runs=2, steps=120))
    assert state.choices == ("op-worst", "round-robin")
    assert state.segments[0].shape.cycle <= 12 and state.segments[1].start == 60
    assert adaptive.scheme_at(70, state).name == "round-robin"
    assert adaptive.candidate("op-worst").objective == "worst"


@pytest.mark.parametrize(("options", "pattern"), [
    ({"criterion": "bound", "candidates": ["round-robin", "predictive", "max-age"]},
     r"^policy\.candidates: the bound criterion compares round-robin and predictive"),
    ({"candidates": "max-age"}, r"^policy\.candidates: expected a list"),
    ({"candidates": ["max-age"]}, r"^policy\.candidates: expected at least two"),
    ({"candidates": ["max-age", "fastest"]}, r"^policy\.candidates\[1\]\.kind: expected one"),
    ({"candidates": ["max-age", "adaptive"]},
     r"^policy\.candidates\[1\]\.kind: an adaptive policy cannot be a candidate"),
    ({"candidates": ["max-age", "max-age"]},
     r"^policy\.candidates\[1\]: a second candidate named 'max-age'"),
    ({"candidates": ["max-age", {"objective": "worst"}]},
     r"^policy\.candidates\[1\]\.kind: required field is missing"),
    ({"candidates": ["max-age", {"kind": "optimised-periodic", "colour": 1}]},
     r"^policy\.candidates\[1\]\.colour: unknown option"),
    ({"candidates": ["max-age", 3]}, r"^policy\.candidates\[1\]: expected a policy kind"),
    ({"candidates": ["max-age", "whittle"], "decisions": ["predictive"]},
     r"^policy\.decisions\[0\]: expected one of"),
])
def test_bad_candidates_are_refused(options, pattern):
    with pytest.raises(ConfigError, match=pattern):
        make_policy("adaptive", slots_periodic=3, slots_predictive=2, delta=0.1, **options)


def test_candidates_in_a_scenario_file(tmp_path, capsys):
    path = tmp_path / "scenario.toml"
    path.write_text(_SCENARIO + '[[policy]]\nkind = "adaptive"\nname = "pick"\ncandidates = '
                    '["round-robin", {kind = "optimised-periodic", objective = "worst"}]\n'
                    'horizon = 30\nruns = 8\n')
    out = tmp_path / "out"
    assert main(["run", "--config", str(path), "--out", str(out), "--no-figure"]) == 0
    assert "-> " in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["policy"][0]["candidates"][1] == {
        "kind": "optimised-periodic", "objective": "worst"}
    assert [p["adaptive"]["pick"] for p in summary["phases"]] == \
        [d["choice"] for d in summary["policy_details"]["pick"]["decisions"]]
    bound = _SCENARIO + ('[[policy]]\nkind = "adaptive"\ncriterion = "bound"\n'
                         'candidates = ["round-robin", "optimised-periodic"]\n')
    path.write_text(bound)
    assert main(["run", "--config", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "the bound criterion compares round-robin and predictive" in \
        capsys.readouterr().err


def test_sweep_tasks_decide_among_candidates_once_per_point():
    from commsched.sweeps.tasks import compute_criteria, compute_runs
    scenario = cs.Scenario.from_dict({
        "scenario": {"systems": 12, "state_dim": 2, "steps": 80, "runs": 10, "seed": 2,
                     "delta": 0.05},
        "dynamics": {"kind": "matrices", "A": [[0.9, 0.0], [0.0, 0.9]]},
        "noise": {"variance": [0.01, 0.01, 1.0] * 4},
        "change": [{"step": 40, "systems": [2], "variance": 0.01}],
        "network": {"slots_periodic": 4, "slots_predictive": 1},
        "policy": [{"kind": "round-robin"}, {"kind": "predictive"},
                   {"kind": "optimised-periodic"},
                   {"kind": "adaptive", "name": "pick", "horizon": 40, "runs": 8,
                    "candidates": ["round-robin", "predictive", "optimised-periodic"]}]})
    seeds = np.random.SeedSequence(5).spawn(2)
    records = compute_criteria(scenario, 0, seeds)
    decisions = [json.loads(r["decisions"])["pick"] for r in records]
    assert decisions == ["optimised-periodic"] * 2
    # The paper's criterion is still recorded between the paper's two schemes.
    assert {r["simulation_choice"] for r in records} <= {"round-robin", "predictive"}
    columns = compute_runs(scenario, 0, 0, 0, 10, np.random.SeedSequence(6), records)
    policy = np.asarray(columns["policy"])
    error = np.asarray(columns["mean_squared_error"])
    np.testing.assert_array_equal(error[policy == "pick"],
                                  error[policy == "optimised-periodic"])
