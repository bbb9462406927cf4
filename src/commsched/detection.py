"""Change detection at the sensors and re-identification: adaptation without an oracle.

The paper assumes that a change of the dynamics is known and the new model given. Here each
sensor finds out by itself (``docs/semantics.md``, Sec. 8):

**Detector.** The sensor sees its state every step, so it sees the one-step residual of its
current model ``(A_d, Sigma_d, mu_d)``,

.. math::

    r_i(k) = x_i(k+1) - A_{d,i} x_i(k), \\qquad
    s_i(k) = (r_i(k) - \\mu_{d,i})' \\Sigma_{d,i}^{-1} (r_i(k) - \\mu_{d,i}),

which is chi-square with ``n`` degrees of freedom while the model holds. A two-sided CUSUM
on ``s`` (the log-likelihood ratio of a covariance scaled by ``shift`` up or down) raises an
alarm when either side crosses its threshold; a change of ``A`` or of the noise mean shows
as larger residuals, so the upper side sees it too. The thresholds are calibrated by that
known distribution (a Markov-chain evaluation of the average run length, Brook and Evans
1972), each side to twice the average run length ``1 / false_alarm_rate``.

**Re-identification.** An alarm opens a window: the next ``window`` transitions of that
system, during which its detector waits and its sensor accumulates the window's sufficient
statistics. When it is complete, least squares
(:func:`commsched.identification.fit_sums`) and three tests sharing ``test_level`` decide:
if the window rejects the current ``A`` (Wilks' test), the model is refitted (``A``,
``Sigma``, ``mu``); else if it rejects the noise scale or mean, the covariance is rescaled
(and the mean replaced); else the alarm is dismissed and nothing changes. Most dismissals
are decided where the window completes (:func:`dismissals`, in both engines' stages). A
window too short or too poor for a well-posed fit is extended by another ``window``
steps, with a :class:`~commsched.errors.DetectionWarning`.

**Announcement.** The sensor's detector uses a new model at once; the remote estimator
only when the model has arrived: it takes the place of the state in that system's next
``m`` delivered messages (``m = ceil(numbers / n)`` for ``announcement = "auto"``), which
do not reset the error. Until then sensor and estimator predict with the old model.

The detector and the re-identification see only the plant's states, so they are the same
for every policy of a simulation (common random numbers); only the announcements depend on
the policy. Both engines run this module's stages with the same floating-point operations
in the same order (the compiled one in :mod:`commsched._fast.detection`).
"""

from __future__ import annotations

import copy
import functools
import math
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError, DetectionWarning, check_choice, check_int, check_real
from .identification import WINDOW_CONDITION_LIMIT
from .systems.base import Plant, SystemParameters, noise_factor

__all__ = ["CALIBRATIONS", "CHANGES", "DETECTION_METHODS", "CusumDesign", "DetectionRun",
           "DetectionSettings", "calibrate_by_simulation", "changeless_plant", "cusum_design",
           "cusum_run_length", "declared_changes", "detected", "detection_statistics",
           "dismissals",
           "run_detectors", "select_models", "state_trajectory"]

#: Values of a policy's ``changes`` option: how its estimators learn of a change.
CHANGES = ("known", "detected")
#: Values of ``[detection] method``.
DETECTION_METHODS = ("cusum",)
#: Values of ``[detection] calibration``.
CALIBRATIONS = ("chi-square", "simulation")
#: Range of ``false_alarm_rate`` (per system per step) that the calibration covers.
RATE_RANGE = (1e-7, 0.1)
#: States of the Markov chain that evaluates a CUSUM's average run length.
_ARL_STATES = 200
#: Outcomes of a window (``kind``): extended, alarm dismissed, rescaled, refitted.
POSTPONED, DISMISSED, RESCALED, REFITTED = -1, 0, 1, 2
#: A refinement of a re-identified model from the longer window (the log's kind).
REFINED = 3
#: Sensors (consecutive systems of a run) whose windows take slots from one pool, in
#: chunks of consecutive slots, so that their sums lie close together.
_REGION_SYSTEMS, _CHUNK_SLOTS = 1024, 16
#: Bits of a detector's status: its model's A differs from the plant's, it is a
#: re-identified model, a window is collecting (0: the model of step 0, nothing to do).
FLAG, POOLED, WINDOW = np.uint8(1), np.uint8(2), np.uint8(4)
_OUTCOMES = {POSTPONED: "postponed", DISMISSED: "dismissed", RESCALED: "rescaled",
             REFITTED: "refitted", REFINED: "refined"}


# -- settings ------------------------------------------------------------------------------

@dataclass(frozen=True)
class DetectionSettings:
    """The ``[detection]`` table: how the sensors detect changes and re-identify.

    Parameters
    ----------
    method : {"cusum"}
        The detector: a two-sided CUSUM on the normalised squared residual.
    false_alarm_rate : float
        Alarms per system per step while the model holds (the inverse of the average
        run length to a false alarm), in ``[1e-7, 0.1]``.
    window : int
        Transitions of data after an alarm from which the model is re-identified.
    shift : float
        The covariance ratio the CUSUM is tuned to (up and down), > 1.
    test_level : float
        Level of the tests that decide, from the window, whether the model changed (shared
        by the three: each at a third of it).
    announcement : int or "auto"
        Messages a new model takes in place of states: ``"auto"``, as many as its numbers
        need (``n`` numbers a message, like a state), except a new scale of the covariance
        (one number), which rides on the system's next delivered state message; or a
        fixed count for every model (0: announced for free, at once).
    refine_window : int
        0 (default), or the steps since the alarm after which a re-identified model is
        re-identified once more, of the same kind, from all of them (> ``window``): a
        short ``window`` reacts fast, the longer one makes the model, and the detector's
        calibration on it, more accurate.
    calibration : {"chi-square", "simulation"}
        How the CUSUM's thresholds and the window tests' distributions are found: from
        the chi-square distribution of a white Gaussian residual under the model (the
        default), or from simulated runs of the plant without its changes (for residuals
        that are not white or not Gaussian, such as the cart-poles' identified models):
        see :func:`calibrate_by_simulation`.
    """

    method: str = "cusum"
    false_alarm_rate: float = 1e-3
    window: int = 50
    shift: float = 2.0
    test_level: float = 0.01
    announcement: int | str = "auto"
    refine_window: int = 0
    calibration: str = "chi-square"

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "method", check_choice("detection.method", self.method,
                                          DETECTION_METHODS))
        rate = check_real("detection.false_alarm_rate", self.false_alarm_rate, minimum=0.0,
                          strict=True)
        if not RATE_RANGE[0] <= rate <= RATE_RANGE[1]:
            raise ConfigError(f"detection.false_alarm_rate: expected a rate per system per "
                              f"step in [{RATE_RANGE[0]:g}, {RATE_RANGE[1]:g}], got {rate:g}")
        set_(self, "false_alarm_rate", rate)
        set_(self, "window", check_int("detection.window", self.window, minimum=1))
        set_(self, "shift", check_real("detection.shift", self.shift, minimum=1.0,
                                       strict=True))
        level = check_real("detection.test_level", self.test_level, minimum=0.0, strict=True)
        if level >= 0.5:
            raise ConfigError(f"detection.test_level: expected a level in (0, 0.5), got "
                              f"{level:g}")
        set_(self, "test_level", level)
        if self.announcement != "auto":
            set_(self, "announcement", check_int(
                "detection.announcement", self.announcement, minimum=0)
                if not isinstance(self.announcement, str) else check_choice(
                "detection.announcement", self.announcement, ("auto",)))
        refine = check_int("detection.refine_window", self.refine_window, minimum=0)
        if 0 < refine <= self.window:
            raise ConfigError(f"detection.refine_window: expected 0 (no refinement) or more "
                              f"steps than detection.window = {self.window}, got {refine}")
        set_(self, "refine_window", refine)
        set_(self, "calibration", check_choice("detection.calibration", self.calibration,
                                               CALIBRATIONS))

    def messages(self, numbers: int, state_dim: int) -> int:
        """Messages that announcing ``numbers`` numbers takes in place of states (``n``
        numbers a message); -1: it rides on the next delivered state message (``"auto"``
        and a single number, the new scale of a rescaled covariance)."""
        if self.announcement == "auto":
            return -1 if numbers <= 1 else -(-numbers // state_dim)
        return int(self.announcement)

    def to_dict(self) -> dict[str, Any]:
        """The settings as plain data (the resolved ``[detection]`` table)."""
        return {"method": self.method, "false_alarm_rate": self.false_alarm_rate,
                "window": self.window, "shift": self.shift, "test_level": self.test_level,
                "announcement": self.announcement, "refine_window": self.refine_window,
                "calibration": self.calibration}


# -- calibration ---------------------------------------------------------------------------

@dataclass(frozen=True)
class CusumDesign:
    """Reference values and thresholds of the two-sided CUSUM for ``n`` dimensions.

    The upper side accumulates ``s - reference_up`` and the lower one
    ``reference_low - s``, each kept at or above zero; an alarm is raised when a side
    exceeds its threshold. With ``c`` the shift, the references are the points where the
    log-likelihood ratio of ``c Sigma`` (upper) or ``Sigma / c`` (lower) against ``Sigma``
    changes sign: ``n log c / (1 - 1 / c)`` and ``n log c / (c - 1)``.
    """

    state_dim: int
    shift: float
    false_alarm_rate: float
    reference_up: float
    threshold_up: float
    reference_low: float
    threshold_low: float

    @property
    def array(self) -> np.ndarray:
        """``[reference_up, threshold_up, reference_low, threshold_low]``."""
        return np.array([self.reference_up, self.threshold_up, self.reference_low,
                         self.threshold_low])


def _chi2_cdf(dof: float, x: np.ndarray) -> np.ndarray:
    from scipy.special import chdtr
    return chdtr(dof, np.maximum(x, 0.0))


def cusum_run_length(threshold: float, reference: float, state_dim: int, *,
                     side: str = "upper", scale: float = 1.0,
                     states: int = _ARL_STATES) -> float:
    """Average run length of a one-sided CUSUM on ``s ~ scale * chi2(n)``, from zero.

    The CUSUM is ``g <- max(0, g + s - reference)`` (upper) or
    ``g <- max(0, g + reference - s)`` (lower), alarming when ``g > threshold``. The run
    length is that of the Markov chain on ``states`` cells of ``[0, threshold]`` (Brook and
    Evans 1972), with the exact transition probabilities of the chi-square increments.

    Parameters
    ----------
    threshold, reference : float
    state_dim : int
        ``n``, the degrees of freedom.
    side : {"upper", "lower"}
    scale : float
        The true covariance over the model's: 1 while the model holds.
    states : int
        Cells of the chain (200 give about 4 significant digits).

    Returns
    -------
    float
        Expected steps until the first alarm, the alarm step included.
    """
    check_choice("side", side, ("upper", "lower"))
    width = threshold / (states - 0.5)
    # From cell i (centre i w) to below the upper edge of cell j ((j + 1/2) w) takes an
    # increment of at most (j - i + 1/2) w: the chain is a Toeplitz one.
    offsets = (np.arange(-states + 1, states) + 0.5) * width
    if side == "upper":
        cdf = _chi2_cdf(state_dim, (offsets + reference) / scale)
    else:                                             # P(reference - s <= offset)
        cdf = 1.0 - _chi2_cdf(state_dim, (reference - offsets) / scale)
    index = np.arange(states)
    below = cdf[index[None, :] - index[:, None] + states - 1]
    transition = np.diff(below, axis=1, prepend=0.0)
    return float(_solve_dominant(np.eye(states) - transition, np.ones(states))[0])


def _solve_dominant(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve a strictly row-diagonally dominant system by Gaussian elimination without
    pivoting (stable for such matrices), in numpy: a multithreaded LAPACK solve of a
    matrix this small is slower than this on a machine whose cores are busy."""
    a = matrix.copy()
    b = rhs.astype(float)
    size = b.shape[0]
    for i in range(size - 1):
        factor = a[i + 1:, i] / a[i, i]
        a[i + 1:, i + 1:] -= factor[:, None] * a[i, i + 1:]
        b[i + 1:] -= factor * b[i]
    x = np.empty(size)
    for i in range(size - 1, -1, -1):
        x[i] = (b[i] - a[i, i + 1:] @ x[i + 1:]) / a[i, i]
    return x


def _calibrate(target: float, reference: float, state_dim: int, side: str) -> float:
    """The threshold whose average run length is ``target``: bracket by doubling, then
    regula falsi (Illinois) on the logarithm of the run length, which is increasing and
    nearly linear in the threshold."""
    def excess(threshold: float) -> float:
        return math.log(cusum_run_length(threshold, reference, state_dim, side=side)) \
            - math.log(target)

    low, high = 1e-6, 1.0
    f_low = excess(low)
    if f_low > 0:
        raise ConfigError(f"detection.false_alarm_rate: {2 / target:g} is too large for a "
                          f"CUSUM on {state_dim} dimensions (a single step alarms less often)")
    f_high = excess(high)
    while f_high < 0:
        low, f_low = high, f_high
        high *= 2.0
        f_high = excess(high)
    side_kept = 0
    for _ in range(60):
        middle = high - f_high * (high - low) / (f_high - f_low)
        f_middle = excess(middle)
        if abs(f_middle) < 1e-10 or high - low < 1e-10 * high:
            return float(middle)
        if f_middle > 0:
            high, f_high = middle, f_middle
            if side_kept == -1:
                f_low /= 2.0
            side_kept = -1
        else:
            low, f_low = middle, f_middle
            if side_kept == 1:
                f_high /= 2.0
            side_kept = 1
    return float(middle)


@functools.lru_cache(maxsize=64)
def cusum_design(state_dim: int, shift: float, false_alarm_rate: float) -> CusumDesign:
    """The CUSUM of ``n`` dimensions calibrated to ``false_alarm_rate``.

    Calibrated by the residual's known distribution under the model (chi-square with
    ``n`` degrees of freedom): each side's threshold gives it an average run length of
    ``2 / false_alarm_rate``, so that the two together alarm at about
    ``false_alarm_rate`` per step (their alarms are rare and nearly exclusive; the tests
    measure the rate by simulation).

    Parameters
    ----------
    state_dim : int
    shift : float
        The covariance ratio each side is tuned to.
    false_alarm_rate : float
        Per system per step.
    """
    log_shift = math.log(shift)
    reference_up = state_dim * log_shift / (1.0 - 1.0 / shift)
    reference_low = state_dim * log_shift / (shift - 1.0)
    target = 2.0 / false_alarm_rate
    return CusumDesign(
        state_dim=state_dim, shift=shift, false_alarm_rate=false_alarm_rate,
        reference_up=reference_up,
        threshold_up=_calibrate(target, reference_up, state_dim, "upper"),
        reference_low=reference_low,
        threshold_low=_calibrate(target, reference_low, state_dim, "lower"))


# -- the window tests ----------------------------------------------------------------------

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
    mean_ratio: np.ndarray        # L (rbar - mu)' Sigma^-1 (rbar - mu) / (n c)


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
                       whitening: np.ndarray) -> _WindowStatistics:
    """The tests' statistics from the windows' sufficient statistics
    (:func:`commsched.identification.window_sums`)."""
    from .identification import fit_sums
    M = sums.shape[0]
    n, L = A.shape[-1], length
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
    with np.errstate(divide="ignore", invalid="ignore"):
        sign_fit, log_fit = np.linalg.slogdet(fit.residual_sscp)
        sign_model, log_model = np.linalg.slogdet(sscp)
    usable = (sign_fit > 0) & (sign_model > 0)
    scale = _weighted_trace(whitening, _centred(sscp, total, mean, L))
    # The mean against the window's own scale about its mean (which may have changed too).
    average = total / L
    z_mean = _whiten(whitening, average - mean)
    own = _weighted_trace(whitening, _centred(sscp, total, average, L)) / (n * (L - 1)) \
        if L > 1 else np.full(M, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = L * np.einsum("mi,mi->m", z_mean, z_mean) / (n * own)
    return _WindowStatistics(fit=fit, residual_sscp=sscp, residual_sum=total,
                             log_ratio=np.where(usable, log_fit - log_model, 0.0),
                             usable=usable, scale=scale,
                             mean_ratio=np.where(np.isfinite(ratio), ratio, 0.0))


class ChiSquareNull:
    """The window tests' distributions for a white Gaussian residual under the model:
    Wilks' ``Lambda(n, L - n, n)`` (Rao's F), the scale chi-square with ``n L`` degrees of
    freedom (two-sided), the mean ``F(n, n (L - 1))``."""

    by = "chi-square"

    def p_values(self, statistics: _WindowStatistics, length: int, state_dim: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from scipy.special import fdtrc
        n, L = state_dim, length
        p_transition = np.where(statistics.usable, _wilks_p_value(
            statistics.log_ratio, n, n, L - n), 1.0)
        p_scale = _two_sided(n * L, statistics.scale)
        p_mean = fdtrc(n, n * max(L - 1, 1), statistics.mean_ratio)
        return p_transition, p_scale, p_mean


def _empirical_upper(null: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``P(null >= value)`` with the add-one rule, from sorted null samples."""
    above = null.size - np.searchsorted(null, values, side="left")
    return (1.0 + above) / (1.0 + null.size)


def _empirical_lower(null: np.ndarray, values: np.ndarray) -> np.ndarray:
    below = np.searchsorted(null, values, side="right")
    return (1.0 + below) / (1.0 + null.size)


def select_models(sums: np.ndarray, length: int, A: np.ndarray, covariance: np.ndarray,
                  mean: np.ndarray, whitening: np.ndarray, level: float, *,
                  decided: np.ndarray | None = None, moved: np.ndarray | None = None,
                  refit: bool = True, null: Any = None) -> WindowOutcome:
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
    of its residuals; ``n^2 + n (n + 1) / 2 + n`` numbers). Else a rejected scale or mean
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

    Returns
    -------
    WindowOutcome
    """
    M, n, L = sums.shape[0], A.shape[-1], length
    statistics = _window_statistics(sums, L, A, mean, whitening)
    fit = statistics.fit
    average = statistics.residual_sum / L
    if decided is None:
        p_transition, p_scale, p_mean = (null or ChiSquareNull()).p_values(statistics, L, n)
        # The three tests share the level (Bonferroni): a window of an unchanged model
        # re-identifies it with probability at most ``level``.
        each = level / 3
        changed = p_transition < each
        refit = changed if refit else np.zeros(M, dtype=bool)
        noise = ~refit & (changed | (p_scale < each) | (p_mean < each))
        moved = noise & (p_mean < each)
    else:
        p_transition = p_scale = p_mean = np.full(M, np.nan)
        changed = decided == REFITTED
        refit = changed
        noise = decided == RESCALED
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
        / (n * L)
    scaled = noise & (factor > 0) & np.isfinite(factor)
    new_covariance[scaled] = covariance[scaled] * factor[scaled, None, None]
    new_whitening[scaled] = whitening[scaled] / np.sqrt(factor[scaled])[:, None, None]
    numbers[noise] = 1 + n * moved[noise]
    kind[noise & ~scaled] = POSTPONED
    # Refitted: the fit's A and its residuals' statistics.
    rows = np.flatnonzero(refit & fit.well_posed)
    if rows.size:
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


def _dismissal_limits(null: Any, length: int, state_dim: int, level: float) -> np.ndarray:
    """Critical values for dismissing an alarm where a window completes (in the sensors'
    stage, :func:`dismissals`): ``[smallest Wilks ratio, scale low, scale high, largest
    mean ratio, window length, smallest pivot ratio]``. A window whose tests all pass them
    is dismissed there; any other goes to :func:`select_models`."""
    n, L = state_dim, length
    each = level / 3
    if L < 2 * n:
        return np.array([np.inf, 0.0, 0.0, 0.0, -1.0, 1.0])
    if isinstance(null, SimulatedNull):
        log_ratio, scale, mean_ratio = null._samples(L)
        lowest = math.exp(float(np.quantile(log_ratio, each))) if log_ratio.size else np.inf
        return np.array([lowest, float(np.quantile(scale, each / 2)),
                         float(np.quantile(scale, 1 - each / 2)),
                         float(np.quantile(mean_ratio, 1 - each)), float(L),
                         1.0 / WINDOW_CONDITION_LIMIT])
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
        From :func:`_dismissal_limits`.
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


# -- calibration by simulation ------------------------------------------------------------

#: Where the simulated calibration draws from (fixed: a property of the detector's
#: design for the plant, not of the experiment's seed).
_CALIBRATION_SEED = (2023, 0x43414C)
#: Steps of each simulated calibration run, and the most system-steps simulated.
_CALIBRATION_STEPS = 1000
_CALIBRATION_BUDGET = 1_000_000
#: Alarms below which the CUSUM's rate is extrapolated rather than counted.
_COUNTED_ALARMS = 30


def changeless_plant(plant: Plant) -> Plant:
    """The plant without its changes: what its model of step 0 describes.

    A :class:`~commsched.LinearFleet` without its changes, a cart-pole fleet without its
    mass changes and later holds.

    Raises
    ------
    ConfigError
        For another kind of plant.
    """
    import dataclasses

    from .systems.linear import LinearFleet
    if isinstance(plant, LinearFleet):
        return dataclasses.replace(plant, changes=())
    if hasattr(plant, "mass_changes") and hasattr(plant, "holds"):
        return dataclasses.replace(plant, mass_changes=(),
                                   holds=tuple(h for h in plant.holds if h.step == 0))
    raise ConfigError(f"detection.calibration: 'simulation' needs a LinearFleet or a "
                      f"cart-pole fleet to simulate without its changes, got a "
                      f"{type(plant).__name__}; use 'chi-square'")


def _cusum_alarm_rate(increments: np.ndarray, threshold: float) -> float:
    """Alarms per step of a CUSUM (restarted at each alarm) over ``increments`` (T, C)."""
    g = np.zeros(increments.shape[1])
    count = 0
    for row in increments:
        g += row
        np.maximum(g, 0.0, out=g)
        alarm = g > threshold
        count += int(alarm.sum())
        g[alarm] = 0.0
    return count / increments.size


def _empirical_threshold(increments: np.ndarray, rate: float) -> float:
    """The CUSUM threshold whose alarm rate on ``increments`` is ``rate``: counted where
    the simulation gives at least a few dozen alarms, else extrapolated from two counted
    rates on the logarithm of the rate, which is nearly linear in the threshold (the run
    length grows exponentially with it)."""
    def solve(target: float) -> float:
        low, high = 0.0, 1.0
        while _cusum_alarm_rate(increments, high) > target:
            low, high = high, 2.0 * high
        for _ in range(40):
            middle = 0.5 * (low + high)
            if _cusum_alarm_rate(increments, middle) > target:
                low = middle
            else:
                high = middle
            if high - low < 1e-4 * high:
                break
        return 0.5 * (low + high)

    counted = _COUNTED_ALARMS / increments.size
    if rate >= counted:
        return solve(rate)
    near, far = min(10 * counted, 0.5), counted
    h_near, h_far = solve(near), solve(far)
    slope = (math.log(far) - math.log(near)) / (h_far - h_near)
    return h_far + (math.log(rate) - math.log(far)) / slope


class SimulatedNull:
    """The window tests' distributions from windows of a simulated plant without changes
    (under its model of step 0): empirical p-values with the add-one rule, per window
    length (computed when a length is first needed)."""

    by = "simulation"

    def __init__(self, states: np.ndarray, A: np.ndarray, mean: np.ndarray,
                 whitening: np.ndarray) -> None:
        # states (R, T + 1, N, n); per-system model arrays (N, ...).
        self._states, self._A, self._mean, self._whitening = states, A, mean, whitening
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _samples(self, length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if length not in self._cache:
            R, T1, N, n = self._states.shape
            blocks = (T1 - 1) // length
            if blocks < 1:
                raise ConfigError(f"detection.window: {length} steps are longer than the "
                                  f"simulated calibration runs ({T1 - 1} steps)")
            from .identification import window_sums
            windows = np.stack([self._states[:, b * length:(b + 1) * length + 1]
                                for b in range(blocks)], axis=1)   # (R, B, L+1, N, n)
            windows = np.moveaxis(windows, 3, 2).reshape(-1, length + 1, n)
            systems = np.tile(np.arange(N), R * blocks)
            statistics = _window_statistics(window_sums(windows), length,
                                            self._A[systems], self._mean[systems],
                                            self._whitening[systems])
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


def _calibration_size(plant: Plant, rate: float) -> tuple[int, int]:
    """Runs and steps of the simulated calibration. A plant that identifies its models
    from simulated logs (the cart-poles) is simulated as long as those logs, which is what
    its settings spend on modelling; any other for enough steps to count about 300 alarms
    per side at the target rate (at most 1e6 system-steps)."""
    runs, steps = getattr(plant, "identification_runs", None), \
        getattr(plant, "identification_steps", None)
    if isinstance(runs, int) and isinstance(steps, int):
        return runs, steps
    wanted = min(10 * _COUNTED_ALARMS / (rate / 2), _CALIBRATION_BUDGET)
    return int(np.clip(math.ceil(wanted / (plant.systems * _CALIBRATION_STEPS)), 1, 256)), \
        _CALIBRATION_STEPS


@functools.lru_cache(maxsize=2)
def _calibration_trajectory(plant: Plant, runs: int, steps: int
                            ) -> tuple[np.ndarray, np.ndarray]:
    """States (R, T + 1, N, n) and residuals (R, T, N, n) of the changeless plant."""
    from .seeding import make_rng
    rng = make_rng(np.random.SeedSequence(_CALIBRATION_SEED[0],
                                          spawn_key=(_CALIBRATION_SEED[1],)))
    states, residuals = [], []
    for x, w, following in state_trajectory(changeless_plant(plant), runs, steps, rng):  # noqa: B007
        states.append(x)
        residuals.append(w)
        last = following
    states.append(last)
    return np.stack(states, axis=1), np.stack(residuals, axis=1)


def calibrate_by_simulation(plant: Plant, settings: DetectionSettings, A: np.ndarray,
                            mean: np.ndarray, whitening: np.ndarray
                            ) -> tuple[CusumDesign, SimulatedNull, dict[str, Any]]:
    """The CUSUM's thresholds and the window tests' distributions from simulated runs.

    The plant without its changes (:func:`changeless_plant`) is simulated from a fixed
    seed: as long as its identification logs for a plant that has them (the cart-poles),
    else for runs of 1000 steps, enough for about 300 alarms per side at the target rate
    (at most 1e6 system-steps). The normalised squared residuals under the model of step
    0 give each side of the CUSUM the threshold at which it alarms at half the target
    rate (counted, or extrapolated on the logarithm of the rate where the simulation is
    too short to count it); windows of the same runs give the tests' distributions.

    Parameters
    ----------
    plant : Plant
    settings : DetectionSettings
    A, mean, whitening : ndarray
        The per-system model of step 0: (N, n, n), (N, n), (N, n, n).

    Returns
    -------
    design : CusumDesign
    null : SimulatedNull
    report : dict
        What was simulated, for the summary.
    """
    n = plant.state_dim
    rate = settings.false_alarm_rate
    runs, steps = _calibration_size(plant, rate)
    states, residuals = _calibration_trajectory(plant, runs, steps)
    u = residuals - mean
    z = np.einsum("nij,rtnj->rtni", whitening, u)
    s = np.einsum("rtni,rtni->rtn", z, z)
    series = np.moveaxis(s, 1, 0).reshape(s.shape[1], -1)          # (T, R N)
    chi = cusum_design(n, settings.shift, rate)
    k_up, k_low = chi.reference_up, chi.reference_low
    h_up = _empirical_threshold(series - k_up, rate / 2)
    h_low = _empirical_threshold(k_low - series, rate / 2)
    design = CusumDesign(state_dim=n, shift=settings.shift, false_alarm_rate=rate,
                         reference_up=k_up, threshold_up=h_up, reference_low=k_low,
                         threshold_low=h_low)
    report = {"runs": runs, "steps": steps,
              "mean_normalised_squared_residual": float(s.mean()),
              "chi_square_threshold_up": chi.threshold_up,
              "chi_square_threshold_low": chi.threshold_low}
    return design, SimulatedNull(states, A, mean, whitening), report


# -- what the plant gives the detectors ------------------------------------------------------

def _propagate_states(A: np.ndarray, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``A x + w`` for states (R, N, n) and ``A`` (1 or N, n, n), summed left to right
    and the residual added last: the operations of the compiled stage."""
    n = x.shape[-1]
    out = np.empty_like(x)
    for j in range(n):
        acc = A[:, j, 0] * x[..., 0]
        for m in range(1, n):
            acc += A[:, j, m] * x[..., m]
        out[..., j] = acc + w[..., j]
    return out


def _as_stack(A: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(A[None] if A.ndim == 2 else A, dtype=np.float64)


def state_trajectory(plant: Plant, runs: int, steps: int,
                     rng: np.random.Generator) -> Iterator[tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]]:
    """Yield ``(x(k), w(k), x(k+1))``, each of shape (runs, N, n), for ``k < steps``.

    ``w(k)`` is what :meth:`Plant.residuals` yields for the same generator (so a policy
    that knows the changes sees the very same numbers). A plant with a ``trajectory``
    method (the cart-poles) gives its true states; for any other the states follow the
    model, ``x(k+1) = A(k) x(k) + w(k)`` from ``x(0) = 0``, which is exact for a
    :class:`~commsched.LinearFleet` (its model is its dynamics) started at rest.
    """
    own = getattr(plant, "trajectory", None)
    if callable(own):
        yield from own(runs, steps, rng)
        return
    x = np.zeros((runs, plant.systems, plant.state_dim))
    starts = (0, *plant.change_steps)
    A = _as_stack(plant.parameters(0).A)
    for k, w in enumerate(plant.residuals(runs, steps, rng)):
        if k in starts:
            A = _as_stack(plant.parameters(k).A)
        following = _propagate_states(A, x, w)
        yield x, w, following
        x = following


def declared_changes(plant: Plant) -> list[tuple[int, tuple[int, ...]]]:
    """The plant's changes of dynamics as ``(step, systems)``, one entry per step.

    A :class:`~commsched.LinearFleet` lists its :class:`~commsched.Change` s (a change of
    nothing, which only marks a phase of the channel, is left out); the cart-pole fleet
    its mass changes and holds; any other plant every system whose model differs between
    consecutive phases.
    """
    found: dict[int, set[int]] = {}
    systems = plant.systems
    changes = getattr(plant, "changes", None)
    masses = getattr(plant, "mass_changes", None)
    if changes is not None and masses is None:
        for change in changes:
            if all(getattr(change, key) is None for key in ("A", "variance", "covariance",
                                                              "mean")):
                continue
            members = range(systems) if change.systems is None else change.systems
            found.setdefault(change.step, set()).update(int(i) for i in members)
    elif masses is not None:
        for change in masses:
            found.setdefault(change.step, set()).update(change.systems)
        for hold in getattr(plant, "holds", ()):
            if hold.step > 0:
                found.setdefault(hold.step, set()).add(hold.system)
    else:
        for step in plant.change_steps:
            before, after = plant.parameters(step - 1), plant.parameters(step)
            differs = (np.any(before.A_per_system != after.A_per_system, axis=(1, 2))
                       | np.any(before.covariance != after.covariance, axis=(1, 2))
                       | np.any(before.mean != after.mean, axis=1))
            if differs.any():
                found[step] = set(np.flatnonzero(differs).tolist())
    return [(step, tuple(sorted(found[step]))) for step in sorted(found)]


def detected(policy: Any, name: str | None = None) -> Any:
    """A copy of ``policy`` whose estimators learn changes by detection.

    Its remote estimators predict with the models the sensors re-identify and announce
    (``changes = "detected"``), instead of the plant's model. Its scheduler knows the model
    of step 0 only; one whose shape comes from the model (``shape_from_model``: an
    optimised periodic table, a Whittle index) recomputes it per run from the announced
    models (:class:`~commsched.policies.detected.DetectedShapes`).

    Parameters
    ----------
    policy : Policy
    name : str, optional
        Result name; ``"<name>-detected"`` by default.
    """
    name = name if name is not None else f"{policy.name}-detected"
    if getattr(policy, "shape_from_model", False):
        from .policies.detected import DetectedShapes
        return DetectedShapes(policy, name)
    out = copy.copy(policy)
    out.changes = "detected"
    out.name = name
    return out


# -- one simulation's detectors ----------------------------------------------------------------

class _ModelPool:
    """Re-identified models, in arrays that grow by doubling (the compiled stage reads
    them): transition, whitening (inverse Cholesky factor), mean, covariance."""

    def __init__(self, state_dim: int) -> None:
        n = state_dim
        self.size = 0
        self.A = np.zeros((4, n, n))
        self.whitening = np.zeros((4, n, n))
        self.mean = np.zeros((4, n))
        self.covariance = np.zeros((4, n, n))

    def add(self, A: np.ndarray, whitening: np.ndarray, mean: np.ndarray,
            covariance: np.ndarray) -> np.ndarray:
        count = A.shape[0]
        needed = self.size + count
        if needed > self.A.shape[0]:
            capacity = max(needed, 2 * self.A.shape[0])
            for name in ("A", "whitening", "mean", "covariance"):
                old = getattr(self, name)
                new = np.zeros((capacity, *old.shape[1:]))
                new[:self.size] = old[:self.size]
                setattr(self, name, new)
        ids = np.arange(self.size, needed)
        self.A[ids] = A
        self.whitening[ids] = whitening
        self.mean[ids] = mean
        self.covariance[ids] = covariance
        self.size = needed
        return ids


class DetectionRun:
    """The sensors' detectors, windows and models, and each detecting policy's estimator
    models and announcements, over one simulation.

    Both engines drive it step by step (:func:`commsched.simulate`): the numpy engine calls
    :meth:`consume`, :meth:`save_errors`, :meth:`correct` and :meth:`detect`; the compiled
    engine does the same inside its kernels on the arrays held here. After each step,
    :meth:`finish_step` opens and closes windows, re-identifies and completes
    announcements, in Python, for both.

    Attributes (shapes with ``R`` runs, ``N`` systems, ``P`` policies)
    -------------------------------------------------------------------
    sensor : (n + 2, R, N) the states ``x(k)`` (``x``, the first ``n``, an (R, N, n) view)
    and the CUSUM sums (``g``, upper and lower, an (R, N, 2) view); alarm : (R, N) uint8,
    set by the stage; det_id, det_status : (R, N) the detector's model (-1: the model of
    step 0, else a pool row) and its bits (``FLAG``, ``POOLED``, ``WINDOW``); est_id,
    est_flag, pending : (P, R, N) each policy's estimator's model, whether its ``A`` differs
    from the plant's, and the messages its announcement still needs.
    """

    def __init__(self, plant: Plant, settings: DetectionSettings, policies: Sequence[Any],
                 *, runs: int, steps: int) -> None:
        self.settings = settings
        self.runs, self.steps = runs, steps
        N, n = plant.systems, plant.state_dim
        self.systems, self.state_dim = N, n
        self.plant = plant
        from .policies.base import detects_changes
        self.detecting = np.array([detects_changes(p) for p in policies], dtype=bool)
        self.phase_starts = (0, *plant.change_steps)
        initial = plant.parameters(0)
        self.A0 = _as_stack(initial.A)
        self.covariance0 = np.asarray(initial.covariance, dtype=float)
        self.mean0 = np.ascontiguousarray(initial.mean, dtype=np.float64)
        _, scale = noise_factor(self.covariance0)
        if scale is not None:
            if np.any(scale <= 0):
                system = int(np.flatnonzero(scale <= 0)[0])
                raise ConfigError(f"detection: the detectors need positive definite noise "
                                  f"covariances; system {system} has variance 0")
            inverse = 1.0 / scale
            self.isotropic = True
            self.inverse_std0 = np.ascontiguousarray(inverse[:1] if np.all(
                inverse == inverse[0]) else inverse)
            self.whitening0 = np.zeros((1, n, n))
        else:
            try:
                factor = np.linalg.cholesky(self.covariance0)
            except np.linalg.LinAlgError:
                eigen = np.linalg.eigvalsh(self.covariance0).min(axis=1)
                system = int(np.argmin(eigen))
                raise ConfigError(f"detection: the detectors need positive definite noise "
                                  f"covariances; system {system}'s is singular (smallest "
                                  f"eigenvalue {eigen[system]:.3g})") from None
            self.isotropic = False
            self.inverse_std0 = np.zeros(1)
            self.whitening0 = np.ascontiguousarray(np.tril(np.linalg.inv(factor)))
        P = len(policies)
        # The sensors' states and CUSUM sums, one component after the other (each
        # contiguous over the systems, for the kernels' vectorised pass); x and g are
        # (R, N, n) and (R, N, 2) views.
        self.sensor = np.zeros((n + 2, runs, N))
        self.x = np.moveaxis(self.sensor[:n], 0, -1)
        self.g = np.moveaxis(self.sensor[n:], 0, -1)
        self.alarm = np.zeros((runs, N), dtype=np.uint8)
        self.det_id = np.full((runs, N), -1, dtype=np.int64)
        # Bits: FLAG (A differs from the plant's), POOLED (a re-identified model), WINDOW.
        self.det_status = np.zeros((runs, N), dtype=np.uint8)
        self.has_mean0 = bool(np.any(self.mean0))
        self.est_id = np.full((P, runs, N), -1, dtype=np.int64)
        self.est_flag = np.zeros((P, runs, N), dtype=np.bool_)
        self.pending = np.zeros((P, runs, N), dtype=np.int64)
        self._pending_id = np.full((P, runs, N), -1, dtype=np.int64)
        self._pending_since = np.zeros((P, runs, N), dtype=np.int64)
        self._pending_messages = np.zeros((P, runs, N), dtype=np.int64)
        self._pending_list = (np.zeros(0, np.int64),) * 3
        self.pool = _ModelPool(n)
        # Windows: slot per (run, system), or -1; data rows 0 .. length are x(start + j).
        self.window_slot = np.full((runs, N), -1, dtype=np.int64)
        self.window_start = np.zeros(8, dtype=np.int64)
        self.window_length = np.zeros(8, dtype=np.int64)
        self._window_owner = np.full((8, 2), -1, dtype=np.int64)
        # Events of windows complete at a step, set by the stage: 1 dismissed there,
        # 2 for finish_step to decide.
        self.events = np.zeros((runs, N), dtype=np.uint8)
        self.window_stage = np.zeros(8, dtype=np.int64)     # 1: first window, 2: refining
        self._window_base = np.full(8, -1, dtype=np.int64)   # the model when it opened
        self._window_decided = np.zeros(8, dtype=np.int64)
        self._window_moved = np.zeros(8, dtype=bool)
        # Each window's sufficient statistics (identification.window_sums' layout).
        self.window_sums = np.zeros((8, 3 * n * n + 2 * n))
        # Free slots per region of sensors (see _open), and the slots handed out so far.
        self._free_slots: dict[int, list[int]] = {}
        self._slots_used = 0
        self._regions_per_run = -(-N // _REGION_SYSTEMS)
        self.oracle_A = self.A0
        self._differs0 = np.zeros(self.A0.shape[0], dtype=bool)
        # Logs.
        self._alarms: list[tuple[np.ndarray, np.ndarray, int]] = []
        self._windows: list[tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]] = []
        self._completions: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, int,
                                      np.ndarray]] = []
        self._postponed_first: tuple[int, int, int, int] | None = None
        self._paused = np.zeros(runs)       # system-steps without a test (windows), per run
        self._spans: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []
        self._analysis: tuple | None = None    # the alarms classified (_analysed)
        self.null: Any = ChiSquareNull()
        self.calibration_report: dict[str, Any] = {}
        if settings.calibration == "simulation":
            systems = np.arange(N)
            _, _, mean, whitening = self._models(np.full(N, -1), systems)
            self.design, self.null, self.calibration_report = calibrate_by_simulation(
                plant, settings, self._model_A(np.full(N, -1), systems), mean, whitening)
        else:
            self.design = cusum_design(n, settings.shift, settings.false_alarm_rate)
        self.thresholds = self.design.array
        self.limits = _dismissal_limits(self.null, settings.window, n, settings.test_level)
        self.notify: dict[int, np.ndarray] = {}

    # -- models ------------------------------------------------------------------------
    def _model_A(self, ids: np.ndarray, systems: np.ndarray) -> np.ndarray:
        """Transition matrices of models ``ids`` (-1: the initial one of ``systems``)."""
        initial = self.A0[systems if self.A0.shape[0] > 1 else np.zeros_like(systems)]
        return np.where((ids >= 0)[:, None, None], self.pool.A[np.maximum(ids, 0)], initial)

    def _oracle_rows(self, systems: np.ndarray) -> np.ndarray:
        return self.oracle_A[systems if self.oracle_A.shape[0] > 1
                             else np.zeros_like(systems)]

    def _flags(self, ids: np.ndarray, runs: np.ndarray, systems: np.ndarray) -> np.ndarray:
        """Whether models ``ids`` of ``systems`` differ in ``A`` from the plant's now."""
        del runs
        out = self._differs0[systems if self._differs0.shape[0] > 1
                             else np.zeros_like(systems)].copy()
        pooled = ids >= 0
        if pooled.any():
            out[pooled] = np.any(self.pool.A[ids[pooled]]
                                 != self._oracle_rows(systems[pooled]), axis=(1, 2))
        return out

    def _set_flag(self, rows: Any, cols: Any, flag: np.ndarray) -> None:
        status = self.det_status[rows, cols]
        self.det_status[rows, cols] = (status & ~FLAG) | (np.asarray(flag) * FLAG)

    @property
    def det_flag(self) -> np.ndarray:
        """Whether each detector's model differs in ``A`` from the plant's, (R, N)."""
        return (self.det_status & FLAG) != 0

    def start_step(self, step: int) -> None:
        """At a change step the plant's ``A`` changes: recompute which models differ."""
        if step == 0 or step not in self.phase_starts:
            return
        self.oracle_A = _as_stack(self.plant.parameters(step).A)
        if self.oracle_A.shape[0] == self.A0.shape[0]:
            self._differs0 = np.any(self.oracle_A != self.A0, axis=(1, 2))
        else:
            wide = np.broadcast_to(self.A0, self.oracle_A.shape) if self.A0.shape[0] == 1 \
                else self.A0
            self._differs0 = np.any(np.broadcast_to(self.oracle_A, wide.shape) != wide,
                                    axis=(1, 2))
        everyone = np.broadcast_to(self._differs0, (self.systems,)) \
            if self._differs0.shape[0] == 1 else self._differs0
        self._set_flag(slice(None), slice(None), everyone[None, :])
        rows, cols = np.nonzero(self.det_id >= 0)
        if rows.size:
            self._set_flag(rows, cols, self._flags(self.det_id[rows, cols], rows, cols))
        for p in np.flatnonzero(self.detecting):
            self.est_flag[p] = everyone[None, :]
            rows, cols = np.nonzero(self.est_id[p] >= 0)
            if rows.size:
                self.est_flag[p, rows, cols] = self._flags(self.est_id[p, rows, cols], rows,
                                                           cols)

    # -- the numpy engine's stages -------------------------------------------------------
    def consume(self, delivered: np.ndarray) -> np.ndarray:
        """Announcements: a delivered message of a system whose estimator still awaits
        model parts carries one (and no state). Returns the deliveries of states."""
        if not self._pending_list[0].size:
            return delivered
        part = delivered & (self.pending > 0)
        self.pending -= part
        # A pending -1 rides on the next delivered state message.
        self.pending[delivered & (self.pending < 0)] = 0
        return delivered & ~part

    def save_errors(self, error: np.ndarray) -> dict[int, np.ndarray]:
        """The errors ``e(k)`` (numpy layout (n, P, R, N)) of the estimators whose model
        differs from the plant's, before the reset."""
        saved = {}
        for p in np.flatnonzero(self.detecting):
            rows, cols = np.nonzero(self.est_flag[p])
            if rows.size:
                saved[int(p)] = (rows, cols, error[:, p, rows, cols].T.copy())
        return saved

    def correct(self, advanced: np.ndarray, saved: dict, state_delivered: np.ndarray,
                reset: str) -> None:
        """Add ``(A(k) - A_model) (x(k) - (1 - d) e(k))`` to the propagated errors of
        estimators whose model differs from the plant's (zero reset: ``x(k) - e(k)``, none
        after a delivery): the residual of their own model (``docs/semantics.md``, 8.4)."""
        n = self.state_dim
        for p, (rows, cols, before) in saved.items():
            delivered = state_delivered[p, rows, cols]
            D = self._oracle_rows(cols) - self._model_A(self.est_id[p, rows, cols], cols)
            x = self.x[rows, cols]
            if reset == "zero":
                keep = ~delivered
                rows, cols, D, x, before = rows[keep], cols[keep], D[keep], x[keep], \
                    before[keep]
                v = x - before
            else:
                v = np.where(delivered[:, None], x, x - before)
            for j in range(n):
                c = D[:, j, 0] * v[:, 0]
                for m in range(1, n):
                    c += D[:, j, m] * v[:, m]
                advanced[j, p, rows, cols] = advanced[j, p, rows, cols] + c

    def detect(self, step: int, w: np.ndarray, following: np.ndarray | None = None) -> None:
        """The detectors' step on the residuals ``w(k)`` (R, N, n): the model's residual,
        its normalised squared norm, the CUSUM, alarms; the states move to ``x(k+1)``
        (``following``, or by the model) and open windows record them."""
        x, n = self.x, self.state_dim
        r = w.copy()
        rows, cols = np.nonzero(self.det_status & FLAG)
        if rows.size:
            D = self._oracle_rows(cols) - self._model_A(self.det_id[rows, cols], cols)
            xs = x[rows, cols]
            c = D[:, :, 0] * xs[:, None, 0]
            for m in range(1, n):
                c += D[:, :, m] * xs[:, None, m]
            r[rows, cols] = w[rows, cols] + c
        u = r - self.mean0 if self.has_mean0 else r
        if self.isotropic:
            z = u * self.inverse_std0[:, None]
        else:
            z = np.empty_like(u)
            T = self.whitening0
            for j in range(n):
                acc = T[:, j, 0] * u[..., 0]
                for m in range(1, j + 1):
                    acc += T[:, j, m] * u[..., m]
                z[..., j] = acc
        s = z[..., 0] * z[..., 0]
        for j in range(1, n):
            s += z[..., j] * z[..., j]
        rows, cols = np.nonzero(self.det_id >= 0)
        if rows.size:
            ids = self.det_id[rows, cols]
            u = r[rows, cols] - self.pool.mean[ids]
            T = self.pool.whitening[ids]
            zz = np.empty_like(u)
            for j in range(n):
                acc = T[:, j, 0] * u[:, 0]
                for m in range(1, j + 1):
                    acc += T[:, j, m] * u[:, m]
                zz[:, j] = acc
            ss = zz[:, 0] * zz[:, 0]
            for j in range(1, n):
                ss += zz[:, j] * zz[:, j]
            s[rows, cols] = ss
        # A sensor collecting a window waits: it tests again with the model that follows.
        k_up, h_up, k_low, h_low = self.thresholds
        testing = self.window_slot < 0
        up = self.g[..., 0] + s - k_up
        up = np.where(up > 0, up, 0.0)
        low = self.g[..., 1] + k_low - s
        low = np.where(low > 0, low, 0.0)
        alarm = ((up > h_up) | (low > h_low)) & testing
        self.g[..., 0] = np.where(testing & ~alarm, up, 0.0)
        self.g[..., 1] = np.where(testing & ~alarm, low, 0.0)
        self.alarm[alarm] = 1
        if following is None:
            following = _propagate_states(self.oracle_A, x, w)
        rows, cols = np.nonzero(self.window_slot >= 0)
        if rows.size:
            # Each open window takes the transition (x(k), x(k+1)), in the compiled
            # stage's order.
            slot = self.window_slot[rows, cols]
            before, after = x[rows, cols], following[rows, cols]
            sums = self.window_sums
            for block, (left, right) in enumerate(((before, before), (before, after),
                                                   (after, after))):
                for a in range(n):
                    for b in range(n):
                        column = block * n * n + a * n + b
                        sums[slot, column] = sums[slot, column] + left[:, a] * right[:, b]
            for a in range(n):
                sums[slot, 3 * n * n + a] = sums[slot, 3 * n * n + a] + before[:, a]
                sums[slot, 3 * n * n + n + a] = sums[slot, 3 * n * n + n + a] + after[:, a]
            complete = step + 1 - self.window_start[slot] == self.window_length[slot]
            if complete.any():
                self._judge(rows[complete], cols[complete], slot[complete])
        self.x[...] = following

    def _judge(self, rows: np.ndarray, cols: np.ndarray, slots: np.ndarray) -> None:
        """Events of windows complete at this step (the compiled stage's
        ``_verdict``): first windows of the configured length are dismissed here when their
        tests pass; the rest are left to :meth:`finish_step`."""
        verdict = np.full(rows.size, 2, dtype=np.uint8)
        mine = (self.window_stage[slots] == 1) & (self.window_length[slots] == self.limits[4])
        if mine.any():
            ids = self.det_id[rows[mine], cols[mine]]
            A, _, mean, whitening = self._models(ids, cols[mine])
            verdict[mine] = dismissals(self.window_sums[slots[mine]], A, whitening, mean,
                                       int(self.limits[4]), self.limits)
        self.events[rows, cols] = verdict

    # -- after every step (both engines) -----------------------------------------------
    def finish_step(self, step: int) -> dict[int, np.ndarray]:
        """Record the step's alarms, open and close windows, re-identify, complete
        announcements. Returns, per policy, the runs whose estimators took a new model
        (in force from ``step + 1``)."""
        notify: dict[int, list[np.ndarray]] = {}
        # Announcements completed during this step.
        pq, pr, pi = self._pending_list
        if pq.size:
            done = self.pending[pq, pr, pi] == 0
            if done.any():
                self._complete(step, pq[done], pr[done], pi[done], notify)
                self._pending_list = (pq[~done], pr[~done], pi[~done])
        # Alarms.
        # (A comparison first: flatnonzero of a bool array is far quicker than of uint8.)
        flat = np.flatnonzero(self.alarm.ravel() != 0)
        if flat.size:
            rows, cols = np.divmod(flat, self.systems)
            self.alarm.ravel()[flat] = 0
            self._alarms.append((rows, cols, step + 1))
            opening = self.window_slot[rows, cols] < 0
            if opening.any():
                self._open(step + 1, rows[opening], cols[opening])
        # Windows complete with this step's state: dismissed by the stage, or decided here.
        flat = np.flatnonzero(self.events.ravel() != 0)
        if flat.size:
            rows, cols = np.divmod(flat, self.systems)
            kinds = self.events.ravel()[flat]
            self.events.ravel()[flat] = 0
            slots = self.window_slot[rows, cols]
            dismissed = kinds == 1
            if dismissed.any():
                self._finish_windows(step, slots[dismissed], rows[dismissed],
                                     cols[dismissed], np.full(int(dismissed.sum()),
                                                              DISMISSED))
            if not dismissed.all():
                self._close(step, slots[~dismissed], notify)
        return {p: np.unique(np.concatenate(runs)) for p, runs in notify.items()}

    def _grow(self) -> int:
        """Double the windows' arrays; returns the first new slot."""
        old = self.window_start.shape[0]
        self.window_start = np.concatenate([self.window_start, np.zeros(old, np.int64)])
        self.window_length = np.concatenate([self.window_length, np.zeros(old, np.int64)])
        self._window_owner = np.concatenate([self._window_owner,
                                             np.full((old, 2), -1, np.int64)])
        for name, fill in (("window_stage", 0), ("_window_base", -1),
                           ("_window_decided", 0)):
            array = getattr(self, name)
            setattr(self, name, np.concatenate([array, np.full(old, fill, np.int64)]))
        self._window_moved = np.concatenate([self._window_moved, np.zeros(old, bool)])
        sums = np.zeros((2 * old, self.window_sums.shape[1]))
        sums[:old] = self.window_sums
        self.window_sums = sums
        return old

    def _regions(self, rows: np.ndarray, cols: np.ndarray) -> list[int]:
        """The slot region of each sensor: runs, then systems by ``_REGION_SYSTEMS``."""
        return (rows * self._regions_per_run + cols // _REGION_SYSTEMS).tolist()

    def _open(self, start: int, rows: np.ndarray, cols: np.ndarray) -> None:
        # Slots come from the sensor's region, in chunks of consecutive slots: the
        # compiled stage passes over the sensors in order, so the sums it updates stay
        # within a few chunks at a time (scattered slots cost a cache miss each).
        slots = np.empty(rows.size, dtype=np.int64)
        for j, region in enumerate(self._regions(rows, cols)):
            free = self._free_slots.setdefault(region, [])
            if not free:
                if self._slots_used + _CHUNK_SLOTS > self.window_start.shape[0]:
                    self._grow()
                first = self._slots_used
                self._slots_used += _CHUNK_SLOTS
                free.extend(range(first + _CHUNK_SLOTS - 1, first - 1, -1))
            slots[j] = free.pop()
        self.window_slot[rows, cols] = slots
        self.window_start[slots] = start
        self.window_length[slots] = self.settings.window
        self._window_owner[slots, 0] = rows
        self._window_owner[slots, 1] = cols
        self.window_stage[slots] = 1
        self._window_base[slots] = self.det_id[rows, cols]
        self.det_status[rows, cols] |= WINDOW
        self.window_sums[slots] = 0.0

    def _models(self, ids: np.ndarray, systems: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``A``, covariance, mean and whitening of models ``ids`` (-1: the initial model
        of ``systems``), each stacked (M, ...)."""
        n = self.state_dim
        A = self._model_A(ids, systems)
        covariance = self.covariance0[systems].copy()
        mean = self.mean0[systems].copy()
        if self.isotropic:
            scale = self.inverse_std0[systems if self.inverse_std0.shape[0] > 1
                                      else np.zeros_like(systems)]
            whitening = scale[:, None, None] * np.eye(n)
        else:
            whitening = self.whitening0[systems].copy()
        pooled = ids >= 0
        if pooled.any():
            covariance[pooled] = self.pool.covariance[ids[pooled]]
            mean[pooled] = self.pool.mean[ids[pooled]]
            whitening[pooled] = self.pool.whitening[ids[pooled]]
        return A, covariance, mean, whitening

    def _close(self, step: int, slots: np.ndarray, notify: dict) -> None:
        settings = self.settings
        rows, cols = self._window_owner[slots, 0], self._window_owner[slots, 1]
        lengths = self.window_length[slots]
        stages = self.window_stage[slots]
        kinds = np.empty(slots.size, dtype=np.int64)
        moved = np.zeros(slots.size, dtype=bool)
        changed = np.zeros(slots.size, dtype=bool)
        for stage, L in {(int(a), int(b)) for a, b in zip(stages, lengths)}:
            members = np.flatnonzero((lengths == L) & (stages == stage))
            r, i, s = rows[members], cols[members], slots[members]
            # The model in force when the window opened: the one that is tested, and the
            # base of a refinement (whose first model replaced it since).
            base = self._window_base[s]
            A, covariance, mean, whitening = self._models(base, i)
            if stage == 1:
                # With a refinement to come, a change of A is refitted from the long
                # window only: a short one gives a rescaled interim model.
                outcome = select_models(self.window_sums[s], L, A, covariance, mean,
                                        whitening, settings.test_level,
                                        refit=settings.refine_window <= L, null=self.null)
            else:
                outcome = select_models(self.window_sums[s], L, A, covariance, mean,
                                        whitening, settings.test_level,
                                        decided=self._window_decided[s],
                                        moved=self._window_moved[s])
            kinds[members] = outcome.kind
            moved[members] = outcome.moved
            changed[members] = outcome.transition_changed
            new = np.flatnonzero(outcome.kind >= RESCALED)
            if new.size:
                model = self.pool.add(outcome.A[new], outcome.whitening[new],
                                      outcome.mean[new], outcome.covariance[new])
                self._adopt(step, r[new], i[new], model, outcome.numbers[new], notify)
        first = stages == 1
        postponed = first & (kinds == POSTPONED)
        if postponed.any():
            if self._postponed_first is None:
                j = int(np.flatnonzero(postponed)[0])
                self._postponed_first = (int(rows[j]), int(cols[j]), step + 1,
                                         int(lengths[j]))
            self.window_length[slots[postponed]] += settings.window
        refine = first & (kinds >= RESCALED) & (settings.refine_window > lengths)
        if refine.any():
            grow = slots[refine]
            self.window_stage[grow] = 2
            self.window_length[grow] = settings.refine_window
            self._window_decided[grow] = np.where(changed[refine], REFITTED, kinds[refine])
            self._window_moved[grow] = moved[refine]
        done = ~(postponed | refine)
        logged = np.where(first, kinds, np.where(kinds >= RESCALED, REFINED, DISMISSED))
        if not done.all():
            self._windows.append((rows[~done], cols[~done], logged[~done], step + 1,
                                  self.window_start[slots[~done]].copy()))
        self._finish_windows(step, slots[done], rows[done], cols[done], logged[done])

    def _finish_windows(self, step: int, slots: np.ndarray, rows: np.ndarray,
                        cols: np.ndarray, logged: np.ndarray) -> None:
        """Log and free finished windows; their sensors test again from the next step."""
        starts = self.window_start[slots].copy()
        self._windows.append((rows, cols, logged, step + 1, starts))
        np.add.at(self._paused, rows, step + 1 - starts)
        self._spans.append((rows, cols, starts, step + 1))
        self.window_slot[rows, cols] = -1
        self.det_status[rows, cols] &= ~np.uint8(WINDOW)
        for slot, region in zip(slots.tolist(), self._regions(rows, cols), strict=True):
            self._free_slots[region].append(slot)
        self._window_owner[slots] = -1

    def _adopt(self, step: int, rows: np.ndarray, cols: np.ndarray, model: np.ndarray,
               numbers: np.ndarray, notify: dict) -> None:
        """The sensor takes its new model at once; each detecting policy's estimator
        after the announcement."""
        self.det_id[rows, cols] = model
        self.det_status[rows, cols] |= POOLED
        self._set_flag(rows, cols, self._flags(model, rows, cols))
        messages = np.array([self.settings.messages(int(c), self.state_dim)
                             for c in numbers], dtype=np.int64)
        for p in np.flatnonzero(self.detecting):
            self._pending_id[p, rows, cols] = model
            self._pending_since[p, rows, cols] = step + 1
            self._pending_messages[p, rows, cols] = messages
            self.pending[p, rows, cols] = messages
            free = messages == 0
            if free.any():
                self._complete(step, np.full(int(free.sum()), p), rows[free], cols[free],
                               notify)
            waiting = ~free
            if waiting.any():
                pq, pr, pi = self._pending_list
                # A newer model replaces one still being announced.
                keep = ~np.isin(pq * self.runs * self.systems + pr * self.systems + pi,
                                p * self.runs * self.systems + rows[waiting] * self.systems
                                + cols[waiting])
                self._pending_list = (
                    np.concatenate([pq[keep], np.full(int(waiting.sum()), p)]),
                    np.concatenate([pr[keep], rows[waiting]]),
                    np.concatenate([pi[keep], cols[waiting]]))

    def _complete(self, step: int, pq: np.ndarray, pr: np.ndarray, pi: np.ndarray,
                  notify: dict) -> None:
        model = self._pending_id[pq, pr, pi]
        self.est_id[pq, pr, pi] = model
        self.est_flag[pq, pr, pi] = self._flags(model, pr, pi)
        self._pending_id[pq, pr, pi] = -1
        self.pending[pq, pr, pi] = 0
        self._completions.append((step + 1, pq.copy(), pr.copy(), pi.copy(),
                                  self._pending_since[pq, pr, pi].copy(),
                                  self._pending_messages[pq, pr, pi].copy()))
        for p in np.unique(pq):
            notify.setdefault(int(p), []).append(pr[pq == p])

    def estimator_models(self, policy: int, run: int) -> SystemParameters:
        """The models policy ``policy``'s estimators of run ``run`` predict with now
        (what its scheduler knows): ``A``, covariance and mean per system."""
        N = self.systems
        A = np.array(np.broadcast_to(self.A0, (N, self.state_dim, self.state_dim)))
        covariance = self.covariance0.copy()
        mean = self.mean0.copy()
        ids = self.est_id[policy, run]
        pooled = np.flatnonzero(ids >= 0)
        if pooled.size:
            A[pooled] = self.pool.A[ids[pooled]]
            covariance[pooled] = self.pool.covariance[ids[pooled]]
            mean[pooled] = self.pool.mean[ids[pooled]]
        return SystemParameters(A, covariance, mean)

    def finish(self) -> None:
        """Warn once about postponed re-identifications."""
        if self._postponed_first is None:
            return
        windows = [w for w in self._windows]
        count = int(sum(int(np.sum(kinds == POSTPONED)) for _, _, kinds, _, _ in windows))
        run, system, step, length = self._postponed_first
        warnings.warn(
            f"{count} re-identification(s) postponed: a window of data was too short or too "
            f"poor for a well-posed least-squares fit (first: system {system} of run {run} "
            f"at step {step}, {length} steps for n = {self.state_dim}; a fit needs at least "
            f"{2 * self.state_dim} steps with regressors of full rank); each was extended "
            f"by detection.window = {self.settings.window} steps", DetectionWarning,
            stacklevel=3)

    # -- the report ----------------------------------------------------------------------
    def report(self, names: Sequence[str]) -> dict[str, Any]:
        """The ``detection`` block of ``summary.json``: per detecting policy, the
        detection of every declared change, false alarms, re-identifications and what
        announcing the models cost."""
        shared = detection_statistics(self, declared_changes(self.plant))
        out = {}
        for p in np.flatnonzero(self.detecting):
            out[names[p]] = {**shared, "announcements": self._announcements(int(p))}
        return out

    def per_run(self) -> dict[str, Any]:
        """Per run, the detection delays of every declared change and the false alarms
        (:func:`detection_delays`): ``{"changes": [{"step", "systems", "delays" (R, M)}],
        "false_alarms_per_1000_system_steps": (R,)}``, what a sweep stores per run."""
        changes = declared_changes(self.plant)
        delays, false = detection_delays(self, changes)
        return {"changes": [{"step": int(step), "systems": [int(i) for i in members],
                             "delays": values}
                            for (step, members), values in zip(changes, delays, strict=True)],
                "false_alarms_per_1000_system_steps": false}

    def _announcements(self, policy: int) -> dict[str, Any]:
        messages, delays = [], []
        for step, pq, _, _, since, count in self._completions:
            mine = pq == policy
            messages.append(count[mine])
            delays.append(step - since[mine])
        messages = np.concatenate(messages) if messages else np.zeros(0)
        delays = np.concatenate(delays) if delays else np.zeros(0)
        waiting = int(np.sum(self._pending_list[0] == policy))
        parts = np.maximum(messages, 0)
        return {"models": int(messages.size), "messages": int(parts.sum()),
                "on_state_messages": int(np.sum(messages < 0)),
                "messages_per_step": float(parts.sum()) / (self.runs * self.steps),
                "steps_to_model": _mean_ci(delays), "pending_at_end": waiting}


def _mean_ci(values: np.ndarray) -> dict[str, Any]:
    from .results import confidence_interval
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return {"mean": None, "ci95": None}
    mean = float(values.mean())
    if values.size < 2:
        return {"mean": mean, "ci95": None}
    low, high = confidence_interval(mean, float(values.std(ddof=1)), values.size)
    return {"mean": mean, "ci95": [float(low), float(high)]}


@dataclass(frozen=True, eq=False)
class _AlarmAnalysis:
    """Every alarm of a simulation classified (:func:`detection_statistics`)."""

    detection_time: dict      # (run, system, change step) -> step of the detection
    kind: np.ndarray          # per alarm: 0 false, 1 detection, 2 repeat
    alarm_time: np.ndarray
    false_per_run: np.ndarray           # false alarms per 1000 tested system-steps (R,)
    false_per_run_initial: np.ndarray   # the same, sensors on the model of step 0
    initial: np.ndarray                 # per alarm: a false alarm on the model of step 0
    tested: np.ndarray                  # tested system-steps per run (R,)
    tested_initial: np.ndarray


def _analyse_alarms(run: DetectionRun,
                    changes: Sequence[tuple[int, tuple[int, ...]]]) -> _AlarmAnalysis:
    """The classification of :func:`detection_statistics` (its docstring defines it)."""
    R, N, T = run.runs, run.systems, run.steps
    if run._alarms:
        a_run = np.concatenate([rows for rows, _, _ in run._alarms])
        a_sys = np.concatenate([cols for _, cols, _ in run._alarms])
        a_time = np.concatenate([np.full(rows.size, t) for rows, _, t in run._alarms])
    else:
        a_run = a_sys = a_time = np.zeros(0, dtype=np.int64)
    changed_at: dict[int, list[int]] = {}
    for step, members in changes:
        for i in members:
            changed_at.setdefault(i, []).append(step)
    kind = np.zeros(a_time.size, dtype=np.int64)           # 0 false, 1 detection, 2 repeat
    detection_time: dict[tuple[int, int, int], int] = {}
    if changed_at:
        # New models of changed systems: (close step, window start) per (run, system).
        model_times: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for rows, cols, kinds, t, starts in run._windows:
            new = (kinds >= RESCALED) & np.isin(cols, list(changed_at))
            for r, i, start in zip(rows[new].tolist(), cols[new].tolist(),
                                   starts[new].tolist()):
                model_times.setdefault((r, i), []).append((t, start))
        # A window open at a change that re-identified the model detects it at its close
        # (its detector was waiting, so no alarm could).
        for (r, i), events in model_times.items():
            for s in changed_at[i]:
                later = [t for t, start in events if start <= s < t]
                if later:
                    detection_time[(r, i, s)] = min(later)
        by_window = dict(detection_time)
        candidates = np.flatnonzero(np.isin(a_sys, list(changed_at)))
        order = candidates[np.lexsort((a_time[candidates], a_sys[candidates],
                                       a_run[candidates]))]
        for j in order.tolist():
            r, i, t = int(a_run[j]), int(a_sys[j]), int(a_time[j])
            before = [s for s in changed_at[i] if s < t]
            if not before:
                continue
            s = before[-1]
            key = (r, i, s)
            found = detection_time.get(key)
            if found is None or (key in by_window and t < found):
                detection_time[key] = t
                by_window.pop(key, None)
                kind[j] = 1
                continue
            models = [m for m, _ in model_times.get((r, i), [])]
            first = found if key not in by_window else found - 1
            if t > found and not any(first < m <= t for m in models):
                kind[j] = 2
    false = kind == 0
    # Steps at which a detector tested: all but those of windows (open ones to the end).
    paused = run._paused.copy()
    open_slots = np.flatnonzero(run._window_owner[:, 0] >= 0)
    np.add.at(paused, run._window_owner[open_slots, 0], T - run.window_start[open_slots])
    tested = N * T - paused
    per_run = np.bincount(a_run[false], minlength=R) / np.maximum(tested, 1) * 1000.0
    # The calibrated part: sensors still on the model of step 0, before any change of
    # their system (afterwards the model is an estimate, and its detector less calibrated).
    bound = np.full((R, N), T, dtype=np.int64)
    for i, steps_changed in changed_at.items():
        bound[:, i] = min(steps_changed)
    for rows, cols, kinds, t, _ in run._windows:
        new = kinds >= RESCALED
        np.minimum.at(bound, (rows[new], cols[new]), t)
    spans = [(r, i, start, np.full(r.size, close)) for r, i, start, close in run._spans]
    if open_slots.size:
        spans.append((run._window_owner[open_slots, 0], run._window_owner[open_slots, 1],
                      run.window_start[open_slots], np.full(open_slots.size, T)))
    paused_initial = np.zeros(R)
    for r, i, start, close in spans:
        overlap = np.clip(np.minimum(close, bound[r, i]) - start, 0, None)
        np.add.at(paused_initial, r, overlap)
    tested_initial = bound.sum(axis=1) - paused_initial
    initial = false & (a_time <= bound[a_run, a_sys])
    per_run_initial = np.bincount(a_run[initial], minlength=R) \
        / np.maximum(tested_initial, 1) * 1000.0
    return _AlarmAnalysis(detection_time, kind, a_time, per_run, per_run_initial, initial,
                          tested, tested_initial)


def _analysed(run: DetectionRun, changes: Sequence[tuple[int, tuple[int, ...]]]
              ) -> _AlarmAnalysis:
    """:func:`_analyse_alarms` once per finished run and changes (the summary's block and
    the per-run delays share it)."""
    key = tuple((int(step), tuple(int(i) for i in members)) for step, members in changes)
    cached = run._analysis
    if cached is None or cached[0] != key or cached[1] != len(run._alarms):
        run._analysis = (key, len(run._alarms), _analyse_alarms(run, changes))
    return run._analysis[2]


def detection_delays(run: DetectionRun, changes: Sequence[tuple[int, tuple[int, ...]]]
                     ) -> tuple[list[np.ndarray], np.ndarray]:
    """Per run: each change's detection delays and the false alarms.

    Returns
    -------
    delays : list of ndarray, shape (R, M)
        Per change of ``changes``, the delay of each of its ``M`` systems in each run (as
        in :func:`detection_statistics`; NaN where it was not detected).
    false_alarms : ndarray, shape (R,)
        False alarms per 1000 tested system-steps, per run.
    """
    found = _analysed(run, changes)
    delays = []
    for step, members in changes:
        out = np.full((run.runs, len(members)), np.nan)
        for j, i in enumerate(members):
            for r in range(run.runs):
                t = found.detection_time.get((r, i, step))
                if t is not None:
                    out[r, j] = t - step
        delays.append(out)
    return delays, found.false_per_run


def detection_statistics(run: DetectionRun,
                         changes: Sequence[tuple[int, tuple[int, ...]]]) -> dict[str, Any]:
    """Detection of each change, false alarms and re-identifications of one simulation.

    An alarm at step ``t`` (raised on the residual of step ``t - 1``) is the *detection*
    of a change of its system at step ``s`` if it is that system's first alarm after
    ``s`` (and at or before its next change); the delay is ``t - s >= 1``. A system whose
    window was collecting at ``s`` (its detector waiting) detects the change when that
    window re-identifies its model, if no alarm came first. Alarms of a
    system after its detection and before its sensor's next new model are *repeats* (the
    old model still in force). Every other alarm is a *false alarm*: those of unchanged
    systems, of changed ones before their change, and after their model was
    re-identified. False alarms are counted per 1000 *tested* system-steps: a detector
    waits while its window collects data. ``..._initial_model`` counts only the sensors
    still on the model of step 0 before any change of their system: the part the
    calibration is for (a re-identified model is an estimate).
    """
    found = _analysed(run, changes)
    R = run.runs
    detection_time, kind, a_time = found.detection_time, found.kind, found.alarm_time
    per_run, per_run_initial = found.false_per_run, found.false_per_run_initial
    initial, tested, tested_initial = found.initial, found.tested, found.tested_initial
    false = kind == 0
    out_changes = []
    for step, members in changes:
        entries, delays_all, hits_all = [], [], []
        for i in members:
            delays = np.array([detection_time[(r, i, step)] - step for r in range(R)
                               if (r, i, step) in detection_time], dtype=float)
            entries.append({"system": int(i), "detected_fraction": delays.size / R,
                            "delay": _mean_ci(delays)})
            delays_all.append(delays)
            hits_all.append(delays.size)
        delays = np.concatenate(delays_all) if delays_all else np.zeros(0)
        out_changes.append({
            "step": int(step), "systems": [int(i) for i in members],
            "detected_fraction": float(sum(hits_all)) / (R * len(members)),
            "min_detected_fraction": float(min(hits_all) / R) if hits_all else None,
            "delay": _mean_ci(delays), "per_system": entries})
    kinds = np.concatenate([k for _, _, k, _, _ in run._windows]) if run._windows \
        else np.zeros(0, dtype=np.int64)
    counts = {name: int(np.sum(kinds == code)) for code, name in _OUTCOMES.items()}
    # Refined models are re-identifications too (each is announced).
    return {
        "settings": run.settings.to_dict(),
        "calibration": {"by": ("chi-square distribution of the normalised squared "
                               "residual under the model (Markov-chain average run length)"
                               if run.settings.calibration == "chi-square" else
                               "simulation of the plant without its changes under its "
                               "model of step 0"),
                        **run.calibration_report,
                        "reference_up": run.design.reference_up,
                        "threshold_up": run.design.threshold_up,
                        "reference_low": run.design.reference_low,
                        "threshold_low": run.design.threshold_low},
        "changes": out_changes,
        "false_alarms_per_1000_system_steps": _mean_ci(per_run),
        "false_alarms_per_1000_system_steps_initial_model": _mean_ci(per_run_initial),
        "false_alarms_initial_model": int(initial.sum()),
        "tested_system_steps_initial_model": float(tested_initial.sum()),
        "alarms": int(a_time.size),
        "false_alarms": int(false.sum()),
        "tested_fraction": float(tested.sum() / (R * run.systems * run.steps)),
        "repeated_alarms": int(np.sum(kind == 2)),
        "reidentifications": counts["rescaled"] + counts["refitted"] + counts["refined"],
        "windows": counts,
    }


# -- detectors without policies (the operating characteristic) ------------------------------

def run_detectors(plant: Plant, settings: Sequence[DetectionSettings], *, runs: int,
                  steps: int, seed: int | np.random.SeedSequence = 0) -> list[dict[str, Any]]:
    """Run only the sensors' detectors and re-identification, for several settings.

    The plant's trajectory is drawn once (as :func:`commsched.simulate` draws it for the
    same seed, so the alarms are those of a simulation with a detecting policy) and every
    setting runs on it. Returns :func:`detection_statistics` per setting.

    Parameters
    ----------
    plant : Plant
    settings : sequence of DetectionSettings
    runs, steps : int
    seed : int or SeedSequence
    """
    from .seeding import as_seed_sequence, child_seeds, make_rng
    runs = check_int("runs", runs, minimum=1)
    steps = check_int("steps", steps, minimum=1)
    noise_seed = child_seeds(as_seed_sequence(seed), 3)[0]
    trajectory = [(w, following) for _, w, following
                  in state_trajectory(plant, runs, steps, make_rng(noise_seed))]
    changes = declared_changes(plant)
    out = []
    for setting in settings:
        run = DetectionRun(plant, setting, [], runs=runs, steps=steps)
        for k, (w, following) in enumerate(trajectory):
            run.start_step(k)
            run.detect(k, w, following)
            run.finish_step(k)
        run.finish()
        out.append(detection_statistics(run, changes))
    return out
