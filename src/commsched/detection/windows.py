"""The window tests: from a window's sufficient statistics, whether (and how) a model
changed (:func:`select_models`), the stage's dismissals where a window completes
(:func:`dismissals`), and the tests' distributions under the model (the nulls)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..identification import WINDOW_CONDITION_LIMIT, fit_sums, window_sums
from .innovations import covariance_numbers, innovation_basis, truncated_model

__all__ = ["DISMISSED", "OUTCOMES", "POSTPONED", "REFINED", "REFITTED", "RESCALED",
           "ChiSquareNull", "SimulatedNull", "WindowOutcome", "dismissal_limits", "dismissals",
           "select_models"]

#: Outcomes of a window (``kind``): extended, alarm dismissed, rescaled, refitted.
POSTPONED, DISMISSED, RESCALED, REFITTED = -1, 0, 1, 2
#: A refinement of a re-identified model from the longer window (the log's kind).
REFINED = 3
#: The names of the outcomes, as the summary counts them.
OUTCOMES = {POSTPONED: "postponed", DISMISSED: "dismissed", RESCALED: "rescaled",
            REFITTED: "refitted", REFINED: "refined"}


@dataclass(frozen=True, eq=False)
class WindowOutcome:
    """What the windows of :func:`select_models` decided, one entry per window.

    ``kind`` is ``POSTPONED`` (-1), ``DISMISSED`` (0), ``RESCALED`` (1) or ``REFITTED``
    (2); for the last two ``A``, ``covariance``, ``mean`` and ``whitening`` (the inverse
    Cholesky factor of the covariance) are the new model and ``numbers`` the count of
    numbers to announce; ``moved`` says whether a rescaled model's mean was replaced and
    ``transition_changed`` whether the window rejected ``A``. The p-values are those of
    the three tests (NaN where given decisions skipped them).
    """

    kind: np.ndarray
    A: np.ndarray
    covariance: np.ndarray
    mean: np.ndarray
    whitening: np.ndarray
    numbers: np.ndarray
    moved: np.ndarray
    transition_changed: np.ndarray
    p_transition: np.ndarray
    p_scale: np.ndarray
    p_mean: np.ndarray


def _two_sided(dof: float, statistic: np.ndarray) -> np.ndarray:
    # scipy.special loads on the first p-value (``import commsched`` does not load scipy).
    from scipy.special import chdtr, chdtrc
    return np.minimum(1.0, 2.0 * np.minimum(chdtr(dof, statistic), chdtrc(dof, statistic)))


def _whiten(whitening: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """``T v`` for ``T`` (M, n, n) and vectors (M, n) or (M, L, n)."""
    if vectors.ndim == 2:
        return np.matmul(whitening, vectors[:, :, None])[:, :, 0]
    return np.matmul(vectors, np.swapaxes(whitening, -1, -2))


def _wilks_p_value(log_ratio: np.ndarray, responses: int, regressors: int,
                   error_dof: int) -> np.ndarray:
    """Upper tail of Wilks' ``Lambda(p, nu, q)`` at ``ln Lambda = log_ratio`` by Rao's F
    approximation (exact for ``p`` or ``q`` at most 2; measured sizes 1.2-1.4% at a
    nominal 1% on autoregressive windows of 10 to 50 steps)."""
    # scipy.special loads on the first p-value (``import commsched`` does not load scipy).
    from scipy.special import fdtrc
    p, q, nu = responses, regressors, error_dof
    product = p * q
    t = math.sqrt((product * product - 4) / (p * p + q * q - 5)) if p * p + q * q > 5 \
        else 1.0
    w = nu + q - (p + q + 1) / 2
    dof = w * t - product / 2 + 1
    if dof <= 0:
        return np.ones_like(log_ratio)
    root = np.exp(np.minimum(log_ratio, 0.0) / t)
    with np.errstate(divide="ignore", invalid="ignore"):
        statistic = (1.0 - root) / root * dof / product
    return np.where(np.isfinite(statistic), fdtrc(product, dof, np.maximum(statistic, 0.0)),
                    0.0)


@dataclass(frozen=True, eq=False)
class _WindowStatistics:
    """The three test statistics of windows under a model, and the least-squares fit."""

    fit: Any
    residual_sscp: np.ndarray     # (M, n, n) sum r r' of the residuals r = y - A x
    residual_sum: np.ndarray      # (M, n)
    log_ratio: np.ndarray         # ln det E - ln det E_0 (Wilks), 0 where unusable
    usable: np.ndarray            # both determinants positive
    scale: np.ndarray             # sum_j (r_j - mu)' Sigma^-1 (r_j - mu)
    mean_ratio: np.ndarray        # L (rbar - mu)' Sigma^-1 (rbar - mu) / (q c)
    rank: int                     # q, the residual's dimensions (n, or a filter's p)


def _weighted_trace(whitening: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``tr(T C T')`` per window: the sum of ``(T v)' (T v)`` over the vectors that make
    ``C``."""
    return np.einsum("mij,mij->m", np.matmul(whitening, matrix), whitening)


def _centred(sscp: np.ndarray, total: np.ndarray, centre: np.ndarray,
             length: int) -> np.ndarray:
    """``sum (r - c)(r - c)'`` from ``sum r r'`` and ``sum r``."""
    return (sscp - total[:, :, None] * centre[:, None, :] - centre[:, :, None] * total[:, None, :]
            + length * centre[:, :, None] * centre[:, None, :])


def _window_statistics(sums: np.ndarray, length: int, A: np.ndarray, mean: np.ndarray,
                       whitening: np.ndarray, rank: int | None = None) -> _WindowStatistics:
    """The tests' statistics from the windows' sufficient statistics
    (:func:`commsched.identification.window_sums`). With ``rank`` q < n (a measuring
    sensor's residual ``K nu``, whitening ``T`` of rank q) Wilks' ratio is that of the
    whitened residuals ``W r`` (``W' W = T' T``, q x n) regressed on the states."""
    M = sums.shape[0]
    n, L = A.shape[-1], length
    q = n if rank is None else rank
    fit = fit_sums(sums, L, n)
    sxx = sums[:, :n * n].reshape(M, n, n)
    sxy = sums[:, n * n:2 * n * n].reshape(M, n, n)
    syy = sums[:, 2 * n * n:3 * n * n].reshape(M, n, n)
    sx, sy = sums[:, 3 * n * n:3 * n * n + n], sums[:, 3 * n * n + n:]
    At = np.swapaxes(A, -1, -2)
    cross = np.matmul(A, sxy)
    sscp = syy - cross - np.swapaxes(cross, -1, -2) + np.matmul(np.matmul(A, sxx), At)
    sscp = (sscp + np.swapaxes(sscp, -1, -2)) / 2
    total = sy - np.matmul(A, sx[:, :, None])[:, :, 0]
    if q < n:
        # E_z = W E W' is the error matrix of the whitened residuals regressed on x.
        basis = innovation_basis(whitening, q)
        fit_matrix = basis @ fit.residual_sscp @ np.swapaxes(basis, -1, -2)
        model_matrix = basis @ sscp @ np.swapaxes(basis, -1, -2)
    else:
        fit_matrix, model_matrix = fit.residual_sscp, sscp
    with np.errstate(divide="ignore", invalid="ignore"):
        sign_fit, log_fit = np.linalg.slogdet(fit_matrix)
        sign_model, log_model = np.linalg.slogdet(model_matrix)
    usable = (sign_fit > 0) & (sign_model > 0)
    scale = _weighted_trace(whitening, _centred(sscp, total, mean, L))
    # The mean against the window's own scale about its mean (which may have changed too).
    average = total / L
    z_mean = _whiten(whitening, average - mean)
    own = _weighted_trace(whitening, _centred(sscp, total, average, L)) / (q * (L - 1)) \
        if L > 1 else np.full(M, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = L * np.einsum("mi,mi->m", z_mean, z_mean) / (q * own)
    return _WindowStatistics(fit=fit, residual_sscp=sscp, residual_sum=total,
                             log_ratio=np.where(usable, log_fit - log_model, 0.0),
                             usable=usable, scale=scale,
                             mean_ratio=np.where(np.isfinite(ratio), ratio, 0.0), rank=q)


class ChiSquareNull:
    """The window tests' distributions for a white Gaussian residual under the model:
    Wilks' ``Lambda(q, L - n, n)`` (Rao's F), the scale chi-square with ``q L`` degrees of
    freedom (two-sided), the mean ``F(q, q (L - 1))``, with ``q`` the residual's
    dimensions (``n``, or ``p`` for a measuring sensor's innovations)."""

    by = "chi-square"

    def p_values(self, statistics: _WindowStatistics, length: int, state_dim: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # scipy.special loads on the first p-value (``import commsched`` does not load scipy).
        from scipy.special import fdtrc
        n, q, L = state_dim, statistics.rank, length
        p_transition = np.where(statistics.usable, _wilks_p_value(
            statistics.log_ratio, q, n, L - n), 1.0)
        p_scale = _two_sided(q * L, statistics.scale)
        p_mean = fdtrc(q, q * max(L - 1, 1), statistics.mean_ratio)
        return p_transition, p_scale, p_mean


def _empirical_upper(null: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``P(null >= value)`` with the add-one rule, from sorted null samples."""
    above = null.size - np.searchsorted(null, values, side="left")
    return (1.0 + above) / (1.0 + null.size)


def _empirical_lower(null: np.ndarray, values: np.ndarray) -> np.ndarray:
    below = np.searchsorted(null, values, side="right")
    return (1.0 + below) / (1.0 + null.size)


def _stable_refits(fit: Any, A: np.ndarray, refit: np.ndarray) -> np.ndarray:
    """``refit`` without the well-posed fits whose ``A`` has a spectral radius of at least
    1 where the model's is below 1. Such a fit is far likelier an artefact (a window
    across a change, whose data no single ``A`` explains) than a change to unstable
    dynamics, and an estimator that predicts with it diverges between messages."""
    rows = np.flatnonzero(refit & fit.well_posed
                          & np.all(np.isfinite(fit.A), axis=(1, 2)))
    if not rows.size:
        return refit
    unstable = np.abs(np.linalg.eigvals(fit.A[rows])).max(axis=1) >= 1.0
    rows = rows[unstable]
    stable_before = np.abs(np.linalg.eigvals(A[rows])).max(axis=1) < 1.0
    out = refit.copy()
    out[rows[stable_before]] = False
    return out


def select_models(sums: np.ndarray, length: int, A: np.ndarray, covariance: np.ndarray,
                  mean: np.ndarray, whitening: np.ndarray, level: float, *,
                  decided: np.ndarray | None = None, moved: np.ndarray | None = None,
                  refit: bool = True, null: Any = None, rank: int | None = None
                  ) -> WindowOutcome:
    """Decide from each window whether (and how) the model changed.

    Three tests of the model in force ``(A, Sigma, mu)`` on the window's residuals
    ``r_j = x(j+1) - A x(j)``, each at a third of ``level`` (so that a window of a model
    that holds re-identifies it with probability at most ``level``):

    * the transition: Wilks' test of ``A`` against the least-squares fit (``Lambda =
      det E / det E_0`` with ``E`` the fit's and ``E_0`` the model's residual matrix,
      ``Lambda(n, L - n, n)`` under the model; Rao's F approximation);
    * the scale: ``sum_j (r_j - mu)' Sigma^-1 (r_j - mu)``, chi-square with ``n L``,
      two-sided;
    * the mean: ``L (rbar - mu)' Sigma^-1 (rbar - mu) / (n c)`` with ``c`` the window's
      own scale about ``rbar`` (so that a change of the scale alone does not reject the
      mean), ``F(n, n (L - 1))``.

    (Those are the distributions of :class:`ChiSquareNull`; ``null`` may give others,
    such as the simulated ones of :func:`calibrate_by_simulation`.)

    A rejected ``A`` gives the refitted model (the fit's ``A`` and the mean and covariance
    of its residuals; ``n^2 + n (n + 1) / 2 + n`` numbers), unless the fit's ``A`` is
    unstable where the model's is stable: that window gives the rescaled model (its
    covariance takes in the part of the residual the model's ``A`` does not predict).
    Else a rejected scale or mean
    gives the rescaled one: ``A`` kept, the mean replaced by ``rbar`` if it was rejected,
    ``Sigma`` times the mean normalised squared residual over ``n`` (1 number, plus ``n``
    for a new mean). Else the alarm is dismissed. A window whose fit is not well-posed
    (:attr:`~commsched.identification.WindowFit.well_posed`) is postponed.

    Parameters
    ----------
    sums : ndarray, shape (M, 3 n^2 + 2 n)
        The windows' sufficient statistics
        (:func:`~commsched.identification.window_sums`, accumulated by the sensors).
    length : int
        ``L``, the transitions of each window.
    A, covariance : ndarray, shape (M, n, n)
    mean : ndarray, shape (M, n)
    whitening : ndarray, shape (M, n, n)
        Inverse Cholesky factors of ``covariance``.
    level : float
    decided, moved : ndarray, optional
        Kinds (``RESCALED`` or ``REFITTED``) and mean replacements decided before (the
        refinement of a re-identified model): the tests are skipped and the model of that
        kind is estimated from the window.
    refit : bool
        False: a rejected ``A`` gives the rescaled model too (an interim model, whose
        covariance takes in the part of the residual the old ``A`` no longer predicts),
        for a refit from a longer window later.
    null : ChiSquareNull or SimulatedNull, optional
        The tests' distributions (default: chi-square).
    rank : int, optional
        ``q``, the dimensions of the residual under the model (default ``n``). A measuring
        sensor's residual ``K nu`` has ``q = p``: its covariance is singular and
        ``whitening`` is the lower-triangular factor of its pseudo-inverse
        (:mod:`~commsched.detection.innovations`); the tests count ``q`` dimensions
        (Wilks' test on the whitened residuals), a rescaled covariance is divided by
        ``q L`` and a refitted one is the rank-``q`` part of the fit's
        (:func:`~commsched.detection.innovations.truncated_model`; ``n q - q (q - 1) / 2``
        numbers for it).

    Returns
    -------
    WindowOutcome
    """
    M, n, L = sums.shape[0], A.shape[-1], length
    q = n if rank is None else rank
    statistics = _window_statistics(sums, L, A, mean, whitening, q)
    fit = statistics.fit
    average = statistics.residual_sum / L
    if decided is None:
        p_transition, p_scale, p_mean = (null or ChiSquareNull()).p_values(statistics, L, n)
        # The three tests share the level (Bonferroni): a window of an unchanged model
        # re-identifies it with probability at most ``level``.
        each = level / 3
        changed = p_transition < each
        refit = _stable_refits(fit, A, changed) if refit else np.zeros(M, dtype=bool)
        noise = ~refit & (changed | (p_scale < each) | (p_mean < each))
        moved = noise & (p_mean < each)
    else:
        p_transition = p_scale = p_mean = np.full(M, np.nan)
        changed = decided == REFITTED
        refit = _stable_refits(fit, A, changed)
        noise = (decided == RESCALED) | (changed & ~refit)
        moved = noise & np.asarray(moved, dtype=bool)
    kind = np.full(M, DISMISSED)
    kind[refit] = REFITTED
    kind[noise] = RESCALED
    new_A = A.copy()
    new_covariance = covariance.copy()
    new_mean = mean.copy()
    new_whitening = whitening.copy()
    numbers = np.zeros(M, dtype=np.int64)
    # Rescaled: A kept; the mean replaced where it was rejected; Sigma times the mean
    # normalised squared residual about that mean, over n.
    new_mean[moved] = average[moved]
    factor = _weighted_trace(whitening, _centred(statistics.residual_sscp,
                                                  statistics.residual_sum, new_mean, L)) \
        / (q * L)
    scaled = noise & (factor > 0) & np.isfinite(factor)
    new_covariance[scaled] = covariance[scaled] * factor[scaled, None, None]
    new_whitening[scaled] = whitening[scaled] / np.sqrt(factor[scaled])[:, None, None]
    numbers[noise] = 1 + n * moved[noise]
    kind[noise & ~scaled] = POSTPONED
    # Refitted: the fit's A and its residuals' statistics.
    rows = np.flatnonzero(refit & fit.well_posed)
    if rows.size and q < n:
        truncated, factors, positive = truncated_model(fit.residual_covariance[rows], q)
        kind[rows[~positive]] = POSTPONED
        good = rows[positive]
        new_A[good] = fit.A[good]
        new_mean[good] = fit.residual_mean[good]
        new_covariance[good] = truncated[positive]
        new_whitening[good] = factors[positive]
        numbers[good] = n * n + covariance_numbers(n, q) + n
    elif rows.size:
        try:
            factors = np.linalg.cholesky(fit.residual_covariance[rows])
        except np.linalg.LinAlgError:
            kind[rows] = POSTPONED
        else:
            new_A[rows] = fit.A[rows]
            new_mean[rows] = fit.residual_mean[rows]
            new_covariance[rows] = fit.residual_covariance[rows]
            new_whitening[rows] = np.linalg.inv(factors)
            numbers[rows] = n * n + n * (n + 1) // 2 + n
    kind[~fit.well_posed] = POSTPONED
    return WindowOutcome(kind=kind, A=new_A, covariance=new_covariance, mean=new_mean,
                         whitening=np.tril(new_whitening), numbers=numbers, moved=moved,
                         transition_changed=changed, p_transition=p_transition,
                         p_scale=p_scale, p_mean=p_mean)


def dismissal_limits(null: Any, length: int, state_dim: int, level: float,
                     rank: int | None = None) -> np.ndarray:
    """Critical values for dismissing an alarm where a window completes (in the sensors'
    stage, :func:`dismissals`): ``[smallest Wilks ratio, scale low, scale high, largest
    mean ratio, window length, smallest pivot ratio]``. A window whose tests all pass them
    is dismissed there; any other goes to :func:`select_models`. The stage's tests are
    those of a residual of full rank: for a residual of ``rank`` below ``n`` (a measuring
    sensor's) no window length matches, and every window goes to :func:`select_models`."""
    n, L = state_dim, length
    each = level / 3
    if L < 2 * n or (rank is not None and rank < n):
        return np.array([np.inf, 0.0, 0.0, 0.0, -1.0, 1.0])
    if isinstance(null, SimulatedNull):
        log_ratio, scale, mean_ratio = null._samples(L)
        lowest = math.exp(float(np.quantile(log_ratio, each))) if log_ratio.size else np.inf
        return np.array([lowest, float(np.quantile(scale, each / 2)),
                         float(np.quantile(scale, 1 - each / 2)),
                         float(np.quantile(mean_ratio, 1 - each)), float(L),
                         1.0 / WINDOW_CONDITION_LIMIT])
    # scipy.special loads on the first p-value (``import commsched`` does not load scipy).
    from scipy.special import chdtri, fdtri
    low, high = -1.0, 0.0
    while _wilks_p_value(np.array([low]), n, n, L - n)[0] >= each:
        low *= 2.0
    for _ in range(80):
        middle = 0.5 * (low + high)
        if _wilks_p_value(np.array([middle]), n, n, L - n)[0] >= each:
            high = middle
        else:
            low = middle
    # Dismiss only clearly inside: the root's upper end.
    return np.array([math.exp(high), float(chdtri(n * L, 1 - each / 2)),
                     float(chdtri(n * L, each / 2)), float(fdtri(n, n * (L - 1), 1 - each)),
                     float(L), 1.0 / WINDOW_CONDITION_LIMIT])


def dismissals(sums: np.ndarray, A: np.ndarray, whitening: np.ndarray, mean: np.ndarray,
               length: int, limits: np.ndarray) -> np.ndarray:
    """The stage's verdict on complete windows: 1 dismissed (every test passes its
    critical value), 2 for :func:`select_models` to decide.

    The numpy form of :func:`commsched._fast.detection.decide_window`, operation for
    operation (explicit Cholesky factors, the Wilks ratio as a product of squared ratios
    of their diagonals), so that both engines dismiss the same alarms.

    Parameters
    ----------
    sums : ndarray, shape (M, 3 n^2 + 2 n)
    A, whitening : ndarray, shape (M, n, n)
    mean : ndarray, shape (M, n)
    length : int
    limits : ndarray, shape (6,)
        From :func:`dismissal_limits`.
    """
    M = sums.shape[0]
    n = A.shape[-1]
    nn = n * n
    verdict = np.full(M, 2, dtype=np.uint8)
    if M == 0:
        return verdict
    ok = np.ones(M, dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        S = [sums[:, j] for j in range(sums.shape[1])]
        P = [[None] * n for _ in range(n)]
        Q = [[None] * n for _ in range(n)]
        for p in range(n):
            for q in range(n):
                acc = A[:, p, 0] * S[nn + q]
                acc2 = A[:, p, 0] * S[q]
                for m in range(1, n):
                    acc = acc + A[:, p, m] * S[nn + m * n + q]
                    acc2 = acc2 + A[:, p, m] * S[m * n + q]
                P[p][q], Q[p][q] = acc, acc2
        E0 = [[None] * n for _ in range(n)]
        for p in range(n):
            for q in range(p + 1):
                acc = Q[p][0] * A[:, q, 0]
                for m in range(1, n):
                    acc = acc + Q[p][m] * A[:, q, m]
                E0[p][q] = ((S[2 * nn + p * n + q] - P[p][q]) - P[q][p]) + acc

        def cholesky(entry):
            factor = [[None] * n for _ in range(n)]
            good = np.ones(M, dtype=bool)
            for q in range(n):
                d = entry(q, q)
                for m in range(q):
                    d = d - factor[q][m] * factor[q][m]
                good &= d > 0.0
                factor[q][q] = np.sqrt(np.where(d > 0.0, d, 1.0))
                for p in range(q + 1, n):
                    v = entry(p, q)
                    for m in range(q):
                        v = v - factor[p][m] * factor[q][m]
                    factor[p][q] = v / factor[q][q]
            return factor, good

        L0, good0 = cholesky(lambda p, q: E0[p][q])
        Lx, goodx = cholesky(lambda p, q: S[p * n + q])
        ok &= good0 & goodx
        smallest = Lx[0][0]
        largest = Lx[0][0]
        for q in range(1, n):
            smallest = np.minimum(smallest, Lx[q][q])
            largest = np.maximum(largest, Lx[q][q])
        ok &= (smallest / largest) * (smallest / largest) > limits[5]
        theta = [[None] * n for _ in range(n)]
        for q in range(n):
            for p in range(n):
                v = S[nn + p * n + q]
                for m in range(p):
                    v = v - Lx[p][m] * theta[m][q]
                theta[p][q] = v / Lx[p][p]
            for p in range(n - 1, -1, -1):
                v = theta[p][q]
                for m in range(n - 1, p, -1):
                    v = v - Lx[m][p] * theta[m][q]
                theta[p][q] = v / Lx[p][p]
        E = [[None] * n for _ in range(n)]
        for p in range(n):
            for q in range(p + 1):
                acc = S[nn + p] * theta[0][q]
                for m in range(1, n):
                    acc = acc + S[nn + m * n + p] * theta[m][q]
                E[p][q] = S[2 * nn + p * n + q] - acc
        LE, goodE = cholesky(lambda p, q: E[p][q])
        ok &= goodE
        ratio = np.ones(M)
        for q in range(n):
            f = LE[q][q] / L0[q][q]
            ratio = ratio * (f * f)
        ok &= ratio >= limits[0]
        total, average = [], []
        for p in range(n):
            acc = A[:, p, 0] * S[3 * nn]
            for m in range(1, n):
                acc = acc + A[:, p, m] * S[3 * nn + m]
            total.append(S[3 * nn + n + p] - acc)
            average.append(total[p] / length)
        scale = np.zeros(M)
        spread = np.zeros(M)
        for p in range(n):
            for j in range(n):
                for q in range(n):
                    e0 = E0[j][q] if q <= j else E0[q][j]
                    c = ((e0 - total[j] * mean[:, q]) - mean[:, j] * total[q]) \
                        + (length * mean[:, j]) * mean[:, q]
                    c2 = e0 - total[j] * average[q]
                    scale = scale + (whitening[:, p, j] * c) * whitening[:, p, q]
                    spread = spread + (whitening[:, p, j] * c2) * whitening[:, p, q]
        ok &= (limits[1] <= scale) & (scale <= limits[2])
        offset = np.zeros(M)
        for p in range(n):
            acc = np.zeros(M)
            for j in range(n):
                acc = acc + whitening[:, p, j] * (average[j] - mean[:, j])
            offset = offset + acc * acc
        own = spread / (n * (length - 1))
        ok &= (length * offset) / (n * own) <= limits[3]
    verdict[ok] = 1
    return verdict



class SimulatedNull:
    """The window tests' distributions from windows of a simulated plant without changes
    (under its model of step 0): empirical p-values with the add-one rule, per window
    length (computed when a length is first needed)."""

    by = "simulation"

    def __init__(self, states: np.ndarray, A: np.ndarray, mean: np.ndarray,
                 whitening: np.ndarray, rank: int | None = None) -> None:
        # states (R, T + 1, N, n); per-system model arrays (N, ...); the residual's rank.
        self._states, self._A, self._mean, self._whitening = states, A, mean, whitening
        self._rank = rank
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _samples(self, length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if length not in self._cache:
            R, T1, N, n = self._states.shape
            blocks = (T1 - 1) // length
            if blocks < 1:
                raise ConfigError(f"detection.window: {length} steps are longer than the "
                                  f"simulated calibration runs ({T1 - 1} steps)")
            windows = np.stack([self._states[:, b * length:(b + 1) * length + 1]
                                for b in range(blocks)], axis=1)   # (R, B, L+1, N, n)
            windows = np.moveaxis(windows, 3, 2).reshape(-1, length + 1, n)
            systems = np.tile(np.arange(N), R * blocks)
            statistics = _window_statistics(window_sums(windows), length,
                                            self._A[systems], self._mean[systems],
                                            self._whitening[systems], self._rank)
            self._cache[length] = (np.sort(statistics.log_ratio[statistics.usable]),
                                   np.sort(statistics.scale), np.sort(statistics.mean_ratio))
        return self._cache[length]

    def p_values(self, statistics: _WindowStatistics, length: int, state_dim: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        log_ratio, scale, mean_ratio = self._samples(length)
        # A smaller log ratio (the fit explains much more) speaks against A.
        p_transition = np.where(statistics.usable, _empirical_lower(log_ratio,
                                                                     statistics.log_ratio),
                                1.0)
        p_scale = np.minimum(1.0, 2.0 * np.minimum(
            _empirical_upper(scale, statistics.scale),
            _empirical_lower(scale, statistics.scale)))
        p_mean = _empirical_upper(mean_ratio, statistics.mean_ratio)
        return p_transition, p_scale, p_mean
