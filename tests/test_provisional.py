"""Provisional models at an alarm: the estimators of a detecting policy react at once, with
the covariance rescaled by the alarm's own evidence, and the window's outcome replaces it."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import detect_along

import commsched as cs
from commsched.detection import DetectionRun, DetectionSettings
from commsched.detection.trajectory import state_trajectory
from commsched.errors import ConfigError
from commsched.experiments.registry import get_experiment
from commsched.policies.detected import detected
from commsched.seeding import make_rng


def _jump_fleet(systems: int = 400, factor: float = 100.0) -> cs.LinearFleet:
    """Alike two-state systems whose noise variance grows ``factor`` times at step 30."""
    return cs.LinearFleet(0.9 * np.eye(2), covariance=0.01, systems=systems,
                          changes=[cs.Change(step=30, systems=list(range(systems)),
                                             variance=0.01 * factor)])


def _run(fleet, settings, steps, seed=5):
    policy = detected(cs.Predictive(slots=2, delta=0.0))
    run = DetectionRun(fleet, settings, [policy], runs=2, steps=steps)
    return detect_along(run, fleet, 2, steps, make_rng(seed))


def test_the_provisional_scale_is_the_alarm_steps_statistic_over_its_dimensions():
    # A 100-fold variance: most sensors alarm at the change's first step. Where that step's
    # scale s / n is at least shift^2 = 4 (s the normalised squared residual of the model in
    # force; s / 100 is chi-square with n = 2 degrees of freedom, so nearly everywhere) the
    # estimators take the model with its covariance times s / n, and hold it while the
    # window collects; the others keep their model. The detectors keep their model.
    fleet = _jump_fleet()
    policy = detected(cs.Predictive(slots=2, delta=0.0))
    run = DetectionRun(fleet, DetectionSettings(window=20), [policy], runs=2, steps=31)
    for k, (_, w, following) in enumerate(state_trajectory(fleet, 2, 31, make_rng(5))):
        run.start_step(k)
        run.detect(k, w, following)
        run.finish_step(k)
    rows, cols, step = run.log.alarms[-1]
    assert step == 31 and rows.size >= 0.85 * 800
    assert np.all(run.det_id[rows, cols] == -1)
    scale = np.sum(w[rows, cols] ** 2, axis=1) / 0.01 / 2
    strong = scale >= 4.0
    assert strong.sum() >= 0.95 * rows.size
    ids = run.announcements._pending_id[0, rows, cols]
    assert np.all(ids[strong] >= 0) and np.all(ids[~strong] == -1)
    covariance = run.pool.covariance[ids[strong]]
    np.testing.assert_allclose(covariance[:, 0, 0] / 0.01, scale[strong], rtol=1e-12)
    np.testing.assert_allclose(covariance[:, 1, 1] / 0.01, scale[strong], rtol=1e-12)
    assert covariance[:, 0, 1].max() == 0.0
    assert 95 < scale[strong].mean() < 125


@pytest.mark.parametrize(("n", "share"), [(2, 0.4), (4, 0.25)])
def test_weak_evidence_and_downward_alarms_wait_for_their_window(n, share):
    # No change, the default false-alarm rate: about half of the false alarms are upward,
    # and fewer of them reach shift^2 (measured: 31% with n = 2, 18% with n = 4).
    fleet = cs.LinearFleet(0.9 * np.eye(n), covariance=0.01, systems=500)
    run = _run(fleet, DetectionSettings(), steps=400, seed=1)
    alarms = sum(r.size for r, _, _ in run.log.alarms)
    # The pool holds the provisional models (the windows of a model that holds are
    # dismissed, but for about test_level of them).
    assert alarms > 250 and run.pool.size < share * alarms


def test_a_dismissed_alarm_restores_the_model_in_force():
    # No change, many false alarms: every window is dismissed or rescaled, and each
    # estimator ends with its sensor's model (or waits for it).
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=0.01, systems=50)
    run = _run(fleet, DetectionSettings(window=15, false_alarm_rate=2e-2), steps=400)
    assert sum(r.size for r, _, _ in run.log.alarms) > 100
    quiet = run.window_slot < 0
    ann = run.announcements
    waiting = ann.pending[0] != 0
    held = np.where(waiting, ann._pending_id[0], ann.est_id[0])
    np.testing.assert_array_equal(held[quiet], run.det_id[quiet])
    assert not run._provisional[quiet].any()


def test_a_detecting_scheduler_reacts_at_the_alarm():
    # The Whittle index of alike systems, one of which becomes 30 times noisier at step 40:
    # with provisional models the detecting scheduler recomputes its index at the alarm and
    # gives the noisier system most slots before its 10-step window has completed; without
    # them it keeps its 3 slots of 10 until then.
    fleet = cs.LinearFleet(0.95 * np.eye(2), covariance=0.01, systems=10,
                           changes=[cs.Change(step=40, systems=[9], variance=0.3)])
    known = cs.make_policy("whittle", slots_periodic=3, slots_predictive=2, delta=0.0)
    shares = {}
    for provisional in (True, False):
        result = cs.simulate(fleet, [known, detected(known)], runs=8, steps=80, seed=3,
                             detection=DetectionSettings(window=10, provisional=provisional),
                             traces=True)
        system9 = result.transmit[:, :, :, 9]
        shares[provisional] = system9[1, :, 40:50].mean()
        assert system9[1, :, 60:].mean() == 1.0
    assert shares[True] >= 0.6 and shares[False] <= 0.4


def test_the_adaptive_policy_switches_at_the_alarm_with_the_default_window():
    # paper-synthetic, whose detection has the default 50-step window: one system of twenty
    # becomes 50 times noisier at step 100, fifteen 20 times at step 200. The oracle
    # switches at the changes; the detecting adaptive policy follows within its detection
    # delay (two or three steps) with provisional models, and 50 steps later without them
    # (the scenario's seed: it draws the shared A too).
    base = get_experiment("paper-synthetic")
    assert base.detection.window == 50 and base.detection.refine_window == 0
    ratios = {}
    for provisional in (True, False):
        result = cs.run(base.replace({"detection.provisional": provisional}), runs=40,
                        seed=1)
        mine = result.mean[result.index("adaptive-detected")]
        oracle = result.mean[result.index("adaptive-simulation")]
        ratios[provisional] = [mine[a:b].mean() / oracle[a:b].mean()
                               for a, b in ((103, 200), (204, 300))]
    assert max(ratios[True]) < 1.06
    assert ratios[False][0] > 1.15


@pytest.mark.parametrize("value", [1, "yes"])
def test_provisional_must_be_a_boolean(value):
    with pytest.raises(ConfigError, match=r"detection\.provisional: expected true or false"):
        DetectionSettings(provisional=value)


def test_in_swarm_gust_the_detecting_adaptive_policy_is_within_a_tenth_of_the_oracle():
    # The numbers of the swarm-gust figure (kept true by test_figures): over each gust,
    # detection delay included, the detecting adaptive policy's error is within 10% of the
    # oracle's (which knows the changes, and gusts are none) and of the better of the two
    # schemes in that gust.
    import json
    from pathlib import Path
    numbers = json.loads((Path(__file__).resolve().parents[1] / "docs" / "images"
                          / "numbers.json").read_text())["swarm-gust"]
    for gust in numbers["gusts"]:
        error = {name: entry["during"] for name, entry in gust["policies"].items()}
        best = min(error["round-robin"], error["predictive"])
        assert error["adaptive-detected"] <= 1.1 * error["adaptive-simulation"], gust["step"]
        assert error["adaptive-detected"] <= 1.1 * best, gust["step"]
