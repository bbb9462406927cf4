"""The ``schedulers`` experiment: every scheduler on one heterogeneous fleet."""

from __future__ import annotations

import numpy as np
import pytest

from commsched.experiments import experiment_names, get_experiment, run


def test_listed_but_not_part_of_the_paper_set():
    assert "schedulers" in experiment_names()
    assert "schedulers" not in experiment_names(paper_only=True)


@pytest.fixture(scope="module")
def result():
    return run(get_experiment("schedulers"), runs=40)


def test_every_scheduler_runs_compiled_on_the_same_fleet(result):
    kinds = {p.kind for p in get_experiment("schedulers").policy}
    assert {"round-robin", "predictive", "random-priority", "optimised-periodic", "max-age",
            "whittle", "aloha", "adaptive"} <= kinds
    assert result.engine == "numba" or result.engine_note  # a fallback always says why
    summary = result.summary()
    for phase in summary["phases"]:
        # Only contention loses messages to collisions; every policy sees 10% channel loss.
        assert phase["collisions_per_step"]["aloha"] > 0
        assert all(v == 0 for k, v in phase["collisions_per_step"].items() if k != "aloha")
        for name, rate in phase["loss_rate"].items():
            if name != "aloha":
                assert rate == pytest.approx(0.1, abs=0.02)


def test_the_index_that_knows_the_models_beats_the_blind_schedules(result):
    """The Whittle index ranks by each system's own cost of age, so the five disturbed
    systems (and, after the change, the ten noisier ones) get more slots: its error is far
    below round-robin's and max-age's in both phases (margins of many standard errors)."""
    summary = result.summary()
    for phase in summary["phases"]:
        error = phase["mean_squared_error"]
        whittle_high = error["whittle"]["ci95"][1]
        for other in ("round-robin", "max-age", "aloha"):
            assert whittle_high < error[other]["ci95"][0], (phase["start"], other)
    assert np.all(np.isfinite(result.mean))
