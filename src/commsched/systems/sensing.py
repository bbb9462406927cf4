"""Sensors that measure: ``y_i(k) = C_i x_i(k) + r_i(k)``, a Kalman filter at each sensor.

A measuring sensor does not know its state. It runs the steady-state Kalman filter of its
system, from the discrete algebraic Riccati equation of the filter,

.. math::

    P^- = A P^- A^\\top - A P^- C^\\top S^{-1} C P^- A^\\top + \\Sigma, \\qquad
    S = C P^- C^\\top + R, \\qquad \\bar K = P^- C^\\top S^{-1}, \\qquad
    \\bar P = (I - \\bar K C) P^-,

and sends its estimate :math:`\\hat x^s_i(k|k)`; the remote estimator predicts with ``A``
between deliveries and takes :math:`\\hat x^s` on delivery. What the sensor knows, and what
triggers and priorities use, is :math:`\\varepsilon_i = \\hat x^s_i - \\check x_i`, which
follows the error recursion of a sensor that sees its state with the innovation
:math:`\\bar K \\nu` as its residual,

.. math::

    \\varepsilon(k+1) = A (1 - d(k)) \\varepsilon(k) + \\bar K \\nu(k+1), \\qquad
    \\nu \\sim \\mathcal N(0, S),

so the engines simulate it unchanged with the residual covariance
:math:`Q = \\bar K S \\bar K^\\top` in place of :math:`\\Sigma`. The filter's own error
:math:`x - \\hat x^s` is orthogonal to every measurement, and so to :math:`\\varepsilon`
when the schedule depends on measurements only: the true cost is
:math:`E\\lVert x - \\check x \\rVert^2 = E\\lVert \\varepsilon \\rVert^2 + \\operatorname{tr}
\\bar P`. The sensor's filter starts in its steady state (:math:`x(0) - \\hat x^s(0)` has
covariance :math:`\\bar P`), so these hold from step 0. ``docs/semantics.md``, §10.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..bounds import distinct_models
from ..errors import ConfigError

__all__ = ["SensorFilter", "check_measurement", "check_measurement_noise", "steady_filter"]


def check_measurement(field: str, C: Any, *, systems: int, state_dim: int) -> np.ndarray:
    """The measurement matrices: one (p, n) matrix shared by all systems, or ``N`` of them.

    Parameters
    ----------
    field : str
        The name in messages (``"sensing.C"``).
    C : array_like
    systems, state_dim : int
        ``N`` and ``n``.

    Returns
    -------
    ndarray, shape (p, n) or (N, p, n)
    """
    try:
        value = np.asarray(C, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{field}: expected a p x {state_dim} matrix or a list of "
                          f"{systems} of them, got {C!r}") from None
    if value.ndim == 1 and value.shape[0] == state_dim:
        value = value[None]                      # one row: one measured combination
    if value.ndim not in (2, 3) or value.shape[-1] != state_dim or value.shape[-2] < 1 or (
            value.ndim == 3 and value.shape[0] != systems):
        raise ConfigError(f"{field}: expected a p x {state_dim} matrix (p outputs of the "
                          f"{state_dim} states) or a list of {systems} of them, got shape "
                          f"{value.shape}")
    if not np.all(np.isfinite(value)):
        raise ConfigError(f"{field}: expected finite entries, got {C!r}")
    return value


def check_measurement_noise(field: str, R: Any, *, systems: int, outputs: int) -> np.ndarray:
    """The measurement noise covariances ``R_i``, shape (N, p, p).

    ``R`` is a variance (``R = r I``), a list of ``N`` variances, one (p, p) matrix or ``N``
    of them; each must be symmetric positive definite (the filter divides by ``S``, and a
    noiseless output is better modelled by a small variance).
    """
    try:
        value = np.asarray(R, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{field}: expected a variance, a list of {systems} variances, a "
                          f"{outputs} x {outputs} matrix or a list of {systems} of them, "
                          f"got {R!r}") from None
    eye = np.eye(outputs)
    if value.ndim == 0:
        value = np.broadcast_to(value * eye, (systems, outputs, outputs))
    elif value.ndim == 1 and value.shape[0] == systems:
        value = value[:, None, None] * eye
    elif value.ndim == 2 and value.shape == (outputs, outputs):
        value = np.broadcast_to(value, (systems, outputs, outputs))
    elif not (value.ndim == 3 and value.shape == (systems, outputs, outputs)):
        raise ConfigError(f"{field}: expected a variance, a list of {systems} variances, a "
                          f"{outputs} x {outputs} matrix (one per output of C) or a list of "
                          f"{systems} of them, got shape {value.shape}")
    if not np.all(np.isfinite(value)):
        raise ConfigError(f"{field}: expected finite entries, got {R!r}")
    if not np.allclose(value, np.swapaxes(value, -1, -2), rtol=1e-10, atol=1e-14):
        raise ConfigError(f"{field}: expected symmetric matrices, got {R!r}")
    first, _ = distinct_models(np.eye(1), value)
    for index in first:
        if np.linalg.eigvalsh(value[index]).min() <= 0.0:
            raise ConfigError(f"{field}: expected positive definite covariances (a "
                              f"positive variance per output), got {value[index].tolist()}"
                              f" for system {int(index)}")
    return value


@dataclass(frozen=True, eq=False)
class SensorFilter:
    """The steady-state Kalman filter of every system for one phase of the dynamics.

    Systems with the same ``(A, Sigma, C, R)`` share one solution: the arrays hold one
    row per distinct model, and :attr:`model` says which row is each system's.

    Attributes
    ----------
    prior : ndarray, shape (M, n, n)
        ``P^-``, the prediction's error covariance (the DARE's solution).
    posterior : ndarray, shape (M, n, n)
        ``Pbar = (I - K C) P^-``, the filtered estimate's error covariance.
    gain : ndarray, shape (M, n, p)
        ``K = P^- C^T S^-1``.
    innovation : ndarray, shape (M, p, p)
        ``S = C P^- C^T + R``.
    model : ndarray of int, shape (N,)
        Each system's row.
    """

    prior: np.ndarray
    posterior: np.ndarray
    gain: np.ndarray
    innovation: np.ndarray
    model: np.ndarray

    @property
    def systems(self) -> int:
        """``N``."""
        return self.model.shape[0]

    def _per_system(self, rows: np.ndarray) -> np.ndarray:
        if rows.shape[0] == 1:
            return np.broadcast_to(rows[0], (self.systems, *rows.shape[1:]))
        return rows[self.model]

    @property
    def error_trace(self) -> np.ndarray:
        """``tr Pbar_i`` per system, shape (N,): the sensor's own mean squared error, which
        the true cost adds to ``E||eps||^2``."""
        return self._per_system(np.trace(self.posterior, axis1=-2, axis2=-1))

    @property
    def residual_covariance(self) -> np.ndarray:
        """``Q_i = K S K^T`` per system, shape (N, n, n): the covariance of the residual of
        the error the sensor knows (read-only view when all systems share it)."""
        rows = np.einsum("mip,mpq,mjq->mij", self.gain, self.innovation, self.gain)
        rows = 0.5 * (rows + np.swapaxes(rows, -1, -2))
        return self._per_system(rows)

    @property
    def residual_factor(self) -> np.ndarray:
        """``L_i`` with ``L L^T = K S K^T``, shape (N, n, n): ``K chol(S)`` in the first
        ``p`` columns, zeros after (exact for a singular ``Q``; both engines draw ``n``
        normals per system-step and use this same factor)."""
        n, p = self.gain.shape[-2], self.gain.shape[-1]
        if p <= n:
            rows = np.zeros((self.gain.shape[0], n, n))
            rows[:, :, :p] = self.gain @ np.linalg.cholesky(self.innovation)
        else:     # more outputs than states: a square root of the n x n covariance
            rows = np.stack([_square_root(q) for q in np.einsum(
                "mip,mpq,mjq->mij", self.gain, self.innovation, self.gain)])
        return self._per_system(rows)

    def per_system(self, name: str) -> np.ndarray:
        """The attribute ``name`` (``"prior"``, ``"posterior"``, ``"gain"``,
        ``"innovation"``) broadcast to one row per system."""
        return self._per_system(getattr(self, name))


def _square_root(matrix: np.ndarray) -> np.ndarray:
    values, vectors = np.linalg.eigh(0.5 * (matrix + matrix.T))
    return vectors * np.sqrt(np.clip(values, 0.0, None))


def steady_filter(A: np.ndarray, covariance: np.ndarray, C: np.ndarray, R: np.ndarray,
                  field: str = "sensing") -> SensorFilter:
    """The steady-state Kalman filter of each system, one DARE per distinct model.

    Parameters
    ----------
    A : ndarray, shape (n, n) or (N, n, n)
    covariance : ndarray, shape (N, n, n)
        Process noise ``Sigma_i``.
    C : ndarray, shape (p, n) or (N, p, n)
    R : ndarray, shape (N, p, p)
    field : str
        Named in the error when a filter has no stabilising solution.

    Raises
    ------
    ConfigError
        When the DARE has no stabilising solution for some system (``(A, C)`` not
        detectable, or ``(A, Sigma^(1/2))`` with an unreachable mode on the unit circle).
    """
    # Loaded on use: scipy costs a quarter of a second, and most fleets see their state.
    import scipy.linalg

    covariance = np.asarray(covariance, dtype=float)
    systems, n = covariance.shape[0], covariance.shape[-1]
    A_all = np.broadcast_to(A, (systems, n, n))
    C_all = np.broadcast_to(C, (systems, *C.shape[-2:]))
    extra = [R] + ([C_all] if C.ndim == 3 else [])
    first, model = distinct_models(A, covariance, *extra)
    priors, posteriors, gains, innovations = [], [], [], []
    for index in first:
        a, sigma, c, r = A_all[index], covariance[index], C_all[index], R[index]
        try:
            with np.errstate(all="ignore"):
                prior = scipy.linalg.solve_discrete_are(a.T, c.T, sigma, r)
        except (np.linalg.LinAlgError, ValueError) as error:
            raise ConfigError(
                f"{field}: the sensor's Kalman filter of system {int(index)} has no steady "
                f"state (the Riccati equation has no stabilising solution: is (A, C) "
                f"detectable?): {error}") from None
        prior = 0.5 * (prior + prior.T)
        innovation = c @ prior @ c.T + r
        innovation = 0.5 * (innovation + innovation.T)
        gain = np.linalg.solve(innovation, c @ prior).T
        posterior = prior - gain @ innovation @ gain.T
        posterior = 0.5 * (posterior + posterior.T)
        if not (np.all(np.isfinite(prior)) and np.abs(np.linalg.eigvals(
                a - a @ gain @ c)).max() < 1.0):
            raise ConfigError(
                f"{field}: the sensor's Kalman filter of system {int(index)} has no stable "
                f"steady state (is (A, C) detectable?)")
        priors.append(prior)
        posteriors.append(posterior)
        gains.append(gain)
        innovations.append(innovation)
    return SensorFilter(np.stack(priors), np.stack(posteriors), np.stack(gains),
                        np.stack(innovations), model)
