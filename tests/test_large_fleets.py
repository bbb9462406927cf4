"""Large fleets end to end: alike systems stay one copy, the simulation criterion's smaller
fleet, progress (on a pseudo-terminal and off it) and the resource guard."""

from __future__ import annotations

import io
import json
import os
import pty
import re
import select
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import small_scenario

import commsched as cs
from commsched import criteria, progress, resources
from commsched.cli import main
from commsched.criteria import criterion_fleet, reduced_fleet, simulation_criterion

SMALL = small_scenario(name="small", changes=[])

HUGE = """\
[scenario]
systems = 1000000000
state_dim = 4
steps = 300
runs = 4
delta = 0.1

[dynamics]
kind = "random-uniform"
stable = true

[noise]
variance = 0.01

[network]
slots_periodic = 250000000
slots_predictive = 100000000

[[policy]]
kind = "round-robin"
[[policy]]
kind = "predictive"
[[policy]]
kind = "adaptive"
criterion = "simulation"
"""


def _stable(seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    while True:
        A = rng.uniform(-1, 1, (4, 4))
        if np.abs(np.linalg.eigvals(A)).max() < 0.95:
            return A


# -- alike systems ------------------------------------------------------------------------

def test_a_shared_covariance_and_mean_are_one_copy_whatever_the_fleet_size():
    fleet = cs.LinearFleet(_stable(), covariance=0.01, systems=10**7,
                           mean=[0.0, 0.1, 0.0, 0.0])
    model = fleet.parameters(0)
    assert model.covariance.shape == (10**7, 4, 4) and model.covariance.strides[0] == 0
    assert model.mean.strides[0] == 0
    factor, scale = fleet._factors[0]
    assert factor.strides[0] == 0 and scale.strides[0] == 0
    np.testing.assert_array_equal(factor[123], 0.1 * np.eye(4))
    # A change of a few systems makes them distinct (a full copy), the rest stay as they were.
    changed = cs.LinearFleet(_stable(), covariance=0.01, systems=50,
                             changes=[cs.Change(step=5, systems=[3], variance=0.5)])
    later = changed.parameters(5).covariance
    assert later[3, 0, 0] == 0.5 and later[4, 0, 0] == 0.01


# -- the simulation criterion's smaller fleet --------------------------------------------

def test_reduced_fleet_keeps_the_fractions_and_the_budget():
    assert reduced_fleet(1_000_000, 250_000, 100_000) == (20_000, 5_000, 2_000)
    assert reduced_fleet(100_000, 25_000, 10_000) == (20_000, 5_000, 2_000)
    assert reduced_fleet(50_000, 12_500, 5_000) == (50_000, 12_500, 5_000)  # within budget
    assert reduced_fleet(999_983, 3, 2) == (999_983, 3, 2)                   # no divisor
    N, periodic, predictive = reduced_fleet(123_456, 30_864, 7_716)
    assert N >= criteria._REDUCED_SYSTEMS and 123_456 % N == 0
    assert periodic * 123_456 == 30_864 * N and predictive * 123_456 == 7_716 * N


def test_only_alike_systems_are_reduced():
    A = _stable()
    alike = cs.LinearFleet(A, covariance=0.01, systems=60_000).parameters(0)
    assert criterion_fleet(alike, 15_000, 6_000) == (20_000, 5_000, 2_000)
    assert criterion_fleet(alike, 15_000, 6_000, cs.channels.Bernoulli(0.1))[0] == 20_000
    lossy = cs.channels.Bernoulli(np.full(60_000, 0.1))
    assert criterion_fleet(alike, 15_000, 6_000, lossy)[0] == 60_000
    variances = np.full(60_000, 0.01)
    variances[7] = 0.5
    distinct = cs.LinearFleet(A, covariance=variances).parameters(0)
    assert criterion_fleet(distinct, 15_000, 6_000)[0] == 60_000


def test_the_smaller_fleet_estimates_what_the_whole_fleet_gives():
    """Round-robin exactly in expectation, predictive up to a finite-size effect far below
    the criterion's confidence intervals (docs of commsched.criteria)."""
    parameters = cs.LinearFleet(_stable(), covariance=0.01, systems=60_000).parameters(0)
    _, reduced = simulation_criterion(parameters, 0.1, 15_000, 6_000, horizon=80, seed=3)
    saved = criteria._REDUCED_SYSTEMS
    try:
        criteria._REDUCED_SYSTEMS = 60_000         # the whole fleet, as before
        _, whole = simulation_criterion(parameters, 0.1, 15_000, 6_000, horizon=80, seed=3)
    finally:
        criteria._REDUCED_SYSTEMS = saved
    assert reduced["systems"] == 20_000 and reduced["runs"] == 10 and "systems" not in whole
    for scheme in ("round-robin", "predictive"):
        a, b = reduced[scheme], whole[scheme]
        half = [(e["ci95"][1] - e["ci95"][0]) / 2 for e in (a, b)]
        tolerance = 2.0 * float(np.hypot(*half))   # 4 standard errors of the difference
        assert abs(a["mean"] - b["mean"]) < tolerance, (scheme, a, b)


def test_the_adaptive_policy_simulates_its_criterion_on_the_smaller_fleet(monkeypatch):
    """The adaptive policy with its default candidates takes the criterion's smaller fleet
    (a budget made small here, so that a fleet of 200 alike systems is large); given
    other candidates, it simulates the whole fleet."""
    monkeypatch.setattr(criteria, "_CRITERION_BUDGET", 400)
    monkeypatch.setattr(criteria, "_REDUCED_SYSTEMS", 20)
    monkeypatch.setenv("COMMSCHED_BACKEND", "numpy")
    fleet = cs.LinearFleet(_stable(), covariance=0.01, systems=200,
                           changes=[cs.Change(step=5, variance=0.2)])
    sizes = []
    original = criteria.simulate
    assert original is cs.simulate

    def counting(plant, *args, **kwargs):
        sizes.append(plant.systems)
        return original(plant, *args, **kwargs)

    monkeypatch.setattr(criteria, "simulate", counting)
    policy = cs.Adaptive(50, 20, 0.1, horizon=20, runs=2)
    result = original(fleet, [policy], runs=1, steps=10, seed=4)
    decisions = result.policy_details[0]["decisions"]
    assert sizes == [20, 20]                  # step 0 and the change: the smaller fleet
    assert [d["details"]["systems"] for d in decisions] == [20, 20]
    assert decisions[0]["details"]["slots_periodic"] == 5
    sizes.clear()
    other = cs.Adaptive(50, 20, 0.1, horizon=20, runs=2,
                        candidates=["round-robin", "max-age"])
    original(fleet, [other], runs=1, steps=10, seed=4)
    assert sizes == [200, 200]


# -- progress --------------------------------------------------------------------------

def test_progress_lines_without_a_terminal():
    stream = io.StringIO()
    reporter = progress.Reporter(stream, delay=0.0)
    assert not reporter.bar
    with progress.reporting(reporter):
        with progress.task("simulation", 50) as advance:
            for _ in range(50):
                advance(1)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 10 and lines[-1].startswith("simulation: 100% (50/50 steps")
    assert "\r" not in stream.getvalue()
    quiet = io.StringIO()
    with progress.reporting(progress.Reporter(quiet, delay=60.0)):
        with progress.task("simulation", 10) as advance:
            advance(10)
    assert quiet.getvalue() == ""                  # shorter than the delay: nothing


def test_notes_reach_the_reporter_where_stages_are_hidden():
    """A computation between a stage's steps (the criterion an adaptive policy re-evaluates)
    shows no stage of its own, but its notes (the kernels it compiles) are shown."""
    stream = io.StringIO()
    with progress.reporting(progress.Reporter(stream, delay=0.0)):
        with progress.task("simulation", 10) as advance:
            with progress.stages_hidden():
                assert not progress.active()
                with progress.task("criterion", 5) as inner:
                    inner(5)
                progress.note("compiling the kernels")
            assert progress.active()
            advance(10)
    text = stream.getvalue()
    assert "compiling the kernels" in text.splitlines()
    assert "criterion" not in text and "simulation: 100% (10/10 steps" in text
    # A reporter without stages (reproduce's workers): notes only, the stages timed.
    stream = io.StringIO()
    reporter = progress.Reporter(stream, delay=0.0, stages=False)
    with progress.reporting(reporter):
        with progress.task("simulation", 10) as advance:
            progress.note("compiled the kernels")
            advance(10)
    assert stream.getvalue().splitlines() == ["compiled the kernels"]
    assert reporter.seconds["simulation"] >= 0.0


def test_progress_slices_give_the_same_numbers():
    """With a reporter the kernels run in slices of steps: the same bits."""
    A = _stable()
    for systems, runs in ((20, 40), (6000, 2)):
        fleet = cs.LinearFleet(A, covariance=0.01, systems=systems,
                               changes=[cs.Change(step=17, variance=0.02)])
        policies = [cs.RoundRobin(systems // 4, 0.1), cs.Predictive(systems // 10, 0.1)]
        plain = cs.simulate(fleet, policies, runs=runs, steps=40, seed=9)
        with progress.reporting(progress.Reporter(io.StringIO(), delay=0.0)):
            sliced = cs.simulate(fleet, policies, runs=runs, steps=40, seed=9)
        assert plain.engine == sliced.engine
        for name in ("mean", "std", "transmissions", "phase_run_mean", "phase_system_mean"):
            np.testing.assert_array_equal(getattr(plain, name), getattr(sliced, name))


def _read_pty(arguments: list[str], env: dict[str, str], timeout: float = 120.0) -> bytes:
    pid, fd = pty.fork()
    if pid == 0:  # pragma: no cover - the child
        os.execve(arguments[0], arguments, env)
    output, deadline = b"", time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.5)
            if ready:
                try:
                    chunk = os.read(fd, 4096)
                except OSError:           # the child closed the terminal
                    break
                if not chunk:
                    break
                output += chunk
    finally:
        os.close(fd)
        os.waitpid(pid, 0)
    return output


def _env() -> dict[str, str]:
    env = dict(os.environ, COMMSCHED_PROGRESS_DELAY="0", MPLBACKEND="Agg")
    env["PYTHONPATH"] = os.pathsep.join([str(Path(cs.__file__).parents[1]),
                                         env.get("PYTHONPATH", "")])
    return env


def test_run_on_a_terminal_shows_the_header_at_once_and_a_progress_bar(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    output = _read_pty([sys.executable, "-m", "commsched.cli", "run", "--config", str(path),
                        "--out", str(tmp_path / "out"), "--no-figure"], _env())
    text = output.decode("utf-8", "replace")
    header = text.index("small: 20 runs x 60 steps, seed 1")
    bar = text.index("simulation:")
    assert "%|" in text[bar:] and "\r" in text[bar:]          # a tqdm bar, updated in place
    assert header < text.index("criterion:") < bar < text.index("mean squared error")
    assert (tmp_path / "out" / "summary.json").exists()


def test_run_without_a_terminal_prints_lines_not_carriage_returns(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    done = subprocess.run([sys.executable, "-m", "commsched.cli", "run", "--config",
                           str(path), "--out", str(tmp_path / "out"), "--no-figure"],
                          env=_env(), capture_output=True, text=True, check=True)
    assert "simulation: 100% (60/60 steps" in done.stderr
    assert "\r" not in done.stderr + done.stdout
    assert done.stdout.startswith("small: 20 runs x 60 steps, seed 1\n")


# -- the resource guard ------------------------------------------------------------------

@pytest.mark.parametrize("command", ["run", "advise", "sweep"])
def test_a_fleet_that_cannot_fit_is_refused_before_anything_is_allocated(
        tmp_path, capsys, command):
    path = tmp_path / "huge.toml"
    text = HUGE + ('\n[sweep.axes]\n"network.slots_predictive" = [100000000, 200000000]\n'
                   if command == "sweep" else "")
    path.write_text(text)
    out = tmp_path / "out"
    arguments = {"run": ["run", "--config", str(path), "--out", str(out)],
                 "advise": ["advise", str(path)],
                 "sweep": ["sweep", str(path), "--out", str(out)]}[command]
    assert main(arguments) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "of memory, but" in err, err
    assert "estimated before allocating anything" in err
    assert "reduce" in err and "scenario.systems (1000000000)" in err
    assert not out.exists()


def test_dry_run_prints_the_estimate_and_runs_nothing(tmp_path, capsys):
    path = tmp_path / "huge.toml"
    path.write_text(HUGE)
    out = tmp_path / "out"
    assert main(["run", "--config", str(path), "--out", str(out), "--dry-run"]) == 0
    console = capsys.readouterr().out
    assert "estimated peak memory" in console
    assert re.search(r"time about [\d.]+ (min|h|days) \([\d.e+]+ system-steps", console)
    assert "would be refused" in console and not out.exists()
    small = tmp_path / "small.toml"
    small.write_text(SMALL)
    assert main(["run", "--config", str(small), "--out", str(out), "--dry-run"]) == 0
    assert "fits in the memory available" in capsys.readouterr().out
    assert not out.exists()


def test_too_many_runs_are_refused_naming_the_runs(tmp_path, capsys):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    assert main(["run", "--config", str(path), "--runs", "1000000000", "--out",
                 str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "reduce scenario.runs (1000000000)" in err
    assert re.search(r"time [\d.]+ (h|days) at [\d.e+]+ system-steps/s", err), err


@pytest.mark.parametrize("changes", ["known", "detected"])
def test_the_estimate_covers_what_the_simulation_allocates(changes):
    # With detection the sensors' arrays triple the simulation's memory here.
    from commsched.experiments import Scenario
    scenario = Scenario.from_dict({
        "scenario": {"systems": 50_000, "state_dim": 4, "steps": 20, "runs": 1,
                     "delta": 0.1},
        "dynamics": {"kind": "random-uniform", "stable": True},
        "noise": {"variance": 0.01},
        "network": {"slots_periodic": 12_500, "slots_predictive": 5_000},
        "policy": [{"kind": "round-robin", "changes": changes},
                   {"kind": "predictive", "changes": changes}]})
    estimate = resources.estimate(scenario, files=False)
    from commsched.experiments.scenario import build_plant, build_policies
    plant, policies = build_plant(scenario), build_policies(scenario)
    # Kernels loaded first, on the engine the estimate expects.
    cs.simulate(plant, policies, runs=1, steps=3, seed=1, backend=estimate.engine)
    tracemalloc.start()
    cs.simulate(plant, policies, runs=1, steps=20, seed=1, backend=estimate.engine)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert 0.5 * peak <= estimate.parts["simulation"] <= 3 * peak
    assert estimate.system_steps == 2 * 50_000 * 20


@pytest.mark.parametrize("policy, engine", [
    ({"kind": "predictive", "changes": "detected"}, "numba"),
    ({"kind": "adaptive", "changes": "detected"}, "numba"),
    ({"kind": "adaptive", "changes": "detected", "candidates": ["max-age", "predictive"]},
     "numpy"),
    ({"kind": "whittle", "changes": "detected"}, "numpy"),
])
def test_the_estimate_takes_the_engine_the_policies_run_on(policy, engine, monkeypatch):
    # Policies that react to re-identified models in Python run on the numpy engine, at its
    # rate; the adaptive policy switching runs between its default candidates does not.
    from commsched._fast import driver
    from commsched.experiments import Scenario
    if not driver.available():
        pytest.skip("numba is not available")
    monkeypatch.delenv("COMMSCHED_BACKEND", raising=False)
    monkeypatch.setattr("commsched.pipeline.AUTO_COMPILED_MIN", 0)   # however small
    scenario = Scenario.from_dict({
        "scenario": {"systems": 20, "state_dim": 4, "steps": 50, "runs": 4, "delta": 0.1},
        "dynamics": {"kind": "random-uniform", "stable": True},
        "noise": {"variance": 0.01},
        "network": {"slots_periodic": 5, "slots_predictive": 2},
        "policy": [{"kind": "round-robin"}, policy]})
    assert resources.estimate(scenario, files=False).engine == engine
    from commsched.experiments.scenario import build_plant, build_policies
    result = cs.simulate(build_plant(scenario), build_policies(scenario), runs=2, steps=20)
    assert result.engine == engine


def test_small_simulations_take_the_numpy_engine_under_auto(monkeypatch):
    """Below AUTO_COMPILED_MIN system-steps backend="auto" runs numpy (and the estimate says
    so); backend="numba" still runs compiled; from the threshold on auto runs compiled."""
    from commsched._fast import driver
    from commsched.experiments import Scenario
    from commsched.pipeline import AUTO_COMPILED_MIN
    if not driver.available():
        pytest.skip("numba is not available")
    monkeypatch.delenv("COMMSCHED_BACKEND", raising=False)
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=0.01, systems=20)
    policies = [cs.RoundRobin(5, 0.1), cs.Predictive(2, 0.1)]
    small = cs.simulate(fleet, policies, runs=4, steps=50, seed=1)
    assert small.engine == "numpy" and "small simulation" in small.engine_note
    forced = cs.simulate(fleet, policies, runs=4, steps=50, seed=1, backend="numba")
    assert forced.engine == "numba"
    np.testing.assert_array_equal(small.transmissions, forced.transmissions)
    runs = AUTO_COMPILED_MIN // (2 * 20 * 50)
    assert cs.simulate(fleet, policies, runs=runs, steps=50, seed=1).engine == "numba"
    # By the size alone: the same call takes the same engine every time.
    assert all(cs.simulate(fleet, policies, runs=4, steps=50, seed=1).engine == "numpy"
               for _ in range(3))
    table = {"scenario": {"systems": 20, "state_dim": 2, "steps": 50, "runs": 4,
                          "delta": 0.1},
             "dynamics": {"kind": "random-uniform", "stable": True},
             "noise": {"variance": 0.01},
             "network": {"slots_periodic": 5, "slots_predictive": 2},
             "policy": [{"kind": "round-robin"}, {"kind": "predictive"}]}
    assert resources.estimate(Scenario.from_dict(table), files=False).engine == "numpy"
    table["scenario"]["runs"] = runs
    assert resources.estimate(Scenario.from_dict(table), files=False).engine == "numba"
    # The pages quote the threshold.
    quoted = f"{AUTO_COMPILED_MIN:.0e}".replace("+0", "")          # 2e6
    docs = Path(__file__).resolve().parents[1] / "docs"
    assert re.search(rf"fewer than\s+{quoted} system-steps", (docs / "performance.md").read_text())
    assert re.search(rf"under\s+{quoted} system-steps", (docs / "getting-started.md").read_text())


def test_rates_are_remembered_for_the_next_estimate(tmp_path, monkeypatch):
    monkeypatch.setenv("COMMSCHED_CACHE_DIR", str(tmp_path))
    assert resources.measured_rate("numba") is None
    resources.record_rate("numba", 10**8, 0.5)           # too short to count
    assert resources.measured_rate("numba") is None
    resources.record_rate("numba", 10**8, 2.0)
    rate, when = resources.measured_rate("numba")
    assert rate == 5e7 and when
    assert json.loads((tmp_path / "rates.json").read_text())["numba"]["system_steps"] == 10**8
    # An entry of an older version (which may have timed a compilation) is not used.
    (tmp_path / "rates.json").write_text(json.dumps(
        {"numba": {"rate": 26.0, "measured": "2026-12-15", "system_steps": 10**3}}))
    assert resources.measured_rate("numba") is None


# -- files ---------------------------------------------------------------------------------

def test_per_system_rows_keep_the_fleet_columns_meaning(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    fleet, per_system = tmp_path / "fleet", tmp_path / "per-system"
    assert main(["run", "--config", str(path), "--out", str(fleet), "--no-figure",
                 "--quiet"]) == 0
    assert main(["run", "--config", str(path), "--out", str(per_system), "--no-figure",
                 "--quiet", "--per-system"]) == 0
    rows = pd.read_parquet(fleet / "timeseries.parquet")
    wide = pd.read_parquet(per_system / "timeseries.parquet")
    assert "mean_squared_error_fleet" not in wide.columns
    first = wide[wide.system == 0].reset_index(drop=True)
    pd.testing.assert_frame_equal(first[rows.columns], rows)
    means = wide.groupby(["policy", "step"], sort=False)["system_mean_squared_error"].mean()
    np.testing.assert_allclose(means.to_numpy(), rows["mean_squared_error"], rtol=1e-12)


def test_a_run_that_compiles_the_kernels_records_no_rate(tmp_path, monkeypatch, capsys):
    """The first run compiles the kernels for a minute or more: its simulation time is not
    the engine's rate, so it must not make later estimates of the same size hours long."""
    import commsched.experiments
    from commsched._fast import driver
    monkeypatch.setenv("COMMSCHED_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(resources, "MIN_MEASURED_SECONDS", 0.0)
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    real_run = commsched.experiments.run

    def compiling_run(*args, **kwargs):
        monkeypatch.setattr(driver, "_compiling", [driver.compile_seconds() + 60.0])
        return real_run(*args, **kwargs)

    monkeypatch.setattr(commsched.experiments, "run", compiling_run)
    assert main(["run", "--config", str(path), "--out", str(tmp_path / "a"),
                 "--no-figure"]) == 0
    assert not (tmp_path / "cache" / "rates.json").exists()
    monkeypatch.setattr(commsched.experiments, "run", real_run)
    assert main(["run", "--config", str(path), "--out", str(tmp_path / "b"),
                 "--no-figure"]) == 0
    assert json.loads((tmp_path / "cache" / "rates.json").read_text())
