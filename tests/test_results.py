"""Result containers (docs/semantics.md): the tidy frame, save/load, the summary."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from commsched import (
    Adaptive,
    Change,
    DivergenceWarning,
    LinearFleet,
    Predictive,
    RoundRobin,
    load,
    simulate,
)
from commsched.results import with_metadata

ARRAYS = ("mean", "std", "transmissions", "phase_run_mean", "phase_system_mean",
          "system_mean", "diverged_step")
SUMMARY_KEYS = {"experiment", "version", "seed", "runs", "steps", "reproduces_paper",
                "config", "policies", "phases", "transmissions_per_step", "diverged"}


@pytest.fixture(scope="module")
def result():
    fleet = LinearFleet(np.diag([0.95, 0.6]), covariance=[0.05, 0.1, 0.2, 0.5, 1.0],
                        changes=[Change(step=12, systems=[4], variance=3.0)])
    policies = [RoundRobin(2, 0.1), Predictive(1, 0.1),
                Adaptive(2, 1, 0.1, criterion="bound")]
    return simulate(fleet, policies, runs=6, steps=25, seed=2, per_system=True)


def test_to_frame_columns_and_values(result):
    frame = result.to_frame()
    assert list(frame.columns) == ["policy", "step", "mean_squared_error", "ci_low",
                                   "ci_high", "transmissions"]
    P, T = result.mean.shape
    assert len(frame) == P * T
    assert frame["policy"].tolist() == [name for name in result.policies for _ in range(T)]
    assert frame["step"].tolist() == list(range(T)) * P
    np.testing.assert_array_equal(frame["mean_squared_error"], result.mean.reshape(-1))
    np.testing.assert_array_equal(frame["transmissions"], result.transmissions.reshape(-1))
    # 95% Student-t interval over runs.
    half = stats.t.ppf(0.975, result.runs - 1) * result.std / math.sqrt(result.runs)
    np.testing.assert_allclose(frame["ci_low"], (result.mean - half).reshape(-1), rtol=1e-12)
    np.testing.assert_allclose(frame["ci_high"], (result.mean + half).reshape(-1), rtol=1e-12)


def test_phase_frame_has_a_row_per_phase_and_policy_with_its_interval(result):
    frame = result.phase_frame()
    assert list(frame.columns) == ["phase", "start", "stop", "policy", "mean_squared_error",
                                   "ci_low", "ci_high", "transmissions"]
    assert len(frame) == len(result.phases) * len(result.policies)
    assert frame[["start", "stop"]].drop_duplicates().values.tolist() == \
        [list(p) for p in result.phases]
    for row in frame.itertuples():
        per_run = result.phase_run_mean[result.index(row.policy), :, row.phase]
        assert row.mean_squared_error == pytest.approx(per_run.mean(), rel=1e-12)
        half = stats.t.ppf(0.975, result.runs - 1) * per_run.std(ddof=1) / \
            math.sqrt(result.runs)
        assert row.ci_high - row.ci_low == pytest.approx(2 * half, rel=1e-9)
        assert row.transmissions == pytest.approx(
            result.transmissions[result.index(row.policy), row.start:row.stop].mean())


def test_to_frame_per_system(result):
    frame = result.to_frame(per_system=True)
    # One meaning per column name: mean_squared_error is the fleet's in every frame and
    # file; the system's own value has a column of its own.
    assert list(frame.columns) == ["policy", "step", "system", "mean_squared_error",
                                   "ci_low", "ci_high", "transmissions",
                                   "system_mean_squared_error"]
    row = frame[(frame.policy == "predictive") & (frame.step == 20) & (frame.system == 3)]
    assert row["system_mean_squared_error"].item() == result.system_mean[1, 20, 3]
    assert row["mean_squared_error"].item() == result.mean[1, 20]
    fleet_only = simulate(LinearFleet(np.eye(1), covariance=1.0, systems=2),
                          [RoundRobin(1, 0.1)], runs=2, steps=3)
    with pytest.raises(ValueError, match="per_system=True"):
        fleet_only.to_frame(per_system=True)


def test_save_load_round_trip_is_exact(result, tmp_path):
    result.save(tmp_path, figure=False)
    loaded = load(tmp_path)
    assert loaded.policies == result.policies
    assert (loaded.runs, loaded.steps, loaded.phase_starts) == (6, 25, (0, 12))
    for name in ARRAYS:
        original, back = getattr(result, name), getattr(loaded, name)
        assert back.dtype == original.dtype, name
        np.testing.assert_array_equal(back, original, err_msg=name)
    assert loaded.summary() == result.summary()
    frame = pd.read_parquet(tmp_path / "timeseries.parquet")
    assert {"policy", "step", "system", "mean_squared_error", "ci_low", "ci_high",
            "transmissions"} <= set(frame.columns)
    assert len(frame) == result.system_mean.size


def test_save_writes_the_design_outputs(result, tmp_path):
    result.save(tmp_path)
    for name in ("summary.json", "timeseries.parquet", "figure.png", "figure.pdf"):
        assert (tmp_path / name).stat().st_size > 0, name


def test_summary_is_json_and_has_the_design_keys(result):
    summary = result.summary()
    text = json.dumps(summary, allow_nan=False)
    assert json.loads(text) == summary
    assert SUMMARY_KEYS <= set(summary)
    assert summary["policies"] == ["round-robin", "predictive", "adaptive-bound"]
    assert (summary["runs"], summary["steps"]) == (6, 25)
    assert [(p["start"], p["stop"]) for p in summary["phases"]] == [(0, 12), (12, 25)]
    for phase in summary["phases"]:
        for name in result.policies:
            entry = phase["mean_squared_error"][name]
            low, high = entry["ci95"]
            assert low <= entry["mean"] <= high
    np.testing.assert_allclose(summary["phases"][0]["mean_squared_error"]["predictive"]
                               ["mean"], result.mean[1, :12].mean(), rtol=1e-12)
    assert summary["transmissions_per_step"]["round-robin"] == pytest.approx(
        result.transmissions[0].mean())
    assert summary["diverged"] == {name: False for name in result.policies}
    decisions = summary["policy_details"]["adaptive-bound"]["decisions"]
    assert [d["step"] for d in decisions] == [0, 12]


def test_summary_carries_experiment_metadata(result, tmp_path):
    tagged = with_metadata(result, experiment="toy", seed=2, reproduces_paper=None,
                           config={"scenario": {"systems": 5}},
                           phases=[{"criterion": {"bound": "round-robin"},
                                    "bounds": {"periodic_worst": 1.0, "predictive": 2.0}},
                                   {"criterion": {"bound": "predictive"},
                                    "bounds": {"periodic_worst": 3.0, "predictive": 2.0}}])
    summary = tagged.summary()
    assert (summary["experiment"], summary["seed"]) == ("toy", 2)
    assert summary["config"] == {"scenario": {"systems": 5}}
    assert summary["phases"][1]["criterion"] == {"bound": "predictive"}
    assert summary["phases"][0]["bounds"]["predictive"] == 2.0
    tagged.save(tmp_path, figure=False)
    assert load(tmp_path).summary() == summary


def test_summary_of_a_diverged_run_is_valid_json():
    fleet = LinearFleet(np.array([[100.0]]), covariance=1.0, systems=200)
    with pytest.warns(DivergenceWarning):
        diverged = simulate(fleet, [RoundRobin(50, 0.1), Predictive(1, 0.1)], runs=2,
                            steps=120, seed=1)
    summary = json.loads(json.dumps(diverged.summary(), allow_nan=False))
    assert summary["diverged"] == {"round-robin": False, "predictive": True}
    assert summary["diverged_step"]["predictive"] == int(diverged.diverged_step[1])
    assert summary["phases"][0]["mean_squared_error"]["predictive"]["mean"] is None
