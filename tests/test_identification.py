"""Least-squares identification (commsched.identification): exact, statistical, error paths."""

from __future__ import annotations

import numpy as np
import pytest

from commsched.errors import ConfigError
from commsched.identification import (
    fit_transition,
    one_step_residuals,
    residual_statistics,
    spectral_radius,
)


def _simulate(A: np.ndarray, runs: int, steps: int, rng: np.random.Generator, *,
              noise_std: float = 0.0, B: np.ndarray | None = None,
              inputs: np.ndarray | None = None) -> np.ndarray:
    """Trajectories (runs, steps + 1, N, n) of x(k+1) = A x(k) [+ B u(k)] + v(k)."""
    N, n, _ = A.shape
    x = np.empty((runs, steps + 1, N, n))
    x[:, 0] = rng.standard_normal((runs, N, n))
    for k in range(steps):
        x[:, k + 1] = np.einsum("nij,rnj->rni", A, x[:, k])
        if B is not None:
            x[:, k + 1] += np.einsum("nij,rnj->rni", B, inputs[:, k])
        x[:, k + 1] += noise_std * rng.standard_normal((runs, N, n))
    return x


@pytest.fixture
def systems(helpers) -> np.ndarray:
    return helpers.random_matrices(np.random.default_rng(3), 3, 4, [0.9, 0.95, 0.7])


def test_noise_free_data_give_the_system_exactly(systems):
    states = _simulate(systems, runs=2, steps=30, rng=np.random.default_rng(0))
    fit = fit_transition(states)
    np.testing.assert_allclose(fit.A, systems, rtol=0, atol=1e-10)
    assert fit.B is None
    assert np.all(fit.residual_rms < 1e-10)
    np.testing.assert_allclose(fit.spectral_radius, [0.9, 0.95, 0.7], atol=1e-9)
    assert np.all(fit.rank == 4)


def test_noise_free_data_with_a_known_input_give_both_matrices(systems):
    rng = np.random.default_rng(1)
    B = rng.standard_normal((3, 4, 1))
    inputs = np.sin(0.3 * np.arange(40))[None, :, None, None] * np.ones((2, 40, 3, 1))
    inputs = inputs + 0.5 * rng.standard_normal(inputs.shape)
    states = _simulate(systems, 2, 40, rng, B=B, inputs=inputs)
    fit = fit_transition(states, inputs)
    np.testing.assert_allclose(fit.A, systems, atol=1e-9)
    np.testing.assert_allclose(fit.B, B, atol=1e-9)


def test_a_single_trajectory_of_one_system_is_accepted():
    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    x = np.empty((20, 2))
    x[0] = [1.0, 0.5]
    x[1] = [0.3, -1.0]  # a kick, so the first two states span the plane
    for k in range(1, 19):
        x[k + 1] = A @ x[k]
    fit = fit_transition(x[1:])
    np.testing.assert_allclose(fit.A[0], A, atol=1e-10)


def test_noisy_data_give_the_system_within_its_standard_error(systems, helpers):
    # Least squares with white noise: entry (i, j) of A_hat has standard error
    # sigma * sqrt([(Z'Z)^-1]_jj), Z the regressors of that system (k-sigma check).
    noise_std = 0.1
    rng = np.random.default_rng(2)
    states = _simulate(systems, runs=40, steps=200, rng=rng, noise_std=noise_std)
    fit = fit_transition(states)
    for i in range(3):
        Z = states[:, :-1, i].reshape(-1, 4)
        standard_error = noise_std * np.sqrt(np.diag(np.linalg.inv(Z.T @ Z)))
        helpers.assert_within(fit.A[i], systems[i], standard_error[None, :],
                              what=f"A[{i}]")
    # The residual covariance estimates the noise covariance 0.01 I (8000 samples: the
    # standard error of a variance is 0.01 * sqrt(2 / 8000) = 1.6e-4).
    np.testing.assert_allclose(fit.residual_covariance, np.broadcast_to(0.01 * np.eye(4),
                                                                         (3, 4, 4)), atol=8e-4)
    np.testing.assert_allclose(fit.residual_mean, 0.0, atol=5e-3)
    assert fit.samples == 40 * 200


def test_residuals_and_their_statistics_match_a_direct_computation(systems):
    rng = np.random.default_rng(4)
    states = _simulate(systems, runs=3, steps=25, rng=rng, noise_std=0.2)
    residual = one_step_residuals(states, systems)
    direct = states[:, 1:] - np.einsum("nij,rtnj->rtni", systems, states[:, :-1])
    np.testing.assert_allclose(residual, direct)
    mean, covariance = residual_statistics(residual)
    flat = residual.reshape(-1, 3, 4)
    for i in range(3):
        np.testing.assert_allclose(mean[i], flat[:, i].mean(axis=0))
        np.testing.assert_allclose(covariance[i], np.cov(flat[:, i].T), atol=1e-14)


def test_report_is_json_ready(systems):
    import json
    states = _simulate(systems, 2, 30, np.random.default_rng(5), noise_std=0.05)
    report = fit_transition(states).report()
    json.dumps(report)
    assert report["full_rank"] is True
    assert len(report["spectral_radius"]) == 3


def test_spectral_radius_of_a_rotation_is_one():
    angle = 0.3
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    assert spectral_radius(rotation) == pytest.approx(1.0)


@pytest.mark.parametrize("shape", [(10, 3, 2), (5,)])
def test_ambiguous_shapes_are_refused(shape):
    with pytest.raises(ConfigError, match="states: expected shape"):
        fit_transition(np.zeros(shape))


def test_unexcited_data_are_refused():
    states = np.zeros((1, 10, 1, 2))
    states[0, :, 0, 0] = 0.9 ** np.arange(10)  # the second coordinate never moves
    with pytest.raises(ConfigError, match="do not excite every direction"):
        fit_transition(states)


def test_non_finite_data_are_refused():
    states = np.ones((1, 10, 1, 2))
    states[0, 3, 0, 1] = np.nan
    with pytest.raises(ConfigError, match="finite"):
        fit_transition(states)


def test_inputs_must_match_the_states():
    states = np.random.default_rng(0).standard_normal((2, 11, 3, 2))
    with pytest.raises(ConfigError, match="inputs: expected shape"):
        fit_transition(states, np.zeros((2, 10, 2, 1)))
