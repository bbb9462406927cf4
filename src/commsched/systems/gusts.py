"""Gusts: transient, random disturbances of some systems of a fleet.

A gust hits a set of systems from ``step`` for ``duration`` steps: during those steps the
residual of each hit system (for a linear fleet with its exact model, the process noise
``v_i(k)``, which drives ``x_i(k+1)``) has its covariance multiplied by ``scale`` and,
optionally, a ``mean`` force added; from ``step + duration`` on the plant follows its model
again. A gust is no change of the model: the estimators keep predicting with the model in
force, and a policy that knows the changes does not learn of it.

The hit systems are either given (``systems``) or ``count`` of them drawn per run, from a
stream of the simulation's seed of its own: every policy of a run sees the same disturbed
systems (common random numbers), and different runs see different ones. The residual of a
hit system becomes

.. math::

    w_i'(k) = g\\, w_i(k) + c_i(k), \\qquad g = \\sqrt{\\mathrm{scale}}, \\quad
    c_i(k) = m + (1 - g)\\,\\mu_i(k),

so its covariance is ``scale Sigma_i`` and its mean ``mu_i + m``; one multiply and one add
per component, the same in every engine. Residuals of the other systems, and of every
system outside the gusts, are untouched (a run without gusts gives the numbers it gave
before).

This module also holds what the breadth index needs about a fleet (the order in which a
growing gust takes systems, worst first) and the exact expected error of a periodic
schedule under a gust of a fixed set at ``delta = 0``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..bounds import schedule_expectation
from ..errors import ConfigError, check_int, check_real
from .base import Plant

__all__ = ["Gust", "GustSchedule", "check_gusts", "disturbance_order", "draw_gusts",
           "gusted_plant", "schedule_expectation_under_gusts", "takes_gusts"]


@dataclass(frozen=True)
class Gust:
    """A transient disturbance of some systems: scaled noise and an added mean force.

    Parameters
    ----------
    step : int
        First step whose residual is disturbed (``x(step + 1)`` is the first state hit).
    duration : int
        Number of disturbed steps; from ``step + duration`` on the plant follows its model.
    scale : float
        Factor on the noise covariance of the hit systems (>= 0; 1 leaves it).
    count : int, optional
        Number of hit systems, drawn per run (the same for every policy of a run).
    systems : sequence of int, optional
        The hit systems (0-based), the same in every run; exclusive with ``count``.
    mean : float or array_like of shape (n,), optional
        A force added to the residual of each hit system during the gust.

    Examples
    --------
    >>> Gust(step=100, duration=20, scale=10.0, count=5).stop
    120
    """

    step: int
    duration: int
    scale: float = 1.0
    count: int | None = None
    systems: Sequence[int] | None = None
    mean: Any = None

    def __post_init__(self) -> None:
        if self.systems is not None and not isinstance(self.systems, str):
            try:
                object.__setattr__(self, "systems", tuple(int(i) for i in self.systems))
            except (TypeError, ValueError):
                pass  # check_gusts names the field

    @property
    def stop(self) -> int:
        """First step after the gust."""
        return self.step + self.duration

    def describe(self) -> dict[str, Any]:
        """The gust as plain data (for summaries)."""
        out: dict[str, Any] = {"step": self.step, "duration": self.duration,
                               "scale": self.scale}
        if self.count is not None:
            out["count"] = self.count
        if self.systems is not None:
            out["systems"] = list(self.systems)
        if self.mean is not None:
            mean = np.asarray(self.mean, dtype=float)
            out["mean"] = float(mean) if mean.ndim == 0 else mean.tolist()
        return out


def check_gusts(gusts: Sequence[Gust] | None, *, systems: int, state_dim: int, steps: int,
                field: str = "gusts", first: int = 0) -> tuple[Gust, ...]:
    """Validate gusts against a fleet and a horizon; they must follow each other in time.

    Parameters
    ----------
    gusts : sequence of Gust or None
    systems, state_dim, steps : int
        ``N``, ``n`` and the horizon ``T``.
    field : str
        How the gusts are named in messages (``"gusts"``; ``"gust"`` in scenario files).
    first : int
        The index in messages of the first gust given.

    Returns
    -------
    tuple of Gust
        With ``scale`` a float and ``mean`` None or an array of shape (n,).
    """
    if gusts is None:
        return ()
    if isinstance(gusts, Gust):
        gusts = (gusts,)
    out: list[Gust] = []
    for index, gust in enumerate(gusts):
        name = f"{field}[{first + index}]"
        if not isinstance(gust, Gust):
            raise ConfigError(f"{name}: expected a Gust, got {type(gust).__name__}")
        step = check_int(f"{name}.step", gust.step, minimum=0, maximum=steps - 1)
        duration = check_int(f"{name}.duration", gust.duration, minimum=1,
                             maximum=steps - step)
        scale = check_real(f"{name}.scale", gust.scale, minimum=0.0)
        if (gust.count is None) == (gust.systems is None):
            raise ConfigError(f"{name}: expected one of count (systems drawn per run) or "
                              f"systems (a list of 0-based indices), got "
                              f"{'both' if gust.count is not None else 'neither'}")
        count = None
        chosen = None
        if gust.count is not None:
            count = check_int(f"{name}.count", gust.count, minimum=1, maximum=systems)
        else:
            chosen = gust.systems
            if (isinstance(chosen, str) or not isinstance(chosen, (list, tuple))
                    or not chosen or not all(isinstance(i, (int, np.integer))
                                             and not isinstance(i, bool) for i in chosen)):
                raise ConfigError(f"{name}.systems: expected a non-empty list of 0-based "
                                  f"system indices, got {gust.systems!r}")
            bad = [i for i in chosen if not 0 <= i < systems]
            if bad:
                raise ConfigError(f"{name}.systems: expected indices in 0..{systems - 1}, "
                                  f"got {bad[0]}")
            if len(set(chosen)) != len(chosen):
                raise ConfigError(f"{name}.systems: expected distinct indices, got "
                                  f"{list(chosen)}")
            chosen = tuple(int(i) for i in chosen)
        mean = None
        if gust.mean is not None:
            try:
                mean = np.array(gust.mean, dtype=float)
            except (TypeError, ValueError):
                raise ConfigError(f"{name}.mean: expected a number or a vector of "
                                  f"{state_dim}, got {gust.mean!r}") from None
            if mean.ndim == 0:
                mean = np.full(state_dim, float(mean))
            if mean.shape != (state_dim,) or not np.all(np.isfinite(mean)):
                raise ConfigError(f"{name}.mean: expected a finite number or a vector of "
                                  f"{state_dim}, got {gust.mean!r}")
            mean.setflags(write=False)
        if out and step < out[-1].stop:
            raise ConfigError(f"{name}.step: expected a step >= {out[-1].stop} (gusts "
                              f"follow each other: {field}[{first + index - 1}] lasts until "
                              f"then), got {step}")
        out.append(Gust(step, duration, scale, count, chosen, mean))
    return tuple(out)


@dataclass(frozen=True, eq=False)
class GustSchedule:
    """The gusts of one simulation, resolved: which systems each hits in each run.

    Attributes
    ----------
    gusts : tuple of Gust
        Validated (:func:`check_gusts`).
    disturbed : ndarray of bool, shape (G, R, N)
        Whether gust ``j`` hits system ``i`` in run ``r``.
    """

    gusts: tuple[Gust, ...]
    disturbed: np.ndarray

    def __len__(self) -> int:
        return len(self.gusts)

    def active(self, step: int) -> int:
        """The gust in force at ``step``, or -1."""
        for index, gust in enumerate(self.gusts):
            if gust.step <= step < gust.stop:
                return index
        return -1

    def apply(self, plant: Plant, step: int, residual: np.ndarray) -> np.ndarray:
        """The residual of ``step`` (runs, N, n) with the gust in force applied (in place).

        ``w' = g w + c`` on the hit systems, ``g = sqrt(scale)`` and ``c = m + (1 - g) mu``
        with the model's noise mean ``mu``; nothing is added where ``c`` is zero.
        """
        index = self.active(step)
        if index < 0:
            return residual
        hit = self.disturbed[index]
        gain, offset = self.terms(index, plant.parameters(step).mean)
        values = residual[hit]
        values *= gain
        if offset is not None:
            values += np.broadcast_to(offset, residual.shape)[hit]
        residual[hit] = values
        return residual

    def terms(self, index: int, mean: np.ndarray) -> tuple[float, np.ndarray | None]:
        """Gust ``index``'s gain ``g`` and offset ``c`` (N, n) on a hit system's residual,
        given the model's noise mean ``mu`` (broadcast to (N, n)); None for a zero offset.
        Every engine applies a gust with these numbers."""
        gust = self.gusts[index]
        gain = float(np.sqrt(gust.scale))
        offset = np.zeros((self.disturbed.shape[2], np.shape(mean)[-1]))
        if gain != 1.0 and np.any(mean):
            offset += (1.0 - gain) * mean
        if gust.mean is not None:
            offset += gust.mean
        return gain, offset if np.any(offset) else None

    def apply_force(self, step: int, force: np.ndarray) -> np.ndarray:
        """An input force of ``step`` (runs, N) with the gust in force applied: on the hit
        systems ``g f + m`` with ``g = sqrt(scale)`` and the gust's mean force ``m`` (a
        number); a new array, or ``force`` itself outside the gusts."""
        index = self.active(step)
        if index < 0:
            return force
        gust = self.gusts[index]
        hit = self.disturbed[index]
        out = np.array(force)
        values = out[hit] * np.sqrt(gust.scale)
        if gust.mean is not None:
            values += float(np.asarray(gust.mean).reshape(-1)[0])
        out[hit] = values
        return out

    def describe(self) -> list[dict[str, Any]]:
        """Per gust: its fields (as :meth:`Gust.describe`) and its first step after it."""
        return [{**gust.describe(), "stop": gust.stop} for gust in self.gusts]


def draw_gusts(gusts: Sequence[Gust], *, runs: int, systems: int,
               seed: np.random.SeedSequence) -> GustSchedule:
    """Resolve validated gusts for ``runs`` replicates: a gust with ``count`` takes, in each
    run, ``count`` systems drawn uniformly without replacement from ``seed``'s stream.

    Parameters
    ----------
    gusts : sequence of Gust
        Validated (:func:`check_gusts`).
    runs, systems : int
        ``R`` and ``N``.
    seed : numpy.random.SeedSequence
        The gusts' own stream (the engine derives it from the simulation's seed).
    """
    rng = np.random.Generator(np.random.SFC64(seed))
    disturbed = np.zeros((len(gusts), runs, systems), dtype=bool)
    for index, gust in enumerate(gusts):
        if gust.systems is not None:
            disturbed[index][:, list(gust.systems)] = True
        else:
            # A random permutation per run: the first `count` of it are hit.
            keys = rng.random((runs, systems))
            chosen = np.argsort(keys, axis=1, kind="stable")[:, :gust.count]
            np.put_along_axis(disturbed[index], chosen, True, axis=1)
    disturbed.setflags(write=False)
    return GustSchedule(tuple(gusts), disturbed)


class _GustedPlant:
    """A plant whose residuals carry the gusts; everything else is the plant's."""

    def __init__(self, plant: Plant, schedule: GustSchedule) -> None:
        self._plant, self._schedule = plant, schedule

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)

    def residuals(self, runs: int, steps: int,
                  rng: np.random.Generator) -> Iterator[np.ndarray]:
        for step, residual in enumerate(self._plant.residuals(runs, steps, rng)):
            yield self._schedule.apply(self._plant, step, residual)


class _ForcedPlant(_GustedPlant):
    """A plant that takes the gusts itself (as forces): its residuals and trajectory are
    simulated with them."""

    def residuals(self, runs: int, steps: int,
                  rng: np.random.Generator) -> Iterator[np.ndarray]:
        return self._plant.residuals(runs, steps, rng, gusts=self._schedule)

    def trajectory(self, runs: int, steps: int, rng: np.random.Generator):
        return self._plant.trajectory(runs, steps, rng, gusts=self._schedule)


def takes_gusts(plant: Plant) -> bool:
    """Whether gusts can act on ``plant``: a plant whose states follow its residuals (a
    linear fleet, whose noise the gusts scale), or one that takes them itself (a class
    attribute ``takes_gusts = True`` and ``gusts`` arguments of ``residuals`` and
    ``trajectory``: the cart-poles, as forces on the carts)."""
    return bool(getattr(plant, "takes_gusts", False)) or not callable(
        getattr(plant, "trajectory", None))


def gusted_plant(plant: Plant, schedule: GustSchedule | None) -> Plant:
    """``plant`` with the gusts of ``schedule`` (``plant`` itself when there are none):
    in its residuals, or, for a plant that takes gusts itself, in its simulation."""
    if schedule is None or not len(schedule):
        return plant
    if getattr(plant, "takes_gusts", False):
        return _ForcedPlant(plant, schedule)  # type: ignore[return-value]
    return _GustedPlant(plant, schedule)  # type: ignore[return-value]


def disturbance_order(A: np.ndarray, covariance: np.ndarray, table) -> np.ndarray:
    """The order in which a growing gust takes systems: worst first.

    Systems are sorted by their periodic cost, the long-run mean of ``E||e_i||^2`` under
    the periodic schedule ``table`` at ``delta = 0``
    (:func:`commsched.bounds.schedule_expectation`), largest first; systems of equal cost
    (alike systems) in index order. The first ``m`` of the order are the disturbed set of
    size ``m``, so the sets are nested.

    Parameters
    ----------
    A : ndarray, shape (n, n) or (N, n, n)
    covariance : ndarray, shape (N, n, n)
    table : CyclicTable
        The periodic schedule (round-robin's).
    """
    costs = schedule_expectation(A, covariance, table)
    return np.argsort(-costs, kind="stable")


def schedule_expectation_under_gusts(plant: Plant, table, steps: int,
                                     gusts: Sequence[Gust] = (), reset: str = "noise"
                                     ) -> np.ndarray:
    """Exact ``E||e_i(k)||^2`` of a static cyclic schedule at ``delta = 0`` over an ideal
    channel, with gusts of fixed sets, shape (T, N).

    At ``delta = 0`` every slot transmits, so each system's error is reset at known steps
    and its mean ``m`` and covariance ``C`` follow ``m(k+1) = (1 - s) A m(k) + mu(k)``,
    ``C(k+1) = (1 - s) A C(k) A' + Sigma(k)`` (``s`` = 1 at a slot; under the zero reset
    ``m(k+1) = (1 - s)(A m + mu)``, likewise ``C``) from ``e(0) = 0``, with the gusts'
    ``scale Sigma`` and ``mu + mean`` on the hit systems during each gust;
    ``E||e||^2 = tr C + ||m||^2``. The fleet's mean is affine in the hit systems' excess
    costs, so the mean over systems is exact for any set.

    Parameters
    ----------
    plant : Plant
        Its model of each step (a linear fleet's dynamics).
    table : CyclicTable
        The schedule, on the global clock (row ``k mod L`` at step ``k``).
    steps : int
        Horizon ``T``.
    gusts : sequence of Gust
        Validated, each with ``systems`` (a fixed set).
    reset : {"noise", "zero"}
    """
    N, n = plant.systems, plant.state_dim
    rows = []
    for j in range(table.cycle):
        holders = np.zeros(N, dtype=bool)
        for m in range(table.row_start[j], table.row_start[j + 1]):
            holders[table.low[m]:table.high[m]] = True
        rows.append(holders)
    for index, gust in enumerate(gusts):
        if gust.systems is None:
            raise ConfigError(f"gusts[{index}]: the exact expectation needs a fixed set "
                              "(systems), got count")
    mean = np.zeros((N, n))
    cov = np.zeros((N, n, n))
    out = np.empty((steps, N))
    starts = (0, *plant.change_steps)
    params = plant.parameters(0)
    for k in range(steps):
        if k in starts:
            params = plant.parameters(k)
        out[k] = np.trace(cov, axis1=-2, axis2=-1) + np.sum(mean * mean, axis=-1)
        keep = ~rows[k % table.cycle]
        A = params.A_per_system
        Sigma = np.array(params.covariance)
        mu = np.array(params.mean)
        for gust in gusts:
            if gust.step <= k < gust.stop:
                hit = list(gust.systems)
                Sigma[hit] *= gust.scale
                if gust.mean is not None:
                    mu[hit] += gust.mean
        propagated_mean = np.einsum("nij,nj->ni", A, mean)
        propagated_cov = A @ cov @ np.swapaxes(A, -1, -2)
        if reset == "noise":
            mean = np.where(keep[:, None], propagated_mean, 0.0) + mu
            cov = np.where(keep[:, None, None], propagated_cov, 0.0) + Sigma
        else:
            mean = np.where(keep[:, None], propagated_mean + mu, 0.0)
            cov = np.where(keep[:, None, None], propagated_cov + Sigma, 0.0)
    return out
