"""Calibration by simulation: the CUSUM's thresholds and the window tests' distributions
from simulated runs of the plant without its changes."""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..seeding import make_rng
from ..systems.base import Plant
from ..systems.linear import LinearFleet
from .cusum import COUNTED_ALARMS, CusumDesign
from .methods import DetectionMethod
from .settings import DetectionSettings
from .trajectory import state_trajectory
from .windows import SimulatedNull

__all__ = ["calibrate_by_simulation", "changeless_plant"]

#: Where the simulated calibration draws from (fixed: a property of the detector's
#: design for the plant, not of the experiment's seed).
_CALIBRATION_SEED = (2023, 0x43414C)
#: Steps of each simulated calibration run, and the most system-steps simulated.
_CALIBRATION_STEPS = 1000
_CALIBRATION_BUDGET = 1_000_000

def changeless_plant(plant: Plant) -> Plant:
    """The plant without its changes: what its model of step 0 describes.

    A :class:`~commsched.LinearFleet` without its changes, a cart-pole fleet without its
    mass changes and later holds.

    Raises
    ------
    ConfigError
        For another kind of plant.
    """

    if isinstance(plant, LinearFleet):
        return dataclasses.replace(plant, changes=())
    if hasattr(plant, "mass_changes") and hasattr(plant, "holds"):
        return dataclasses.replace(plant, mass_changes=(),
                                   holds=tuple(h for h in plant.holds if h.step == 0))
    raise ConfigError(f"detection.calibration: 'simulation' needs a LinearFleet or a "
                      f"cart-pole fleet to simulate without its changes, got a "
                      f"{type(plant).__name__}; use 'chi-square'")


def _calibration_size(plant: Plant, rate: float) -> tuple[int, int]:
    """Runs and steps of the simulated calibration. A plant that identifies its models
    from simulated logs (the cart-poles) is simulated as long as those logs, which is what
    its settings spend on modelling; any other for enough steps to count about 300 alarms
    per side at the target rate (at most 1e6 system-steps)."""
    runs, steps = getattr(plant, "identification_runs", None), \
        getattr(plant, "identification_steps", None)
    if isinstance(runs, int) and isinstance(steps, int):
        return runs, steps
    wanted = min(10 * COUNTED_ALARMS / (rate / 2), _CALIBRATION_BUDGET)
    return int(np.clip(math.ceil(wanted / (plant.systems * _CALIBRATION_STEPS)), 1, 256)), \
        _CALIBRATION_STEPS


@functools.lru_cache(maxsize=2)
def _calibration_trajectory(plant: Plant, runs: int, steps: int
                            ) -> tuple[np.ndarray, np.ndarray]:
    """States (R, T + 1, N, n) and residuals (R, T, N, n) of the changeless plant."""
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
                            mean: np.ndarray, whitening: np.ndarray,
                            method: DetectionMethod | None = None, *, rank: int | None = None
                            ) -> tuple[CusumDesign, SimulatedNull, dict[str, Any]]:
    """The CUSUM's thresholds and the window tests' distributions from simulated runs.

    The plant without its changes (:func:`changeless_plant`) is simulated from a fixed
    seed: as long as its identification logs for a plant that has them (the cart-poles),
    else for runs of 1000 steps, enough for about 300 alarms per side at the target rate
    (at most 1e6 system-steps). The normalised squared residuals under the model of step
    0 give each side of the CUSUM the threshold at which it alarms at its share of the
    target rate, half for the two-sided CUSUM (counted, or extrapolated on the logarithm
    of the rate where the simulation is too short to count it:
    :meth:`~commsched.detection.methods.DetectionMethod.calibrated`); windows of the same
    runs give the tests' distributions.

    Parameters
    ----------
    plant : Plant
    settings : DetectionSettings
    A, mean, whitening : ndarray
        The per-system model of step 0: (N, n, n), (N, n), (N, n, n).
    method : DetectionMethod, optional
        The settings' method (built from them when omitted).
    rank : int, optional
        The residual's dimensions under the model, the statistic's degrees of freedom
        (default ``n``; ``p`` for sensors that measure ``p < n`` outputs).

    Returns
    -------
    design : CusumDesign
    null : SimulatedNull
    report : dict
        What was simulated, for the summary.
    """
    dof = plant.state_dim if rank is None else rank
    rate = settings.false_alarm_rate
    runs, steps = _calibration_size(plant, rate)
    states, residuals = _calibration_trajectory(plant, runs, steps)
    u = residuals - mean
    z = np.einsum("nij,rtnj->rtni", whitening, u)
    s = np.einsum("rtni,rtni->rtn", z, z)
    series = np.moveaxis(s, 1, 0).reshape(s.shape[1], -1)          # (T, R N)
    method = settings.detector() if method is None else method
    chi = method.design(dof, rate)
    design = method.calibrated(series, dof, rate)
    report = {"runs": runs, "steps": steps,
              "mean_normalised_squared_residual": float(s.mean()),
              "chi_square_threshold_up": chi.threshold_up,
              "chi_square_threshold_low": chi.threshold_low}
    return design, SimulatedNull(states, A, mean, whitening, rank), report
