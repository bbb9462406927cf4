"""The two-sided CUSUM on the normalised squared residual: its design and the average
run length that calibrates its thresholds (Brook and Evans 1972)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, check_choice

__all__ = ["CusumDesign", "calibrate_threshold", "cusum_alarm_rate", "cusum_design",
           "cusum_references", "cusum_run_length", "empirical_threshold"]

#: States of the Markov chain that evaluates a CUSUM's average run length.
_ARL_STATES = 200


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
    # scipy.special loads on the first p-value (``import commsched`` does not load scipy).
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


def calibrate_threshold(target: float, reference: float, state_dim: int, side: str) -> float:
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


def cusum_references(state_dim: int, shift: float) -> tuple[float, float]:
    """``(reference_up, reference_low)`` of the CUSUM tuned to a covariance ratio ``shift``:
    where the log-likelihood ratio of ``shift * Sigma`` (upper) or ``Sigma / shift`` (lower)
    against ``Sigma`` changes sign, ``n log c / (1 - 1 / c)`` and ``n log c / (c - 1)``."""
    log_shift = math.log(shift)
    return (state_dim * log_shift / (1.0 - 1.0 / shift),
            state_dim * log_shift / (shift - 1.0))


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
    reference_up, reference_low = cusum_references(state_dim, shift)
    target = 2.0 / false_alarm_rate
    return CusumDesign(
        state_dim=state_dim, shift=shift, false_alarm_rate=false_alarm_rate,
        reference_up=reference_up,
        threshold_up=calibrate_threshold(target, reference_up, state_dim, "upper"),
        reference_low=reference_low,
        threshold_low=calibrate_threshold(target, reference_low, state_dim, "lower"))


# -- calibration on simulated statistics -------------------------------------------------

#: Alarms below which the CUSUM's rate is extrapolated rather than counted.
COUNTED_ALARMS = 30


def cusum_alarm_rate(increments: np.ndarray, threshold: float) -> float:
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


def empirical_threshold(increments: np.ndarray, rate: float) -> float:
    """The CUSUM threshold whose alarm rate on ``increments`` is ``rate``: counted where
    the simulation gives at least a few dozen alarms, else extrapolated from two counted
    rates on the logarithm of the rate, which is nearly linear in the threshold (the run
    length grows exponentially with it)."""
    def solve(target: float) -> float:
        low, high = 0.0, 1.0
        while cusum_alarm_rate(increments, high) > target:
            low, high = high, 2.0 * high
        for _ in range(40):
            middle = 0.5 * (low + high)
            if cusum_alarm_rate(increments, middle) > target:
                low = middle
            else:
                high = middle
            if high - low < 1e-4 * high:
                break
        return 0.5 * (low + high)

    counted = COUNTED_ALARMS / increments.size
    if rate >= counted:
        return solve(rate)
    near, far = min(10 * counted, 0.5), counted
    h_near, h_far = solve(near), solve(far)
    slope = (math.log(far) - math.log(near)) / (h_far - h_near)
    return h_far + (math.log(rate) - math.log(far)) / slope
