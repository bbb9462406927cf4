"""Shared helpers of the test suite: random systems, Monte-Carlo tolerances and the
scenario files the tests share.

Monte-Carlo checks use ``K_SIGMA`` standard errors. Every simulation has a fixed seed, so a
check that passes passes every time; the tolerance says how far the numbers may drift when
an implementation changes its random stream (e.g. a faster engine) while staying correct.
"""

from __future__ import annotations

import json
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import commsched as cs
from commsched._fast import driver
from commsched.detection import state_trajectory
from commsched.systems import SystemParameters

#: Width of the Monte-Carlo tolerances, in standard errors.
K_SIGMA = 4.0

#: Skips a test of the compiled engine where numba cannot be imported.
needs_numba = pytest.mark.skipif(not driver.available(),
                                 reason=f"numba unavailable: {driver.import_error()!r}")


def detect_along(run, fleet, runs: int, steps: int, rng: np.random.Generator):
    """Feed a :class:`~commsched.detection.DetectionRun` the fleet's own state trajectory
    (every sensor sees its noise; no scheduler), step by step; returns the run."""
    for k, (_, w, following) in enumerate(state_trajectory(fleet, runs, steps, rng)):
        run.start_step(k)
        run.detect(k, w, following)
        run.finish_step(k)
    return run


def assert_detecting_engines_agree(plant, policies, settings, **options):
    """Simulate with change detection in both engines and assert that they agree: the
    same transmissions and detection report, the errors to rounding; the second policy
    must have alarmed and re-identified. Returns the compiled engine's result."""
    compiled = cs.simulate(plant, policies, detection=settings, backend="numba", **options)
    reference = cs.simulate(plant, policies, detection=settings, backend="numpy", **options)
    assert compiled.engine == "numba" and reference.engine == "numpy"
    np.testing.assert_array_equal(compiled.transmissions, reference.transmissions)
    np.testing.assert_array_equal(compiled.delivered_per_step, reference.delivered_per_step)
    np.testing.assert_allclose(compiled.mean, reference.mean, rtol=1e-12, atol=0)
    np.testing.assert_allclose(compiled.phase_run_mean, reference.phase_run_mean,
                               rtol=1e-12, atol=0)
    assert compiled.detection == reference.detection
    assert compiled.policy_details == reference.policy_details
    block = reference.detection[policies[1].name]
    assert block["alarms"] > 0 and block["reidentifications"] > 0
    return compiled


# -- scenario files ------------------------------------------------------------------------

def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def scenario_text(sections: dict[str, Any]) -> str:
    """A scenario file: each section a table (``{"scenario": {...}}``) or, for arrays of
    tables, a list of them (``{"policy": [{...}, ...]}``), one ``key = value`` line each, in
    the order given, without blank lines (so that tests can edit it by replacing lines)."""
    lines = []
    for name, body in sections.items():
        for table in body if isinstance(body, list) else [body]:
            lines.append(f"[[{name}]]" if isinstance(body, list) else f"[{name}]")
            lines += [f"{key} = {_toml(value)}" for key, value in table.items()]
    return "\n".join(lines) + "\n"


#: The small fleet many tests simulate: 6 systems of one stable 2 x 2 matrix.
SMALL_DYNAMICS = {"kind": "matrices", "A": [[0.9, 0.1], [0.0, 0.8]]}
#: The change most of them use: system 5's noise variance from 0.1 to 1.0 at step 30.
SMALL_CHANGE = {"step": 30, "systems": [5], "variance": 1.0}


def small_scenario(*, dynamics: dict = SMALL_DYNAMICS, noise: dict | None = None,
                   changes: list[dict] | None = None, slots: tuple[int, int] = (2, 1),
                   policies: tuple[str | dict, ...] = (), after: dict | None = None,
                   **settings: Any) -> str:
    """The small fleet's scenario file: ``[scenario]`` (6 systems, n = 2, 60 steps, 20
    runs, delta = 0.1, overridden by ``settings``; a ``name`` first), ``dynamics``,
    ``noise`` (variance 0.1), ``changes`` (default ``[SMALL_CHANGE]``), ``[network]`` of
    ``slots``, then the policies (kinds or tables) and the sections of ``after``."""
    scenario = {"name": settings.pop("name")} if "name" in settings else {}
    scenario.update({"systems": 6, "state_dim": 2, "steps": 60, "runs": 20, "delta": 0.1,
                     **settings})
    sections: dict[str, Any] = {"scenario": scenario, "dynamics": dynamics,
                                "noise": {"variance": 0.1} if noise is None else noise}
    changes = [SMALL_CHANGE] if changes is None else changes
    if changes:
        sections["change"] = list(changes)
    sections["network"] = {"slots_periodic": slots[0], "slots_predictive": slots[1]}
    if policies:
        sections["policy"] = [{"kind": p} if isinstance(p, str) else p for p in policies]
    sections.update(after or {})
    return scenario_text(sections)


def random_matrices(rng: np.random.Generator, count: int, n: int,
                    radius: float | list[float]) -> np.ndarray:
    """``count`` random (n, n) matrices with the given spectral radii, shape (count, n, n)."""
    radii = np.broadcast_to(np.asarray(radius, dtype=float), (count,))
    A = rng.normal(size=(count, n, n))
    current = np.abs(np.linalg.eigvals(A)).max(axis=-1)
    return A * (radii / current)[:, None, None]


def random_covariances(rng: np.random.Generator, count: int, n: int,
                       scale: float = 1.0) -> np.ndarray:
    """``count`` random symmetric positive definite (n, n) matrices, shape (count, n, n)."""
    W = rng.normal(size=(count, n, n))
    covariance = scale * (W @ np.swapaxes(W, -1, -2) / n + 0.1 * np.eye(n))
    return (covariance + np.swapaxes(covariance, -1, -2)) / 2


def stable_uniform_matrix(seed: int, n: int = 4) -> np.ndarray:
    """docs/semantics.md: entries U[-1, 1], redrawn until the spectral radius is below 1."""
    rng = np.random.default_rng(seed)
    while True:
        A = rng.uniform(-1.0, 1.0, size=(n, n))
        if np.abs(np.linalg.eigvals(A)).max() < 1.0:
            return A


def squared_error_moments(A: np.ndarray, covariance: np.ndarray, mean: np.ndarray,
                          period: int) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force mean and variance of ``||e||^2`` for ``e = sum_{m<T} A^m v_m``.

    ``e`` is Gaussian with mean ``m = sum A^m mu`` and covariance ``C = sum A^m Sigma A^m'``,
    so ``E||e||^2 = Tr C + ||m||^2`` and ``Var||e||^2 = 2 Tr C^2 + 4 m' C m``. Written with
    ``numpy.linalg.matrix_power`` one system at a time, independently of ``commsched.bounds``.

    Returns arrays of shape (N,).
    """
    systems = covariance.shape[0]
    A = np.broadcast_to(A, covariance.shape)
    expectation = np.empty(systems)
    variance = np.empty(systems)
    for i in range(systems):
        C = sum(np.linalg.matrix_power(A[i], m) @ covariance[i]
                @ np.linalg.matrix_power(A[i], m).T for m in range(period))
        drift = sum(np.linalg.matrix_power(A[i], m) @ mean[i] for m in range(period))
        expectation[i] = np.trace(C) + drift @ drift
        variance[i] = 2 * np.trace(C @ C) + 4 * drift @ C @ drift
    return expectation, variance


class ScriptedPlant:
    """A deterministic plant: fixed model, residuals given in full, no randomness.

    Implements the :class:`commsched.Plant` protocol with ``residuals`` of shape
    (steps, N, n), the same for every run.
    """

    def __init__(self, A: np.ndarray, residuals: np.ndarray) -> None:
        self._residuals = np.asarray(residuals, dtype=float)
        _, systems, n = self._residuals.shape
        self._parameters = SystemParameters(np.asarray(A, dtype=float),
                                            np.zeros((systems, n, n)), np.zeros((systems, n)))

    @property
    def systems(self) -> int:
        return self._residuals.shape[1]

    @property
    def state_dim(self) -> int:
        return self._residuals.shape[2]

    @property
    def change_steps(self) -> tuple[int, ...]:
        return ()

    def parameters(self, step: int) -> SystemParameters:
        return self._parameters

    def residuals(self, runs, steps, rng):
        for k in range(steps):
            yield np.broadcast_to(self._residuals[k], (runs, *self._residuals.shape[1:]))


def assert_within(estimate, expected, standard_error, what: str = "estimate") -> None:
    """Two-sided k-sigma check, elementwise: ``|estimate - expected| <= K_SIGMA * se``."""
    estimate, expected, standard_error = np.broadcast_arrays(
        np.asarray(estimate, float), np.asarray(expected, float),
        np.asarray(standard_error, float))
    z = (estimate - expected) / standard_error
    worst = np.unravel_index(np.argmax(np.abs(z)), z.shape)
    assert np.all(np.abs(z) <= K_SIGMA), (
        f"{what}: {estimate[worst]:.6g} vs expected {expected[worst]:.6g} at {worst}, "
        f"z = {z[worst]:.2f} (tolerance {K_SIGMA} standard errors)")


def _one_sided(excess, estimate, limit, what: str, relation: str) -> None:
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert np.all(excess <= K_SIGMA), (
        f"{what}: {estimate[worst]:.6g} {relation} {limit[worst]:.6g} at {worst} by "
        f"{excess[worst]:.2f} standard errors (tolerance {K_SIGMA})")


def assert_at_most(estimate, limit, standard_error, what: str = "estimate") -> None:
    """One-sided k-sigma check, elementwise: ``estimate <= limit + K_SIGMA * se``."""
    estimate, limit, standard_error = np.broadcast_arrays(
        np.asarray(estimate, float), np.asarray(limit, float),
        np.asarray(standard_error, float))
    _one_sided((estimate - limit) / standard_error, estimate, limit, what, "exceeds")


def assert_at_least(estimate, limit, standard_error, what: str = "estimate") -> None:
    """One-sided k-sigma check, elementwise: ``estimate >= limit - K_SIGMA * se``."""
    estimate, limit, standard_error = np.broadcast_arrays(
        np.asarray(estimate, float), np.asarray(limit, float),
        np.asarray(standard_error, float))
    _one_sided((limit - estimate) / standard_error, estimate, limit, what, "falls below")


@pytest.fixture
def helpers() -> SimpleNamespace:
    """The helpers of this module, for tests (fixtures keep them import-mode independent)."""
    return SimpleNamespace(
        random_matrices=random_matrices, random_covariances=random_covariances,
        stable_uniform_matrix=stable_uniform_matrix,
        squared_error_moments=squared_error_moments, ScriptedPlant=ScriptedPlant,
        assert_within=assert_within, assert_at_most=assert_at_most,
        assert_at_least=assert_at_least, K_SIGMA=K_SIGMA, scenario_text=scenario_text,
        small_scenario=small_scenario)


@pytest.fixture(autouse=True)
def _private_rate_cache(tmp_path_factory, monkeypatch):
    """Runs remember their measured rate in the user's cache folder: not the tests'."""
    monkeypatch.setenv("COMMSCHED_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "cache"))
