"""The compiled engine against the numpy engine, closed forms and its contract.

Kinds of test here (STYLE point 10): the inlined random generator against numpy's, bit for
bit; the two engines on the same noise, which must give identical decisions and errors (the
statistics agree to the rounding of their sums) over a grid of cases that covers both
kernels, the n = 4 and generic paths, ties and K >= N; theory versus simulation at a scale
only the compiled engine reaches (the exact periodic expectation, Monte-Carlo with k-sigma
tolerances); divergence; dispatch, the numpy fallback and a lazy numba import; and the
benchmark suite's quick mode as a smoke test. Nothing here asserts a time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import needs_numba

from commsched import (
    Adaptive,
    Change,
    ConfigError,
    DivergenceWarning,
    LinearFleet,
    Policy,
    Predictive,
    RoundRobin,
    simulate,
)
from commsched._fast import driver
from commsched._fast.layout import SMALL_FLEET, noise_layout

ROOT = Path(__file__).resolve().parent.parent



# -- the random numbers ----------------------------------------------------------------------

def test_compiled_engine_is_available_where_numba_is_installed():
    """The kernels take numpy's ziggurat tables from numba (a private module): if a numba
    release moves them, this fails instead of every run quietly falling back to numpy."""
    import importlib.util
    if importlib.util.find_spec("numba") is None:
        pytest.skip("numba is not installed")
    assert driver.available(), f"numba is installed but the kernels fail: " \
                               f"{driver.import_error()!r}"


@needs_numba
@pytest.mark.parametrize("seed", [0, 12345])
def test_inlined_generator_is_numpys_stream_bit_for_bit(seed):
    """The kernels' SFC64 + ziggurat gives ``Generator(SFC64).standard_normal``'s numbers,
    including the rare wedge and tail branches, and leaves the same state behind."""
    from commsched._fast import rng
    generator = np.random.Generator(np.random.SFC64(seed))
    state = np.array(generator.bit_generator.state["state"]["state"], dtype=np.uint64)
    count = 1_000_000
    ours = np.empty(count)
    rng.standard_normals(state, ours)
    theirs = generator.standard_normal(count)
    assert np.abs(theirs).max() > 3.6541528853610088          # the tail branch was taken
    np.testing.assert_array_equal(ours.view(np.uint64), theirs.view(np.uint64))
    np.testing.assert_array_equal(state, generator.bit_generator.state["state"]["state"])


@pytest.mark.parametrize(("runs", "systems"), [(1, 1), (7, 20), (1000, 20), (3, 4096),
                                               (2, 4097), (1, 100_000), (2, 1_000_000)])
def test_noise_layout_partitions_the_grid(runs, systems):
    layout = noise_layout(runs, systems)
    covered = np.zeros((runs, systems), dtype=int)
    for chunk in range(layout.chunks):
        r0, r1, s0, s1 = layout.chunk(chunk)
        assert r0 < r1 and s0 < s1
        covered[r0:r1, s0:s1] += 1
    assert np.all(covered == 1)
    assert layout.replicate_parallel == (systems <= SMALL_FLEET)
    if not layout.replicate_parallel:        # equal blocks, a multiple of 8 of them
        sizes = np.diff(layout.system_edges)
        assert sizes.max() - sizes.min() <= 1 and layout.system_blocks % 8 == 0


def test_chunked_residuals_have_the_fleet_moments(helpers):
    """``LinearFleet.residuals`` through many chunk streams: v ~ N(mu, Sigma) per system."""
    rng = np.random.default_rng(5)
    N, n, runs, steps = 3, 2, 3000, 4
    covariance = helpers.random_covariances(rng, N, n, 0.5)
    mean = rng.normal(0.0, 1.0, (N, n))
    fleet = LinearFleet(np.eye(n), covariance=covariance, mean=mean)
    assert noise_layout(runs, N).chunks > 1
    v = np.stack(list(fleet.residuals(runs, steps, np.random.default_rng(1))))
    v = v.reshape(-1, N, n)                                       # (samples, N, n)
    samples = v.shape[0]
    standard_error = np.sqrt(np.diagonal(covariance, axis1=1, axis2=2) / samples)
    helpers.assert_within(v.mean(axis=0), mean, standard_error, what="residual mean")
    centred = v - mean
    sample_cov = np.einsum("sni,snj->nij", centred, centred) / samples
    var = np.diagonal(covariance, axis1=1, axis2=2)
    cov_error = np.sqrt((var[:, :, None] * var[:, None, :] + covariance ** 2) / samples)
    helpers.assert_within(sample_cov, covariance, cov_error, what="residual covariance")


# -- the two engines on the same noise -------------------------------------------------------

def _matrices(rng, count, n, radius):
    A = rng.normal(size=(count, n, n))
    return A * (radius / np.abs(np.linalg.eigvals(A)).max(axis=-1))[:, None, None]


def _covariances(rng, count, n):
    W = rng.normal(size=(count, n, n))
    return W @ np.swapaxes(W, 1, 2) / n + 0.05 * np.eye(n)


def _case(name):
    """(fleet, policies, runs, steps) of one named case."""
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    if name == "paper-like":                  # small fleet, n = 4, shared A, adaptive
        A = _matrices(rng, 1, 4, 0.95)[0]
        fleet = LinearFleet(A, covariance=0.01, systems=20, changes=[
            Change(step=15, systems=[19], variance=0.5),
            Change(step=30, systems=list(range(5, 20)), variance=0.2)])
        return fleet, [RoundRobin(5, 0.1), Predictive(2, 0.1),
                       Adaptive(5, 2, 0.1, criterion="bound"),
                       Adaptive(5, 2, 0.1, criterion="simulation", horizon=20, runs=8)], 60, 45
    if name == "generic-n":                   # n = 3, per-system A, full covariance, mean
        fleet = LinearFleet(_matrices(rng, 30, 3, 1.02), covariance=_covariances(rng, 30, 3),
                            mean=rng.normal(0.0, 0.1, (30, 3)),
                            changes=[Change(step=10, A=0.5 * np.eye(3))])
        return fleet, [RoundRobin(7, 0.2), Predictive(20, 0.2),
                       Predictive(1, 0.0, name="predictive-1")], 25, 30
    if name == "n4-general-noise":            # n = 4 path with a Cholesky factor and a mean
        fleet = LinearFleet(_matrices(rng, 12, 4, 0.9), covariance=_covariances(rng, 12, 4),
                            mean=0.05)
        return fleet, [RoundRobin(3, 0.3), Predictive(3, 0.3)], 40, 30
    if name == "ties-and-all-slots":          # silent systems tie at 0; K >= N; K not | N
        fleet = LinearFleet(1.1 * np.eye(2), covariance=[0.0, 0.5, 0.0, 1.0, 0.0, 0.2])
        return fleet, [Predictive(6, 0.1, name="everyone"),
                       Predictive(4, 0.0, name="ties"), RoundRobin(4, 0.0)], 9, 25
    if name == "large-shared":                # the system-parallel kernel, n = 4
        A = _matrices(rng, 1, 4, 0.97)[0]
        fleet = LinearFleet(A, covariance=rng.uniform(0.005, 0.05, 9000),
                            changes=[Change(step=6, systems=list(range(100)), variance=1.0)])
        return fleet, [RoundRobin(2250, 0.05), Predictive(900, 0.05),
                       Predictive(5, 0.05, name="predictive-5"),
                       Adaptive(2250, 900, 0.05, criterion="bound")], 2, 12
    if name == "large-per-system":            # system-parallel, generic n, per-system A
        fleet = LinearFleet(_matrices(rng, 5000, 2, 1.05),
                            covariance=_covariances(rng, 5000, 2),
                            mean=rng.normal(0.0, 0.05, (5000, 2)))
        return fleet, [Predictive(500, 0.1), RoundRobin(1000, 0.1)], 1, 10
    if name == "large-ties":                  # half the fleet silent: ties fill the quota
        # (n = 4 and top-K alone: the kernels of the benchmark's predictive rows.)
        variance = np.where(np.arange(5000) % 2 == 0, 0.0, 0.1)
        fleet = LinearFleet(0.9 * np.eye(4), covariance=variance)
        return fleet, [Predictive(3000, 0.0, name="ties"), Predictive(2600, 0.01)], 1, 8
    raise KeyError(name)


CASES = ["paper-like", "generic-n", "n4-general-noise", "ties-and-all-slots", "large-shared",
         "large-per-system", "large-ties"]


def assert_same_statistics(fast, reference):
    """Identical decisions and statistics, up to the rounding of sums taken in another order."""
    assert fast.policies == reference.policies
    np.testing.assert_array_equal(fast.transmissions, reference.transmissions)
    np.testing.assert_array_equal(fast.diverged_step, reference.diverged_step)
    for name in ("mean", "phase_run_mean", "phase_system_mean", "system_mean"):
        a, b = getattr(fast, name), getattr(reference, name)
        if b is None:
            assert a is None
            continue
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0.0, err_msg=name)
    # std comes from sum of squares minus squared sum: relative rounding grows with
    # mean^2 / variance, so compare it on the scale of the mean.
    scale = np.abs(reference.mean) + 1e-300
    np.testing.assert_allclose(fast.std / scale, reference.std / scale, rtol=0, atol=1e-6)
    assert fast.policy_details == reference.policy_details


@needs_numba
@pytest.mark.parametrize("name", CASES)
def test_engines_agree_on_the_same_noise(name):
    fleet, policies, runs, steps = _case(name)
    assert (fleet.systems > SMALL_FLEET) == name.startswith("large")
    fast = simulate(fleet, policies, runs=runs, steps=steps, seed=11, per_system=True,
                    backend="numba")
    reference = simulate(fleet, policies, runs=runs, steps=steps, seed=11, per_system=True,
                         backend="numpy")
    assert_same_statistics(fast, reference)
    if runs == 1:
        # One run: the per-system means are the squared errors themselves, bit for bit.
        np.testing.assert_array_equal(fast.system_mean, reference.system_mean)
    if name.endswith("ties"):
        # delta = 0: every slot is used, the ties at the threshold included.
        slots = [p.slots for p in policies]
        assert np.all(fast.transmissions[0, 1:] == min(slots[0], fleet.systems))


@needs_numba
def test_default_backend_matches_the_traces_of_the_numpy_engine():
    """Without traces the default takes the compiled engine; the numpy engine's traces
    (which it keeps alone) describe the very same simulation."""
    fleet, policies, runs, steps = _case("paper-like")
    fast = simulate(fleet, policies, runs=runs, steps=steps, seed=3)
    traced = simulate(fleet, policies, runs=runs, steps=steps, seed=3, traces=True)
    np.testing.assert_array_equal(fast.transmissions,
                                  traced.transmit.sum(axis=3).mean(axis=1))
    np.testing.assert_allclose(fast.mean, traced.squared_error.mean(axis=(1, 3)), rtol=1e-12)


@needs_numba
@pytest.mark.parametrize("case", ["large-shared", "paper-like"])
def test_results_do_not_depend_on_the_thread_count(case):
    """The large fleet's blocks (numba's parallel loop) and the small fleet's groups of
    chunks (shares run on the engine's own threads) give the same bits on any number of
    threads."""
    import numba
    fleet, policies, runs, steps = _case(case)
    before = numba.get_num_threads()
    outcomes = []
    try:
        for threads in (1, before):
            numba.set_num_threads(threads)
            outcomes.append(simulate(fleet, policies[:2], runs=runs, steps=steps, seed=5,
                                     backend="numba"))
    finally:
        numba.set_num_threads(before)
    for name in ("mean", "std", "transmissions", "phase_run_mean", "phase_system_mean"):
        assert getattr(outcomes[0], name).tobytes() == getattr(outcomes[1], name).tobytes()


# -- theory versus simulation at scale -------------------------------------------------------

@needs_numba
def test_large_fleet_round_robin_matches_the_exact_periodic_expectation(helpers):
    """delta = 0, per-system A, N = 6000 (system-parallel kernel): just before its slot a
    system's mean squared error is sum_{m<T} Tr(A^m Sigma A^m') (docs/semantics.md)."""
    rng = np.random.default_rng(8)
    N, n, K = 6000, 4, 2000                          # T_per = 3
    A = helpers.random_matrices(rng, N, n, rng.uniform(0.3, 1.1, N))
    covariance = helpers.random_covariances(rng, N, n, 0.2)
    fleet = LinearFleet(A, covariance=covariance)
    steps = 9
    result = simulate(fleet, [RoundRobin(K, 0.0)], runs=1, steps=steps, seed=2,
                      per_system=True, backend="numba")
    expectation, variance = helpers.squared_error_moments(A, covariance, np.zeros((N, n)), 3)
    # Block b holds the slots at k = b + 3 j; from j = 1 on its errors are T = 3 steps old.
    before_slot = np.array([result.system_mean[0, i // K + 3 + 3 * j, i]
                            for j in range(2) for i in range(N)]).reshape(2, N).mean(axis=0)
    # Averaged over the fleet: one z-score over N systems and two visits each.
    estimate = before_slot.mean()
    standard_error = np.sqrt(variance.sum() / 2) / N
    helpers.assert_within(estimate, expectation.mean(), standard_error,
                          what="fleet mean before the slot")
    np.testing.assert_array_equal(result.transmissions[0, 1:], K)


@needs_numba
def test_large_fleet_predictive_awards_its_slots_to_the_largest_errors():
    """delta = 0 and K < N: every step fills exactly K slots; with the slots going to the
    largest errors, the mean error stays below round-robin's with as many slots."""
    N, K = 20_000, 2_000
    # (n = 4: the kernels of the large-shared agreement case.)
    fleet = LinearFleet(np.eye(4), covariance=np.linspace(0.01, 1.0, N))
    result = simulate(fleet, [Predictive(K, 0.0), RoundRobin(K, 0.0)], runs=1, steps=60,
                      seed=4, backend="numba")
    np.testing.assert_array_equal(result.transmissions[0, 1:], K)
    assert result.mean[0, 20:].mean() < 0.9 * result.mean[1, 20:].mean()


@needs_numba
def test_look_ahead_selection_makes_the_decisions_of_the_full_selection():
    """The large-fleet kernel takes a top-K step's threshold from what the previous step's
    pass counted inside a window around the last threshold, and runs the full radix
    selection where the window missed it (here at the jump of every error at the change);
    random-access messages are counted ahead in the same way. Ties at a zero threshold
    (half the fleet silent, more slots than errors) take the quota path. Every decision
    equals the numpy engine's."""
    from commsched.policies import Aloha, MaxAge, RandomPriority, Whittle
    N = 5000
    variance = np.where(np.arange(N) % 2 == 0, 0.0, np.linspace(0.01, 0.1, N))
    fleet = LinearFleet(0.9 * np.eye(2), covariance=variance,
                        changes=[Change(step=30, variance=100 * variance)])
    policies = [Predictive(600, 0.0), Predictive(3000, 0.0, name="ties"),
                MaxAge(1250, 0.01), Whittle(1250, 0.01), RandomPriority(500, 0.01),
                Aloha(1250, 0.01, 0.5)]
    fast = simulate(fleet, policies, runs=2, steps=50, seed=3, per_system=True,
                    backend="numba")
    ahead, full, counted = driver.last_tally()
    assert ahead > 0 and full > 0 and counted > 0
    reference = simulate(fleet, policies, runs=2, steps=50, seed=3, per_system=True,
                         backend="numpy")
    assert_same_statistics(fast, reference)
    np.testing.assert_array_equal(fast.collisions, reference.collisions)
    np.testing.assert_array_equal(fast.transmissions[1, 1:], 3000)


# -- divergence ------------------------------------------------------------------------------

@needs_numba
@pytest.mark.parametrize("systems", [200, 5000])
def test_divergence_is_detected_by_both_engines(systems):
    # (n = 4: the kernels of the paper's two schedulers.)
    fleet = LinearFleet(100.0 * np.eye(4), covariance=1.0, systems=systems)
    policies = [RoundRobin(systems // 4, 0.1), Predictive(1, 0.1)]
    outcomes = []
    for backend in ("numba", "numpy"):
        with pytest.warns(DivergenceWarning, match=r"'predictive' diverged"):
            outcomes.append(simulate(fleet, policies, runs=2, steps=200, seed=1,
                                     backend=backend))
    fast, reference = outcomes
    assert fast.diverged_step[1] >= 0
    assert fast.diverged_step.tolist() == reference.diverged_step.tolist()
    np.testing.assert_array_equal(fast.transmissions, reference.transmissions)


# -- dispatch and fallback -------------------------------------------------------------------

class EveryOther(Policy):
    """A user-defined policy: the compiled engine does not know it."""

    name, slots, delta = "every-other", 1, 0.0

    def transmit(self, step, squared_error, state):
        mask = np.zeros(squared_error.shape, dtype=bool)
        mask[:, step % squared_error.shape[1]] = step % 2 == 0
        return mask, state


class TweakedRoundRobin(RoundRobin):
    """A subclass may change the rules, so it is not taken for a RoundRobin."""


def test_backend_validation_and_what_the_compiled_engine_refuses():
    fleet = LinearFleet(0.5 * np.eye(2), covariance=0.1, systems=4)
    with pytest.raises(ConfigError, match=r"^backend: expected one of"):
        simulate(fleet, [RoundRobin(1, 0.1)], runs=1, steps=3, backend="jax")
    for policies, traces, reason in [([EveryOther()], False, "EveryOther"),
                                     ([TweakedRoundRobin(1, 0.1)], False, "TweakedRoundRobin"),
                                     ([RoundRobin(1, 0.1)], True, "traces")]:
        with pytest.raises(ConfigError, match=rf"^backend: .*{reason}"):
            simulate(fleet, policies, runs=1, steps=3, traces=traces, backend="numba")
        # The default quietly takes the numpy engine.
        assert simulate(fleet, policies, runs=1, steps=3, traces=traces).steps == 3


def test_auto_falls_back_to_numpy_without_numba(monkeypatch):
    fleet, policies, runs, steps = _case("generic-n")
    expected = simulate(fleet, policies, runs=runs, steps=steps, seed=2, backend="numpy")
    monkeypatch.setattr(driver, "_imported", [False])
    monkeypatch.setattr(driver, "_import_error", ImportError("No module named 'numba'"))

    def refuse(*args, **kwargs):
        raise AssertionError("the compiled engine was called")

    monkeypatch.setattr(driver, "simulate_compiled", refuse)
    result = simulate(fleet, policies, runs=runs, steps=steps, seed=2)
    assert result.mean.tobytes() == expected.mean.tobytes()
    with pytest.raises(ConfigError, match=r"^backend: the compiled engine needs numba"):
        simulate(fleet, policies, runs=runs, steps=steps, backend="numba")


def test_environment_variable_turns_the_compiled_engine_off(monkeypatch):
    monkeypatch.setenv("COMMSCHED_BACKEND", "numpy")

    def refuse(*args, **kwargs):
        raise AssertionError("the compiled engine was called")

    monkeypatch.setattr(driver, "simulate_compiled", refuse)
    fleet = LinearFleet(0.5 * np.eye(2), covariance=0.1, systems=4)
    assert simulate(fleet, [Predictive(1, 0.1)], runs=2, steps=5).runs == 2


def test_everything_runs_where_numba_cannot_be_imported():
    """A process where ``import numba`` fails: the default takes the numpy engine."""
    code = ("import sys; sys.modules['numba'] = None\n"
            "import numpy as np, commsched\n"
            "from commsched._fast import driver\n"
            "fleet = commsched.LinearFleet(0.5 * np.eye(2), covariance=0.1, systems=5)\n"
            "r = commsched.simulate(fleet, [commsched.Predictive(2, 0.1)], runs=3, steps=4)\n"
            "assert not driver.available() and r.mean.shape == (1, 4)\n")
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert completed.returncode == 0, completed.stderr[-2000:]


def test_importing_commsched_and_its_cli_does_not_import_numba():
    code = ("import sys, commsched, commsched.cli, commsched.engine; "
            "sys.exit('numba' in sys.modules)")
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert completed.returncode == 0, "numba was imported at start-up"


# -- the benchmark suite ---------------------------------------------------------------------

def test_benchmark_quick_mode_runs(tmp_path):
    """``python -m benchmarks --quick`` (the CI smoke test) prints its tables, and its JSON
    renders to the README's two tables (``python -m benchmarks.readme``)."""
    # The very package these tests import (installed or this checkout's src/: its kernels
    # are then already compiled, as numba's cache is per source file), and the benchmarks.
    import commsched
    package = Path(commsched.__file__).resolve().parent.parent
    environment = {**os.environ, "PYTHONPATH": os.pathsep.join([str(package), str(ROOT)])}
    with warnings.catch_warnings():
        completed = subprocess.run(
            [sys.executable, "-m", "benchmarks", "--quick", "--no-cli", "--json",
             str(tmp_path / "bench.json")], cwd=ROOT, capture_output=True, text=True,
            env=environment, timeout=600)
    assert completed.returncode == 0, completed.stderr[-2000:]
    out = completed.stdout
    assert "| workload |" in out and "plain Python loop" in out and "normals only" in out
    assert "(a) paper-synthetic" in out and "(b) N=" in out and "(c) N=" in out
    assert "random-priority" in out and "round-robin's rate" in out
    assert "| N | T | policy | engine peak" in out
    tables = subprocess.run(
        [sys.executable, "-m", "benchmarks.readme", str(tmp_path / "bench.json")], cwd=ROOT,
        capture_output=True, text=True, env=environment, timeout=60, check=True).stdout
    assert "| workload | compiled | numpy | plain Python loop |" in tables
    assert "| workload (compiled engine) | timed in alternation with |" in tables


def test_the_readme_tables_render_the_detecting_rows():
    """The detecting rows of a benchmark run (stored: ``--quick`` times detection on the
    numpy engine only) render with their label and their ratio to the plain twin."""
    from benchmarks import readme
    rows = json.loads((ROOT / "tests" / "data" / "bench-detecting-rows.json").read_text())[
        "rows"]
    rates, ratios = readme.rates_table(rows), readme.ratios_table(rows)
    assert "shared A, round-robin, detecting, false_alarm_rate = 1e-5, R=1, T=30 |" in rates
    assert rates.count("| n/a | n/a |") == 3     # no plain loop beside a detecting row
    assert ratios.count("| the same without the detectors |") == 3
    assert "| the same without the detectors | 0.04 |" in ratios    # 0.007 s over 0.186 s


def test_the_kernels_cache_covers_every_source_they_inline():
    """numba's cache notices edits of a kernel's own file only: the written kernels live in
    a folder named after the digest of every source they may inline, so an edit of a stage
    (or of a constant taken from outside the package) gives kernels compiled anew."""
    from commsched._fast import specialise
    names = {path.name for path in specialise.linked_sources()}
    for module in ("stages.py", "selection.py", "rng.py", "detection.py", "codes.py",
                   "records.py", "sweep.py", "replicates.py", "blocks.py", "flags.py",
                   "channels.py", "shapes.py"):
        assert module in names, module
    assert "driver.py" not in names and "engine.py" not in names


def test_an_edited_source_gives_another_digest(tmp_path):
    from commsched._fast import specialise
    sources = specialise.linked_sources()
    copies = []
    for path in sources:
        copy = tmp_path / path.relative_to(sources[0].parents[2])
        copy.parent.mkdir(parents=True, exist_ok=True)
        copy.write_bytes(path.read_bytes())
        copies.append(copy)
    root = tmp_path / "commsched"
    before = specialise.digest(copies, root)
    assert before == specialise.sources_digest()
    stage = next(c for c in copies if c.name == "stages.py")
    stage.write_bytes(stage.read_bytes() + b"\n# an edit\n")
    assert specialise.digest(copies, root) != before


def test_a_plain_round_robin_run_compiles_only_its_stages():
    """Specialised kernels: a round-robin run over the ideal channel without detection has
    no top-K selection, channel, contention or detectors in its kernels' flags."""
    from commsched._fast.codes import CHANNEL_IDEAL
    from commsched.policies.base import PolicyContext
    fleet = LinearFleet(0.5 * np.eye(4), covariance=0.1, systems=8)
    context = PolicyContext(plant=fleet, runs=2, steps=5, seed=np.random.SeedSequence(0))
    policies = [RoundRobin(2, 0.1)]
    states = [p.init(context) for p in policies]
    plan = driver.lower_policies(policies, states, context, 5)
    config = driver.configuration(plan, [], [CHANNEL_IDEAL], 4, False)
    assert config.cyclic and not (config.top_k or config.random_access or config.lossy
                                  or config.detecting or config.ages)
    flags = config.flags_source()
    for name in ("TOP_K", "RANDOM_ACCESS", "LOSSY", "DETECTING"):
        assert f"\n{name} = False" in flags
    with_pred = [RoundRobin(2, 0.1), Predictive(1, 0.1)]
    plan = driver.lower_policies(with_pred, [p.init(context) for p in with_pred], context, 5)
    assert driver.configuration(plan, [], [CHANNEL_IDEAL], 4, False).top_k
