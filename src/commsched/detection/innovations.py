"""The innovations of a measuring sensor's filter, as its detector reads them.

A sensor that measures (:mod:`commsched.systems.sensing`) knows its filter's estimate
:math:`\\hat x(k)`, whose one-step residual under the model is

.. math::

    r(k) = \\hat x(k+1) - A \\hat x(k) = \\bar K \\nu(k+1), \\qquad \\nu \\sim
    \\mathcal N(0, S),

of covariance :math:`Q = \\bar K S \\bar K^\\top`, of rank ``p`` (the outputs) when
:math:`\\bar K` (n, p) has full column rank. The detector's statistic is the filter's
normalised innovation, recovered from the residual with the gain's pseudo-inverse:

.. math::

    s = r^\\top Q^+ r = \\nu^\\top S^{-1} \\nu \\quad (r = \\bar K \\nu), \\qquad
    Q^+ = \\bar K^{+\\top} S^{-1} \\bar K^+,

chi-square with ``p`` degrees of freedom. The detectors of both engines compute
:math:`s = \\lVert T (r - \\mu) \\rVert^2` with a lower-triangular ``T`` (the inverse Cholesky
factor for a positive definite covariance); here ``T`` is the lower-triangular factor of
:math:`Q^+ = T^\\top T` (of rank ``p``), from a QL decomposition, so that the same stage
computes the innovation's statistic. ``docs/semantics.md``, §10.7.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError

__all__ = ["check_gain_rank", "covariance_numbers", "filter_whitening", "innovation_basis",
           "lower_whitening", "truncated_model"]

#: Smallest singular value of a gain, relative to its largest, for a full column rank.
_GAIN_RANK_TOLERANCE = 1e-10


def lower_whitening(basis: np.ndarray) -> np.ndarray:
    """Lower-triangular ``T`` (M, n, n) with ``T' T = W' W`` for ``W`` (M, q, n), q <= n.

    ``[W; 0] = U T`` with ``U`` orthogonal (a QL decomposition, by the QR decomposition
    of the matrix with rows and columns reversed), so ``||T u|| = ||W u||`` for every
    ``u``. Rows are signed to give ``T`` a non-negative diagonal.
    """
    M, q, n = basis.shape
    padded = np.zeros((M, n, n))
    padded[:, :q] = basis
    _, upper = np.linalg.qr(padded[:, ::-1, ::-1])
    lower = np.ascontiguousarray(upper[:, ::-1, ::-1])
    signs = np.where(np.diagonal(lower, axis1=1, axis2=2) < 0, -1.0, 1.0)
    return lower * signs[:, :, None]


def filter_whitening(gain: np.ndarray, innovation: np.ndarray,
                     field: str = "sensing.C") -> np.ndarray:
    """The detector's whitening of a steady-state filter's residual ``K nu``.

    Parameters
    ----------
    gain : ndarray, shape (M, n, p)
        ``K``, of full column rank ``p <= n``.
    innovation : ndarray, shape (M, p, p)
        ``S``.
    field : str
        Named in the error for a gain of lower rank.

    Returns
    -------
    ndarray, shape (M, n, n)
        Lower-triangular ``T`` with ``T' T = K^+' S^-1 K^+ = (K S K')^+``, so that
        ``||T K nu||^2 = nu' S^-1 nu``.

    Raises
    ------
    ConfigError
        When some ``K`` has dependent columns (outputs of ``C`` that are combinations of
        others carry no innovation of their own).
    """
    check_gain_rank(gain, field)
    pseudo_inverse = np.linalg.pinv(gain)                            # (M, p, n)
    factor = np.linalg.cholesky(innovation)
    basis = np.linalg.solve(factor, pseudo_inverse)                  # chol(S)^-1 K^+
    return lower_whitening(basis)


def check_gain_rank(gain: np.ndarray, field: str = "sensing.C") -> None:
    """Refuse filters' gains ``K`` (M, n, p) of rank below ``min(n, p)``: the residual
    ``K nu`` would carry fewer dimensions of the innovation than the outputs (``p <= n``:
    dependent rows of ``C``) or than the states (``p > n``)."""
    singular = np.linalg.svd(gain, compute_uv=False)
    deficient = singular[:, -1] <= _GAIN_RANK_TOLERANCE * singular[:, 0]
    if np.any(deficient):
        raise ConfigError(f"{field}: change detection with measuring sensors needs a "
                          f"filter's gain of full rank {min(gain.shape[-2:])} (independent "
                          f"outputs: C of full row rank); the gain of model "
                          f"{int(np.flatnonzero(deficient)[0])} has a lower rank")


def innovation_basis(whitening: np.ndarray, rank: int) -> np.ndarray:
    """``W`` (M, q, n) with ``W' W = T' T`` for whitenings ``T`` (M, n, n) of rank ``q``:
    the coordinates in which the residual is the white innovation (the window tests')."""
    _, values, vectors = np.linalg.svd(whitening)
    return values[:, :rank, None] * vectors[:, :rank]


def truncated_model(covariance: np.ndarray, rank: int) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]:
    """The rank-``q`` part of residual covariances, for a model in innovation form.

    A refitted model's residual covariance is that of an estimated residual: of full rank
    although the filter's residual has rank ``q``. Its ``q`` largest eigenvalues and their
    vectors make the new model's covariance ``V Lambda V'`` and whitening
    (``T' T = V Lambda^-1 V'``).

    Parameters
    ----------
    covariance : ndarray, shape (M, n, n)
    rank : int

    Returns
    -------
    covariance : ndarray, shape (M, n, n)
    whitening : ndarray, shape (M, n, n)
        Lower-triangular.
    positive : ndarray of bool, shape (M,)
        Whether the ``q`` eigenvalues are positive (else the rows are meaningless).
    """
    values, vectors = np.linalg.eigh(0.5 * (covariance + np.swapaxes(covariance, -1, -2)))
    values, vectors = values[:, ::-1][:, :rank], vectors[:, :, ::-1][:, :, :rank]
    positive = values[:, -1] > 0.0
    safe = np.where(values > 0.0, values, 1.0)
    truncated = np.einsum("mik,mk,mjk->mij", vectors, values, vectors)
    basis = np.swapaxes(vectors, -1, -2) / np.sqrt(safe)[:, :, None]
    return truncated, lower_whitening(basis), positive


def covariance_numbers(state_dim: int, rank: int) -> int:
    """Numbers of a symmetric ``n x n`` covariance of rank ``q``: ``n q - q (q - 1) / 2``
    (``n (n + 1) / 2`` at full rank)."""
    return state_dim * rank - rank * (rank - 1) // 2
