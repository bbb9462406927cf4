"""Change detection with measuring sensors: the CUSUM on the filters' normalised
innovations (docs/semantics.md, Sec. 10.7).

Kinds of test here: closed forms (the statistic is ``nu' S^-1 nu``; its whitening a
lower-triangular factor of the pseudo-inverse), Monte-Carlo against closed forms (the
statistic's mean ``p``, the false-alarm rate, the rescaled covariance after a noise change),
sensing that reduces to full-state sensing (``C = I``, ``R -> 0``), both engines bit for
bit, the adaptive policy without the oracle, a scenario file through the CLI, and error
paths that name their field.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from conftest import (
    K_SIGMA,
    assert_detecting_engines_agree,
    detect_along,
    needs_numba,
    small_scenario,
)

import commsched as cs
from commsched.cli import main
from commsched.detection import (
    DetectionRun,
    DetectionSettings,
    cusum_design,
    detected,
    run_detectors,
    state_trajectory,
)
from commsched.detection.innovations import filter_whitening, truncated_model
from commsched.errors import ConfigError
from commsched.seeding import make_rng

#: A 2-state system measured in its first component (p = 1 < n = 2).
A_MEASURED = np.array([[0.95, 0.2], [-0.2, 0.9]])
C_FIRST = [[1.0, 0.0]]


def _measured_fleet(systems: int = 50, **kwargs) -> cs.LinearFleet:
    return cs.LinearFleet(A_MEASURED, covariance=0.01, systems=systems, C=C_FIRST, R=0.01,
                          **kwargs)


def _poisson_tolerance(expected: float) -> float:
    return K_SIGMA * math.sqrt(expected)


# -- the statistic ---------------------------------------------------------------------------

def test_the_statistic_is_the_filters_normalised_innovation():
    """``||T K nu||^2 = nu' S^-1 nu`` for the filter's gain and innovation covariance, with
    ``T`` lower triangular and ``T' T = (K S K')^+`` (three states, two outputs)."""
    A = np.array([[0.9, 0.2, 0.0], [0.0, 0.8, 0.3], [0.1, 0.0, 0.7]])
    C = [[1.0, 0.0, 0.0], [0.0, 0.5, 1.0]]
    fleet = cs.LinearFleet(A, covariance=0.02, systems=1, C=C, R=[[0.01, 0.002],
                                                                   [0.002, 0.03]])
    sensors = fleet.sensor_filter(0)
    K, S = sensors.gain, sensors.innovation
    T = filter_whitening(K, S)
    assert np.array_equal(T, np.tril(T))
    Q = K @ S @ np.swapaxes(K, -1, -2)
    np.testing.assert_allclose(np.swapaxes(T, -1, -2) @ T, np.linalg.pinv(Q[0])[None],
                               rtol=1e-8, atol=1e-8 * np.abs(np.linalg.pinv(Q[0])).max())
    nu = np.random.default_rng(0).normal(size=(100, 2))
    whitened = np.einsum("ij,kj->ki", T[0], nu @ K[0].T)
    np.testing.assert_allclose((whitened ** 2).sum(axis=1),
                               np.einsum("ki,ij,kj->k", nu, np.linalg.inv(S[0]), nu),
                               rtol=1e-10)
    run = DetectionRun(fleet, DetectionSettings(), [], runs=1, steps=10)
    assert run.rank == 2 and run.design.state_dim == 2


def test_the_statistics_mean_under_the_model_is_the_number_of_outputs():
    """Monte-Carlo mean (and variance) of ``s`` on the simulated estimates against ``p``
    (and ``2 p``) of the chi-square, K_SIGMA standard errors (the innovations are white, so
    the samples are independent)."""
    A = np.array([[0.9, 0.2, 0.0], [0.0, 0.8, 0.3], [0.1, 0.0, 0.7]])
    fleet = cs.LinearFleet(A, covariance=0.02, systems=40,
                           C=[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], R=0.01)
    run = DetectionRun(fleet, DetectionSettings(), [], runs=1, steps=10)
    p = 2
    s = []
    for x, _, following in state_trajectory(fleet, 20, 250,
                                            make_rng(np.random.SeedSequence(5))):
        # The residual of the sensor's model on its filter's estimates.
        r = following - np.einsum("ij,rnj->rni", A, x)
        z = np.einsum("nij,rnj->rni", run.whitening0, r)
        s.append((z ** 2).sum(axis=-1))
    s = np.concatenate(s).ravel()
    assert abs(s.mean() - p) < K_SIGMA * math.sqrt(2 * p / s.size)
    # var(s) = 2p; the variance of the sample variance of chi-square(p) is
    # (mu4 - sigma^4) / count with mu4 = 12 p (p + 4).
    assert abs(s.var() - 2 * p) < K_SIGMA * math.sqrt((12 * p * (p + 4) - 4 * p * p) / s.size)


def test_a_refitted_residual_covariance_keeps_the_filters_rank():
    rng = np.random.default_rng(1)
    k = rng.normal(size=(5, 3, 1))
    noisy = k @ np.swapaxes(k, -1, -2) + 1e-6 * np.eye(3)
    covariance, T, positive = truncated_model(noisy, 1)
    assert positive.all()
    assert np.array_equal(T, np.tril(T))
    np.testing.assert_allclose(np.linalg.matrix_rank(covariance, tol=1e-9), 1)
    np.testing.assert_allclose(np.swapaxes(T, -1, -2) @ T, np.linalg.pinv(covariance,
                                                                             rcond=1e-9),
                               rtol=1e-6, atol=1e-6)


# -- detection -------------------------------------------------------------------------------

@pytest.mark.parametrize("rate", [1e-3, 1e-2])
def test_false_alarm_rate_of_measuring_sensors_matches_the_configured_one(rate):
    """No change: alarms of sensors on the model of step 0 per tested system-step equal the
    configured rate within Poisson tolerance (K_SIGMA) plus 3% for the two-sided
    approximation; the chi-square design has one degree of freedom."""
    stats = run_detectors(_measured_fleet(),
                          [DetectionSettings(false_alarm_rate=rate, window=50)],
                          runs=40, steps=500, seed=11)[0]
    assert stats["calibration"]["degrees_of_freedom"] == 1
    assert stats["calibration"]["threshold_up"] == cusum_design(1, 2.0, rate).threshold_up
    assert stats["false_alarms"] == stats["alarms"]
    expected = rate * stats["tested_system_steps_initial_model"]
    assert abs(stats["false_alarms_initial_model"] - expected) < \
        _poisson_tolerance(expected) + 0.03 * expected
    windows = stats["windows"]
    closed = windows["dismissed"] + windows["rescaled"] + windows["refitted"]
    assert windows["dismissed"] > 0.95 * closed


def test_calibration_by_simulation_finds_the_chi_square_thresholds_of_p_dimensions():
    settings = DetectionSettings(false_alarm_rate=1e-2, calibration="simulation")
    run = DetectionRun(_measured_fleet(20), settings, [], runs=1, steps=10)
    chi = cusum_design(1, 2.0, 1e-2)
    assert run.design.state_dim == 1
    assert run.design.threshold_up == pytest.approx(chi.threshold_up, rel=0.1)
    assert run.design.threshold_low == pytest.approx(chi.threshold_low, rel=0.1)
    assert run.calibration_report["mean_normalised_squared_residual"] == \
        pytest.approx(1.0, abs=0.02)


def test_a_fourfold_noise_covariance_is_detected_fast_and_rescaled():
    """Half the systems' noise covariance times 4 at step 200: every changed sensor alarms,
    within a few steps on average, and its windows rescale the model by the mean of the
    statistic under the new filter, ``tr(Q_0^+ Q_new) / p`` (closed form, Monte-Carlo over
    the re-identified models)."""
    changed = list(range(25))
    fleet = _measured_fleet(changes=[cs.Change(step=200, systems=changed, variance=0.04)])
    settings = DetectionSettings(false_alarm_rate=1e-3, window=50)
    run = DetectionRun(fleet, settings, [], runs=20, steps=400)
    detect_along(run, fleet, 20, 400, make_rng(np.random.SeedSequence(11)))
    stats = cs.detection.detection_statistics(run, cs.detection.declared_changes(fleet))
    change = stats["changes"][0]
    assert change["detected_fraction"] == 1.0
    assert change["delay"]["mean"] < 15
    assert stats["windows"]["rescaled"] >= 20 * 25 * 0.9
    # Rescaled models of the changed systems after the change.
    ids = run.det_id[:, changed]
    assert (ids >= 0).all()
    scales = run.pool.covariance[ids.ravel()][:, 0, 0] / run.bank.covariance0[0, 0, 0]
    Q_new = fleet.parameters(200).covariance[0]
    expected = float(np.trace(np.linalg.pinv(run.bank.covariance0[0]) @ Q_new))
    # Each scale is the mean of L = 50 samples of a multiple of chi-square(1).
    assert abs(scales.mean() - expected) < K_SIGMA * expected * math.sqrt(2 / 50 / scales.size) \
        + 0.05 * expected                       # windows that open after a false alarm


def test_a_change_of_A_is_refitted_with_a_covariance_of_the_filters_rank():
    A_new = np.array([[0.6, 0.5], [-0.4, 0.8]])
    fleet = _measured_fleet(20, changes=[cs.Change(step=100, systems=list(range(10)),
                                                   A=A_new)])
    settings = DetectionSettings(false_alarm_rate=1e-3, window=100)
    run = DetectionRun(fleet, settings, [], runs=10, steps=400)
    detect_along(run, fleet, 10, 400, make_rng(np.random.SeedSequence(2)))
    ids = run.det_id[:, :10].ravel()
    refitted = ids[ids >= 0]
    assert refitted.size >= 80
    A_fit = run.pool.A[refitted]
    assert np.abs(A_fit.mean(axis=0) - A_new).max() < 0.05
    covariance = run.pool.covariance[refitted]
    assert (np.linalg.matrix_rank(covariance, tol=1e-12 * np.abs(covariance).max()) == 1).all()
    assert np.isfinite(run.pool.whitening[refitted]).all()


def test_full_measurements_without_noise_give_the_full_state_detection():
    """``C = I``, ``R -> 0``: the detectors' alarms, delays and windows are those of sensors
    that see their state (the same draws; the filter is the identity up to ``R``)."""
    changes = [cs.Change(step=150, systems=[0, 1, 2], variance=0.05)]
    plain = cs.LinearFleet(A_MEASURED, covariance=0.01, systems=20, changes=changes)
    measured = cs.LinearFleet(A_MEASURED, covariance=0.01, systems=20, changes=changes,
                              C=np.eye(2), R=1e-12)
    settings = [DetectionSettings(false_alarm_rate=1e-2, window=20)]
    full = run_detectors(plain, settings, runs=20, steps=300, seed=3)[0]
    filtered = run_detectors(measured, settings, runs=20, steps=300, seed=3)[0]
    assert filtered["calibration"]["degrees_of_freedom"] == 2
    assert filtered["alarms"] == full["alarms"]
    assert filtered["windows"] == full["windows"]
    assert filtered["changes"][0]["delay"]["mean"] == pytest.approx(
        full["changes"][0]["delay"]["mean"], rel=1e-9)


def test_the_adaptive_policy_re_identifies_with_measuring_sensors():
    fleet = _measured_fleet(10, changes=[cs.Change(step=60, systems=[9], variance=0.04)])
    policy = cs.Adaptive(3, 2, 0.05, changes="detected", runs=4, horizon=40)
    result = cs.simulate(fleet, [cs.RoundRobin(3, 0.05), policy], runs=10, steps=140, seed=3,
                         detection=DetectionSettings(window=10, false_alarm_rate=1e-3))
    block = result.detection["adaptive-detected"]
    assert block["changes"][0]["detected_fraction"] >= 0.9
    assert block["reidentifications"] >= 9
    assert result.policy_details[1]["reevaluations"] >= 9
    assert block["announcements"]["models"] >= 9
    # The cost adds the filters' error, as without detection.
    floor = float(fleet.parameters(0).filter_error[0])
    assert result.mean.min() >= floor * (1 - 1e-12)


@needs_numba
@pytest.mark.parametrize("case", ["shared", "per-system, lossy", "zero reset"])
def test_numpy_and_compiled_engines_agree_with_measuring_sensors(case):
    A_fast = np.array([[0.5, 0.8], [-0.3, 0.9]])
    changes = [cs.Change(step=40, systems=[2, 4], A=A_fast),
               cs.Change(step=80, systems=[7, 9], variance=0.3)]
    extra = {}
    if case == "per-system, lossy":
        As = np.random.default_rng(3).uniform(-0.6, 0.6, (12, 2, 2))
        plant = cs.LinearFleet(As, covariance=np.linspace(0.01, 0.05, 12), changes=changes,
                               C=[[1.0, 0.0]], R=np.linspace(0.01, 0.02, 12))
        extra["channel"] = cs.Bernoulli(0.2)
    else:
        plant = cs.LinearFleet(A_MEASURED, covariance=0.01, systems=12, changes=changes,
                               C=C_FIRST, R=0.01)
        # A channel that loses nothing: every message arrives, and the three cases share
        # one kernel configuration (the lossy one).
        extra["channel"] = cs.Bernoulli(0.0)
    if case == "zero reset":
        extra["reset"] = "zero"
    policies = [cs.RoundRobin(3, 0.01), detected(cs.RoundRobin(3, 0.01)),
                detected(cs.Predictive(2, 0.01))]
    settings = DetectionSettings(window=10, refine_window=30, false_alarm_rate=1e-2)
    assert_detecting_engines_agree(plant, policies, settings, runs=20, steps=120, seed=4,
                                   **extra)


# -- configuration and the command line ------------------------------------------------------

SCENARIO = small_scenario(
    name="detect-measured", steps=120, runs=10, delta=0.05,
    dynamics={"kind": "matrices", "A": A_MEASURED.tolist()}, noise={"variance": 0.01},
    changes=[{"step": 50, "systems": [5], "variance": 0.04}],
    policies=("round-robin", {"kind": "predictive", "changes": "detected"}),
    after={"sensing": {"C": C_FIRST, "R": 0.01},
           "detection": {"false_alarm_rate": 0.002, "window": 10}})


def test_a_scenario_with_sensing_and_detected_changes_runs_and_reports_detections(tmp_path):
    path = tmp_path / "scenario.toml"
    path.write_text(SCENARIO)
    out = tmp_path / "out"
    assert main(["run", "--config", str(path), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    block = summary["detection"]["predictive-detected"]
    assert block["calibration"]["degrees_of_freedom"] == 1
    change = block["changes"][0]
    assert change["step"] == 50 and change["systems"] == [5]
    assert change["detected_fraction"] >= 0.9
    assert block["reidentifications"] >= 9
    assert summary["config"]["sensing"]["C"] == C_FIRST


@pytest.mark.parametrize("edit, pattern", [
    (('R = 0.01\n', 'R = 0.01\nfiltering = "estimator"\n'),
     r"policy\.changes: change detection with measuring sensors tests the sensors' "
     r"filters' innovations and needs filtering = 'sensor'"),
])
def test_bad_measuring_detection_exits_2_naming_the_field(tmp_path, capsys, edit, pattern):
    path = tmp_path / "bad.toml"
    assert edit[0] in SCENARIO
    path.write_text(SCENARIO.replace(*edit, 1))
    out = tmp_path / "out"
    assert main(["run", "--config", str(path), "--out", str(out), "--quiet"]) == 2
    assert re.search(pattern, capsys.readouterr().err)
    assert not out.exists()


def test_dependent_outputs_are_refused_naming_sensing_C(tmp_path, capsys):
    text = small_scenario(
        name="detect-dependent", steps=60, runs=2, state_dim=3,
        dynamics={"kind": "matrices", "A": (0.8 * np.eye(3)).tolist()},
        noise={"variance": 0.01}, changes=[],
        policies=({"kind": "round-robin", "changes": "detected"},),
        after={"sensing": {"C": [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], "R": 0.01}})
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    assert main(["run", "--config", str(path), "--out", str(out), "--quiet"]) == 2
    assert re.search(r"sensing\.C: change detection with measuring sensors needs a filter's "
                     r"gain of full rank 2", capsys.readouterr().err)
    assert not out.exists()
    with pytest.raises(ConfigError, match=r"^sensing\.C: "):
        DetectionRun(cs.LinearFleet(0.8 * np.eye(3), covariance=0.01, systems=2,
                                    C=[[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], R=0.01),
                     DetectionSettings(), [], runs=1, steps=10)
