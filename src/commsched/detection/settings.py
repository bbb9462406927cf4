"""The ``[detection]`` settings; a policy's ``changes`` option (:data:`CHANGES`) and
:func:`detected`, which makes a policy detect, come from :mod:`commsched.policies`."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError, check_bool, check_choice, check_int, check_real
from ..policies.base import CHANGES
from ..policies.detected import detected
from .methods import DetectionMethod, detection_methods, make_detector

__all__ = ["CALIBRATIONS", "CHANGES", "DETECTION_METHODS", "RATE_RANGE", "DetectionSettings",
           "detected"]

#: The built-in values of ``[detection] method`` (all: :func:`.methods.detection_methods`).
DETECTION_METHODS = ("cusum",)
#: Values of ``[detection] calibration``.
CALIBRATIONS = ("chi-square", "simulation")
#: Range of ``false_alarm_rate`` (per system per step) that the calibration covers.
RATE_RANGE = (1e-7, 0.1)


@dataclass(frozen=True)
class DetectionSettings:
    """The ``[detection]`` table: how the sensors detect changes and re-identify.

    Parameters
    ----------
    method : str
        The detection method (:mod:`commsched.detection.methods`): ``"cusum"``, a
        two-sided CUSUM on the normalised squared residual, or another registered one.
    false_alarm_rate : float
        Alarms per system per step while the model holds (the inverse of the average
        run length to a false alarm), in ``[1e-7, 0.1]``.
    window : int
        Transitions of data after an alarm from which the model is re-identified.
    shift : float
        The covariance ratio the CUSUM is tuned to (up and down), > 1 (given to a method
        whose factory takes it).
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
    provisional : bool
        Whether the estimators of a detecting policy take a provisional model at an alarm
        with strong evidence (default): an upward alarm whose step's normalised squared
        residual, over its degrees of freedom, is at least ``shift ** 2`` gives the
        model in force with its covariance scaled by that ratio. The window's outcome
        replaces it; a dismissed alarm restores the model in force before it. ``False``:
        the estimators keep their model until the window has re-identified one.
    calibration : {"chi-square", "simulation"}
        How the CUSUM's thresholds and the window tests' distributions are found: from
        the chi-square distribution of a white Gaussian residual under the model (the
        default), or from simulated runs of the plant without its changes (for residuals
        that are not white or not Gaussian, such as the cart-poles' identified models):
        see :func:`calibrate_by_simulation`.
    options : mapping
        The method's own options (its factory's keyword arguments besides ``shift``).
    """

    method: str = "cusum"
    false_alarm_rate: float = 1e-3
    window: int = 50
    shift: float = 2.0
    test_level: float = 0.01
    announcement: int | str = "auto"
    refine_window: int = 0
    provisional: bool = True
    calibration: str = "chi-square"
    options: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "method", check_choice("detection.method", self.method,
                                          detection_methods()))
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
        set_(self, "provisional", check_bool("detection.provisional", self.provisional))
        set_(self, "calibration", check_choice("detection.calibration", self.calibration,
                                               CALIBRATIONS))
        set_(self, "options", dict(self.options))
        self.detector()        # the method's options, checked once

    def messages(self, numbers: int, state_dim: int) -> int:
        """Messages that announcing ``numbers`` numbers takes in place of states (``n``
        numbers a message); -1: it rides on the next delivered state message (``"auto"``
        and a single number, the new scale of a rescaled covariance)."""
        if self.announcement == "auto":
            return -1 if numbers <= 1 else -(-numbers // state_dim)
        return int(self.announcement)

    def detector(self) -> DetectionMethod:
        """The detection method with its options."""
        return make_detector(self.method, self.shift, self.options)

    def to_dict(self) -> dict[str, Any]:
        """The settings as plain data (the resolved ``[detection]`` table)."""
        return {"method": self.method, "false_alarm_rate": self.false_alarm_rate,
                "window": self.window, "shift": self.shift, "test_level": self.test_level,
                "announcement": self.announcement, "refine_window": self.refine_window,
                "provisional": self.provisional, "calibration": self.calibration, **self.options}
