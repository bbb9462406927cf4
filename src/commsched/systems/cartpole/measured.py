"""Cart-poles whose sensors measure: cart position and pole angle with noise, a Kalman filter
at each sensor.

:class:`MeasuredCartPoles` wraps a :class:`~commsched.systems.cartpole.CartPoleFleet`. Each
sensor measures ``y_i(k) = C x_i(k) + r_i(k)``, ``r_i ~ N(0, R)``, and runs the steady-state
Kalman filter of its cart's identified model (``A_i`` and the covariance of its residuals,
:mod:`commsched.systems.sensing`) along the true MuJoCo trajectory; it sends its estimate
:math:`\\hat x^s_i(k|k)`. The engine simulates the error the sensor knows,
:math:`\\varepsilon = \\hat x^s - \\check x`, whose residual is that of the sensor's estimate,
``x^s(k+1) - A_i x^s(k)``; the reported cost adds ``tr Pbar_i`` of the model
(``docs/semantics.md``, §10). The plant is nonlinear and its identified model approximate,
so the filter's realised error can differ from ``tr Pbar``: the plant's report gives both.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from ...errors import ConfigError
from ..base import SystemParameters
from ..sensing import SensorFilter, check_measurement, check_measurement_noise, steady_filter
from .fleet import CartPoleFleet

__all__ = ["MeasuredCartPoles"]


class MeasuredCartPoles:
    """A cart-pole fleet seen through measuring sensors with a Kalman filter each.

    Parameters
    ----------
    fleet : CartPoleFleet
        The carts, their controllers and their identified models.
    C : array_like, shape (p, 4) or (N, p, 4)
        What each sensor measures (rows of the state, :data:`STATE_LABELS` order).
    R : float, sequence of float or array_like
        The measurement noise covariance (as for :class:`~commsched.LinearFleet`).
    """

    #: Gusts are not simulated through the sensors' filters.
    takes_gusts = False

    def __init__(self, fleet: CartPoleFleet, C: Any, R: Any) -> None:
        if not isinstance(fleet, CartPoleFleet):
            raise ConfigError(f"fleet: expected a CartPoleFleet, got {type(fleet).__name__}")
        self.fleet = fleet
        self.C = check_measurement("C", C, systems=fleet.systems, state_dim=fleet.state_dim)
        self.R = check_measurement_noise("R", R, systems=fleet.systems,
                                         outputs=self.C.shape[-2])
        self._filters: dict[int, SensorFilter] = {}
        self._parameters: dict[int, SystemParameters] = {}
        self._realised: np.ndarray | None = None

    # -- the Plant protocol --------------------------------------------------------------
    @property
    def systems(self) -> int:
        """Number of carts ``N``."""
        return self.fleet.systems

    @property
    def state_dim(self) -> int:
        """4."""
        return self.fleet.state_dim

    @property
    def change_steps(self) -> tuple[int, ...]:
        """The fleet's change steps."""
        return self.fleet.change_steps

    @property
    def measuring(self) -> bool:
        """True: the sensors measure."""
        return True

    def _phase(self, step: int) -> int:
        return self.fleet._phase_index(step)

    def sensor_filter(self, step: int) -> SensorFilter:
        """The sensors' steady-state filter in force at ``step`` (of the identified model)."""
        phase = self._phase(step)
        if phase not in self._filters:
            model = self.fleet.parameters(step)
            self._filters[phase] = steady_filter(model.A, model.covariance, self.C, self.R,
                                                 field="sensing.C")
        return self._filters[phase]

    def parameters(self, step: int) -> SystemParameters:
        """The model of the error the sensor knows at ``step``: the identified ``A``, the
        residual covariance ``K S K^T`` and ``filter_error = tr Pbar`` (zero mean)."""
        phase = self._phase(step)
        if phase not in self._parameters:
            model, kalman = self.fleet.parameters(step), self.sensor_filter(step)
            zero = np.broadcast_to(np.zeros(self.state_dim), (self.systems, self.state_dim))
            self._parameters[phase] = SystemParameters(model.A, kalman.residual_covariance,
                                                       zero, kalman.error_trace)
        return self._parameters[phase]

    def residuals(self, runs: int, steps: int, rng: np.random.Generator,
                  gusts: Any = None) -> Iterator[np.ndarray]:
        """Simulate the carts and the sensors' filters; yield ``x^s(k+1) - A x^s(k)``.

        The measurement noise comes from its own stream, seeded from four raw words of
        ``rng`` before the carts draw theirs; the filter starts from ``x^s(0) = x(0) - f``
        with ``f ~ N(0, Pbar)`` (its steady state).
        """
        if gusts is not None:
            raise ConfigError("gusts: measuring cart-poles take no gusts")
        noise = np.random.Generator(np.random.SFC64(np.random.SeedSequence(
            [int(word) for word in rng.bit_generator.random_raw(4)])))
        N, n, p = self.systems, self.state_dim, self.C.shape[-2]
        C = np.broadcast_to(self.C, (N, p, n))
        noise_factor = np.linalg.cholesky(self.R)
        realised = np.zeros(N)
        estimate = None
        for k, (x, _, x_next) in enumerate(self.fleet.trajectory(runs, steps, rng)):
            kalman = self.sensor_filter(k)
            A = np.broadcast_to(self.fleet.parameters(k).A, (N, n, n))
            if estimate is None:
                start = np.linalg.cholesky(kalman.per_system("posterior") + 1e-15 * np.eye(n))
                estimate = x - np.einsum("nij,rnj->rni", start,
                                         noise.standard_normal((runs, N, n)))
            y = np.einsum("npi,rni->rnp", C, x_next) + np.einsum(
                "npq,rnq->rnp", noise_factor, noise.standard_normal((runs, N, p)))
            predicted = np.einsum("nij,rnj->rni", A, estimate)
            following = predicted + np.einsum(
                "nip,rnp->rni", kalman.per_system("gain"),
                y - np.einsum("npi,rni->rnp", C, predicted))
            realised += ((x_next - following) ** 2).sum(axis=-1).mean(axis=0)
            if k == steps - 1:       # the engine stops at the last residual
                self._realised = realised / steps
            yield following - predicted
            estimate = following

    def report(self) -> dict[str, Any]:
        """The fleet's report, with the sensors': what they measure, the model's
        ``tr Pbar`` per phase and the filters' realised mean squared error in the last
        simulation (per cart, over its steps and runs)."""
        out = self.fleet.report()
        phases = sorted({0, *self.change_steps})
        out["sensing"] = {
            "C": self.C.tolist(), "R": self.R[0].tolist() if np.all(self.R == self.R[0])
            else self.R.tolist(),
            "filter_error_model": [self.parameters(s).filter_error.tolist() for s in phases],
            "filter_error_realised": None if self._realised is None
            else self._realised.tolist()}
        return out

    def __getattr__(self, name: str) -> Any:
        # Everything else (identification, balance, configurations) is the fleet's.
        if name == "fleet":
            raise AttributeError(name)
        return getattr(self.fleet, name)
