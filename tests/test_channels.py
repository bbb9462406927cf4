"""The step pipeline's channel stage and conventions: ideal results pinned, both engines bit
for bit under loss, closed forms under Bernoulli loss, Gilbert-Elliott statistics, the zero
reset against a peer project's exact number, circular round-robin.

Closed forms at ``delta = 0`` come from :func:`commsched.bounds.schedule_expectation`
(long-run mean under a cyclic schedule with independent loss); the simulations measure it
over a window after a burn-in (a change that changes nothing marks the window).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import small_scenario

import commsched as cs
from commsched import bounds
from commsched.channels import (
    Bernoulli,
    ChannelContext,
    GilbertElliott,
    Ideal,
    channel_kinds,
    channel_uniforms,
    make_channel,
)
from commsched.errors import ConfigError
from commsched.policies import Aloha, MaxAge, RandomPriority, Whittle
from commsched.policies.base import ShapedPolicy
from commsched.policies.shapes import CyclicTable, TopK

#: Numbers computed by other projects' own code (tests/data/README.md says which).
DATA = Path(__file__).resolve().parent / "data"


def _window_mean(result, policy: int = 0, phase: int = 1):
    """Mean over the window's steps, systems and runs, and its standard error over runs."""
    per_run = result.phase_run_mean[policy, :, phase]
    return per_run.mean(), per_run.std(ddof=1) / math.sqrt(per_run.size)


def _both(fleet, policies, **kwargs):
    numpy = cs.simulate(fleet, policies, backend="numpy", **kwargs)
    numba = cs.simulate(fleet, policies, backend="numba", **kwargs)
    return numpy, numba


def _assert_same(first, second):
    np.testing.assert_array_equal(first.transmissions, second.transmissions)
    np.testing.assert_array_equal(first.delivered_per_step, second.delivered_per_step)
    np.testing.assert_allclose(first.mean, second.mean, rtol=1e-12, atol=0)
    np.testing.assert_allclose(first.phase_run_mean, second.phase_run_mean, rtol=1e-12,
                               atol=0)


# -- the ideal channel changes nothing --------------------------------------------------------

def test_ideal_channel_pins_the_readme_example_and_a_large_fleet():
    fleet = cs.LinearFleet(np.array([[0.95, 0.1], [0.0, 0.9]]), covariance=0.01, systems=10,
                           changes=[cs.Change(step=100, systems=[9], variance=1.0)])
    policies = [cs.RoundRobin(3, 0.05), cs.Predictive(2, 0.05),
                cs.Adaptive(3, 2, 0.05, criterion="simulation")]
    result = cs.simulate(fleet, policies, runs=200, steps=200, seed=1)
    np.testing.assert_allclose(result.mean.sum(axis=1), [
        53.3213748161601, 27.835314214191044, 27.835314214191044], rtol=1e-13)
    for channel in (None, Ideal(), [(0, Ideal()), (100, Ideal())]):
        same = cs.simulate(fleet, policies, runs=200, steps=200, seed=1, channel=channel)
        np.testing.assert_array_equal(same.mean, result.mean)
    big = cs.LinearFleet(0.8 * np.eye(4), covariance=0.01, systems=5000)    # block kernel
    result = cs.simulate(big, [cs.RoundRobin(50, 0.0), cs.Predictive(40, 0.02)], runs=2,
                         steps=30, seed=4)
    np.testing.assert_allclose(result.mean.sum(axis=1), [2.981956239980266,
                                                         2.8891281557538626], rtol=1e-13)


# -- the channels' own statistics -------------------------------------------------------------

def test_channel_uniforms_are_uniform_and_independent_of_who_asks():
    keys = np.array([11, 12, 13], dtype=np.uint64)
    run, system = np.indices((50, 400)).reshape(2, -1)
    u = channel_uniforms(keys[0], 7, 50, 400, run, system)
    assert 0.0 <= u.min() and u.max() < 1.0
    counts = np.histogram(u, bins=20, range=(0, 1))[0]
    expected = u.size / 20
    assert np.abs(counts - expected).max() < 5 * math.sqrt(expected)
    # Any subset of messages sees the very numbers of the full grid.
    subset = channel_uniforms(keys[0], 7, 50, 400, run[::7], system[::7])
    np.testing.assert_array_equal(subset, u[::7])
    other_step = channel_uniforms(keys[0], 8, 50, 400, run, system)
    assert abs(np.corrcoef(u, other_step)[0, 1]) < 0.01


@pytest.mark.parametrize("good_to_bad, bad_to_good", [(0.05, 0.2), (0.2, 0.5)])
def test_gilbert_elliott_loss_rate_and_burst_length(helpers, good_to_bad, bad_to_good):
    """Every system transmits every step: the measured loss rate is the stationary one and
    a burst of losses lasts 1 / bad_to_good steps on average (loss_good 0, loss_bad 1)."""
    runs, systems, steps = 20, 100, 1000
    shape = GilbertElliott(good_to_bad, bad_to_good).lower(systems)
    context = ChannelContext(runs, systems, np.array([1, 2, 3], dtype=np.uint64))
    medium = shape.init(context)
    transmit = np.ones((1, runs, systems), dtype=bool)
    lost = np.empty((steps, runs, systems), dtype=bool)
    for k in range(steps):
        delivered, medium = shape.deliver(k, transmit, medium, context)
        lost[k] = ~delivered[0]
    stationary = good_to_bad / (good_to_bad + bad_to_good)
    per_system = lost.mean(axis=0).ravel()
    helpers.assert_within(per_system.mean(), stationary,
                          per_system.std(ddof=1) / math.sqrt(per_system.size), "loss rate")
    # Burst lengths: runs of consecutive losses, per (run, system).
    padded = np.concatenate([np.zeros((1, runs, systems), bool), lost,
                             np.zeros((1, runs, systems), bool)]).reshape(steps + 2, -1)
    edges = np.diff(padded.astype(np.int8), axis=0)
    lengths = (np.nonzero(edges.T == -1)[1] - np.nonzero(edges.T == 1)[1])
    helpers.assert_within(lengths.mean(), 1 / bad_to_good,
                          lengths.std(ddof=1) / math.sqrt(lengths.size), "burst length")


def test_gilbert_elliott_starts_from_its_stationary_distribution():
    shape = GilbertElliott(0.1, 0.3).lower(5)
    context = ChannelContext(4000, 5, np.array([5, 6, 7], dtype=np.uint64))
    bad = shape.init(context)
    assert abs(bad.mean() - 0.25) < 4 * math.sqrt(0.25 * 0.75 / bad.size)


# -- closed forms under loss, in both engines --------------------------------------------------

@pytest.mark.parametrize("loss", [0.1, 0.5])
def test_bernoulli_loss_round_robin_matches_the_closed_form(helpers, loss):
    rng = np.random.default_rng(3)
    A = helpers.random_matrices(rng, 6, 3, [0.6, 0.8, 0.95, 1.02, 0.9, 0.7])
    covariance = helpers.random_covariances(rng, 6, 3, 0.1)
    fleet = cs.LinearFleet(A, covariance=covariance, changes=[cs.Change(step=60)])
    policy = cs.RoundRobin(2, 0.0)
    expected = bounds.schedule_expectation(A, covariance, policy.table(6), loss=loss).mean()
    numpy, numba = _both(fleet, [policy], runs=3000, steps=400, seed=5,
                         channel=Bernoulli(loss))
    _assert_same(numpy, numba)
    mean, error = _window_mean(numba)
    helpers.assert_within(mean, expected, error, f"mean squared error at loss {loss}")
    summary = numba.summary()
    helpers.assert_within(summary["loss_rate"]["round-robin"], loss,
                          math.sqrt(loss * (1 - loss) / (3000 * 400 * 2)), "loss rate")
    assert summary["phases"][1]["delivered_per_step"]["round-robin"] < 2.0
    assert numba.to_frame()["delivered"].mean() == pytest.approx(
        summary["delivered_per_step"]["round-robin"])


def test_bernoulli_loss_per_system_and_closed_form_in_circular_order(helpers):
    rng = np.random.default_rng(8)
    A = helpers.random_matrices(rng, 7, 2, 0.9)
    covariance = helpers.random_covariances(rng, 7, 2, 0.2)
    loss = np.linspace(0.0, 0.6, 7)
    fleet = cs.LinearFleet(A, covariance=covariance, changes=[cs.Change(step=80)])
    policy = cs.RoundRobin(3, 0.0, order="circular")
    numpy, numba = _both(fleet, [policy], runs=2000, steps=400, seed=9,
                         channel=Bernoulli(loss.tolist()), per_system=True)
    _assert_same(numpy, numba)
    expected = bounds.schedule_expectation(A, covariance, policy.table(7), loss=loss)
    per_system = numba.phase_system_mean[0, 1]
    # Standard error of a per-system window mean, from its spread over runs, is not kept;
    # bound it by that of the fleet mean times sqrt(N) (systems are independent).
    _, error = _window_mean(numba)
    helpers.assert_within(per_system, expected, error * math.sqrt(7) * 1.5,
                          "per-system mean squared error")
    assert np.all(numba.transmissions == 3)                 # circular: every slot used


def test_round_robin_orders_and_the_zero_reset_at_delta_zero(helpers):
    """Blocks leave the last block partly empty, circular order uses every slot; the zero
    reset accumulates one step of noise less before each slot."""
    rng = np.random.default_rng(4)
    A = helpers.random_matrices(rng, 5, 2, 0.95)
    covariance = helpers.random_covariances(rng, 5, 2, 0.3)
    fleet = cs.LinearFleet(A, covariance=covariance, changes=[cs.Change(step=40)])
    blocks, circular = cs.RoundRobin(2, 0.0, name="blocks"), \
        cs.RoundRobin(2, 0.0, name="circular", order="circular")
    assert [blocks.table(5).row(k).tolist() for k in range(4)] == [[0, 1], [2, 3], [4],
                                                                   [0, 1]]
    assert [circular.table(5).row(k).tolist() for k in range(3)] == [[0, 1], [2, 3],
                                                                     [0, 4]]
    for reset in ("noise", "zero"):
        # A channel that loses nothing: the kernels of the closed forms under loss.
        numpy, numba = _both(fleet, [blocks, circular], runs=3000, steps=300, seed=2,
                             reset=reset, traces=False, channel=Bernoulli(0.0))
        _assert_same(numpy, numba)
        for p, policy in enumerate((blocks, circular)):
            expected = bounds.schedule_expectation(A, covariance, policy.table(5),
                                                   reset=reset).mean()
            mean, error = _window_mean(numba, p)
            helpers.assert_within(mean, expected, error, f"{policy.name}, {reset} reset")
    # Just before a slot (blocks, no loss): the exact expectation of each convention.
    traced = cs.simulate(fleet, [blocks], runs=4000, steps=60, seed=6, traces=True,
                         reset="zero")
    squared = traced.squared_error[0]                       # (R, T, N)
    before = squared[:, 30, 0]                              # system 0's slot at step 30
    helpers.assert_within(before.mean(), bounds.periodic_expectation(
        A, covariance, 2, reset="zero")[0], before.std(ddof=1) / math.sqrt(before.size),
        "zero reset before a slot")


def test_zero_reset_reproduces_the_peer_periodic_schedule_cost(helpers):
    """demirelbu/periodic-schedules' exact cost of the schedule {0,1}, {2,3} for four
    unstable systems on two channels, with that code's convention (zero reset)."""
    peer = json.loads((DATA / "periodic_schedules_D2.json").read_text())
    A, covariance = np.array(peer["A"]), np.array(peer["covariance"])
    rows = [sorted(row) for row in peer["schedule"]]
    policy = cs.RoundRobin(peer["slots"], 0.0)
    assert [policy.table(4).row(k).tolist() for k in range(2)] == rows
    assert bounds.schedule_expectation(A, covariance, policy.table(4), reset="zero").mean() \
        == pytest.approx(peer["peer_mean_squared_error"], rel=1e-12)
    fleet = cs.LinearFleet(A, covariance=covariance, changes=[cs.Change(step=2)])
    numpy, numba = _both(fleet, [policy], runs=4000, steps=200, seed=1, reset="zero")
    _assert_same(numpy, numba)
    mean, error = _window_mean(numba)
    helpers.assert_within(mean, peer["peer_mean_squared_error"], error, "peer cost")
    # With the default reset one more step of noise accumulates: clearly above.
    default = cs.simulate(fleet, [policy], runs=200, steps=200, seed=1)
    assert _window_mean(default)[0] > 1.5 * peer["peer_mean_squared_error"]


# -- both engines agree bit for bit under every channel and shape ------------------------------

class MaxAgeForTest(ShapedPolicy):
    """Top-K by age, as a shape (no priority exchange: K_per slots)."""

    def __init__(self, slots, delta, name="max-age"):
        self.slots, self.delta, self.name = slots, delta, name

    def shape(self, context):
        return TopK(self.slots, "age")


class LookupForTest(ShapedPolicy):
    """Top-K by a per-system score looked up from the age."""

    def __init__(self, slots, delta, lookup, name="lookup"):
        self.slots, self.delta, self.name, self.lookup = slots, delta, name, lookup

    def shape(self, context):
        return TopK(self.slots, "age_lookup", self.lookup)


class TableForTest(ShapedPolicy):
    """A static schedule with rows of several ranges and an empty row."""

    def __init__(self, name="table"):
        self.slots, self.delta, self.name = 3, 0.01, name

    def shape(self, context):
        N = context.plant.systems
        return CyclicTable.from_rows([[0, 2, N - 1], [], [1, 3, 4]], N)


@pytest.mark.parametrize("systems", [9, 5000])
@pytest.mark.parametrize("channel", [
    Bernoulli(0.3),
    GilbertElliott(0.1, 0.4, loss_good=0.05, loss_bad=0.8),
    [(0, Bernoulli(0.2)), (20, GilbertElliott(0.2, 0.3)), (35, Ideal())],
])
def test_engines_agree_bit_for_bit_under_loss(helpers, systems, channel):
    rng = np.random.default_rng(systems)
    # Per-system matrices on the small fleet; a shared one on the large (block) kernel,
    # whose bound criterion would otherwise dominate the test's time.
    A = helpers.random_matrices(rng, systems, 4, rng.uniform(0.5, 1.05, systems)) \
        if systems < 1000 else helpers.random_matrices(rng, 1, 4, 0.95)[0]
    lookup = rng.uniform(0, 5, size=(systems, 6)).cumsum(axis=1)
    fleet = cs.LinearFleet(A, covariance=0.02, systems=systems,
                           changes=[cs.Change(step=20, systems=[1], variance=0.5),
                                    cs.Change(step=35)])
    policies = [cs.RoundRobin(3, 0.01), cs.RoundRobin(4, 0.0, name="circular",
                                                      order="circular"),
                cs.Predictive(2, 0.01), MaxAgeForTest(3, 0.0), Aloha(3, 0.01, 0.5),
                Whittle(2, 0.01),
                LookupForTest(2, 0.01, lookup), TableForTest(),
                cs.Adaptive(3, 2, 0.01, criterion="bound"), RandomPriority(2, 0.01)]
    for reset in ("noise", "zero"):
        numpy, numba = _both(fleet, policies, runs=3, steps=50, seed=7, channel=channel,
                             reset=reset)
        assert numba.engine == "numba" and numpy.engine == "numpy"
        _assert_same(numpy, numba)
        assert np.all(numba.delivered_per_step <= numba.transmissions)
        assert numba.summary()["loss_rate"]["predictive"] > 0
        np.testing.assert_array_equal(numpy.collisions, numba.collisions)
        assert numba.summary()["collisions_per_step"]["aloha"] > 0


def test_loss_draws_are_common_to_all_policies():
    """The same (run, system, step) sees the same outcome under every policy."""
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=0.1, systems=6)
    policies = [cs.RoundRobin(3, 0.0), cs.RoundRobin(3, 0.0, name="copy"),
                cs.Predictive(3, 0.0)]
    result = cs.simulate(fleet, policies, runs=50, steps=40, seed=3, traces=True,
                         channel=Bernoulli(0.4))
    sent, delivered = result.transmit, result.delivered_traces
    np.testing.assert_array_equal(delivered[0], delivered[1])
    both = sent[0] & sent[2]
    assert both.sum() > 100
    np.testing.assert_array_equal(delivered[0][both], delivered[2][both])
    # Acknowledged delivery: a lost message does not reset the error.
    lost = sent[0] & ~delivered[0]
    squared = result.squared_error[0]
    r, k, i = np.nonzero(lost[:, :-1])
    assert np.all(squared[r, k + 1, i] > 0)


def test_age_scheduler_numpy_form_follows_the_delivery_feedback():
    fleet = cs.LinearFleet(np.eye(1), covariance=1.0, systems=4)
    result = cs.simulate(fleet, [MaxAgeForTest(1, 0.0)], runs=1, steps=9, traces=True)
    holders = [int(np.flatnonzero(row)[0]) for row in result.transmit[0, 0]]
    # Ages start equal (ties to the lowest index), then the oldest system gets the slot.
    assert holders == [0, 0, 1, 2, 3, 0, 1, 2, 3]


# -- configuration of channels -----------------------------------------------------------------

def test_channel_registry_and_option_errors():
    assert channel_kinds()[:3] == ("ideal", "bernoulli", "gilbert-elliott")
    assert isinstance(make_channel("bernoulli", loss=[0.1, 0.2]), Bernoulli)
    with pytest.raises(ConfigError, match=r"^channel.kind: expected one of 'ideal'"):
        make_channel("lossy")
    with pytest.raises(ConfigError, match=r"^channel.los: unknown option of a 'bernoulli' "
                                          r"channel; expected one of: kind, loss"):
        make_channel("bernoulli", los=0.1)
    with pytest.raises(ConfigError, match=r"^channel.loss: expected a probability in"):
        make_channel("bernoulli", loss=1.5)
    with pytest.raises(ConfigError, match=r"^channel.loss: required field is missing"):
        make_channel("bernoulli")
    with pytest.raises(ConfigError, match=r"^channel.bad_to_good: required"):
        make_channel("gilbert-elliott", good_to_bad=0.1)
    with pytest.raises(ConfigError, match=r"^channel.loss\[1\]: expected a number"):
        Bernoulli([0.1, "x"])
    with pytest.raises(ConfigError, match=r"^channel.loss: expected one value or a list "
                                          r"of 4"):
        Bernoulli([0.1, 0.2]).lower(4)
    fleet = cs.LinearFleet(np.eye(1), covariance=1.0, systems=4,
                           changes=[cs.Change(step=5)])
    with pytest.raises(ConfigError, match=r"^channel: a channel change at step 3"):
        cs.simulate(fleet, [cs.RoundRobin(1, 0.0)], runs=1, steps=10,
                    channel=[(0, Ideal()), (3, Bernoulli(0.1))])
    with pytest.raises(ConfigError, match=r"^reset: expected one of"):
        cs.simulate(fleet, [cs.RoundRobin(1, 0.0)], runs=1, steps=10, reset="state")


def test_advise_and_run_report_the_channel(tmp_path, capsys):
    """From a scenario file: advise prints round-robin's exact mean over the channel, and a
    run's summary and time series carry the deliveries."""
    from commsched.cli import main
    config = tmp_path / "lossy.toml"
    config.write_text(small_scenario(
        name="lossy", delta=0.0, reset="zero",
        after={"channel": {"kind": "bernoulli", "loss": 0.25}},
        changes=[{"step": 30, "channel": {"loss": 0.5}}],
        policies=({"kind": "round-robin", "order": "circular"}, "predictive")))
    assert main(["advise", str(config), "--json", "--no-simulation"]) == 0
    report = json.loads(capsys.readouterr().out)
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    covariance = np.broadcast_to(0.1 * np.eye(2), (6, 2, 2))
    table = cs.RoundRobin(2, 0.0, order="circular").table(6)
    for phase, loss in zip(report["phases"], (0.25, 0.5), strict=True):
        expected = bounds.schedule_expectation(A, covariance, table, loss=loss, reset="zero")
        np.testing.assert_allclose([s["periodic_mean_delta0"] for s in phase["systems"]],
                                   expected)
        assert phase["periodic_mean"]["channel"] == "bernoulli"
        assert phase["periodic_mean"]["order"] == "circular"
    out = tmp_path / "out"
    assert main(["run", "--config", str(config), "--out", str(out)]) == 0
    console = capsys.readouterr().out
    assert "delivered/step" in console and "loss" in console
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["channel"]["kind"] == "bernoulli"
    assert summary["config"]["scenario"]["reset"] == "zero"
    rates = [phase["loss_rate"]["round-robin"] for phase in summary["phases"]]
    assert 0.1 < rates[0] < 0.4 and 0.35 < rates[1] < 0.65
    import pandas as pd
    frame = pd.read_parquet(out / "timeseries.parquet")
    assert {"transmissions", "delivered"} <= set(frame.columns)


# -- contention access ------------------------------------------------------------------------

@pytest.mark.parametrize("systems, channels, q", [(10, 3, 0.4), (30, 5, 0.15), (5000, 400, 0.05)])
def test_aloha_deliveries_match_slotted_aloha_at_delta_zero(helpers, systems, channels, q):
    """Every system contends at delta = 0: deliveries per step are
    K (N q / K) (1 - q / K)^(N - 1), in both engines (N = 5000 runs the block kernel), and
    every attempt is either delivered or collided."""
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=0.1, systems=systems)
    runs = 400 if systems < 100 else 4
    # On the large fleet other schedulers run beside it: the kernels of the look-ahead
    # selection's test.
    beside = [] if systems < 1000 else [cs.Predictive(600, 0.0), MaxAge(1250, 0.01),
                                        RandomPriority(500, 0.01)]
    numpy, numba = _both(fleet, [Aloha(channels, 0.0, q), *beside], runs=runs, steps=100,
                         seed=11)
    _assert_same(numpy, numba)
    np.testing.assert_array_equal(numpy.collisions, numba.collisions)
    expected = channels * (systems * q / channels) * (1 - q / channels) ** (systems - 1)
    delivered = numba.delivered[0]
    helpers.assert_within(delivered.mean(), expected,
                          delivered.std(ddof=1) / math.sqrt(delivered.size) + 1e-12,
                          "deliveries per step")
    np.testing.assert_allclose(numba.transmissions[0], delivered + numba.collisions[0])
    helpers.assert_within(numba.transmissions[0].mean(), systems * q,
                          numba.transmissions[0].std(ddof=1) / 10 + 1e-12, "attempts")
    summary = numba.summary()
    assert summary["collisions_per_step"]["aloha"] == pytest.approx(
        numba.collisions[0].mean())
    assert "collisions_per_step" in summary["phases"][0]


def test_aloha_is_a_registered_kind_with_its_options():
    policy = cs.make_policy("aloha", slots_periodic=3, slots_predictive=2, delta=0.1,
                            access_probability=0.5)
    assert isinstance(policy, Aloha) and policy.slots == 3
    with pytest.raises(ConfigError, match=r"policy.access_probability: expected a "
                                          r"probability in \(0, 1\]"):
        Aloha(3, 0.1, 1.5)
    with pytest.raises(ConfigError, match=r"policy.access_probability: expected a number > 0"):
        Aloha(3, 0.1, 0.0)
