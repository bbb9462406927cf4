"""Change detection at the sensors and re-identification (docs/semantics.md, Sec. 8).

Kinds of test here: the CUSUM's run length against a Monte-Carlo count; the measured
false-alarm rate against the configured one without changes (two settings, k-sigma);
re-identification of a known A from a window against its least-squares standard error;
a window too short postponed with a warning; the estimator of a stale model against a
direct simulation of x and xhat; numpy and compiled engines bit for bit; the adaptive
policy without the oracle; configuration, summary, console, figure and detect-curve.
"""

from __future__ import annotations

import io
import json
import math
import warnings
from pathlib import Path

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
    cusum_run_length,
    detected,
    run_detectors,
    select_models,
    state_trajectory,
)
from commsched.errors import ConfigError, DetectionWarning
from commsched.identification import fit_sums, fit_windows, window_sums
from commsched.seeding import as_seed_sequence, child_seeds, make_rng

A_SLOW = np.array([[0.9, 0.2], [0.0, 0.7]])
A_FAST = np.array([[0.5, 0.8], [-0.3, 0.9]])


def _poisson_tolerance(expected: float) -> float:
    return K_SIGMA * math.sqrt(expected)


# -- calibration ----------------------------------------------------------------------------

def test_cusum_run_length_matches_a_monte_carlo_count():
    """The Markov-chain run length of each side against the mean of simulated run lengths."""
    design = cusum_design(4, 2.0, 1e-2)
    rng = np.random.default_rng(0)
    for side, reference, threshold in (("upper", design.reference_up, design.threshold_up),
                                       ("lower", design.reference_low, design.threshold_low)):
        expected = cusum_run_length(threshold, reference, 4, side=side)
        assert expected == pytest.approx(200.0, rel=1e-3)       # 2 / rate, per side
        s = rng.chisquare(4, (4000, 2000))
        increments = s - reference if side == "upper" else reference - s
        g = np.zeros(4000)
        first = np.full(4000, -1)
        for t in range(2000):
            g = np.maximum(0.0, g + increments[:, t])
            hit = (g > threshold) & (first < 0)
            first[hit] = t + 1
        lengths = first[first > 0]
        assert lengths.size > 3900
        se = lengths.std() / math.sqrt(lengths.size)
        assert abs(lengths.mean() - expected) < K_SIGMA * se + 0.01 * expected


@pytest.mark.parametrize("rate", [1e-3, 1e-2])
def test_false_alarm_rate_without_changes_matches_the_configured_one(rate):
    """No change in the dynamics: the alarms of sensors on the model of step 0 (the exact
    model here), per tested system-step, equal the configured rate within Monte-Carlo
    tolerance (Poisson, K_SIGMA) plus 3% for the two-sided approximation. Over all
    sensors the rate is a little higher: the few models re-identified after a false
    alarm are estimates (docs/semantics.md, 8.2)."""
    fleet = cs.LinearFleet(np.array([[0.8, 0.3, 0.0, 0.0], [0.0, 0.7, 0.2, 0.0],
                                     [0.0, 0.0, 0.6, 0.1], [0.1, 0.0, 0.0, 0.5]]),
                           covariance=0.02, systems=50)
    stats = run_detectors(fleet, [DetectionSettings(false_alarm_rate=rate, window=50)],
                          runs=40, steps=500, seed=11)[0]
    assert stats["false_alarms"] == stats["alarms"]               # nothing changed
    expected = rate * stats["tested_system_steps_initial_model"]
    assert abs(stats["false_alarms_initial_model"] - expected) < \
        _poisson_tolerance(expected) + 0.03 * expected
    measured = stats["false_alarms_per_1000_system_steps_initial_model"]["mean"]
    assert measured == pytest.approx(1000 * rate, rel=0.1)
    overall = stats["false_alarms_per_1000_system_steps"]["mean"]
    assert 1000 * rate * 0.9 < overall < 1000 * rate * 1.2
    windows = stats["windows"]
    closed = windows["dismissed"] + windows["rescaled"] + windows["refitted"]
    assert windows["dismissed"] > 0.9 * closed


def test_calibration_by_simulation_agrees_with_the_chi_square_for_white_residuals():
    fleet = cs.LinearFleet(0.7 * np.eye(3), covariance=0.05, systems=20)
    settings = DetectionSettings(false_alarm_rate=1e-2, calibration="simulation")
    run = DetectionRun(fleet, settings, [], runs=1, steps=10)
    chi = cusum_design(3, 2.0, 1e-2)
    assert run.design.threshold_up == pytest.approx(chi.threshold_up, rel=0.1)
    assert run.design.threshold_low == pytest.approx(chi.threshold_low, rel=0.1)
    assert run.calibration_report["runs"] * run.calibration_report["steps"] > 0


# -- re-identification --------------------------------------------------------------------

def test_window_fit_recovers_a_known_A_within_its_standard_error():
    """Least squares on one window of 400 steps: every entry of A within K_SIGMA of its
    standard error sqrt(Sigma_jj [(X'X)^-1]_mm); the sums give the same fit."""
    rng = np.random.default_rng(5)
    A = np.array([[0.9, 0.2, 0.0, 0.0], [0.0, 0.7, 0.1, 0.0], [0.0, 0.0, 0.5, 0.3],
                  [0.1, 0.0, 0.0, 0.8]])
    sigma = 0.1
    x = np.zeros((1, 401, 4))
    for k in range(400):
        x[0, k + 1] = A @ x[0, k] + sigma * rng.standard_normal(4)
    fit = fit_windows(x)
    assert fit.well_posed[0]
    X = x[0, :-1]
    se = sigma * np.sqrt(np.diag(np.linalg.inv(X.T @ X)))        # per column m
    assert np.all(np.abs(fit.A[0] - A) < K_SIGMA * se[None, :])
    same = fit_sums(window_sums(x), 400, 4)
    np.testing.assert_allclose(same.A, fit.A, rtol=0, atol=1e-10)
    np.testing.assert_allclose(same.residual_covariance, fit.residual_covariance,
                               rtol=1e-10)


def test_a_change_of_A_is_detected_and_refitted_close_to_the_new_A():
    fleet = cs.LinearFleet(A_SLOW, covariance=0.01, systems=8,
                           changes=[cs.Change(step=60, systems=[2, 5], A=A_FAST)])
    settings = DetectionSettings(window=40, refine_window=200, false_alarm_rate=1e-4)
    run = DetectionRun(fleet, settings, [], runs=6, steps=400)
    noise = child_seeds(as_seed_sequence(3), 3)[0]
    detect_along(run, fleet, 6, 400, make_rng(noise))
    ids = run.det_id[:, [2, 5]]
    assert np.all(ids >= 0)
    # The refined fit from 200 steps: its A within 0.15 of the new A, entry by entry
    # (its standard error is about 0.03 for these data).
    assert np.abs(run.pool.A[ids] - A_FAST).max() < 0.15
    untouched = run.det_id[:, [0, 1, 3, 4, 6, 7]]
    assert np.mean(untouched < 0) > 0.9


def test_a_window_too_short_for_a_fit_is_postponed_with_a_warning():
    """window = 3 < 2 n = 8: the fit waits (3 -> 6 -> 9 steps) and warns, once."""
    fleet = cs.LinearFleet(0.8 * np.eye(4), covariance=0.01, systems=4,
                           changes=[cs.Change(step=30, systems=[1], variance=0.5)])
    with pytest.warns(DetectionWarning, match=r"postponed.*too short.*at least 8 steps"):
        stats = run_detectors(fleet, [DetectionSettings(window=3)], runs=3, steps=80,
                              seed=2)[0]
    assert stats["windows"]["postponed"] > 0
    assert stats["reidentifications"] >= 3
    assert stats["changes"][0]["detected_fraction"] == 1.0


def test_select_models_dismisses_rescales_and_refits():
    rng = np.random.default_rng(9)
    M, L, n = 3, 200, 2
    x = np.zeros((M, L + 1, n))
    scales = [0.1, 0.3, 0.1]
    for k in range(L):
        x[0, k + 1] = A_SLOW @ x[0, k] + scales[0] * rng.standard_normal(n)
        x[1, k + 1] = A_SLOW @ x[1, k] + scales[1] * rng.standard_normal(n)
        x[2, k + 1] = A_FAST @ x[2, k] + scales[2] * rng.standard_normal(n)
    A = np.tile(A_SLOW, (M, 1, 1))
    covariance = np.tile(0.01 * np.eye(n), (M, 1, 1))
    outcome = select_models(window_sums(x), L, A, covariance, np.zeros((M, n)),
                            np.tile(10.0 * np.eye(n), (M, 1, 1)), 0.01)
    assert outcome.kind.tolist() == [0, 1, 2]       # dismissed, rescaled, refitted
    assert outcome.covariance[1, 0, 0] == pytest.approx(0.09, rel=0.2)
    assert outcome.numbers.tolist() == [0, 1, n * n + n * (n + 1) // 2 + n]


# -- the estimators of detecting policies ----------------------------------------------------

@pytest.mark.parametrize("reset", ["noise", "zero"])
def test_a_stale_model_propagates_as_a_direct_simulation_of_x_and_xhat(reset):
    """No re-identification within the horizon: the estimator keeps A_SLOW after the
    change; its error equals x - xhat of a direct simulation (docs/semantics.md, 8.4)."""
    fleet = cs.LinearFleet(A_SLOW, covariance=0.01, systems=6,
                           changes=[cs.Change(step=30, systems=[2, 4], A=A_FAST)])
    settings = DetectionSettings(window=999, false_alarm_rate=1e-7)
    result = cs.simulate(fleet, [detected(cs.RoundRobin(2, 0.0))], runs=3, steps=60, seed=5,
                         traces=True, detection=settings, reset=reset)
    noise = child_seeds(as_seed_sequence(5), 3)[0]
    estimate = np.zeros((3, 6, 2))
    errors = []
    for k, (x, _, following) in enumerate(state_trajectory(fleet, 3, 60, make_rng(noise))):
        errors.append(((x - estimate) ** 2).sum(-1))
        sent = result.transmit[0, :, k]
        if reset == "noise":
            estimate = np.einsum("ij,rnj->rni", A_SLOW, np.where(sent[..., None], x,
                                                                  estimate))
        else:
            estimate = np.where(sent[..., None], following,
                                np.einsum("ij,rnj->rni", A_SLOW, estimate))
    np.testing.assert_allclose(result.squared_error[0], np.stack(errors, axis=1),
                               rtol=1e-12, atol=1e-15)


def test_announcements_take_messages_in_place_of_states():
    fleet = cs.LinearFleet(A_SLOW, covariance=0.01, systems=6,
                           changes=[cs.Change(step=40, systems=[1, 3], variance=0.4)])
    policy = detected(cs.Predictive(2, 0.0))
    result = cs.simulate(fleet, [policy], runs=20, steps=150, seed=1,
                         detection=DetectionSettings(window=10, announcement=3))
    block = result.detection[policy.name]
    announced = block["announcements"]
    assert announced["models"] >= 40                       # both systems, in every run
    assert announced["messages"] == 3 * announced["models"]
    assert announced["on_state_messages"] == 0
    free = cs.simulate(fleet, [policy], runs=20, steps=150, seed=1,
                       detection=DetectionSettings(window=10, announcement=0))
    assert free.detection[policy.name]["announcements"]["messages"] == 0
    # The sensors' part does not depend on what announcing costs.
    assert free.detection[policy.name]["changes"] == block["changes"]


def _doubled(A: np.ndarray) -> np.ndarray:
    """The 4 x 4 block-diagonal matrix of two copies of the 2 x 2 ``A``."""
    return np.kron(np.eye(2), A)


@needs_numba
@pytest.mark.parametrize("case", ["shared", "per-system, lossy", "zero reset", "blocks"])
def test_numpy_and_compiled_engines_agree_bit_for_bit_with_detection(case):
    if case == "blocks":
        plant = cs.LinearFleet(0.8 * np.eye(4), covariance=0.01, systems=5000,
                               changes=[cs.Change(step=15, systems=list(range(50)),
                                                  variance=0.3)])
        runs, steps = 2, 30
    elif case == "per-system, lossy":
        As = np.random.default_rng(3).uniform(-0.6, 0.6, (12, 2, 2))
        plant = cs.LinearFleet(As, covariance=np.linspace(0.01, 0.05, 12), mean=0.01,
                               changes=[cs.Change(step=50, systems=[1, 5], A=A_FAST)])
        runs, steps = 20, 120
    else:
        # n = 4 (the kernels of the paper's experiment, without contention).
        plant = cs.LinearFleet(_doubled(A_SLOW), covariance=0.01, systems=12,
                               changes=[cs.Change(step=40, systems=[2, 4], A=_doubled(A_FAST)),
                                        cs.Change(step=80, systems=[7, 9], variance=0.3)])
        runs, steps = 20, 120
    extra = {"channel": cs.Bernoulli(0.2)} if "lossy" in case else {}
    if case == "zero reset":
        extra["reset"] = "zero"
    N = plant.systems
    # The adaptive policy moves each run to its candidate's plan row between steps.
    # Contention with detection in the lossy case only: the others then share their kernel
    # configurations with other tests (the resource estimate's, the paper's experiment).
    aloha = [] if "lossy" not in case else [detected(cs.make_policy(
        "aloha", slots_periodic=N // 4, slots_predictive=1, delta=0.01))]
    policies = [cs.RoundRobin(N // 4, 0.01), detected(cs.RoundRobin(N // 4, 0.01)),
                detected(cs.Predictive(N // 6, 0.01)), *aloha,
                cs.Adaptive(N // 4, N // 8, 0.01, changes="detected", runs=2, horizon=20)]
    settings = DetectionSettings(window=10, refine_window=30, false_alarm_rate=1e-2)
    compiled = assert_detecting_engines_agree(plant, policies, settings, runs=runs,
                                              steps=steps, seed=4, **extra)
    adaptive = compiled.policy_details[-1]
    assert adaptive["switches"] > 0 and adaptive["predictive_share"]["first_step"] == 0.0


def test_detection_does_not_change_the_policies_that_know_the_changes():
    fleet = cs.LinearFleet(A_SLOW, covariance=0.01, systems=10,
                           changes=[cs.Change(step=50, systems=[9], variance=0.5)])
    known = [cs.RoundRobin(3, 0.05), cs.Predictive(2, 0.05)]
    alone = cs.simulate(fleet, known, runs=30, steps=120, seed=2, backend="numpy")
    together = cs.simulate(fleet, [*known, detected(cs.RoundRobin(3, 0.05))], runs=30,
                           steps=120, seed=2, backend="numpy")
    np.testing.assert_array_equal(together.mean[:2], alone.mean)
    np.testing.assert_array_equal(together.transmissions[:2], alone.transmissions)


# -- the adaptive scheme without the oracle ---------------------------------------------------

def test_adaptive_with_detected_changes_decides_per_run_after_re_identification():
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=0.01, systems=10,
                           changes=[cs.Change(step=60, systems=[9], variance=2.0)])
    oracle = cs.Adaptive(3, 2, 0.05, criterion="simulation", runs=5, horizon=60)
    policy = cs.Adaptive(3, 2, 0.05, changes="detected", runs=5, horizon=60)
    assert policy.name == "adaptive-detected" and type(policy).__name__ == "DetectedAdaptive"
    assert cs.Adaptive(3, 2, 0.05, criterion="bound", changes="detected").name == \
        "adaptive-bound-detected"
    result = cs.simulate(fleet, [oracle, policy], runs=20, steps=160, seed=3,
                         detection=DetectionSettings(window=10))
    assert "re-identified" not in (result.engine_note or "")     # either engine runs it
    details = result.policy_details[1]
    share = np.array(details["predictive_share_per_step"])
    oracle_choices = {d["step"]: d["choice"] for d in result.policy_details[0]["decisions"]}
    assert oracle_choices[60] == "predictive"
    assert share[:60].max() == share[0]                  # nothing changes before the change
    assert share[-1] >= 0.9                               # switched once the model arrived
    assert details["reevaluations"] >= 20
    late = slice(100, 160)
    assert result.mean[1, late].mean() <= 1.1 * result.mean[0, late].mean()
    cs.check_policy(policy, cs.PolicyContext(plant=fleet, runs=3, steps=20))


def _variance_change_fleet() -> cs.LinearFleet:
    """Ten alike systems; the last one's noise variance triples at step 40."""
    return cs.LinearFleet(0.95 * np.eye(2), covariance=0.01, systems=10,
                          changes=[cs.Change(step=40, systems=[9], variance=3.0)])


def test_a_detecting_scheduler_recomputes_its_shape_from_the_announced_models_only():
    # A Whittle index computed from the model: the policy that knows the changes
    # recomputes it at step 40 and gives the noisier system 9 every step from then on; the
    # detecting one, without provisional models, keeps the index of alike systems until its
    # sensors have re-identified the model (a 10-step window after the alarm), then
    # recomputes it per run.
    fleet = _variance_change_fleet()
    known = cs.make_policy("whittle", slots_periodic=3, slots_predictive=2, delta=0.0)
    policy = detected(known)
    assert type(policy).__name__ == "DetectedShapes" and policy.name == "whittle-detected"
    result = cs.simulate(fleet, [known, policy], runs=8, steps=200, seed=3,
                         detection=DetectionSettings(window=10, provisional=False),
                         traces=True)
    assert "in Python between steps" in cs.simulate(fleet, [policy], runs=2,
                                                    steps=50).engine_note
    system9 = result.transmit[:, :, :, 9]
    assert system9[0, :, 40:50].mean() == 1.0
    assert system9[1, :, 40:50].mean() == pytest.approx(0.3, abs=0.1)   # 3 of 10 slots
    assert system9[:, :, 120:].mean() == 1.0
    details = result.policy_details[1]
    assert details["runs_recomputed"] == 8 and details["recomputed_shapes"] >= 8
    late = slice(120, 200)
    assert result.mean[1, late].mean() == pytest.approx(result.mean[0, late].mean(), rel=0.05)
    # Configured by changes = "detected" as well.
    made = cs.make_policy("whittle", slots_periodic=3, slots_predictive=2, delta=0.0,
                          changes="detected")
    assert type(made).__name__ == "DetectedShapes"
    cs.check_policy(made, cs.PolicyContext(plant=fleet, runs=3, steps=20))


def test_adaptive_with_detected_changes_chooses_among_any_candidates():
    # The first candidate wins the tie of alike systems; after the change each run's
    # Whittle index is recomputed from the models its sensors announced, and matches the
    # policy that knows the change.
    fleet = _variance_change_fleet()
    candidates = ["whittle", "max-age", "round-robin"]
    policy = cs.Adaptive(3, 2, 0.0, changes="detected", runs=5, horizon=60,
                         candidates=candidates)
    known = cs.make_policy("whittle", slots_periodic=3, slots_predictive=2, delta=0.0)
    result = cs.simulate(fleet, [policy, known], runs=8, steps=200, seed=3,
                         detection=DetectionSettings(window=10), traces=True)
    details = result.policy_details[0]
    assert details["candidates"] == candidates
    assert details["decisions"][0]["choice"] == "whittle"
    assert details["reevaluations"] >= 8
    assert set(details["shares"]) == set(details["share_per_step"]) == set(candidates)
    assert sum(details["shares"][name]["mean"] for name in candidates) == pytest.approx(1)
    assert result.transmit[0, :, 120:, 9].mean() == 1.0
    late = slice(120, 200)
    assert result.mean[0, late].mean() == pytest.approx(result.mean[1, late].mean(), rel=0.05)
    assert cs.Adaptive(3, 2, 0.0, changes="detected", candidates=candidates,
                       criterion="simulation").name == "adaptive-detected"


def test_adaptive_with_detected_changes_follows_each_runs_candidate_with_its_ages():
    # Per run, the stage of the candidate the run follows; ages are the network's.
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=0.01, systems=6)
    policy = cs.Adaptive(2, 1, 0.0, changes="detected", runs=3, horizon=30,
                         candidates=["max-age", "predictive"])
    context = cs.PolicyContext(plant=fleet, runs=4, steps=10)
    state = policy.init(context)
    assert state.age is not None and state.age.shape == (4, 6)
    state.choice = np.array([0, 1, 0, 1])
    state.age = np.array([[5, 1, 1, 1, 1, 4]] * 4)
    squared = np.tile(np.arange(6.0), (4, 1))
    transmit, state = policy.transmit(3, squared, state)
    np.testing.assert_array_equal(transmit[0], [1, 0, 0, 0, 0, 1])     # oldest two
    np.testing.assert_array_equal(transmit[1], [0, 0, 0, 0, 0, 1])     # largest error
    state = policy.feedback(3, transmit, state)
    np.testing.assert_array_equal(state.age[0], [1, 2, 2, 2, 2, 1])
    cs.check_policy(policy, context)
    # A run on a contention candidate attempts and collides as that candidate alone.
    policy = cs.Adaptive(2, 1, 0.0, changes="detected", runs=3, horizon=30,
                         candidates=[{"kind": "aloha", "access_probability": 0.5},
                                     "predictive"])
    aloha = policy.candidates[0]
    state, alone = policy.init(context), aloha.init(context)
    state.choice = np.array([0, 1, 0, 0])
    assert any(type(s.shape).__name__ == "RandomAccess" for s in state.segments)
    for step in range(5):
        attempts, state = policy.transmit(step, squared, state)
        own, _ = aloha.transmit(step, squared, alone)
        rows = state.choice == 0
        np.testing.assert_array_equal(attempts[rows], own[rows])
        np.testing.assert_array_equal(policy.contend(step, attempts, state)[rows],
                                      aloha.contend(step, own, alone)[rows])


def test_adaptive_with_detected_changes_refuses_given_decisions():
    with pytest.raises(ConfigError, match="policy.decisions: not with changes = 'detected'"):
        cs.Adaptive(3, 2, 0.05, changes="detected", decisions=["round-robin"])


# -- configuration, summary, console, figure, CLI ----------------------------------------------

SCENARIO = small_scenario(
    name="detect-small", steps=120, runs=10, delta=0.05,
    dynamics={"kind": "matrices", "A": [[0.9, 0.2], [0.0, 0.7]]}, noise={"variance": 0.01},
    changes=[{"step": 50, "systems": [5], "variance": 0.5}],
    policies=("round-robin", {"kind": "predictive", "changes": "detected"},
              {"kind": "adaptive", "changes": "detected", "runs": 4, "horizon": 40}),
    after={"detection": {"false_alarm_rate": 0.002, "window": 10}})


@pytest.mark.parametrize("field, value, pattern", [
    ("false_alarm_rate", 0.5, r"detection\.false_alarm_rate: expected a rate per system per "
                              r"step in \[1e-07, 0\.1\], got 0\.5"),
    ("window", 0, r"detection\.window: expected an integer >= 1, got 0"),
    ("method", "glr", r"detection\.method: expected one of 'cusum', got 'glr'"),
    ("refine_window", 5, r"detection\.refine_window: expected 0 \(no refinement\) or more "
                         r"steps than detection\.window = 10, got 5"),
    ("announcement", "some", r"detection\.announcement: expected one of 'auto', got 'some'"),
    ("calibration", "guess", r"detection\.calibration: expected one of 'chi-square', "
                             r"'simulation', got 'guess'"),
    ("colour", 1, r"detection\.colour: unknown field"),
])
def test_detection_table_errors_name_the_field(tmp_path, capsys, field, value, pattern):
    import re
    path = tmp_path / "bad.toml"
    table = {"false_alarm_rate": 0.002, "window": 10, field: value}
    lines = "".join(f"{key} = {json.dumps(item)}\n" for key, item in table.items())
    text = SCENARIO.replace("false_alarm_rate = 0.002\nwindow = 10\n", lines)
    path.write_text(text)
    out = tmp_path / "out"
    assert main(["run", "--config", str(path), "--out", str(out), "--quiet"]) == 2
    assert re.search(pattern, capsys.readouterr().err)
    assert not out.exists()


def test_policy_changes_option_is_checked_and_names_the_policy():
    import tomllib

    from commsched.experiments import Scenario
    from commsched.experiments.scenario import build_policies
    scenario = Scenario.from_dict(tomllib.loads(SCENARIO))
    names = [p.name for p in build_policies(scenario)]
    assert names == ["round-robin", "predictive-detected", "adaptive-detected"]
    with pytest.raises(ConfigError, match=r"policy\[1\]\.changes: expected one of 'known', "
                                          r"'detected', got 'guessed'"):
        Scenario.from_dict(tomllib.loads(SCENARIO.replace('changes = "detected"\n[[',
                                                          'changes = "guessed"\n[[', 1)))


def _command(tmp_path, *argv: str) -> Path:
    """Run the CLI on SCENARIO (``{path}`` in ``argv``), postponed re-identifications not
    warned about; the scenario file's path."""
    path = tmp_path / "scenario.toml"
    path.write_text(SCENARIO)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DetectionWarning)
        assert main([a.format(path=path) for a in argv]) == 0
    return path


def test_run_writes_the_detection_block_and_the_console_prints_it(tmp_path, capsys):
    out = tmp_path / "out"
    _command(tmp_path, "run", "--config", "{path}", "--out", str(out))
    console = capsys.readouterr().out
    assert "detection (predictive-detected, adaptive-detected): cusum" in console
    assert "change at step 50 (systems 5): detected in" in console
    assert "false alarms per 1000 system-steps" in console
    # Each phase's line of the adaptive policy ends with the runs' candidates there.
    adaptive = [line for line in console.splitlines()
                if line.split()[:1] == ["adaptive-detected"] and "squared error" in line]
    assert len(adaptive) == 2 and all("   -> " in line and "%" in line for line in adaptive)
    summary = json.loads((out / "summary.json").read_text())
    block = summary["detection"]["adaptive-detected"]
    change = block["changes"][0]
    assert change["step"] == 50 and change["systems"] == [5]
    assert 0.0 <= change["detected_fraction"] <= 1.0
    assert set(change["delay"]) == {"mean", "ci95"}
    assert set(block["false_alarms_per_1000_system_steps"]) == {"mean", "ci95"}
    assert isinstance(block["reidentifications"], int)
    assert summary["config"]["detection"]["window"] == 10
    loaded = cs.load(out)
    assert loaded.detection == summary["detection"]
    artists = loaded.plot()
    assert len(artists["detections"]) == 1


def test_detect_curve_writes_its_files_and_refuses_bad_rates(tmp_path, capsys):
    out = tmp_path / "curve"
    path = _command(tmp_path, "detect-curve", "{path}", "--rates", "1e-3,1e-2", "--runs", "20",
             "--out", str(out))
    console = capsys.readouterr().out
    assert "rate 0.001" in console and "rate 0.01" in console
    curve = json.loads((out / "detect_curve.json").read_text())
    assert [p["false_alarm_rate"] for p in curve["points"]] == [1e-3, 1e-2]
    alarms = [p["false_alarms_per_1000_system_steps"]["mean"] for p in curve["points"]]
    assert alarms[0] < alarms[1]
    for suffix in ("csv", "png", "pdf"):
        assert (out / f"detect_curve.{suffix}").exists()
    assert main(["detect-curve", str(path), "--rates", "often", "--out",
                 str(tmp_path / "x")]) == 2
    assert "--rates: expected comma-separated numbers" in capsys.readouterr().err
    assert main(["detect-curve", "no-such-thing", "--out", str(tmp_path / "y")]) == 2


def test_a_sweep_chunk_runs_an_adaptive_policy_with_detected_changes():
    """It decides per run, inside the chunk: no criteria task is needed for it."""
    import tomllib

    from commsched.experiments import Scenario
    from commsched.sweeps.execute import _needs_criteria
    from commsched.sweeps.tasks import compute_runs
    text = SCENARIO.replace('[[policy]]\nkind = "round-robin"\n', "")
    text = text.replace('[[policy]]\nkind = "predictive"\nchanges = "detected"\n', "")
    scenario = Scenario.from_dict(tomllib.loads(text))
    assert not _needs_criteria(scenario)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DetectionWarning)
        rows = compute_runs(scenario, 0, 0, 0, 4, np.random.SeedSequence(1))
    assert set(rows["policy"]) == {"adaptive-detected"}
    assert np.all(np.isfinite(rows["mean_squared_error"]))


def test_re_evaluations_do_not_advance_the_simulations_progress(monkeypatch):
    """The criterion's own simulations, run between the steps of a simulation with an
    adaptive policy that detects changes, are no steps of that simulation."""
    from commsched import progress
    advanced: dict[tuple[str, int], int] = {}
    original = progress._Stage.advance

    def counting(stage, count=1):
        key = (stage.name, stage.total)
        advanced[key] = advanced.get(key, 0) + count
        original(stage, count)

    monkeypatch.setattr(progress._Stage, "advance", counting)
    monkeypatch.setenv("COMMSCHED_BACKEND", "numpy")     # the criterion's numpy path too
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=0.01, systems=10,
                           changes=[cs.Change(step=30, systems=[9], variance=2.0)])
    policy = cs.Adaptive(3, 2, 0.05, changes="detected", runs=5, horizon=40)
    with progress.reporting(progress.Reporter(io.StringIO(), delay=0.0)):
        result = cs.simulate(fleet, [policy], runs=10, steps=80, seed=3,
                             detection=DetectionSettings(window=10))
    assert result.policy_details[0]["reevaluations"] >= 10
    # The first decision, before the simulation starts, is the criterion's stage.
    assert advanced == {("criterion", 40): 40, ("simulation", 80): 80}
