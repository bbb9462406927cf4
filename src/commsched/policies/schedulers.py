"""The paper's two schedulers: round-robin (periodic) and predictive triggering."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import check_real
from .base import Policy, check_slots, register_policy

__all__ = ["Predictive", "RoundRobin", "round_robin_block", "top_k_mask"]


def round_robin_block(step: int, systems: int, slots: int) -> tuple[int, int]:
    """Systems ``[start, stop)`` that own the slots at ``step`` under round-robin.

    Block ``b = step mod T_per`` with ``T_per = ceil(N / K_per)`` holds systems
    ``b K_per .. b K_per + K_per - 1``; the last block is partly empty when ``K_per``
    does not divide ``N``. The clock is global (DESIGN Sec. 2).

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


def top_k_mask(values: np.ndarray, k: int) -> np.ndarray:
    """Boolean mask of the ``k`` largest entries of each row, ties to the lowest index.

    Parameters
    ----------
    values : ndarray, shape (R, N)
    k : int

    Returns
    -------
    ndarray of bool, shape (R, N), exactly ``min(k, N)`` True entries per row.
    """
    runs, systems = values.shape
    if k >= systems:
        return np.ones_like(values, dtype=bool)
    # The k-th largest value of each row; entries above it are in, ties at it are
    # filled in index order (a stable rule that argpartition alone does not give).
    kth = np.partition(values, systems - k, axis=1)[:, systems - k, None]
    above = values > kth
    tied = values == kth
    missing = k - above.sum(axis=1, keepdims=True)
    return above | (tied & (np.cumsum(tied, axis=1) <= missing))


class RoundRobin(Policy):
    """Round-robin scheduling with ``K_per`` slots and threshold ``delta``.

    Parameters
    ----------
    slots : int
        ``K_per``, slots per step.
    delta : float
        Trigger threshold (paper eq. 4).
    name : str
        Result name, ``"round-robin"`` by default.
    """

    def __init__(self, slots: int, delta: float, name: str = "round-robin") -> None:
        self.slots = check_slots("slots_periodic", slots)
        self.delta = check_real("delta", delta, minimum=0.0)
        self.name = name

    def transmit(self, step: int, squared_error: np.ndarray,
                 state: Any) -> tuple[np.ndarray, Any]:
        mask = np.zeros(squared_error.shape, dtype=bool)
        start, stop = round_robin_block(step, squared_error.shape[1], self.slots)
        mask[:, start:stop] = squared_error[:, start:stop] >= self.delta
        return mask, state


class Predictive(Policy):
    """Predictive triggering: ``K_pred`` slots to the largest squared errors.

    Slots go to the ``K_pred`` systems with the largest ``||e_i(k)||^2`` (ties to the
    lowest index); an awarded slot is used iff ``||e_i(k)||^2 >= delta``.

    Parameters
    ----------
    slots : int
        ``K_pred``, slots per step left after the priority exchange.
    delta : float
        Trigger threshold (paper eq. 4).
    name : str
        Result name, ``"predictive"`` by default.
    """

    def __init__(self, slots: int, delta: float, name: str = "predictive") -> None:
        self.slots = check_slots("slots_predictive", slots)
        self.delta = check_real("delta", delta, minimum=0.0)
        self.name = name

    def transmit(self, step: int, squared_error: np.ndarray,
                 state: Any) -> tuple[np.ndarray, Any]:
        mask = top_k_mask(squared_error, self.slots)
        mask &= squared_error >= self.delta
        return mask, state


@register_policy("round-robin")
def _make_round_robin(*, slots_periodic: int, slots_predictive: int, delta: float,
                      name: str = "round-robin", slots: int | None = None) -> RoundRobin:
    return RoundRobin(slots_periodic if slots is None else slots, delta, name=name)


@register_policy("predictive")
def _make_predictive(*, slots_periodic: int, slots_predictive: int, delta: float,
                     name: str = "predictive", slots: int | None = None) -> Predictive:
    return Predictive(slots_predictive if slots is None else slots, delta, name=name)
