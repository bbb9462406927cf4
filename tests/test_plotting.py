"""The run figure, read back from its matplotlib objects: adaptive policies visible beside
the line they follow, off-scale (diverged) curves clipped and said so, titles."""

from __future__ import annotations

import json
import tomllib
import warnings

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import small_scenario

import commsched as cs  # noqa: E402
from commsched import DivergenceWarning  # noqa: E402
from commsched.cli import main  # noqa: E402
from commsched.experiments.scenario import Scenario  # noqa: E402
from commsched.plotting import OFF_SCALE_RATIO, figure_title, plot_mean_squared_error  # noqa: E402
from commsched.results import SimulationResult  # noqa: E402

SCENARIO = small_scenario(policies=(
    "round-robin", "predictive", {"kind": "adaptive", "criterion": "bound"},
    {"kind": "adaptive", "criterion": "simulation", "horizon": 30, "runs": 10}))


@pytest.fixture
def axes():
    figure, ax = plt.subplots()
    yield ax
    plt.close(figure)


def _result(mean: np.ndarray, *, names=None, runs: int = 10, metadata=None,
            diverged=None) -> SimulationResult:
    """A result with the given mean curves (P, T) and a small spread."""
    P, T = mean.shape
    return SimulationResult(
        policies=tuple(names or [f"policy-{p}" for p in range(P)]), runs=runs, steps=T,
        phase_starts=(0,), mean=mean, std=0.1 * np.abs(mean), transmissions=np.ones((P, T)),
        phase_run_mean=np.ones((P, runs, 1)), phase_system_mean=np.ones((P, 1, 3)),
        diverged_step=np.full(P, -1) if diverged is None else np.asarray(diverged),
        metadata=metadata or {})


@pytest.fixture(scope="module")
def adaptive_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("plot") / "small-fleet.toml"
    path.write_text(SCENARIO)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return cs.run(cs.load_scenario(path), seed=2)


def test_adaptive_policies_are_drawn_beneath_with_staggered_markers(adaptive_run, axes):
    """The adaptive policies repeat another curve: drawn first it would be hidden, drawn
    on top it would hide it. They go beneath (the others stay whole), dashed and thinner,
    with hollow markers wider than the line, at different steps for the two of them."""
    artists = plot_mean_squared_error(adaptive_run, ax=axes)
    lines = dict(zip(adaptive_run.policies, artists["lines"]))
    followers = [lines["adaptive-bound"], lines["adaptive-simulation"]]
    for name in ("round-robin", "predictive"):
        assert lines[name].get_marker() in ("None", None, "")
        assert lines[name].get_linestyle() == "-"
    for line in followers:
        assert line.get_marker() not in ("None", None, "")
        assert line.get_markerfacecolor() == "none"          # hollow
        assert line.get_linestyle() in ("--", ":")
        assert line.get_markersize() > 2 * lines["round-robin"].get_linewidth()
        assert line.get_zorder() < lines["round-robin"].get_zorder()
        assert line.get_linewidth() < lines["round-robin"].get_linewidth()
    marked = [set(line.get_markevery()) for line in followers]
    assert all(len(m) >= 5 for m in marked)            # one per ~T/20 steps (T = 60)
    assert not marked[0] & marked[1], "the two adaptive policies' markers coincide"
    assert followers[0].get_marker() != followers[1].get_marker()
    # The legend shows the markers too.
    handles = {text.get_text(): handle for text, handle in zip(
        axes.get_legend().get_texts(), axes.get_legend().legend_handles)}
    assert handles["adaptive-simulation"].get_marker() == followers[1].get_marker()


def test_markers_sit_on_the_teeth_of_a_saw_tooth():
    """On a saw-tooth (round-robin's cycle) a marker goes to the top of its window, clear
    of a flat curve below; on a flat curve markers are evenly spaced."""
    from commsched.plotting import _marker_steps
    saw = np.tile([1.0, 2.0, 3.0, 4.0], 30)
    assert all(saw[k] == 4.0 for k in _marker_steps(saw, 0, 5, 10))
    assert all(saw[k] == 4.0 for k in _marker_steps(saw, 5, 5, 10))
    flat = np.full(120, 2.0)
    assert _marker_steps(flat, 5, 5, 10) == list(range(7, 120, 10))


def test_diverged_policy_is_clipped_and_said_so(axes):
    """A = 100: predictive with 1 slot for 200 systems overflows (squared errors near
    1e305 before it does) while round-robin with 50 slots stays near 1e12. The y axis
    spans round-robin; predictive leaves it, marked where, with its peak in the legend
    and a note beside it."""
    fleet = cs.LinearFleet(np.array([[100.0]]), covariance=1.0, systems=200)
    with pytest.warns(DivergenceWarning):
        result = cs.simulate(fleet, [cs.RoundRobin(50, 0.1), cs.Predictive(1, 0.1)],
                             runs=3, steps=300, seed=1)
    stop = int(result.diverged_step[1])
    peak = np.nanmax(result.mean[1, :stop])
    assert peak > 1e250
    artists = plot_mean_squared_error(result, ax=axes)
    bottom, top = axes.get_ylim()
    assert axes.get_yscale() == "linear"
    assert bottom == 0
    assert result.ci_high[0].max() <= top < 1.2 * result.ci_high[0].max()
    labels = [t.get_text() for t in axes.get_legend().get_texts()]
    assert f"predictive (diverged at step {stop})\n  off the axis, peak {peak:.2g}" in labels
    assert "round-robin" in labels
    assert len(artists["notes"]) == 1
    assert "y axis clipped" in artists["notes"][0].get_text()
    assert "predictive leaves it" in artists["notes"][0].get_text()
    (triangle,) = artists["clipped"]
    x, y = triangle.get_data()
    assert y[0] == top and result.mean[1, int(x[0])] > top
    assert len(artists["bands"]) == 1  # no band for the clipped curve


def test_a_curve_far_above_the_others_leaves_the_axis_also_without_divergence(axes):
    steps = np.arange(100)
    mean = np.stack([0.1 + 0.01 * np.sin(steps), 0.2 + 0.0 * steps, 1.1 ** steps])
    artists = plot_mean_squared_error(_result(mean), ax=axes, log=True)
    assert axes.get_yscale() == "log"
    assert axes.get_ylim()[1] < 1.0      # 1.1 ** 99 = 1.3e4 > 1000 x 0.22
    assert len(artists["clipped"]) == 1 and len(artists["bands"]) == 2
    # Within the ratio nothing is clipped.
    close = np.stack([0.1 + 0 * steps, (0.5 * OFF_SCALE_RATIO) * 0.1 + 0 * steps])
    figure, ax = plt.subplots()
    artists = plot_mean_squared_error(_result(close), ax=ax)
    assert not artists["clipped"] and not artists["notes"]
    assert ax.get_ylim()[1] >= 0.5 * OFF_SCALE_RATIO * 0.1
    plt.close(figure)


def test_titles_name_the_scenario_never_a_bare_placeholder(adaptive_run, tmp_path):
    # From a file without scenario.name: the file's name.
    assert adaptive_run.metadata["experiment"] == "small-fleet"
    assert figure_title(adaptive_run) == "small-fleet: mean over 20 runs, 95% CI bands"
    # A Scenario object without a name: its size and network.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nameless = cs.run(Scenario.from_dict(tomllib.loads(SCENARIO)), runs=4)
    assert nameless.metadata["experiment"] == "scenario"
    assert figure_title(nameless) == (
        r"6 systems, K_per = 2, K_pred = 1, $\delta$ = 0.1: mean over 4 runs, 95% CI bands")
    # A plain simulation: no name to give.
    plain = _result(np.ones((1, 5)), runs=3)
    assert figure_title(plain) == "Mean over 3 runs, 95% CI bands"
    assert figure_title(plain, bands=False) == "Mean over 3 runs"
    assert figure_title(_result(np.ones((1, 5)), runs=1)) == "One run"
    assert figure_title(_result(np.ones((1, 5)), metadata={"experiment": "x"})).startswith(
        "x: ")
    # A loaded run keeps its title.
    adaptive_run.save(tmp_path / "saved", figure=False)
    assert figure_title(cs.load(tmp_path / "saved")) == figure_title(adaptive_run)


def _write_fleet(tmp_path):
    path = tmp_path / "fleet.toml"
    path.write_text(SCENARIO)
    return path


def test_run_config_without_a_name_is_named_after_its_file(tmp_path, monkeypatch, capsys):
    """No scenario.name: the output folder, the console header and the figure title use
    the file's name, not "scenario"."""
    monkeypatch.chdir(tmp_path)
    path = _write_fleet(tmp_path)
    assert main(["run", "--config", str(path), "--runs", "4", "--no-figure"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("fleet: 4 runs x 60 steps")
    summary = json.loads((tmp_path / "results" / "fleet" / "summary.json").read_text())
    assert summary["experiment"] == "fleet"
    assert summary["config"]["scenario"]["name"] == "fleet"
    # A name in the file wins.
    named = tmp_path / "other.toml"
    named.write_text(SCENARIO.replace("[scenario]\n", '[scenario]\nname = "mine"\n'))
    assert cs.load_scenario(named).name == "mine"
