"""The ``[detection]`` settings, and what a policy's ``changes`` option means."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError, check_choice, check_int, check_real

__all__ = ["CALIBRATIONS", "CHANGES", "DETECTION_METHODS", "RATE_RANGE", "DetectionSettings",
           "detected"]

#: Values of a policy's ``changes`` option: how its estimators learn of a change.
CHANGES = ("known", "detected")
#: Values of ``[detection] method``.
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
        from ..policies.detected import DetectedShapes
        return DetectedShapes(policy, name)
    out = copy.copy(policy)
    out.changes = "detected"
    out.name = name
    return out

