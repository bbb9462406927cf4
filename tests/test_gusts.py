"""Gusts: transient disturbances drawn per run, their statistics, and the breadth index."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import needs_numba

from commsched import ConfigError, LinearFleet, Predictive, RoundRobin, simulate
from commsched.cli import main
from commsched.criteria import periodic_gust_exact
from commsched.experiments import Scenario
from commsched.experiments.robustness import breadth_index
from commsched.resources import estimate
from commsched.systems.gusts import Gust, check_gusts, disturbance_order


def _silent(name: str, slots: int = 2) -> RoundRobin:
    """A policy that never transmits: its errors are the plant's accumulated noise."""
    return RoundRobin(slots, 1e300, name=name)


def _six_systems() -> tuple[LinearFleet, list]:
    """Six alike stable systems under round-robin and predictive triggering."""
    return (LinearFleet(0.9 * np.eye(2), covariance=0.1, systems=6),
            [RoundRobin(2, 0.0), Predictive(1, 0.0)])


def test_drawn_gust_hits_the_same_systems_under_every_policy_and_others_across_runs():
    fleet = LinearFleet(np.zeros((1, 1)), covariance=1.0, systems=10)
    result = simulate(fleet, [_silent("a"), Predictive(2, 1e300, name="b")], runs=30,
                      steps=8, seed=4, traces=True,
                      gusts=[Gust(step=5, duration=1, scale=1e14, count=3)])
    # e(6) = w(5): the hit systems' errors are ~1e14 times larger.
    hit = result.squared_error[:, :, 6] > 1e4                         # (P, R, N)
    assert np.all(hit.sum(axis=2) == 3)
    assert np.array_equal(hit[0], hit[1])
    sets = {tuple(np.flatnonzero(row)) for row in hit[0]}
    assert len(sets) > 10
    # Before and after the gust nothing is disturbed.
    assert np.all(result.squared_error[:, :, :6] < 1e4)
    assert np.all(result.squared_error[:, :, 7] < 1e4)


def test_gust_scales_the_covariance_and_adds_its_mean():
    # A = 0: e(k+1) = w(k), so E||e(k+1)||^2 = tr(scale Sigma) + ||mu + m||^2 on hit systems.
    mu = np.array([0.3, -0.2])
    fleet = LinearFleet(np.zeros((2, 2)), covariance=[[0.5, 0.1], [0.1, 0.2]], mean=mu,
                        systems=4)
    force = np.array([1.0, 0.5])
    result = simulate(fleet, [_silent("a")], runs=4000, steps=4, seed=1, per_system=True,
                      gusts=[Gust(step=1, duration=1, scale=4.0, systems=[2], mean=force)])
    observed = result.system_mean[0, 2]                                 # (N,)
    nominal = 0.7 + mu @ mu
    disturbed = 4.0 * 0.7 + (mu + force) @ (mu + force)
    # Standard error of a mean of 4000 squared Gaussians of this size: below 2%.
    assert observed[2] == pytest.approx(disturbed, rel=0.05)
    np.testing.assert_allclose(observed[[0, 1, 3]], nominal, rtol=0.06)
    np.testing.assert_allclose(result.system_mean[0, 3], nominal, rtol=0.06)


def test_runs_without_gusts_and_steps_before_a_gust_are_unchanged():
    fleet, policies = _six_systems()
    plain = simulate(fleet, policies, runs=5, steps=30, seed=2, backend="numpy",
                     traces=True)
    gusty = simulate(fleet, policies, runs=5, steps=30, seed=2, traces=True,
                     gusts=[Gust(step=12, duration=5, scale=3.0, count=2)])
    assert np.array_equal(plain.squared_error[:, :, :13], gusty.squared_error[:, :, :13])
    assert not np.array_equal(plain.squared_error, gusty.squared_error)
    assert plain.gusts is None and "gusts" not in plain.summary()


def test_gust_statistics_report_staleness_and_recovery():
    fleet = LinearFleet(0.8 * np.eye(2), covariance=0.05, systems=8)
    result = simulate(fleet, [RoundRobin(2, 0.0), Predictive(1, 0.0)], runs=40, steps=80,
                      seed=3, gusts=[Gust(step=30, duration=10, scale=20.0, count=4)])
    (gust,) = result.summary()["gusts"]
    assert gust["stale_age"] == 4 and gust["stop"] == 40
    rr, pred = gust["policies"]["round-robin"], gust["policies"]["predictive"]
    # Round-robin's information is never older than its cycle at delta = 0.
    assert rr["max_age"] == 4 and rr["stale_share"] == 0.0
    assert pred["max_age"] > 4 and 0 < pred["stale_share"] < 1
    for stats in (rr, pred):
        assert stats["mean_squared_error"]["mean"] > 2 * stats["before"]
        assert stats["recovery_steps"] is not None and stats["recovery_steps"] < 40
        low, high = stats["with_recovery"]["ci95"]
        assert low < stats["with_recovery"]["mean"] < high


@pytest.mark.parametrize(("gust", "message"), [
    (Gust(step=5, duration=3, count=11), "gusts[0].count: expected an integer <= 10"),
    (Gust(step=5, duration=3), "gusts[0]: expected one of count"),
    (Gust(step=5, duration=3, count=2, systems=[1]), "gusts[0]: expected one of count"),
    (Gust(step=5, duration=3, systems=[1, 12]), "gusts[0].systems: expected indices"),
    (Gust(step=5, duration=3, count=2, mean=[1.0, 2.0, 3.0]), "gusts[0].mean"),
    (Gust(step=5, duration=30, count=2), "gusts[0].duration: expected an integer <= 15"),
    (Gust(step=5, duration=3, count=2, scale=-1), "gusts[0].scale"),
])
def test_bad_gusts_name_their_field(gust, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        check_gusts([gust], systems=10, state_dim=2, steps=20)


def test_gusts_must_follow_each_other():
    with pytest.raises(ConfigError, match=r"gusts\[1\].step: expected a step >= 8"):
        check_gusts([Gust(5, 3, count=1), Gust(7, 2, count=1)], systems=4, state_dim=1,
                    steps=20)


@needs_numba
@pytest.mark.parametrize(("systems", "runs"), [(50, 1), (50, 30), (5000, 1)])
def test_gusts_in_both_engines_agree_bit_for_bit(systems, runs):
    """The same gusts (drawn sets, a fixed set with a mean force) in both engines, on the
    small-fleet kernel and the large-fleet one: the same decisions and gust records, and
    with one run the same errors bit for bit (its per-system means are the errors).

    Four-dimensional systems of their own dynamics; on the small fleet the noise has a mean
    (a gust's offset then has its ``(1 - g) mu`` term) and the second policy is predictive.
    The large fleet runs two round-robin schedules: the gust's stage is the same code in
    both kernels, and the large-fleet kernel with top-K selection compiles for a minute.
    """
    small = systems < 1000
    rng = np.random.default_rng(7)
    A = 0.9 * np.eye(4) + 0.05 * rng.standard_normal((systems, 4, 4))
    fleet = LinearFleet(A, covariance=0.01, systems=systems,
                        mean=[0.02, 0.0, -0.01, 0.0] if small else None)
    second = (Predictive(systems // 10, 0.01) if small
              else RoundRobin(systems // 10, 0.0, name="predictive"))
    policies = [RoundRobin(systems // 5, 0.01), second]
    gusts = [Gust(step=8, duration=6, scale=9.0, count=systems // 4),
             Gust(step=20, duration=4, scale=0.25, systems=[1, 3, 4],
                  mean=[0.5, 0.0, -0.3, 0.1])]
    results = [simulate(fleet, policies, runs=runs, steps=36, seed=9, per_system=True,
                        backend=backend, gusts=gusts) for backend in ("numba", "numpy")]
    compiled, reference = results
    assert compiled.engine == "numba" and reference.engine == "numpy"
    np.testing.assert_array_equal(compiled.transmissions, reference.transmissions)
    if runs == 1:
        np.testing.assert_array_equal(compiled.system_mean, reference.system_mean)
    np.testing.assert_allclose(compiled.system_mean, reference.system_mean, rtol=1e-12)
    np.testing.assert_allclose(compiled.run_step_mean, reference.run_step_mean, rtol=1e-12)
    for ours, theirs in zip(compiled.gust_ages, reference.gust_ages, strict=True):
        np.testing.assert_array_equal(ours, theirs)
    if small:
        before = simulate(fleet, policies, runs=runs, steps=36, seed=9, per_system=True,
                          backend="numba")
        # Up to the first gust's step the gusts change nothing; after it they do.
        np.testing.assert_array_equal(before.system_mean[:, :9],
                                      compiled.system_mean[:, :9])
        assert not np.array_equal(before.system_mean, compiled.system_mean)
    for ours, theirs in zip(compiled.summary()["gusts"], reference.summary()["gusts"],
                            strict=True):
        for name in ("round-robin", "predictive"):
            a, b = ours["policies"][name], theirs["policies"][name]
            assert a["max_age"] == b["max_age"] and a["stale_share"] == b["stale_share"]
            assert a["recovery_steps"] == b["recovery_steps"]
            assert a["mean_squared_error"]["mean"] == pytest.approx(
                b["mean_squared_error"]["mean"], rel=1e-12)


def _scenario(**gust_tables) -> dict:
    return {"scenario": {"systems": 8, "state_dim": 2, "steps": 40, "runs": 60,
                         "delta": 0.0, "seed": 5},
            "dynamics": {"kind": "matrices", "A": [[0.95, 0.2], [0.0, 0.9]]},
            "noise": {"variance": 0.01},
            "network": {"slots_periodic": 2, "slots_predictive": 1},
            "policy": [{"kind": "round-robin"}, {"kind": "predictive"}],
            **gust_tables}


def test_scenario_gust_tables_are_checked_and_run():
    data = _scenario(gust=[{"step": 10, "duration": 5, "scale": 10, "count": 3},
                           {"step": 20, "duration": 5, "systems": [0, 1], "mean": 0.1}])
    scenario = Scenario.from_dict(data)
    assert [g.step for g in scenario.gusts] == [10, 20]
    assert scenario.to_dict()["gust"][1] == {"step": 20, "duration": 5, "scale": 1.0,
                                             "systems": [0, 1], "mean": 0.1}
    assert scenario.replace({"gust.0.scale": 3.0}).gusts[0].scale == 3.0
    bad = _scenario(gust=[{"step": 10, "duration": 5, "count": 3},
                          {"step": 12, "duration": 5, "count": 3}])
    with pytest.raises(ConfigError, match=r"gust\[1\].step: expected a step >= 15"):
        Scenario.from_dict(bad)
    with pytest.raises(ConfigError, match=r"gust\[0\].size: unknown field"):
        Scenario.from_dict(_scenario(gust=[{"step": 1, "duration": 2, "size": 3}]))
    with pytest.raises(ConfigError, match=r"gust\[0\].count: expected an integer <= 8"):
        Scenario.from_dict(_scenario(gust=[{"step": 1, "duration": 2, "count": 9}]))


@needs_numba
def test_resource_estimate_counts_the_gusts_records_on_the_engine_that_runs_them(
        monkeypatch):
    monkeypatch.delenv("COMMSCHED_BACKEND", raising=False)
    data = _scenario(gust=[{"step": 10, "duration": 5, "scale": 10, "count": 3}])
    data["scenario"].update(systems=5000, runs=8)      # 3.2e6 system-steps
    data["network"].update(slots_periodic=1000, slots_predictive=500)
    result = estimate(Scenario.from_dict(data))
    assert result.engine == "numba"
    # Each run's mean at every step and the ages, per policy: 8 P R (T + N) bytes.
    assert result.parts["of which gusts"] == 8 * 2 * 8 * (40 + 5000)


def test_round_robin_exact_error_under_a_gust_matches_simulation():
    fleet = LinearFleet(np.array([[0.95, 0.2], [0.0, 0.9]]), covariance=0.01, systems=8)
    table = RoundRobin(2, 0.0).table(8)
    policy = RoundRobin(2, 0.0)
    for systems in [(3,), (0, 2, 5), tuple(range(8))]:
        gust = Gust(step=10, duration=6, scale=8.0, systems=systems, mean=[0.05, 0.0])
        base, excess = periodic_gust_exact(fleet, table, gust, recovery=6)
        exact = base + excess[list(systems)].sum()
        result = simulate(fleet, [policy], runs=3000, steps=22, seed=len(systems),
                          gusts=[gust])
        per_run = result.run_step_mean[0, :, 10:22].mean(axis=1)
        error = per_run.std(ddof=1) / np.sqrt(per_run.size)
        assert abs(per_run.mean() - exact) < 4 * error, (systems, per_run.mean(), exact)


def test_disturbance_order_is_worst_first_and_alike_in_index_order():
    covariance = np.array([0.1, 0.3, 0.1, 0.2])[:, None, None] * np.eye(2)
    table = RoundRobin(2, 0.0).table(4)
    assert disturbance_order(0.9 * np.eye(2), covariance, table).tolist() == [1, 3, 0, 2]
    alike = np.broadcast_to(0.1 * np.eye(2), (4, 2, 2))
    assert disturbance_order(0.9 * np.eye(2), alike, table).tolist() == [0, 1, 2, 3]


def test_bisection_finds_the_m_star_of_exhaustive_evaluation():
    scenario = Scenario.from_dict(_scenario(gust=[{"step": 12, "duration": 6, "count": 1}]))
    scales = [4.0, 30.0]
    bisected = breadth_index(scenario, scales)
    every = breadth_index(scenario, scales, exhaustive=True)
    for fast, full in zip(bisected["scales"], every["scales"], strict=True):
        assert fast["m_star"] == full["m_star"]
        assert fast["bracket"] == full["bracket"]
        assert fast["consistent"] == full["consistent"]
        assert len(fast["evaluations"]) < len(full["evaluations"]) == 8
    assert bisected["exact_first"]
    assert any(entry["m_star"] is not None for entry in every["scales"])


def _eight_systems(scenario_line: str, tables: str) -> str:
    """A scenario file of eight 2-dimensional systems, K_per = 2, K_pred = 1, delta = 0:
    ``scenario_line`` added to its ``[scenario]`` table, ``tables`` after it."""
    return f"""
[scenario]
systems = 8
state_dim = 2
steps = 40
{scenario_line}
delta = 0.0
[dynamics]
kind = "matrices"
A = [[0.95, 0.2], [0.0, 0.9]]
[noise]
variance = 0.01
[network]
slots_periodic = 2
slots_predictive = 1
{tables}"""


def test_robustness_command_prints_json(tmp_path, capsys):
    path = tmp_path / "fleet.toml"
    path.write_text(_eight_systems("runs = 40", """
[[gust]]
step = 12
duration = 6
count = 2
"""))
    code = main(["robustness", str(path), "--scales", "4,30", "--json", "--out",
                 str(tmp_path / "out"), "--no-figure"])
    assert code == 0
    import json
    report = json.loads(capsys.readouterr().out)
    assert [entry["scale"] for entry in report] == [4.0, 30.0]
    assert all(set(entry) == {"scale", "m_star", "bracket"} for entry in report)
    assert (tmp_path / "out" / "robustness.json").exists()
    assert main(["robustness", str(path), "--scales", "a,b"]) == 2


def test_robust_choice_has_the_lower_worst_case_where_it_differs_in_swarm_gust():
    from commsched import Adaptive
    from commsched.criteria import robust_criterion, simulation_criterion
    from commsched.experiments import build_plant, get_experiment
    scenario = get_experiment("swarm-gust")
    parameters = build_plant(scenario).parameters(0)
    delta, network = scenario.scenario.delta, scenario.network
    slots = (network.slots_periodic, network.slots_predictive)
    mean_choice, _ = simulation_criterion(parameters, delta, *slots, seed=1)
    policy = Adaptive(*slots, delta, criterion="robust", gust_scale=10.0, gust_duration=20)
    robust_choice, details = policy.decide(parameters, np.random.SeedSequence(1))
    assert details["family"]["count_max"] == 60
    # In the swarm the two criteria differ: predictive triggering is better on average,
    # round-robin when a gust hits the whole swarm.
    assert (mean_choice, robust_choice) == ("predictive", "round-robin")
    # The worst cases measured again on other noise rank them the same way.
    _, again = robust_criterion(parameters, delta, *slots, scale=10.0, duration=20,
                                seed=np.random.SeedSequence(77))
    worst = again["worst_case"]
    assert worst[robust_choice]["ci95"][1] < worst[mean_choice]["ci95"][0]


def test_swarm_gust_example_file_is_the_experiment():
    from pathlib import Path

    from commsched.experiments import get_experiment, load_scenario
    path = Path(__file__).resolve().parents[1] / "examples" / "swarm-gust.toml"
    assert load_scenario(path).to_dict() == get_experiment("swarm-gust").to_dict()


def test_cart_poles_take_a_gust_as_a_force_on_the_hit_carts():
    pytest.importorskip("mujoco")
    from commsched.systems import CartPoleFleet
    fleet = CartPoleFleet(systems=4, identification_runs=2, identification_steps=200,
                          settle_steps=50)
    policies = [RoundRobin(2, 0.0), Predictive(1, 0.0)]
    quiet = simulate(fleet, policies, runs=6, steps=40, seed=1, traces=True)
    gusty = simulate(fleet, policies, runs=6, steps=40, seed=1, traces=True,
                     gusts=[Gust(20, 8, 25.0, systems=[1], mean=1.0)])
    # The force acts on x(21) first, and only on cart 1: its errors grow, the other
    # carts' stay under round-robin (they share no physics; predictive triggering gives
    # cart 1 more of its slots).
    assert np.array_equal(quiet.squared_error[:, :, :21], gusty.squared_error[:, :, :21])
    during = slice(21, 29)
    others = [0, 2, 3]
    np.testing.assert_allclose(gusty.squared_error[0, :, during][..., others],
                               quiet.squared_error[0, :, during][..., others], rtol=1e-9,
                               atol=1e-15)
    assert (gusty.squared_error[:, :, during, 1].mean()
            > 5 * quiet.squared_error[:, :, during, 1].mean())
    with pytest.raises(ConfigError, match=r"gusts\[0\].mean: a CartPoleFleet takes"):
        simulate(fleet, policies, runs=2, steps=40, seed=1,
                 gusts=[Gust(20, 8, 2.0, count=1, mean=[1.0, 0.0, 0.0, 0.0])])


def test_gust_statistics_survive_saving_and_loading(tmp_path):
    from commsched import load
    fleet = LinearFleet(0.8 * np.eye(2), covariance=0.05, systems=6)
    result = simulate(fleet, [RoundRobin(2, 0.0), Predictive(1, 0.0)], runs=5, steps=40,
                      seed=3, gusts=[Gust(step=20, duration=5, scale=9.0, count=2)])
    result.save(tmp_path, figure=False)
    loaded = load(tmp_path)
    assert loaded.summary()["gusts"] == result.summary()["gusts"]
    assert np.array_equal(loaded.run_step_mean, result.run_step_mean)


def test_adaptive_policy_with_the_robust_criterion_runs_and_advise_reports_it(tmp_path,
                                                                               capsys):
    from commsched import Adaptive
    fleet = LinearFleet(np.array([[0.95, 0.2], [0.0, 0.9]]), covariance=0.01, systems=8)
    policy = Adaptive(2, 1, 0.0, criterion="robust", gust_scale=20.0, gust_duration=6,
                      count_max=4, runs=20)
    result = simulate(fleet, [policy], runs=4, steps=30, seed=1)
    (decision,) = result.policy_details[0]["decisions"]
    assert decision["details"]["family"] == {"scale": 20.0, "duration": 6, "count_max": 4,
                                             "burn_in": 16, "recovery": 6}
    assert sorted(decision["details"]["per_count"]) == [1, 2, 3, 4]
    assert decision["choice"] in ("round-robin", "predictive")
    too_many = Adaptive(2, 1, 0.0, criterion="robust", count_max=9)
    with pytest.raises(ConfigError, match="policy.count_max: expected at most the fleet's 8"):
        simulate(fleet, [too_many], runs=2, steps=10)
    path = tmp_path / "fleet.toml"
    path.write_text(_eight_systems("", """
[[policy]]
kind = "adaptive"
criterion = "robust"
gust_scale = 30.0
gust_duration = 6
"""))
    assert main(["advise", str(path)]) == 0
    out = capsys.readouterr().out
    assert "robust: worst case over gusts of up to 8 systems, noise x 30 for 6 steps" in out
    assert "breadth index m*(30) = " in out and "robust criterion -> " in out


def test_a_gust_that_changes_nothing_gives_the_compiled_engines_numbers():
    """Scale 1 without a mean leaves every residual as it was (``1 w + 0`` adds nothing):
    the numpy engine with such a gust gives the compiled engine's errors bit for bit."""
    pytest.importorskip("numba")
    fleet, policies = _six_systems()
    compiled = simulate(fleet, policies, runs=4, steps=30, seed=2, backend="numba",
                        per_system=True)
    gusty = simulate(fleet, policies, runs=4, steps=30, seed=2, per_system=True,
                     gusts=[Gust(step=10, duration=8, scale=1.0, count=3)])
    assert compiled.engine == "numba" and gusty.engine == "numpy"
    assert np.array_equal(compiled.transmissions, gusty.transmissions)
    np.testing.assert_allclose(gusty.system_mean, compiled.system_mean, rtol=1e-12)
