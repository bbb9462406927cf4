"""The plant contract shared by every fleet of systems.

The engine never sees states, only what the remote estimators need. For an estimator that
predicts with a model ``A_model(k)`` (paper eq. 2),

.. math::

    e_i(k+1) = A_{\\mathrm{model},i}(k)\\,(1 - \\gamma_i(k))\\,e_i(k) + w_i(k),
    \\qquad w_i(k) = x_i(k+1) - A_{\\mathrm{model},i}(k)\\,x_i(k),

so a plant is fully described by its model at each step and its one-step *residuals*
``w``. For a linear fleet with an exact model ``w`` is the process noise ``v``; for an
identified model of a nonlinear plant (the MuJoCo cart-poles) it is the identification
residual along the true trajectory. Because communication does not act on the plant
(control is local; ``docs/semantics.md``, Sec. 2.5), the residuals are the same for every
policy: common random numbers come for free.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import is_uniform

__all__ = ["Plant", "SystemParameters", "noise_factor"]


@dataclass(frozen=True, eq=False)
class SystemParameters:
    """The model of a fleet in force during one phase (between two change steps).

    Attributes
    ----------
    A : ndarray, shape (n, n) or (N, n, n)
        State transition matrix, shared by all systems when 2-D.
    covariance : ndarray, shape (N, n, n)
        Covariance ``Sigma_i`` of the residual (process noise) of each system; a read-only
        broadcast view when all systems share one.
    mean : ndarray, shape (N, n)
        Mean ``mu_i`` of the residual; non-zero models a load disturbance. A read-only
        broadcast view when all systems share one.
    filter_error : ndarray, shape (N,), or None
        For sensors that measure (:mod:`commsched.systems.sensing`): ``tr Pbar_i``, the
        mean squared error of each sensor's own Kalman filter, which the true cost adds to
        that of the error the sensor knows; ``covariance`` is then the covariance
        ``K S K^T`` of that error's residual. None for sensors that see their state.
    measurement : tuple of ndarray, or None
        ``(C, R)`` when the sensors send raw measurements and the remote estimator runs a
        Kalman filter with intermittent observations (``C`` (p, n) or (N, p, n), ``R``
        (N, p, p)); ``covariance`` is then the process noise's. None otherwise.
    """

    A: np.ndarray
    covariance: np.ndarray
    mean: np.ndarray
    filter_error: np.ndarray | None = None
    measurement: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def systems(self) -> int:
        """Number of systems ``N``."""
        return self.covariance.shape[0]

    @property
    def state_dim(self) -> int:
        """State dimension ``n``."""
        return self.covariance.shape[-1]

    @property
    def shared(self) -> bool:
        """True when one matrix ``A`` is shared by all systems."""
        return self.A.ndim == 2

    @property
    def A_per_system(self) -> np.ndarray:
        """``A`` broadcast to shape (N, n, n) (a read-only view when shared)."""
        return np.broadcast_to(self.A, (self.systems, self.state_dim, self.state_dim))


def noise_factor(covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Return factors ``L`` with ``L L^T = Sigma`` for a stack of covariances.

    Parameters
    ----------
    covariance : ndarray, shape (N, n, n)
        Symmetric positive semi-definite matrices (singular ones allowed).

    Returns
    -------
    factor : ndarray, shape (N, n, n)
        Cholesky factors where ``Sigma`` is positive definite, symmetric square roots
        where it is singular. A read-only broadcast view of one factor when all systems
        share one covariance.
    scale : ndarray, shape (N,) or None
        Standard deviations when every ``Sigma_i`` is a multiple of the identity (the
        common case ``Sigma_i = sigma_i I``), which lets the engine skip the product.
    """
    covariance = np.asarray(covariance, dtype=float)
    systems, n = covariance.shape[0], covariance.shape[-1]
    if is_uniform(covariance):
        # One covariance for all systems: factorise it once, and keep one copy.
        sigma = covariance[0]
        isotropic = bool(np.array_equal(sigma, sigma[0, 0] * np.eye(n)))
        scale = np.broadcast_to(np.sqrt(sigma[0, 0]), (systems,)) if isotropic else None
        factor = np.sqrt(sigma[0, 0]) * np.eye(n) if isotropic else _factor(sigma)
        return np.broadcast_to(factor, (systems, n, n)), scale
    diagonal = np.diagonal(covariance, axis1=-2, axis2=-1)
    isotropic = bool(np.array_equal(covariance, diagonal[:, :1, None] * np.eye(n)))
    scale = np.sqrt(diagonal[:, 0]) if isotropic else None
    if isotropic:
        # The Cholesky factor of v I is sqrt(v) I, exactly: no factorisation per system.
        return scale[:, None, None] * np.eye(n), scale
    try:
        return np.linalg.cholesky(covariance), scale      # one batched LAPACK call
    except np.linalg.LinAlgError:                         # some are singular
        return np.stack([_factor(sigma) for sigma in covariance]), scale


def _factor(sigma: np.ndarray) -> np.ndarray:
    """``L`` with ``L L^T = Sigma`` for one matrix: Cholesky, or the symmetric square root
    of a singular one."""
    try:
        return np.linalg.cholesky(sigma)
    except np.linalg.LinAlgError:
        values, vectors = np.linalg.eigh(sigma)
        return vectors * np.sqrt(np.clip(values, 0.0, None))


@runtime_checkable
class Plant(Protocol):
    """What the engine needs from a fleet of ``N`` systems of state dimension ``n``.

    A plant is immutable configuration; randomness is passed in. Implementations:
    :class:`commsched.LinearFleet` and the MuJoCo cart-pole fleet.
    """

    @property
    def systems(self) -> int:
        """Number of systems ``N``."""

    @property
    def state_dim(self) -> int:
        """State dimension ``n``."""

    @property
    def change_steps(self) -> tuple[int, ...]:
        """Sorted steps ``k > 0`` at which the model changes (known change times)."""

    def parameters(self, step: int) -> SystemParameters:
        """The model in force at ``step`` (what estimators and criteria know)."""

    def residuals(self, runs: int, steps: int,
                  rng: np.random.Generator) -> Iterator[np.ndarray]:
        """Yield ``w(k)`` of shape (runs, N, n) for ``k = 0 .. steps - 1``."""
