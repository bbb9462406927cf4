"""The paper's two schedulers: round-robin (periodic) and predictive triggering."""

from __future__ import annotations

from ..errors import check_choice
from .base import PolicyContext, SlottedPolicy, register_policy
from .shapes import CyclicTable, top_k_mask

__all__ = ["ORDERS", "Predictive", "RoundRobin", "round_robin_block", "top_k_mask"]


def round_robin_block(step: int, systems: int, slots: int) -> tuple[int, int]:
    """Systems ``[start, stop)`` that own the slots at ``step`` under round-robin.

    Block ``b = step mod T_per`` with ``T_per = ceil(N / K_per)`` holds systems
    ``b K_per .. b K_per + K_per - 1``; the last block is partly empty when ``K_per``
    does not divide ``N``. The clock is global (a policy that switches back to
    round-robin continues the rotation).

    Parameters
    ----------
    step : int
    systems : int
        ``N``.
    slots : int
        ``K_per``.
    """
    period = -(-systems // slots)
    start = (step % period) * slots
    return start, min(start + slots, systems)


ORDERS = ("blocks", "circular")


class RoundRobin(SlottedPolicy):
    """Round-robin scheduling with ``K_per`` slots and threshold ``delta``.

    A cyclic slot table on the global clock: ``order="blocks"`` (the paper's reading)
    gives step ``k`` block ``k mod T_per`` (:func:`round_robin_block`); ``"circular"``
    gives it systems ``(k K_per + j) mod N``, ``j < K_per``, so every slot is used when
    ``K_per`` does not divide ``N``.

    Parameters
    ----------
    slots : int
        ``K_per``, slots per step.
    delta : float
        Trigger threshold (paper eq. 3).
    name : str
        Result name, ``"round-robin"`` by default.
    order : {"blocks", "circular"}
        Which systems share a step.
    """

    default_name = "round-robin"

    def __init__(self, slots: int, delta: float, name: str = "round-robin",
                 order: str = "blocks") -> None:
        super().__init__(slots, delta, name)
        self.order = check_choice("policy.order", order, ORDERS)

    def table(self, systems: int) -> CyclicTable:
        """The slot table for a fleet of ``systems``."""
        if self.order == "blocks":
            return CyclicTable.blocks(systems, self.slots)
        return CyclicTable.circular(systems, self.slots)

    def shape(self, context: PolicyContext) -> CyclicTable:
        return self.table(context.plant.systems)


class Predictive(SlottedPolicy):
    """Predictive triggering: ``K_pred`` slots to the largest squared errors.

    Slots go to the ``K_pred`` systems with the largest ``||e_i(k)||^2`` (ties to the
    lowest index); an awarded slot is used iff ``||e_i(k)||^2 >= delta``.

    Parameters
    ----------
    slots, delta, name : int, float, str
        ``K_pred`` (the slots per step left after the priority exchange), the trigger
        threshold (paper eq. 3) and the result name (``"predictive"`` by default).
    """

    slots_field = "slots_predictive"
    default_name = "predictive"
    ranks_by = "squared_error"


@register_policy("round-robin")
def _make_round_robin(*, slots_periodic: int, slots_predictive: int, delta: float,
                      name: str = "round-robin", slots: int | None = None,
                      order: str = "blocks") -> RoundRobin:
    return RoundRobin(slots_periodic if slots is None else slots, delta, name=name, order=order)


@register_policy("predictive")
def _make_predictive(*, slots_periodic: int, slots_predictive: int, delta: float,
                     name: str = "predictive", slots: int | None = None) -> Predictive:
    return Predictive(slots_predictive if slots is None else slots, delta, name=name)

