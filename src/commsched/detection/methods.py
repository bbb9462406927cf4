"""Detection methods: the component that says how the sensors' detector is designed
(``[detection] method``), registered in :data:`commsched.registry.DETECTORS`.

Both engines run one detector stage, the same for every method: on the normalised squared
residual ``s(k)`` of the sensor's model (chi-square with ``n`` degrees of freedom while the
model holds) an upper CUSUM accumulates ``s - reference_up`` and a lower one
``reference_low - s``, each kept at or above zero and restarted at an alarm, and an alarm is
raised when a side exceeds its threshold. A method is the design of that stage: its
:class:`~commsched.detection.cusum.CusumDesign` (the two references and the two thresholds,
what the compiled stage receives as ``[reference_up, threshold_up, reference_low,
threshold_low]``), calibrated to the scenario's ``false_alarm_rate`` either by the chi-square
distribution (:meth:`DetectionMethod.design`) or on simulated residuals of the plant without
its changes (:meth:`DetectionMethod.calibrated`, ``calibration = "simulation"``). A side
that must never alarm has threshold ``inf`` (a one-sided detector). So a method of another
package runs compiled with no kernel change. What a method cannot change: the statistic, the
stage's recursion, the windows, tests and re-identification after an alarm, and the
announcements (docs/extending.md says so).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigError, check_choice, check_real
from ..registry import DETECTORS
from .cusum import (
    CusumDesign,
    calibrate_threshold,
    cusum_design,
    cusum_references,
    empirical_threshold,
)

__all__ = ["Cusum", "DetectionMethod", "detection_methods", "make_detector",
           "register_detector"]


def register_detector(kind: str):
    """Register a detection method's factory under ``kind`` for ``[detection] method``
    (another package registers through the ``commsched.detectors`` entry-point group).

    The factory's keyword arguments are the method's options (given in the ``[detection]``
    table beside the common fields); it returns a :class:`DetectionMethod`.
    """
    return DETECTORS.decorator(kind)


def detection_methods() -> tuple[str, ...]:
    """The registered detection methods (then those of installed packages' entry points)."""
    return DETECTORS.kinds()


def make_detector(kind: str, shift: float, options: Mapping[str, Any]) -> DetectionMethod:
    """The detection method ``kind`` with its own ``options`` and the common ``shift``
    (passed where its factory takes it).

    Raises
    ------
    ConfigError
        For an unknown method or option (naming ``detection.<option>``) or a value its
        factory refuses.
    """
    check_choice("detection.method", kind, detection_methods())
    allowed = DETECTORS.options(kind)
    if allowed is not None:
        for key in options:
            if key not in allowed or key == "shift":
                listed = ", ".join(o for o in allowed if o != "shift") or "none"
                raise ConfigError(f"detection.{key}: unknown option of the {kind!r} "
                                  f"detection method; expected one of: {listed}")
    given = dict(options)
    if allowed is None or "shift" in allowed:
        given["shift"] = shift
    try:
        method = DETECTORS.factory(kind)(**given)
    except TypeError as exc:  # a required option is missing
        raise ConfigError(f"detection: invalid options for the {kind!r} detection method "
                          f"({exc})") from None
    if not isinstance(method, DetectionMethod):
        raise ConfigError(f"detection.method: the {kind!r} factory returned a "
                          f"{type(method).__name__}, not a DetectionMethod")
    return method


class DetectionMethod:
    """The design of the sensors' detector stage (see the module's docstring).

    Subclass and give :meth:`references` and :attr:`shares`; the chi-square and the
    simulated calibrations then follow from the calibration helpers of
    :mod:`commsched.detection.cusum` (override :meth:`design` or :meth:`calibrated` to
    calibrate otherwise).
    """

    #: The share of the false-alarm rate each side may spend (upper, lower), summing to
    #: 1; a side with share 0 never alarms (threshold ``inf``).
    shares: tuple[float, float] = (0.5, 0.5)

    def references(self, state_dim: int) -> tuple[float, float]:
        """``(reference_up, reference_low)`` for residuals of ``state_dim`` dimensions."""
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        """The method's options, as the summary's settings show them."""
        return {}

    def design(self, state_dim: int, false_alarm_rate: float) -> CusumDesign:
        """The design calibrated by the chi-square distribution of ``s``: each side's
        threshold gives it an average run length of ``1 / (share * false_alarm_rate)``
        (:func:`~commsched.detection.cusum.calibrate_threshold`)."""
        up, low = self.references(state_dim)
        thresholds = [math.inf if share == 0 else
                      calibrate_threshold(1.0 / (share * false_alarm_rate), reference,
                                          state_dim, side)
                      for share, reference, side in zip(self.shares, (up, low),
                                                        ("upper", "lower"), strict=True)]
        return CusumDesign(state_dim=state_dim, shift=self.describe().get("shift", math.nan),
                           false_alarm_rate=false_alarm_rate, reference_up=up,
                           threshold_up=thresholds[0], reference_low=low,
                           threshold_low=thresholds[1])

    def calibrated(self, series: np.ndarray, state_dim: int,
                   false_alarm_rate: float) -> CusumDesign:
        """The design calibrated on simulated values of ``s``, ``series`` (T, C): each
        side's threshold is the one at which it alarms at its share of the rate
        (:func:`~commsched.detection.cusum.empirical_threshold`)."""
        up, low = self.references(state_dim)
        share_up, share_low = self.shares
        h_up = math.inf if share_up == 0 else \
            empirical_threshold(series - up, false_alarm_rate * share_up)
        h_low = math.inf if share_low == 0 else \
            empirical_threshold(low - series, false_alarm_rate * share_low)
        return CusumDesign(state_dim=state_dim, shift=self.describe().get("shift", math.nan),
                           false_alarm_rate=false_alarm_rate, reference_up=up,
                           threshold_up=h_up, reference_low=low, threshold_low=h_low)


class Cusum(DetectionMethod):
    """The two-sided CUSUM of the log-likelihood ratio of a covariance scaled by ``shift``
    up or down (``method = "cusum"``, the default): references ``n log c / (1 - 1 / c)``
    and ``n log c / (c - 1)``, each side spending half the false-alarm rate
    (:func:`~commsched.detection.cusum.cusum_design`).

    Parameters
    ----------
    shift : float
        The covariance ratio ``c > 1`` each side is tuned to.
    """

    def __init__(self, shift: float = 2.0) -> None:
        self.shift = check_real("detection.shift", shift, minimum=1.0, strict=True)

    def references(self, state_dim: int) -> tuple[float, float]:
        return cusum_references(state_dim, self.shift)

    def describe(self) -> dict[str, Any]:
        return {"shift": self.shift}

    def design(self, state_dim: int, false_alarm_rate: float) -> CusumDesign:
        return cusum_design(state_dim, self.shift, false_alarm_rate)

    def calibrated(self, series: np.ndarray, state_dim: int,
                   false_alarm_rate: float) -> CusumDesign:
        chi = cusum_design(state_dim, self.shift, false_alarm_rate)
        k_up, k_low = chi.reference_up, chi.reference_low
        h_up = empirical_threshold(series - k_up, false_alarm_rate / 2)
        h_low = empirical_threshold(k_low - series, false_alarm_rate / 2)
        return CusumDesign(state_dim=state_dim, shift=self.shift,
                           false_alarm_rate=false_alarm_rate, reference_up=k_up,
                           threshold_up=h_up, reference_low=k_low, threshold_low=h_low)


@register_detector("cusum")
def _make_cusum(*, shift: float = 2.0) -> Cusum:
    return Cusum(shift)
