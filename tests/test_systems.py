"""LinearFleet construction from python-control systems and its validation."""

from __future__ import annotations

import numpy as np
import pytest

import commsched as cs


def test_from_statespace_discrete_shared_and_per_system():
    control = pytest.importorskip("control")
    A = np.array([[1.0, 0.1], [0.0, 0.9]])
    sys = control.ss(A, np.eye(2), np.eye(2), np.zeros((2, 2)), dt=0.1)
    fleet = cs.LinearFleet.from_statespace(sys, covariance=0.01, count=5)
    assert fleet.systems == 5 and fleet.A.shape == (2, 2)
    np.testing.assert_array_equal(fleet.A, A)
    other = control.ss(0.5 * A, np.eye(2), np.eye(2), np.zeros((2, 2)), dt=True)
    fleet = cs.LinearFleet.from_statespace([sys, other, sys], covariance=[0.1, 0.2, 0.3])
    assert fleet.A.shape == (3, 2, 2)
    np.testing.assert_array_equal(fleet.A[1], 0.5 * A)
    result = cs.simulate(fleet, [cs.RoundRobin(1, 0.0)], runs=5, steps=10, seed=0)
    assert result.mean.shape == (1, 10)


def test_from_statespace_refuses_continuous_time():
    control = pytest.importorskip("control")
    sys = control.ss(-np.eye(2), np.eye(2), np.eye(2), np.zeros((2, 2)))
    with pytest.raises(cs.ConfigError, match=r"systems\[0\]: expected a discrete-time"):
        cs.LinearFleet.from_statespace(sys, count=3)
    with pytest.raises(cs.ConfigError, match=r"systems\[0\]: expected a control.StateSpace"):
        cs.LinearFleet.from_statespace("not a system", count=3)


def test_fleet_needs_the_number_of_systems_when_everything_is_shared():
    with pytest.raises(cs.ConfigError, match="systems: expected the number of systems"):
        cs.LinearFleet(np.eye(2), covariance=0.1)
    assert cs.LinearFleet(np.eye(2), covariance=[0.1, 0.2, 0.3]).systems == 3


def test_singular_covariance_is_allowed_and_respected():
    covariance = np.array([[1.0, 1.0], [1.0, 1.0]])  # rank one: noise along (1, 1)
    fleet = cs.LinearFleet(np.zeros((2, 2)), covariance=covariance, systems=2)
    noise = next(fleet.residuals(1000, 1, np.random.default_rng(0)))
    np.testing.assert_allclose(noise[..., 0], noise[..., 1])
    np.testing.assert_allclose(np.cov(noise[:, 0].T), covariance, atol=0.15)
