"""The remote estimator's Kalman filter with intermittent observations: its exact expected
error under round-robin and Bernoulli loss.

With ``filtering = "estimator"`` a sensor sends its raw measurement ``y = C x + r`` and the
remote estimator runs a Kalman filter whose update happens on delivery only (Sinopoli et
al., "Kalman filtering with intermittent observations", IEEE TAC 2004). Under round-robin
at ``delta = 0`` its expected error is known exactly and is finite iff
``p rho(A)^(2T) < 1`` (``docs/semantics.md``, §10.6); ``commsched advise`` prints it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .bounds import distinct_models

__all__ = ["intermittent_filter_expectation"]


def _stein(F: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``Y = sum_j F^j M F^jT``, the solution of ``Y = F Y F^T + M`` (``rho(F) < 1``)."""
    n = F.shape[0]
    vector = np.linalg.solve(np.eye(n * n) - np.kron(F, F), M.reshape(-1))
    Y = vector.reshape(n, n)
    return 0.5 * (Y + Y.T)


def _updated_mean(A_T: np.ndarray, W_T: np.ndarray, C: np.ndarray, R: np.ndarray, loss: float,
                  tolerance: float, atoms_max: int = 4000) -> np.ndarray:
    """``E[u]``, the stationary mean of the covariance just after a delivered measurement.

    Between two deliveries the slot's covariance is propagated ``J + 1`` times by
    ``Phi(Y) = A^T Y A^TT + W_T`` (``J ~ Geometric``: ``J`` lost messages, probability
    ``(1 - p) p^J``), then updated: ``u' = U(Phi^(J+1)(u))``. The law of ``u`` is iterated
    as weighted atoms (all of a step's children in one batch), until its mean settles to
    ``tolerance`` (at most 300 iterations). Atoms closer than a grid (relative 1e-6,
    coarser if there would be more than ``atoms_max``) are merged into their weighted mean:
    the means of the linear propagation are kept exactly, and the update's are off by the
    second order of the merged spread.
    """
    n = W_T.shape[0]

    def phi(Y):
        return np.einsum("ij,mjk,lk->mil", A_T, Y, A_T) + W_T

    def update(prior):
        PC = prior @ C.T
        S = np.einsum("pi,miq->mpq", C, PC) + R
        posterior = prior - PC @ np.linalg.solve(S, np.swapaxes(PC, -1, -2))
        return 0.5 * (posterior + np.swapaxes(posterior, -1, -2))

    u = np.zeros((1, n, n))
    for _ in range(10_000):            # the lossless fixed point: the first atom
        nxt = update(phi(u))
        if np.allclose(nxt, u, rtol=1e-15, atol=0.0):
            break
        u = nxt
    if loss <= 0.0:
        return u[0]
    # Children with more losses than `terms` weigh below 1e-17 (renormalised away).
    terms = int(np.ceil(np.log(1e-17) / np.log(loss))) + 1
    weights, values = np.ones(1), u
    mean = u[0]
    scale = max(float(np.abs(u).max()), 1e-300)
    grid = 1e-6
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(300):
            children, child_weights = [], []
            Y, w = phi(values), weights * (1.0 - loss)
            for _ in range(terms):
                finite = np.all(np.isfinite(Y), axis=(1, 2))
                if not finite.any():
                    break
                children.append(update(Y[finite]))
                child_weights.append(w[finite])
                Y, w = phi(Y), w * loss
            values = np.concatenate(children)
            weights = np.concatenate(child_weights)
            while True:
                keys = np.round(values.reshape(len(values), -1) / (scale * grid))
                _, inverse, counts = np.unique(keys, axis=0, return_inverse=True,
                                               return_counts=True)
                if counts.size <= atoms_max:
                    break
                grid *= 4.0
            inverse = inverse.reshape(-1)
            total = np.bincount(inverse, weights=weights)
            merged = np.stack([np.bincount(inverse, weights=weights * values[:, i, j])
                               for i in range(n) for j in range(n)], axis=-1)
            values = (merged / total[:, None]).reshape(-1, n, n)
            weights = total / total.sum()
            new_mean = np.einsum("m,mij->ij", weights, values)
            if np.abs(new_mean - mean).max() <= tolerance * scale:
                return new_mean
            mean = new_mean
    return mean


def intermittent_filter_expectation(A: np.ndarray, covariance: np.ndarray, C: np.ndarray,
                                    R: np.ndarray, period: int, loss: Any = 0.0,
                                    tolerance: float = 1e-9
                                    ) -> tuple[np.ndarray, np.ndarray]:
    """Exact expected squared error of a remote Kalman filter with intermittent
    observations under round-robin at ``delta = 0`` and Bernoulli loss.

    The sensor of system ``i`` sends its raw measurement ``y = C x + r`` in its slot, every
    ``period`` (``T``) steps; a message is lost with probability ``p``; the remote filter
    updates its covariance on delivery only. With ``X`` the covariance after a slot (updated
    or not) and ``u`` the one just after the last delivery, ``X = Phi^J(u)`` with ``J`` the
    losses since (``P(J = j) = (1 - p) p^j``, independent of ``u``), ``Phi^j`` linear, so

    .. math::

        E[X] = (1 - p) \\sum_j (\\sqrt p\\,A^T)^j E[u] (\\sqrt p\\,A^T)^{j\\top}
             + p \\sum_j (\\sqrt p\\,A^T)^j W_T (\\sqrt p\\,A^T)^{j\\top},

    with :math:`W_h = \\sum_{j<h} A^j \\Sigma A^{j\\top}`: finite iff
    :math:`p \\rho(A)^{2T} < 1` (Sinopoli et al., "Kalman filtering with intermittent
    observations", IEEE TAC 2004, for an invertible ``C``), infinite otherwise. ``E[u]``
    is the stationary mean of the update chain (:func:`_updated_mean`, to ``tolerance``).

    Parameters
    ----------
    A, covariance, C, R : ndarray
        The systems and their sensors, as for
        :func:`~commsched.systems.sensing.steady_filter`.
    period : int
        ``T``, the steps between a system's slots.
    loss : float or ndarray of shape (N,)
        Bernoulli loss probability per message.
    tolerance : float
        Relative accuracy of ``E[u]``.

    Returns
    -------
    before_slot : ndarray, shape (N,)
        ``E tr P`` at a slot step, before its message (the largest of the cycle).
    long_run : ndarray, shape (N,)
        The long-run mean over steps of ``E||x - x_remote||^2``.
    """
    covariance = np.asarray(covariance, dtype=float)
    systems, n = covariance.shape[0], covariance.shape[-1]
    A_all = np.broadcast_to(np.asarray(A, dtype=float), (systems, n, n))
    C = np.asarray(C, dtype=float)
    C_all = np.broadcast_to(C, (systems, *C.shape[-2:]))
    loss_all = np.broadcast_to(np.asarray(loss, dtype=float), (systems,))
    first, model = distinct_models(A, covariance, R, loss_all,
                                   *([C_all] if C.ndim == 3 else []))
    before = np.empty(first.size)
    long_run = np.empty(first.size)
    for row, index in enumerate(first):
        a, sigma, c, r, p = (A_all[index], covariance[index], C_all[index], R[index],
                             float(loss_all[index]))
        powers = [np.eye(n)]
        for _ in range(period):
            powers.append(a @ powers[-1])
        W = [np.zeros((n, n))]
        for h in range(period):
            W.append(W[-1] + powers[h] @ sigma @ powers[h].T)
        A_T = powers[period]
        radius = float(np.abs(np.linalg.eigvals(A_T)).max())
        if p >= 1.0 or p * radius ** 2 >= 1.0:
            before[row] = long_run[row] = np.inf
            continue
        mean_u = _updated_mean(A_T, W[period], c, r, p, tolerance)
        F = np.sqrt(p) * A_T
        X = (1.0 - p) * _stein(F, mean_u) + (p * _stein(F, W[period]) if p > 0 else 0.0)
        traces = [np.trace(powers[h] @ X @ powers[h].T + W[h]) for h in range(1, period + 1)]
        before[row] = traces[-1]
        long_run[row] = float(np.mean(traces))
    return before[model], long_run[model]
