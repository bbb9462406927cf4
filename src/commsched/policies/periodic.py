"""The optimised periodic scheduler: a static cyclic table computed offline from the models.

Round-robin gives every system one slot per ``T_per = ceil(N / K_per)`` steps whatever its
model. ``optimised-periodic`` keeps what makes round-robin cheap, a static table on the
global clock with ``K_per`` slots and no priority exchange, but chooses the table: row
``k mod L`` of a table of ``L <= cycle`` rows holds the slots of step ``k``, and the table
minimises the exact long-run mean of the expected squared error at ``delta = 0``
(:func:`commsched.bounds.schedule_expectation`), averaged over the systems
(``objective = "mean"``) or of the worst system (``"worst"``). A noisy or fast-growing
system gets more slots, a quiet one fewer.

The table comes from :func:`~commsched.policies.optimiser.optimise_schedule` (the
optimisation is described there).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..channels import IndependentLoss
from ..errors import CommschedError, check_choice, check_int
from ..systems.base import SystemParameters
from .base import PolicyContext, ShapedState, SlottedPolicy, access_keys, register_policy
from .optimiser import (
    OBJECTIVES,
    PeriodicSchedule,
    default_cycle,
    optimise_schedule,
)
from .shapes import Segment

__all__ = ["OBJECTIVES", "OptimisedPeriodic", "PeriodicSchedule", "default_cycle",
           "optimise_schedule"]

#: Schedules a policy keeps for models it has seen (the criterion asks again).
_CACHE = 8


# -- the policy ------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PeriodicState(ShapedState):
    """State of :class:`OptimisedPeriodic`: its segments and the schedule of each, as
    ``(start step, PeriodicSchedule)``."""

    schedules: tuple = ()


class OptimisedPeriodic(SlottedPolicy):
    """A static cyclic schedule optimised offline from the models (:func:`optimise_schedule`).

    ``K_per`` slots, no priority exchange, the global clock ``k mod L``; a slot holder
    transmits iff ``||e_i(k)||^2 >= delta``. The table is computed from the model in force
    at step 0 and recomputed at every change step, for the channel in force there
    (Bernoulli loss in closed form; other channels as if ideal) and the reset convention.

    Parameters
    ----------
    slots, delta, name : int, float, str
        ``K_per``, the trigger threshold (paper eq. 3) and the result name
        (``"optimised-periodic"`` by default).
    cycle : int, optional
        Longest table (default :func:`default_cycle`, ``max(4 T_per, 32)``).
    objective : {"mean", "worst"}
        Minimise the mean over systems of the long-run mean squared error at
        ``delta = 0``, or the largest system's.
    """

    default_name = "optimised-periodic"
    shape_from_model = True

    def __init__(self, slots: int, delta: float, name: str | None = None,
                 cycle: int | None = None, objective: str = "mean") -> None:
        super().__init__(slots, delta, name)
        self.cycle = None if cycle is None else check_int("policy.cycle", cycle, minimum=1)
        self.objective = check_choice("policy.objective", objective, OBJECTIVES)
        self._cache: OrderedDict[bytes, PeriodicSchedule] = OrderedDict()

    def schedule(self, parameters: SystemParameters, channel: Any = None,
                 reset: str = "noise") -> PeriodicSchedule:
        """The optimised schedule for one model.

        Parameters
        ----------
        parameters : SystemParameters
            The model in force.
        channel : Channel, optional
            The channel in force (None: ideal). Bernoulli loss enters the cost exactly;
            a channel without a closed form is treated as ideal (noted in the result).
        reset : {"noise", "zero"}
        """
        systems = parameters.systems
        shape = None if channel is None else channel.lower(systems)
        notes = []
        if shape is None:
            loss, name = np.zeros(1), "ideal"
        elif isinstance(shape, IndependentLoss):
            loss, name = np.asarray(shape.loss, dtype=float), channel.kind
        else:
            loss, name = np.zeros(1), "ideal"
            notes.append(f"optimised for the ideal channel: no closed form for a "
                         f"{channel.kind!r} channel")
        if np.any(parameters.mean):
            notes.append("the costs take the noise as zero-mean")
        digest = hashlib.blake2b(digest_size=16)
        for array in (parameters.A, parameters.covariance, loss):
            digest.update(np.ascontiguousarray(array, dtype=float).tobytes())
            digest.update(repr(np.shape(array)).encode())
        digest.update(f"{reset}|{name}|{systems}".encode())
        key = digest.digest()
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        result = optimise_schedule(parameters.A, parameters.covariance, self.slots,
                                   cycle=self.cycle, objective=self.objective, loss=loss,
                                   reset=reset, channel=name,
                                   note="; ".join(notes) or None)
        self._cache[key] = result
        while len(self._cache) > _CACHE:
            self._cache.popitem(last=False)
        return result

    def schedules(self, context: PolicyContext) -> tuple[tuple[int, PeriodicSchedule], ...]:
        """The schedule in force from step 0 and from each change step.

        Parameters
        ----------
        context : PolicyContext
        """
        plant = context.plant
        if not hasattr(plant, "parameters"):
            raise CommschedError(f"{self.name}: the schedule is computed from the fleet's "
                                 "model; call init(context) with the plant first")
        reset = getattr(context, "reset", "noise")
        return tuple((start, self.schedule(parameters, context.channel_at(start), reset))
                     for start, parameters in context.phase_models())

    def segments(self, context: PolicyContext) -> tuple[Segment, ...]:
        return tuple(Segment(start, schedule.table, self.delta)
                     for start, schedule in self.schedules(context))

    def init(self, context: PolicyContext) -> PeriodicState:
        schedules = self.schedules(context)
        segments = tuple(Segment(start, schedule.table, self.delta)
                         for start, schedule in schedules)
        return PeriodicState(segments, None, access_keys(context), schedules)

    def describe(self, state: PeriodicState) -> dict[str, Any]:
        """The schedule of each phase, for the summary."""
        return {"objective": self.objective, "phases": [
            {"step": int(start), "schedule": schedule.describe()}
            for start, schedule in getattr(state, "schedules", ())]}


@register_policy("optimised-periodic")
def _make_optimised_periodic(*, slots_periodic: int, slots_predictive: int, delta: float,
                             name: str = "optimised-periodic", slots: int | None = None,
                             cycle: int | None = None,
                             objective: Literal["mean", "worst"] = "mean"
                             ) -> OptimisedPeriodic:
    return OptimisedPeriodic(slots_periodic if slots is None else slots, delta, name=name,
                             cycle=cycle, objective=objective)
