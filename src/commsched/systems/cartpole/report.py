"""What a cart-pole fleet's simulations report: :class:`BalanceReport` (did every pole
stay within its bound, where did the held carts stay) and :class:`PoleFellWarning`. The
identification's report is :func:`~commsched.systems.cartpole.simulation.phase_report`, the
fleet's whole ``plant`` section :meth:`CartPoleFleet.report
<commsched.systems.cartpole.CartPoleFleet.report>`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["BalanceReport", "PoleFellWarning"]


class PoleFellWarning(RuntimeWarning):
    """A pole left the stated angle bound: that run's errors are not a balanced cart's."""


def _read_only(value: Any) -> np.ndarray:
    array = np.array(value, copy=True)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class BalanceReport:
    """Whether every pole stayed within the angle bound in one simulation.

    The arrays are read-only copies of what they were given.

    Attributes
    ----------
    angle_bound : float
        The bound on ``|pole angle|``, rad.
    max_abs_angle : ndarray, shape (R, N)
        Largest ``|pole angle|`` of each run and cart, checked at every controller sample
        (settling steps included).
    exceeded : ndarray of bool, shape (R, N)
        Whether the pole left the bound.
    first_exceeded : ndarray of int, shape (R, N)
        First step with ``|angle| > angle_bound`` where ``exceeded`` (negative: while
        settling, before step 0); meaningless elsewhere.
    instability_warnings : int
        MuJoCo bad-acceleration resets (the simulation itself blew up) over all carts.
    held_position_mean : ndarray, shape (R, N)
        Mean cart position over the logged steps a cart was held (NaN: never held), m.
    saturated_samples : int
        Controller samples (of all runs and carts) whose force command was clipped to the
        motor's limit; non-zero means the closed loop left its linear regime.
    """

    angle_bound: float
    max_abs_angle: np.ndarray
    exceeded: np.ndarray
    first_exceeded: np.ndarray
    instability_warnings: int = 0
    held_position_mean: np.ndarray | None = None
    saturated_samples: int = 0

    def __post_init__(self) -> None:
        for name in ("max_abs_angle", "exceeded", "first_exceeded", "held_position_mean"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _read_only(value))

    @property
    def fallen(self) -> list[tuple[int, int]]:
        """``(run, cart)`` pairs whose pole left the bound, in run-major order."""
        return [(int(r), int(i)) for r, i in np.argwhere(self.exceeded)]

    @property
    def all_balanced(self) -> bool:
        """True when no pole left the bound and MuJoCo reported no instability."""
        return not self.fallen and self.instability_warnings == 0

    def message(self) -> str:
        """One line on the fallen poles (at most ten listed) and MuJoCo's instabilities."""
        fallen = self.fallen
        shown = ", ".join(f"(run {r}, cart {i})" for r, i in fallen[:10])
        more = f" and {len(fallen) - 10} more" if len(fallen) > 10 else ""
        text = (f"{len(fallen)} pole(s) left the angle bound of {self.angle_bound} rad"
                + (f": {shown}{more}" if fallen else ""))
        if self.instability_warnings:
            text += f"; MuJoCo reported {self.instability_warnings} unstable step(s)"
        return text

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for ``summary.json``."""
        return {
            "angle_bound_rad": self.angle_bound,
            "checked": "|pole angle| at every controller sample of every run and cart",
            "all_balanced": self.all_balanced,
            "max_abs_angle_rad": float(self.max_abs_angle.max()),
            "max_abs_angle_per_system_rad": self.max_abs_angle.max(axis=0).tolist(),
            "fallen": [{"run": r, "system": i, "first_step": int(self.first_exceeded[r, i]),
                        "max_abs_angle_rad": float(self.max_abs_angle[r, i])}
                       for r, i in self.fallen],
            "instability_warnings": self.instability_warnings,
            "saturated_force_samples": self.saturated_samples,
        }

    def held_positions(self) -> dict[int, dict[str, float]]:
        """Per held cart: mean over runs of its mean position while held, and the range
        over runs, m."""
        if self.held_position_mean is None:
            return {}
        out = {}
        for i in np.flatnonzero(~np.isnan(self.held_position_mean).all(axis=0)):
            values = self.held_position_mean[:, i]
            out[int(i)] = {"mean_position_m": float(values.mean()),
                           "min_run_mean_m": float(values.min()),
                           "max_run_mean_m": float(values.max())}
        return out
