"""End-to-end CLI runs on small sizes, error paths and the paper's synthetic pattern."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import small_scenario

import commsched as cs
from commsched.cli import main

BASE = small_scenario(name="small")


@pytest.fixture
def scenario_file(tmp_path: Path) -> Path:
    path = tmp_path / "small.toml"
    path.write_text(BASE)
    return path


def test_run_config_writes_all_outputs(scenario_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", "--config", str(scenario_file), "--out", str(out), "--seed", "3"]) == 0
    assert {p.name for p in out.iterdir()} >= {"summary.json", "timeseries.parquet",
                                               "figure.png", "figure.pdf"}
    summary = json.loads((out / "summary.json").read_text())
    for key in ("experiment", "version", "seed", "runs", "steps", "reproduces_paper", "config",
                "policies", "phases", "transmissions_per_step", "diverged"):
        assert key in summary
    assert summary["seed"] == 3 and summary["runs"] == 20 and summary["steps"] == 60
    assert summary["policies"] == ["round-robin", "predictive", "adaptive-bound",
                                   "adaptive-simulation"]
    assert [(p["start"], p["stop"]) for p in summary["phases"]] == [(0, 30), (30, 60)]
    phase = summary["phases"][1]
    low, high = phase["mean_squared_error"]["predictive"]["ci95"]
    assert low <= phase["mean_squared_error"]["predictive"]["mean"] <= high
    assert set(phase["criterion"]) == {"bound", "simulation"}
    assert summary["reproduces_paper"] is None  # no claim to check
    frame = pd.read_parquet(out / "timeseries.parquet")
    assert list(frame.columns) == ["policy", "step", "mean_squared_error", "ci_low", "ci_high",
                                   "transmissions"]
    assert len(frame) == 4 * 60
    assert "mean squared error" in capsys.readouterr().out


def test_run_per_system_adds_system_column(scenario_file, tmp_path):
    out = tmp_path / "out"
    assert main(["run", "--config", str(scenario_file), "--out", str(out), "--per-system",
                 "--no-figure", "--quiet"]) == 0
    frame = pd.read_parquet(out / "timeseries.parquet")
    assert "system" in frame.columns and len(frame) == 4 * 60 * 6
    assert not (out / "figure.png").exists()


@pytest.mark.parametrize("edit, field", [
    (("A = [[0.9, 0.1], [0.0, 0.8]]", "A = [[0.9, 0.1, 0.0], [0.0, 0.8, 0.0]]"),
     "dynamics.A: expected a square matrix"),
    (("A = [[0.9, 0.1], [0.0, 0.8]]", "A = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]"),
     "dynamics.A: expected state dimension 2"),
    (("variance = 0.1", "variance = -0.1"), "noise.variance: expected a positive semi-definite"),
    (("variance = 0.1", "covariance = [[1.0, 0.5], [0.0, 1.0]]"),
     "noise.covariance: expected a symmetric"),
    (("slots_predictive = 1", "slots_predictive = 3"),
     "network.slots_predictive: expected at most network.slots_periodic"),
    (("slots_periodic = 2", "slots_periodic = 6"),
     r"network.slots_periodic: expected fewer slots than systems \(K < N = 6\)"),
    (("delta = 0.1", "delta = -0.5"), "scenario.delta: expected a number >= 0"),
    (("step = 30", "step = 60"), r"change\[0\].step: expected a step in 1..59"),
    (("systems = [5]", "systems = [6]"), r"change\[0\].systems: expected indices in 0..5"),
    (("[network]", '[[policy]]\nkind = "lottery"\n\n[network]'),
     r"policy\[0\].kind: expected one of 'round-robin', 'predictive', 'adaptive'"),
    (("systems = 6", "systems = = 6"), r"invalid TOML: .*line 3"),
    (("systems = 6", "sytems = 6"), "scenario.sytems: unknown field"),
    (("runs = 20", "runs = 0"), "scenario.runs: expected an integer >= 1"),
])
def test_bad_input_exits_2_naming_the_field(tmp_path, capsys, edit, field):
    old, new = edit
    assert old in BASE
    path = tmp_path / "bad.toml"
    path.write_text(BASE.replace(old, new, 1))
    out = tmp_path / "out"
    assert main(["run", "--config", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ")
    import re
    assert re.search(field, err), err
    assert not out.exists(), "bad input must write no partial results"


def test_unknown_experiment_and_bad_override(capsys, tmp_path):
    assert main(["run", "no-such-experiment"]) == 2
    assert "unknown experiment 'no-such-experiment'" in capsys.readouterr().err
    assert main(["run", "my-scenario.toml"]) == 2
    assert "with --config FILE" in capsys.readouterr().err
    assert main(["run", "paper-synthetic", "--runs", "0", "--out", str(tmp_path / "o")]) == 2
    assert "runs: expected an integer >= 1" in capsys.readouterr().err
    assert main(["run"]) == 2  # neither NAME nor --config
    assert main(["advise", str(tmp_path / "missing.toml")]) == 2


def test_list_shows_paper_experiments(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "paper-synthetic " in out and "paper-synthetic-literal" in out
    assert main(["list", "--json"]) == 0
    names = [e["name"] for e in json.loads(capsys.readouterr().out)]
    assert "paper-synthetic" in names


def test_advise_text_and_json(scenario_file, capsys):
    assert main(["advise", str(scenario_file)]) == 0
    text = capsys.readouterr().out
    assert "verdict: bound criterion ->" in text and "Lemma 1 bound" in text
    assert main(["advise", str(scenario_file), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert {"systems", "predictive_bound", "simulated", "verdict"} <= set(report)
    assert len(report["systems"]) == 6
    assert set(report["verdict"]) == {"bound", "simulation"}
    assert set(report["simulated"]["round-robin"]) >= {"mean", "ci95"}
    assert len(report["phases"]) == 2  # one change
    row = report["systems"][0]
    # Exact periodic expectation at delta = 0 is below the Prop. 1 bound at delta > 0.
    assert row["periodic_expectation_delta0"] <= row["periodic_bound"]


def test_divergence_is_reported_not_plotted_silently(tmp_path, capsys):
    # A threshold so large that nothing is sent before the errors of a violently unstable
    # system overflow.
    text = (BASE.replace("A = [[0.9, 0.1], [0.0, 0.8]]", "A = [[1e10, 0.0], [0.0, 1e10]]")
            .replace("delta = 0.1", "delta = 1e300").replace("steps = 60", "steps = 400")
            .replace("step = 30", "step = 300"))
    path = tmp_path / "unstable.toml"
    path.write_text(text)
    out = tmp_path / "out"
    assert main(["run", "--config", str(path), "--out", str(out)]) == 0
    console = capsys.readouterr().out
    assert "WARNING: policy 'round-robin' diverged" in console
    summary = json.loads((out / "summary.json").read_text())
    assert summary["diverged"]["round-robin"] is True
    assert summary["diverged_step"]["round-robin"] > 0


def test_reproduce_writes_table(tmp_path, capsys):
    # Two experiments side by side, each in a process of its own: the numbers of one
    # after another.
    out = tmp_path / "repro"
    assert main(["reproduce", "--out", str(out), "--only", "paper-synthetic", "--only",
                 "mager-disturbance", "--runs", "10", "--jobs", "2"]) == 0
    printed = capsys.readouterr().out
    assert "2 at a time" in printed and printed.count("wrote ") == 3
    assert (out / "paper-synthetic" / "summary.json").exists()
    table = (out / "reproduction.md").read_text()
    assert "| paper-synthetic | 100-199 | predictive |" in table
    assert table.index("| paper-synthetic |") < table.index("| mager-disturbance |")
    side_by_side = pd.read_csv(out / "reproduction.csv")
    assert set(side_by_side.experiment) == {"paper-synthetic", "mager-disturbance"}
    alone = tmp_path / "alone"
    assert main(["reproduce", "--out", str(alone), "--only", "paper-synthetic", "--runs",
                 "10", "--jobs", "1"]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(alone / "reproduction.csv"),
                                  side_by_side[side_by_side.experiment == "paper-synthetic"])
    assert len(pd.read_csv(alone / "reproduction.csv")) == 3 * 5


def test_reproduce_runs_experiments_with_the_same_kernels_one_after_another():
    from commsched.cli import _startable
    keys = ["numba", "numba", "numpy:cartpole", "numpy:cartpole", "numpy:mager"]
    assert _startable(range(5), [], keys, 2) == [0, 2]
    assert _startable([1, 3, 4], ["numba"], keys, 1) == [3]
    assert _startable([1, 4], ["numba", "numpy:cartpole"], keys, 0) == []
    assert _startable([1, 4], ["numba"], keys, 2) == [4]
    assert _startable([1], [], keys, 3) == [1]


def test_paper_synthetic_reproduces_described_pattern(tmp_path):
    """The reproducing reading shows the paper's pattern in its own
    numbers (500 runs, seed 1), the literal reading does not and says so. Both keep the
    numbers of the engine before the channel stage existed (same seeds, ideal channel)."""
    out = tmp_path / "syn"
    assert main(["run", "paper-synthetic", "--runs", "500", "--seed", "1", "--out", str(out),
                 "--quiet", "--no-figure"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    pinned = [{"round-robin": 0.10989422930949118, "predictive": 0.1119739373449273,
               "adaptive-simulation": 0.10989422930949118},
              {"round-robin": 0.34494299536702966, "predictive": 0.22929438079015588,
               "adaptive-simulation": 0.22928152743366884},
              {"round-robin": 1.4538782463914421, "predictive": 1.5855457172367469,
               "adaptive-simulation": 1.4545087947866866}]
    for phase, expected in zip(summary["phases"], pinned, strict=True):
        for name, value in expected.items():
            assert phase["mean_squared_error"][name]["mean"] == pytest.approx(value, rel=1e-13)
    assert summary["transmissions_per_step"]["adaptive-simulation"] == \
        pytest.approx(3.0148266666666665, rel=1e-13)
    assert summary["loss_rate"]["round-robin"] == 0.0
    assert cs.load(out).delivered is None              # ideal: no delivery arrays at all
    assert summary["reproduces_paper"] is True
    phases = summary["phases"]
    mse = [{k: v["mean"] for k, v in p["mean_squared_error"].items()} for p in phases]
    assert abs(mse[0]["round-robin"] - mse[0]["predictive"]) < 0.1 * mse[0]["round-robin"]
    assert mse[1]["predictive"] < mse[1]["round-robin"]
    assert mse[2]["round-robin"] < mse[2]["predictive"]
    for phase, better in ((1, "predictive"), (2, "round-robin")):
        assert mse[phase]["adaptive-simulation"] <= 1.02 * mse[phase][better]
        assert phases[phase]["criterion"]["simulation"] == better

    literal = tmp_path / "literal"
    assert main(["run", "paper-synthetic-literal", "--runs", "100", "--seed", "3", "--out",
                 str(literal), "--quiet", "--no-figure"]) == 0
    summary = json.loads((literal / "summary.json").read_text())
    assert summary["reproduces_paper"] is False
    assert not all(p["holds"] for p in summary["paper_check"]["phases"])
    stored = cs.load(literal)
    np.testing.assert_allclose(stored.phase_run_mean.mean(axis=1)[:2], [
        [10.069329385503723, 10.029817445018045, 3.8450083971604916],
        [13.757983378779265, 13.833658833221591, 5.05110064820916]], rtol=1e-13)
    np.testing.assert_array_equal(stored.transmissions.sum(axis=1)[:2], [1493.25, 598.0])


@pytest.mark.parametrize("command", [["run", "--config"], ["advise"], ["sweep"]])
def test_a_scenario_file_that_is_not_utf8_exits_2_naming_the_file(tmp_path, capsys,
                                                                   command):
    path = tmp_path / "latin1.toml"
    path.write_bytes(BASE.replace('"small"', '"k\xe4lte"').encode("latin-1"))
    out = tmp_path / "out"
    extra = ["--out", str(out)] if command[0] in ("run", "sweep") else []
    assert main([*command, str(path), *extra]) == 2
    err = capsys.readouterr().err
    assert f"{path}: the " in err and "is not UTF-8" in err
    assert not out.exists()


def test_load_scenario_names_a_file_that_is_not_utf8(tmp_path):
    from commsched import ConfigError, load_scenario
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'[scenario]\nname = "k\xe4lte"\n')
    with pytest.raises(ConfigError, match=r"latin1.toml: the scenario file is not UTF-8"):
        load_scenario(path)


def test_run_without_name_or_config_says_what_to_give(capsys):
    assert main(["run"]) == 2
    err = capsys.readouterr().err
    assert "give an experiment NAME" in err and "not both" not in err
    assert main(["run", "paper-synthetic", "--config", "x.toml"]) == 2
    assert "not both" in capsys.readouterr().err


def test_help_and_console_name_every_file_a_run_writes(scenario_file, tmp_path, capsys):
    assert main(["run", "--help"]) == 0
    assert "statistics.npz" in capsys.readouterr().out
    out = tmp_path / "out"
    assert main(["run", "--config", str(scenario_file), "--out", str(out)]) == 0
    console = capsys.readouterr().out
    for written in sorted(p.name for p in out.iterdir()):
        assert written in console
