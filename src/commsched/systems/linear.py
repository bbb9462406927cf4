"""Fleets of linear time-invariant systems with scheduled changes (paper eq. 1).

.. math::

    x_i(k+1) = A_i x_i(k) + v_i(k), \\qquad v_i(k) \\sim \\mathcal N(\\mu_i, \\Sigma_i)

The remote estimators know the current ``A_i`` (the paper assumes changes are detected and
the systems re-identified), so the one-step residual is the process noise itself. How
noise, changes and phases are read: ``docs/semantics.md``, Sec. 1 and 2.4.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._fast.layout import chunk_generators, draw_phase_noise, noise_layout
from ..errors import (
    ConfigError,
    as_matrix_stack,
    check_choice,
    check_covariance,
    check_int,
    check_mean,
)
from .base import SystemParameters, noise_factor
from .sensing import SensorFilter, check_measurement, check_measurement_noise, steady_filter

__all__ = ["FILTERING", "Change", "LinearFleet"]

#: Where a measuring fleet's Kalman filter runs.
FILTERING = ("sensor", "estimator")

@dataclass(frozen=True)
class Change:
    """A change of the dynamics from ``step`` on, for some or all systems.

    Parameters
    ----------
    step : int
        First step whose transition uses the new values (``x(step+1)`` is the first state
        they affect). Must satisfy ``0 < step < steps`` of the simulation.
    systems : sequence of int, optional
        0-based indices of the systems that change; all systems when omitted.
    A : array_like, optional
        New transition matrix, shape (n, n) (for every listed system) or (len(systems), n, n).
    variance : float or sequence of float, optional
        New isotropic noise covariance ``variance * I``; exclusive with ``covariance``.
    covariance : array_like, optional
        New noise covariance, shape (n, n) or (len(systems), n, n).
    mean : array_like, optional
        New noise mean, a scalar, shape (n,) or (len(systems), n).
    """

    step: int
    systems: tuple[int, ...] | None = None
    A: Any = None
    variance: Any = None
    covariance: Any = None
    mean: Any = None

    def __post_init__(self) -> None:
        if self.systems is not None:
            object.__setattr__(self, "systems", tuple(int(i) for i in self.systems))


@dataclass(frozen=True, eq=False)
class LinearFleet:
    """``N`` linear systems with Gaussian process noise and scheduled changes.

    Parameters
    ----------
    A : array_like, shape (n, n) or (N, n, n)
        Transition matrices; a single matrix is shared by all systems (and simulated faster).
    covariance : float, sequence of float or array_like
        Noise covariance: a variance ``v`` (``Sigma = v I`` for all), ``N`` variances, one
        (n, n) matrix or ``N`` matrices. The paper's ``Sigma_i = sigma_i I`` reads
        ``sigma_i`` as a variance.
    mean : array_like, optional
        Noise mean (scalar, (n,) or (N, n)); zero by default.
    systems : int, optional
        ``N``; required when ``A`` is shared and ``covariance`` does not say it.
    changes : sequence of Change
        Scheduled changes, applied in step order.
    C : array_like, optional
        Sensors that measure ``y_i = C_i x_i + r_i``: one (p, n) matrix or ``N`` of them.
        Each sensor runs the steady-state Kalman filter of its system and sends its
        estimate (:mod:`commsched.systems.sensing`). Default: sensors that see the state
        (or ``C = I`` when only ``R`` is given).
    R : float, sequence of float or array_like, optional
        The measurement noise covariance ``R_i``: a variance (``r I``), ``N`` variances,
        one (p, p) matrix or ``N`` of them; required with ``C``. With measuring sensors the
        noise must have zero mean, and :meth:`parameters` gives the model of the error the
        sensor knows (residual covariance ``K S K^T``, and ``filter_error = tr Pbar``).
    filtering : {"sensor", "estimator"}
        Where the Kalman filter runs: at the sensor, which sends its estimate (default), or
        at the remote estimator, which receives raw measurements and runs a filter with
        intermittent observations (numpy engine; ``docs/semantics.md``, §10.6).

    Examples
    --------
    >>> import numpy as np
    >>> fleet = LinearFleet(0.9 * np.eye(2), covariance=0.01, systems=3,
    ...                     changes=[Change(step=50, systems=[2], variance=0.5)])
    >>> fleet.parameters(60).covariance[2]
    array([[0.5, 0. ],
           [0. , 0.5]])
    """

    A: np.ndarray
    covariance: Any = 1.0
    mean: Any = None
    systems: int | None = None
    changes: Sequence[Change] = ()
    C: Any = None
    R: Any = None
    filtering: str = "sensor"
    _phases: tuple[SystemParameters, ...] = field(init=False, repr=False)
    _phase_starts: tuple[int, ...] = field(init=False, repr=False)
    _factors: tuple[tuple[np.ndarray, np.ndarray | None], ...] = field(init=False, repr=False)
    _filters: tuple[SensorFilter, ...] = field(init=False, repr=False)
    _process: tuple[SystemParameters, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        A = as_matrix_stack("A", self.A)
        n = A.shape[-1]
        systems = self.systems
        if A.ndim == 3:
            if systems is not None and check_int("systems", systems, minimum=1) != A.shape[0]:
                raise ConfigError(f"systems: expected {A.shape[0]} to match the {A.shape[0]} "
                                  f"matrices of A, got {systems}")
            systems = A.shape[0]
        elif systems is None:
            cov = np.asarray(self.covariance, dtype=float)
            if cov.ndim == 1 or cov.ndim == 3:
                systems = cov.shape[0]
            else:
                raise ConfigError("systems: expected the number of systems when A and the "
                                  "covariance are shared, got None")
        systems = check_int("systems", systems, minimum=1)
        covariance = check_covariance("covariance", self.covariance, systems=systems,
                                      state_dim=n)
        mean = (np.broadcast_to(np.zeros(n), (systems, n)) if self.mean is None
                else check_mean("mean", self.mean, systems=systems, state_dim=n))
        given = tuple(self.changes)
        for index, change in enumerate(given):
            check_int(f"changes[{index}].step", change.step, minimum=1)
        # Applied in step order (stable for equal steps); messages name the change by its
        # position in the user's list, not in the sorted one.
        order = sorted(range(len(given)), key=lambda i: given[i].step)
        changes = tuple(given[i] for i in order)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "systems", systems)
        object.__setattr__(self, "covariance", covariance)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "changes", changes)
        phases = [SystemParameters(A, covariance, mean)]
        for index in order:
            phases.append(self._apply(phases[-1], given[index], f"changes[{index}]"))
        # Several changes at one step collapse into one phase.
        steps = [0] + [c.step for c in changes]
        merged: dict[int, SystemParameters] = {}
        for step, phase in zip(steps, phases):
            merged[step] = phase
        object.__setattr__(self, "_phase_starts", tuple(merged))
        check_choice("filtering", self.filtering, FILTERING)
        if self.C is None and self.R is None:
            if self.filtering != "sensor":
                raise ConfigError(f"filtering: expected measuring sensors (C, R) for "
                                  f"filtering={self.filtering!r}, got none")
            object.__setattr__(self, "_filters", ())
            object.__setattr__(self, "_process", ())
            object.__setattr__(self, "_phases", tuple(merged.values()))
            object.__setattr__(self, "_factors", tuple(noise_factor(p.covariance)
                                                       for p in self._phases))
            return
        self._measure(tuple(merged.values()))

    def _measure(self, phases: tuple[SystemParameters, ...]) -> None:
        """Measuring sensors: each phase's filter, and the model of the error they know."""
        n, systems = self.state_dim, self.systems
        if self.R is None:
            raise ConfigError("R: expected the measurement noise covariance (a variance, N "
                              "variances, a p x p matrix or N of them) with C, got None")
        C = check_measurement("C", np.eye(n) if self.C is None else self.C,
                              systems=systems, state_dim=n)
        R = check_measurement_noise("R", self.R, systems=systems, outputs=C.shape[-2])
        for index, phase in enumerate(phases):
            if np.any(phase.mean):
                where = ("mean" if index == 0 else
                         f"changes (the change at step {self._phase_starts[index]}).mean")
                raise ConfigError(f"{where}: expected zero-mean noise with measuring sensors "
                                  f"(C, R given), got a non-zero mean")
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "R", R)
        if self.filtering == "estimator":
            # Raw measurements: the errors are the true ones, driven by the process noise.
            object.__setattr__(self, "_filters", ())
            object.__setattr__(self, "_process", phases)
            object.__setattr__(self, "_phases", tuple(
                SystemParameters(phase.A, phase.covariance, phase.mean, None, (C, R))
                for phase in phases))
            object.__setattr__(self, "_factors", tuple(noise_factor(p.covariance)
                                                       for p in phases))
            return
        filters: list[SensorFilter] = []
        known: dict[tuple[int, int], SensorFilter] = {}
        for phase in phases:
            key = (id(phase.A), id(phase.covariance))       # a change of the channel only
            if key not in known:
                known[key] = steady_filter(phase.A, phase.covariance, C, R, field="C")
            filters.append(known[key])
        object.__setattr__(self, "_filters", tuple(filters))
        object.__setattr__(self, "_phases", tuple(
            SystemParameters(phase.A, f.residual_covariance, phase.mean, f.error_trace)
            for phase, f in zip(phases, filters, strict=True)))
        object.__setattr__(self, "_factors", tuple((f.residual_factor, None)
                                                   for f in filters))
        object.__setattr__(self, "_process", phases)

    def _apply(self, previous: SystemParameters, change: Change,
               field_name: str) -> SystemParameters:
        n, systems = previous.state_dim, previous.systems
        check_int(f"{field_name}.step", change.step, minimum=1)
        indices = np.arange(systems) if change.systems is None else np.asarray(
            change.systems, dtype=int)
        if indices.size == 0 or indices.min() < 0 or indices.max() >= systems:
            raise ConfigError(f"{field_name}.systems: expected indices in 0..{systems - 1}, "
                              f"got {list(change.systems or [])}")
        count = indices.size
        A = previous.A
        if change.A is not None:
            new = as_matrix_stack(f"{field_name}.A", change.A, state_dim=n)
            if new.ndim == 3 and new.shape[0] != count:
                raise ConfigError(f"{field_name}.A: expected {count} matrices, one per "
                                  f"changed system, got {new.shape[0]}")
            if change.systems is None and new.ndim == 2 and A.ndim == 2:
                A = new
            else:
                A = np.array(previous.A_per_system)
                A[indices] = new
                if np.all(A == A[0]):
                    A = A[0].copy()
        covariance = previous.covariance
        if change.variance is not None and change.covariance is not None:
            raise ConfigError(f"{field_name}: expected one of variance or covariance, "
                              "got both")
        new_cov = change.variance if change.variance is not None else change.covariance
        if new_cov is not None:
            name = "variance" if change.variance is not None else "covariance"
            value = check_covariance(f"{field_name}.{name}", new_cov, systems=count,
                                     state_dim=n)
            covariance = previous.covariance.copy()
            covariance[indices] = value
        mean = previous.mean
        if change.mean is not None:
            mean = previous.mean.copy()
            mean[indices] = check_mean(f"{field_name}.mean", change.mean, systems=count,
                                       state_dim=n)
        return SystemParameters(A, covariance, mean)

    @classmethod
    def from_statespace(cls, systems: Any, covariance: Any = 1.0, mean: Any = None,
                        changes: Sequence[Change] = (), count: int | None = None) -> LinearFleet:
        """Build a fleet from discrete-time python-control ``StateSpace`` systems.

        Parameters
        ----------
        systems : control.StateSpace or sequence of control.StateSpace
            One system (shared by ``count`` copies) or one per system. Only ``A`` is used:
            the estimators forward the whole state (paper Fig. 1).
        covariance, mean, changes
            As for :class:`LinearFleet`.
        count : int, optional
            Number of copies of a single shared system.
        """
        items = list(systems) if isinstance(systems, (list, tuple)) else [systems]
        matrices = []
        for index, item in enumerate(items):
            if not hasattr(item, "A") or not hasattr(item, "dt"):
                raise ConfigError(f"systems[{index}]: expected a control.StateSpace, got "
                                  f"{type(item).__name__}")
            if item.dt is None or item.dt is False or item.dt == 0:
                raise ConfigError(f"systems[{index}]: expected a discrete-time StateSpace "
                                  f"(dt > 0 or True), got dt={item.dt!r}; discretise it "
                                  "first, e.g. with control.c2d")
            matrices.append(np.asarray(item.A, dtype=float))
        if len(matrices) == 1:
            return cls(matrices[0], covariance=covariance, mean=mean, systems=count,
                       changes=changes)
        return cls(np.stack(matrices), covariance=covariance, mean=mean, changes=changes)

    @property
    def state_dim(self) -> int:
        """State dimension ``n``."""
        return self.A.shape[-1]

    @property
    def change_steps(self) -> tuple[int, ...]:
        """Steps at which the dynamics change, ascending."""
        return self._phase_starts[1:]

    def _phase_index(self, step: int) -> int:
        return int(np.searchsorted(self._phase_starts, step, side="right")) - 1

    @property
    def measuring(self) -> bool:
        """True when the sensors measure (``C`` and ``R`` given), whichever side filters."""
        return self.R is not None

    def parameters(self, step: int) -> SystemParameters:
        """The dynamics in force at ``step`` (after every change with ``change.step <= step``).

        With measuring sensors, the model of the error the sensor knows: ``covariance`` is
        ``K S K^T`` and ``filter_error`` is ``tr Pbar`` (:meth:`process` has ``Sigma``).
        """
        return self._phases[self._phase_index(step)]

    def process(self, step: int) -> SystemParameters:
        """The plant's own model at ``step``: ``A``, the process noise ``Sigma``, its mean
        (the same as :meth:`parameters` unless the sensors measure)."""
        if not self._process:
            return self.parameters(step)
        return self._process[self._phase_index(step)]

    def sensor_filter(self, step: int) -> SensorFilter | None:
        """The sensors' steady-state Kalman filter in force at ``step`` (None: the sensors
        see their state)."""
        return self._filters[self._phase_index(step)] if self._filters else None

    def _noise_phases(self) -> tuple[tuple[int, SystemParameters, np.ndarray,
                                           np.ndarray | None], ...]:
        """Per phase: its first step, its model, the noise factor ``L`` (N, n, n) and the
        isotropic standard deviations (N,) or None. For the engines; not public API."""
        return tuple((start, phase, *factors) for start, phase, factors
                     in zip(self._phase_starts, self._phases, self._factors, strict=True))

    def residuals(self, runs: int, steps: int,
                  rng: np.random.Generator) -> Iterator[np.ndarray]:
        """Yield the process noise ``v(k)``, shape (runs, N, n), for ``k = 0 .. steps - 1``.

        The standard normals come from independent SFC64 streams, one per chunk of the
        (run, system) grid, seeded from ``rng``; each chunk consumes its stream in (step,
        run, system, component) order. The chunks depend only on ``runs`` and ``N``, so the
        numpy engine and the compiled one draw identical noise (see
        ``commsched._fast.layout``); ``v = L z + mu`` is computed in a fixed order for the
        same reason.
        """
        layout = noise_layout(runs, self.systems)
        generators = chunk_generators(rng, layout)
        bounds = [*self._phase_starts, steps]
        for index, (start, stop) in enumerate(zip(bounds[:-1], bounds[1:])):
            if start >= steps:
                break
            factor, scale = self._factors[index]
            yield from draw_phase_noise(generators, layout, runs, min(stop, steps) - start,
                                        factor, scale, self._phases[index].mean)
