"""What a cart-pole fleet reports about itself: balance checks, identification, warnings.

:func:`fleet_report` builds the ``plant`` section of ``summary.json`` (what
:meth:`CartPoleFleet.report <commsched.systems.cartpole.CartPoleFleet.report>` returns)
from the fleet's settings, its identified phases and the balance check of its last
simulation. Everything here only reads: the simulations and fits themselves are in
:mod:`commsched.systems.cartpole.fleet`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .model import CART_POSITION, STATE_LABELS

if TYPE_CHECKING:
    from .fleet import CartPoleFleet, PhaseIdentification

__all__ = ["BalanceReport", "PoleFellWarning", "fleet_report", "identification_report",
           "phase_report"]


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


def phase_report(identification: PhaseIdentification) -> dict[str, Any]:
    """The identification of one phase, JSON-ready.

    Its start step and cart masses, the regression, the fit quality
    (:meth:`commsched.identification.LinearFit.report`), the estimator's residual (per-cart
    RMS, covariance trace and mean norm), the held carts, the largest pole angle of the
    logs and the relative spectral-norm distance of each identified ``A_i`` to the
    linearised closed loop ``A - B K`` of its cart mass.
    """
    configuration = identification.configuration
    fit = identification.fit
    parameters = identification.parameters
    held = configuration.held
    report: dict[str, Any] = {
        "start": configuration.start,
        "cart_mass_kg": list(configuration.cart_mass),
        "regression": "x(k+1) ~ A x(k) + b s(k), s the logged sine force"
                      if identification.with_sine else "x(k+1) ~ A x(k)",
        "fit": fit.report(),
        "estimator_residual": {
            "from": "logs with the holds, A from logs without" if held.any()
                    else "the identification logs",
            "rms": identification.residual_rms.tolist(),
            "covariance_trace": np.trace(parameters.covariance, axis1=-2, axis2=-1).tolist(),
            "mean_norm": np.linalg.norm(parameters.mean, axis=-1).tolist()},
        "held_systems": np.flatnonzero(held).tolist(),
        "identification_max_abs_angle_rad": float(identification.balance.max_abs_angle.max()),
    }
    # How far the identified matrices are from the linearised closed loop, per cart.
    linear = dict(identification.linearised_closed_loop)
    reference = np.stack([linear[m] for m in configuration.cart_mass])
    report["distance_to_linearised_closed_loop"] = (
        np.linalg.norm(fit.A - reference, ord=2, axis=(-2, -1))
        / np.linalg.norm(reference, ord=2, axis=(-2, -1))).tolist()
    report["linearised_closed_loop_spectral_radius"] = {
        f"{m:g} kg": float(np.abs(np.linalg.eigvals(a)).max()) for m, a in linear.items()}
    return report


def identification_report(fleet: CartPoleFleet) -> dict[str, Any]:
    """The identification of every phase of ``fleet``, JSON-ready (identifies the phases
    not identified yet).

    Per phase (:func:`phase_report`): its start step and cart masses, the samples per cart,
    per-cart residual RMS and relative residual ``||W||_F / ||X_next||_F``, spectral
    radius and norm of each identified ``A_i``, the residual covariance trace and mean
    norm, and the relative spectral-norm distance to the linearised closed loop ``A - B K``.
    """
    return {
        "method": ("per-cart least squares x(k+1) ~ A_i x(k) + b_i s(k) with the logged "
                   "sine force s" if fleet.identify_with_sine else
                   "per-cart least squares x(k+1) ~ A_i x(k)")
                  + " on logs of each phase; the estimators predict with A_i alone",
        "runs_per_phase": fleet.identification_runs,
        "steps_per_run": fleet.identification_steps,
        "settle_steps": fleet.settle_steps,
        "phases": [phase_report(fleet.identification(j))
                   for j in range(len(fleet.change_steps) + 1)],
    }


def fleet_report(fleet: CartPoleFleet) -> dict[str, Any]:
    """Everything the summary needs about ``fleet``, JSON-ready.

    The state and its units, the error scaling (none), the physical constants, the
    controller, the holds, the identification of every phase and the balance check of
    the last simulation; ``warnings`` lists fallen poles (shown by the CLI).
    """
    balance = fleet.balance_report()
    gain = fleet.gain
    return {
        "kind": "cartpole",
        "state": list(STATE_LABELS),
        "error": "squared Euclidean norm of the state error in the units above, unscaled",
        "constants": asdict(fleet.constants),
        "physics_timestep_s": fleet.physics_timestep,
        "controller_period_s": fleet.controller_period,
        "controller": {
            "law": "u = -K x + sine + noise, zero-order hold over the controller period, "
                   "clipped to the force limit",
            "force_limit_N": fleet.force_limit,
            "gain": gain.tolist(),
            "design": "discrete-time LQR on the linearised nominal cart-pole",
            "state_cost": list(fleet.state_cost), "input_cost": fleet.input_cost,
            "closed_loop_spectral_radius_nominal": float(np.abs(np.linalg.eigvals(
                fleet.closed_loop_matrix())).max())},
        "holds": [{"system": h.system, "position_m": h.position, "step": h.step,
                   "force_N": float(gain[CART_POSITION] * h.position),
                   "observed": None if balance is None
                   else balance.held_positions().get(h.system)}
                  for h in fleet.holds],
        "identification": identification_report(fleet),
        "balance": None if balance is None else balance.to_dict(),
        "warnings": [] if balance is None or balance.all_balanced
        else [balance.message()],
    }
