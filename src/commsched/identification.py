"""Least-squares identification of linear models from logged trajectories (paper Sec. 4.2).

The paper identifies the closed-loop matrices of its cart-poles "via least-squares both
before and after the change in the dynamics"; the remote estimators then predict with the
identified model (paper eq. 2). For every system ``i`` independently,

.. math::

    \\min_{A_i, B_i} \\sum_{r, k} \\lVert x_{r,i}(k+1) - A_i x_{r,i}(k) - B_i u_{r,i}(k)
    \\rVert^2 ,

pooled over the replicates ``r`` (independent logged runs of the same system) and the
steps ``k``. The known input ``u`` is optional: the estimators of the paper know no input,
so the cart-pole fleet fits the autonomous model ``x(k+1) ~ A x(k)`` and the unknown sine
and noise forces end up in the residual (:mod:`commsched.systems.cartpole`).

The residual statistics, mean ``mu_i`` and covariance ``Sigma_i``, are what the criteria of
the adaptive scheme take as the noise model (``docs/semantics.md``, Sec. 2.5 and 7).

Shapes follow the engine's axis order with the step axis of a log inserted:
``states`` is (R, T + 1, N, n) (runs, steps, systems, state), ``inputs`` (R, T, N, m).
All functions are pure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError

__all__ = ["LinearFit", "WindowFit", "fit_sums", "fit_transition", "fit_windows",
           "one_step_residuals", "residual_statistics", "spectral_radius", "window_sums"]

#: Largest condition number of a window's regressors for a well-posed fit: beyond it, half
#: of the float64 digits of the solution are noise.
WINDOW_CONDITION_LIMIT = 1e8


def _as_log(field: str, value: Any, *, lag: int) -> np.ndarray:
    """Validate a log of shape (T + lag, n) (one run of one system) or (R, T + lag, N, n).

    Three dimensions are refused on purpose: (R, T, n) and (T, N, n) cannot be told apart.
    """
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{field}: expected numbers, got {value!r} ({exc})") from None
    if array.ndim == 2:
        array = array[None, :, None, :]
    if array.ndim != 4:
        raise ConfigError(f"{field}: expected shape (steps, n) for one run of one system or "
                          f"(runs, steps, systems, n), got shape {array.shape}")
    if array.shape[1] < 1 + lag:
        raise ConfigError(f"{field}: expected at least {1 + lag} logged steps, got "
                          f"{array.shape[1]}")
    if not np.all(np.isfinite(array)):
        raise ConfigError(f"{field}: expected finite numbers, got non-finite entries (did a "
                          "simulation diverge?)")
    return array


def spectral_radius(A: np.ndarray) -> np.ndarray:
    """Largest absolute eigenvalue of each matrix.

    Parameters
    ----------
    A : ndarray, shape (..., n, n)

    Returns
    -------
    ndarray, shape (...)
    """
    return np.abs(np.linalg.eigvals(np.asarray(A, dtype=float))).max(axis=-1)


def one_step_residuals(states: np.ndarray, A: np.ndarray, inputs: np.ndarray | None = None,
                       B: np.ndarray | None = None) -> np.ndarray:
    """Residuals ``w(k) = x(k+1) - A x(k) - B u(k)`` of a model along logged trajectories.

    This is the quantity the engine propagates (``commsched.systems.base``): the remote
    estimator's one-step prediction error.

    Parameters
    ----------
    states : ndarray, shape (R, T + 1, N, n)
    A : ndarray, shape (n, n) or (N, n, n)
    inputs : ndarray, shape (R, T, N, m), optional
    B : ndarray, shape (n, m) or (N, n, m), optional
        Required with ``inputs``.

    Returns
    -------
    ndarray, shape (R, T, N, n)
    """
    states = np.asarray(states, dtype=float)
    A = np.broadcast_to(np.asarray(A, dtype=float),
                        (states.shape[2], states.shape[3], states.shape[3]))
    residual = states[:, 1:] - np.einsum("nij,rtnj->rtni", A, states[:, :-1])
    if inputs is not None:
        if B is None:
            raise ConfigError("B: expected the input matrix when inputs are given, got None")
        inputs = np.asarray(inputs, dtype=float)
        B = np.broadcast_to(np.asarray(B, dtype=float),
                            (states.shape[2], states.shape[3], inputs.shape[-1]))
        residual -= np.einsum("nij,rtnj->rtni", B, inputs)
    return residual


def residual_statistics(residuals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-system mean and covariance of residuals, pooled over runs and steps.

    Parameters
    ----------
    residuals : ndarray, shape (R, T, N, n)

    Returns
    -------
    mean : ndarray, shape (N, n)
    covariance : ndarray, shape (N, n, n)
        Sample covariance about the mean (``ddof = 1``), exactly symmetric.
    """
    residuals = np.asarray(residuals, dtype=float)
    R, T, N, n = residuals.shape
    flat = residuals.reshape(R * T, N, n)
    mean = flat.mean(axis=0)
    centred = flat - mean
    covariance = np.einsum("sni,snj->nij", centred, centred) / max(R * T - 1, 1)
    return mean, (covariance + np.swapaxes(covariance, -1, -2)) / 2


@dataclass(frozen=True, eq=False)
class LinearFit:
    """A least-squares fit ``x(k+1) ~ A x(k) [+ B u(k)]`` of ``N`` systems.

    Attributes
    ----------
    A : ndarray, shape (N, n, n)
        Identified transition matrices.
    B : ndarray, shape (N, n, m) or None
        Identified input matrices (``None`` when fitted without inputs).
    residual_mean : ndarray, shape (N, n)
        Mean ``mu_i`` of the residuals of the fit.
    residual_covariance : ndarray, shape (N, n, n)
        Covariance ``Sigma_i`` of the residuals of the fit (``ddof = 1``).
    samples : int
        Regression samples per system (runs times steps).
    rank : ndarray of int, shape (N,)
        Numerical rank of each system's regressor matrix (full rank: ``n + m``).
    residual_rms : ndarray, shape (N,)
        Root mean squared residual norm, ``sqrt(mean_k ||w(k)||^2)``.
    relative_residual : ndarray, shape (N,)
        ``||W||_F / ||X_next||_F``: the part of the next states the model does not explain.
    """

    A: np.ndarray
    B: np.ndarray | None
    residual_mean: np.ndarray
    residual_covariance: np.ndarray
    samples: int
    rank: np.ndarray
    residual_rms: np.ndarray
    relative_residual: np.ndarray

    @property
    def spectral_radius(self) -> np.ndarray:
        """Spectral radius of each identified ``A_i``, shape (N,)."""
        return spectral_radius(self.A)

    @property
    def spectral_norm(self) -> np.ndarray:
        """Spectral norm ``||A_i||`` (the norm of the paper's bounds), shape (N,)."""
        return np.linalg.norm(self.A, ord=2, axis=(-2, -1))

    @property
    def systems(self) -> int:
        """Number of systems ``N``."""
        return self.A.shape[0]

    def report(self) -> dict[str, Any]:
        """The fit as a JSON-ready dict: per-system lists and fleet-wide extremes."""
        trace = np.trace(self.residual_covariance, axis1=-2, axis2=-1)
        return {
            "samples_per_system": int(self.samples),
            "full_rank": bool(np.all(self.rank == self.A.shape[-1] + (
                0 if self.B is None else self.B.shape[-1]))),
            "residual_norm": (self.residual_rms * np.sqrt(self.samples)).tolist(),
            "residual_rms": self.residual_rms.tolist(),
            "relative_residual": self.relative_residual.tolist(),
            "relative_residual_max": float(self.relative_residual.max()),
            "spectral_radius": self.spectral_radius.tolist(),
            "spectral_radius_max": float(self.spectral_radius.max()),
            "spectral_norm": self.spectral_norm.tolist(),
            "residual_covariance_trace": trace.tolist(),
            "residual_mean_norm": np.linalg.norm(self.residual_mean, axis=-1).tolist(),
        }


def fit_transition(states: Any, inputs: Any = None) -> LinearFit:
    """Identify ``x(k+1) ~ A_i x(k) [+ B_i u(k)]`` per system by least squares.

    Each system is fitted on its own, pooling all runs; the regression is solved with
    :func:`numpy.linalg.lstsq` (an orthogonal factorisation, not the normal equations,
    so a poorly excited system loses accuracy gracefully instead of squaring its
    condition number).

    Parameters
    ----------
    states : array_like, shape (R, T + 1, N, n) or (T + 1, n)
        Logged states (runs, steps, systems, state); a 2-D array is one run of one system.
    inputs : array_like, shape (R, T, N, m) or (T, m), optional
        Known inputs applied between consecutive states; omit for an autonomous model.

    Returns
    -------
    LinearFit
        Identified matrices, the residual mean and covariance and the fit quality.

    Raises
    ------
    ConfigError
        When shapes disagree, entries are not finite, or some system's data do not excite
        every direction (rank-deficient regressors: the model would not be identifiable).

    Examples
    --------
    >>> import numpy as np
    >>> A = np.array([[0.9, 0.1], [0.0, 0.8]])
    >>> x = np.empty((50, 2)); x[0] = [1.0, -1.0]
    >>> rng = np.random.default_rng(0)
    >>> for k in range(49):
    ...     x[k + 1] = A @ x[k] + 0.1 * rng.standard_normal(2)
    >>> bool(np.allclose(fit_transition(x).A[0], A, atol=0.1))
    True
    """
    states = _as_log("states", states, lag=1)
    R, T1, N, n = states.shape
    T = T1 - 1
    regressors = states[:, :-1]
    m = 0
    if inputs is not None:
        inputs = _as_log("inputs", inputs, lag=0)
        if inputs.shape[:3] != (R, T, N):
            raise ConfigError(f"inputs: expected shape ({R}, {T}, {N}, m) to match states of "
                              f"shape {states.shape}, got {inputs.shape}")
        m = inputs.shape[-1]
        regressors = np.concatenate([regressors, inputs], axis=-1)
    targets = states[:, 1:]
    samples = R * T
    A = np.empty((N, n, n))
    B = np.empty((N, n, m)) if m else None
    rank = np.empty(N, dtype=int)
    for i in range(N):
        Z = regressors[:, :, i].reshape(samples, n + m)
        Y = targets[:, :, i].reshape(samples, n)
        theta, _, rank[i], _ = np.linalg.lstsq(Z, Y, rcond=None)
        if rank[i] < n + m:
            raise ConfigError(
                f"states: the data of system {i} do not excite every direction (regressor "
                f"rank {rank[i]} < {n + m}); log more runs, longer runs or add excitation")
        A[i] = theta[:n].T
        if B is not None:
            B[i] = theta[n:].T
    residuals = one_step_residuals(states, A, None if B is None else inputs, B)
    mean, covariance = residual_statistics(residuals)
    squared = np.einsum("rtni,rtni->n", residuals, residuals)
    target_squared = np.einsum("rtni,rtni->n", targets, targets)
    return LinearFit(
        A=A, B=B, residual_mean=mean, residual_covariance=covariance, samples=samples,
        rank=rank, residual_rms=np.sqrt(squared / samples),
        relative_residual=np.sqrt(squared / np.maximum(target_squared, np.finfo(float).tiny)))


@dataclass(frozen=True, eq=False)
class WindowFit:
    """Least-squares fits ``x(j+1) ~ A x(j)`` of ``M`` short logs, one system each.

    What a sensor re-identifies its model from after a detected change
    (:mod:`commsched.detection`): each log is one system's states over a window of ``L``
    transitions.

    Attributes
    ----------
    A : ndarray, shape (M, n, n)
        Identified transition matrices (meaningless where ``well_posed`` is False).
    residual_mean : ndarray, shape (M, n)
    residual_covariance : ndarray, shape (M, n, n)
        Sample covariance of the fit's residuals about their mean (``ddof = 1``).
    residual_sscp : ndarray, shape (M, n, n)
        ``sum_j u_j u_j'`` of the residuals ``u_j`` (not centred): the error matrix of the
        regression, for tests of ``A``.
    rank : ndarray of int, shape (M,)
        Numerical rank of each log's regressor matrix (full rank: ``n``).
    condition : ndarray, shape (M,)
        Condition number of each regressor matrix (inf where rank-deficient).
    well_posed : ndarray of bool, shape (M,)
        Full rank, condition number below :data:`WINDOW_CONDITION_LIMIT`, and at least
        ``2 n`` transitions, so that the residual covariance of a fitted ``A`` has at
        least ``n`` degrees of freedom and is positive definite.
    """

    A: np.ndarray
    residual_mean: np.ndarray
    residual_covariance: np.ndarray
    residual_sscp: np.ndarray
    rank: np.ndarray
    condition: np.ndarray
    well_posed: np.ndarray


def fit_windows(states: Any) -> WindowFit:
    """Identify ``x(j+1) ~ A x(j)`` by least squares on each of ``M`` logs at once.

    The batched counterpart of :func:`fit_transition` for many short logs (one system
    each, no inputs): the regression is solved through the singular value decomposition
    of each regressor matrix (the minimum-norm least-squares solution, as
    :func:`numpy.linalg.lstsq`), so that a rank-deficient log gives a finite answer that
    ``well_posed`` marks as unusable instead of an error.

    Parameters
    ----------
    states : array_like, shape (M, L + 1, n)
        ``M`` logs of ``L + 1`` consecutive states.

    Returns
    -------
    WindowFit

    Raises
    ------
    ConfigError
        When the logs have the wrong shape or non-finite entries.

    Examples
    --------
    >>> import numpy as np
    >>> A = np.array([[0.9, 0.2], [0.0, 0.7]])
    >>> rng = np.random.default_rng(0)
    >>> x = np.zeros((1, 201, 2))
    >>> for k in range(200):
    ...     x[0, k + 1] = A @ x[0, k] + 0.1 * rng.standard_normal(2)
    >>> fit = fit_windows(x)
    >>> bool(fit.well_posed[0]), bool(np.allclose(fit.A[0], A, atol=0.1))
    (True, True)
    """
    try:
        states = np.asarray(states, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"states: expected numbers, got {states!r} ({exc})") from None
    if states.ndim != 3 or states.shape[1] < 2:
        raise ConfigError(f"states: expected shape (logs, steps + 1, n) with at least 2 "
                          f"steps, got shape {states.shape}")
    if not np.all(np.isfinite(states)):
        raise ConfigError("states: expected finite numbers, got non-finite entries (did a "
                          "simulation diverge?)")
    M, L1, n = states.shape
    L = L1 - 1
    X, Y = states[:, :-1], states[:, 1:]
    U, singular, Vt = np.linalg.svd(X, full_matrices=False)      # (M, L, r), (M, r), (M, r, n)
    largest = singular[:, :1]
    cutoff = largest * max(L, n) * np.finfo(float).eps
    kept = singular > cutoff
    rank = kept.sum(axis=1)
    inverse = np.where(kept, 1.0 / np.where(kept, singular, 1.0), 0.0)
    # theta = V diag(1/s) U' Y, shape (M, n, n); A = theta'.
    theta = np.matmul(np.swapaxes(Vt, -1, -2),
                      inverse[:, :, None] * np.matmul(np.swapaxes(U, -1, -2), Y))
    A = np.swapaxes(theta, -1, -2)
    residuals = Y - np.matmul(X, theta)
    mean = residuals.mean(axis=1)
    centred = residuals - mean[:, None]
    covariance = np.matmul(np.swapaxes(centred, -1, -2), centred) / max(L - 1, 1)
    covariance = (covariance + np.swapaxes(covariance, -1, -2)) / 2
    sscp = np.matmul(np.swapaxes(residuals, -1, -2), residuals)
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.where(rank == n, largest[:, 0] / singular[:, -1], np.inf)
    well_posed = (rank == n) & (condition < WINDOW_CONDITION_LIMIT) & (L >= 2 * n)
    return WindowFit(A=A, residual_mean=mean, residual_covariance=covariance,
                     residual_sscp=sscp, rank=rank, condition=condition,
                     well_posed=well_posed)


def window_sums(states: Any) -> np.ndarray:
    """The sufficient statistics of ``M`` logs for :func:`fit_sums`.

    Parameters
    ----------
    states : array_like, shape (M, L + 1, n)

    Returns
    -------
    ndarray, shape (M, 3 n^2 + 2 n)
        Per log, with ``x_j`` the regressors and ``y_j = x_{j+1}`` the targets:
        ``sum x x'``, ``sum x y'``, ``sum y y'`` (row by row), ``sum x``, ``sum y``. The
        sensors of :mod:`commsched.detection` accumulate the same sums step by step.
    """
    states = np.asarray(states, dtype=float)
    M, _, n = states.shape
    X, Y = states[:, :-1], states[:, 1:]
    def outer(a, b):
        return np.matmul(np.swapaxes(a, -1, -2), b).reshape(M, n * n)
    return np.concatenate([outer(X, X), outer(X, Y), outer(Y, Y), X.sum(axis=1),
                           Y.sum(axis=1)], axis=1)


def fit_sums(sums: np.ndarray, length: int, state_dim: int) -> WindowFit:
    """:func:`fit_windows` from the sufficient statistics of the logs (:func:`window_sums`).

    The least-squares solution of the normal equations ``A' = (sum x x')^+ sum x y'``
    (pseudo-inverse, from the eigen-decomposition); the residual matrix is
    ``sum y y' - (sum x y')' A'``. Forming the normal equations squares the condition
    number, so a log is well-posed here when the condition number of ``sum x x'`` is below
    :data:`WINDOW_CONDITION_LIMIT` (that of the regressors below its square root, 1e4),
    besides full rank and ``L >= 2 n``.

    Parameters
    ----------
    sums : ndarray, shape (M, 3 n^2 + 2 n)
    length : int
        ``L``, the transitions in each log.
    state_dim : int
        ``n``.

    Returns
    -------
    WindowFit
    """
    sums = np.asarray(sums, dtype=float)
    n, L = state_dim, length
    M = sums.shape[0]
    sxx = sums[:, :n * n].reshape(M, n, n)
    sxy = sums[:, n * n:2 * n * n].reshape(M, n, n)
    syy = sums[:, 2 * n * n:3 * n * n].reshape(M, n, n)
    sx = sums[:, 3 * n * n:3 * n * n + n]
    sy = sums[:, 3 * n * n + n:]
    sxx = (sxx + np.swapaxes(sxx, -1, -2)) / 2
    values, vectors = np.linalg.eigh(sxx)
    largest = values[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.where(values[:, 0] > 0, largest / values[:, 0], np.inf)
    tolerance = np.maximum(largest, np.finfo(float).tiny) * n * np.finfo(float).eps * 10
    kept = values > tolerance[:, None]
    rank = kept.sum(axis=1)
    # The pseudo-inverse from the eigen-decomposition of the symmetric sum x x'.
    inverse = np.where(kept, 1.0 / np.where(kept, values, 1.0), 0.0)
    theta = np.matmul(vectors * inverse[:, None, :],
                      np.matmul(np.swapaxes(vectors, -1, -2), sxy))          # A'
    A = np.swapaxes(theta, -1, -2)
    sscp = syy - np.matmul(np.swapaxes(sxy, -1, -2), theta)
    sscp = (sscp + np.swapaxes(sscp, -1, -2)) / 2
    mean = (sy - np.matmul(A, sx[:, :, None])[:, :, 0]) / L
    covariance = (sscp - L * mean[:, :, None] * mean[:, None, :]) / max(L - 1, 1)
    covariance = (covariance + np.swapaxes(covariance, -1, -2)) / 2
    well_posed = (rank == n) & (condition < WINDOW_CONDITION_LIMIT) & (L >= 2 * n)
    return WindowFit(A=A, residual_mean=mean, residual_covariance=covariance,
                     residual_sscp=sscp, rank=rank, condition=np.sqrt(condition),
                     well_posed=well_posed)
