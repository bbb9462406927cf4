"""Age-based schedulers: the oldest information first, and the Whittle index of the age.

Both rank systems by what the scheduler knows from the deliveries it received: the age
``a_i(k)`` (steps since system ``i``'s last delivered message; ``a_i(0) = 0``). No priority
exchange is needed, so both have all ``K_per`` slots; the trigger ``||e_i(k)||^2 >= delta``
still applies to an awarded slot.
"""

from __future__ import annotations

import numpy as np

from ..bounds import age_costs
from .base import PolicyContext, SlottedPolicy, register_policy
from .shapes import Segment, TopK

__all__ = ["MaxAge", "Whittle", "age_costs", "whittle_index"]


def whittle_index(costs: np.ndarray) -> np.ndarray:
    r"""The age-based Whittle index of a reliable channel from the costs by age.

    For a source whose cost at age :math:`h` is a non-decreasing :math:`f(h)`, and whose
    age returns to 1 after a delivery, a transmission charge :math:`C` makes "transmit
    once the age reaches :math:`H`" optimal for the single-source problem, at average
    cost :math:`J(H) = (\sum_{k=1}^{H} f(k) + C) / H`. The index at age :math:`h` is the
    charge at which :math:`H = h` and :math:`H = h + 1` are equally good,
    :math:`J(h) = J(h + 1)`:

    .. math:: W(h) = h\,f(h + 1) - \sum_{k=1}^{h} f(k) \;\ge 0,

    (Tripathi and Modiano, "A Whittle Index Approach to Minimizing Functions of Age of
    Information", Allerton 2019, reliable channels), with :math:`W(0) = 0`.

    Parameters
    ----------
    costs : ndarray, shape (..., H + 1)
        ``f(0) .. f(H)`` (:func:`age_costs`).

    Returns
    -------
    ndarray, shape (..., H)
        ``W(0) .. W(H - 1)``.
    """
    costs = np.asarray(costs, dtype=float)
    ages = np.arange(costs.shape[-1] - 1)
    accumulated = np.cumsum(costs[..., 1:], axis=-1)           # sum_{k=1}^{h} f(k), h >= 1
    index = np.zeros(costs.shape[:-1] + (costs.shape[-1] - 1,))
    with np.errstate(over="ignore", invalid="ignore"):
        index[..., 1:] = ages[1:] * costs[..., 2:] - accumulated[..., :-1]
    # Overflow (a fast-growing unstable system): the largest finite index, so that such a
    # system still outranks every finite one.
    top = np.finfo(float).max
    return np.clip(np.nan_to_num(index, nan=top, posinf=top), 0.0, None)


class MaxAge(SlottedPolicy):
    """The ``K_per`` systems with the largest age hold the slots, ties to the lowest index.

    Greedy oldest-first: optimal for symmetric networks (Kadota et al. 2018).

    Parameters
    ----------
    slots : int
        ``K_per``.
    delta : float
        Trigger threshold (paper eq. 3).
    name : str
        Result name, ``"max-age"`` by default.
    """

    default_name = "max-age"

    def shape(self, context: PolicyContext) -> TopK:
        return TopK(self.slots, "age")


class Whittle(SlottedPolicy):
    """The ``K_per`` systems with the largest age-based Whittle index hold the slots.

    The index (:func:`whittle_index`) comes from each system's model through its cost by
    age, :func:`age_costs`, and is recomputed from the new model at every change step.

    Parameters
    ----------
    slots : int
        ``K_per``.
    delta : float
        Trigger threshold (paper eq. 3).
    name : str
        Result name, ``"whittle"`` by default.
    """

    default_name = "whittle"

    def segments(self, context: PolicyContext) -> tuple[Segment, ...]:
        plant = context.plant
        starts = [0, *(s for s in plant.change_steps if s < context.steps)]
        out = []
        for start in starts:
            parameters = plant.parameters(start)
            A, covariance = parameters.A, parameters.covariance
            # Alike systems share one row of the table.
            alike = (A.ndim == 2) and bool(np.all(covariance == covariance[:1]))
            costs = age_costs(A, covariance[:1] if alike else covariance, context.steps + 1)
            out.append(Segment(start, TopK(self.slots, "age_lookup",
                                           whittle_index(costs)), self.delta))
        return tuple(out)


@register_policy("max-age")
def _make_max_age(*, slots_periodic: int, slots_predictive: int, delta: float,
                  name: str = "max-age", slots: int | None = None) -> MaxAge:
    return MaxAge(slots_periodic if slots is None else slots, delta, name=name)


@register_policy("whittle")
def _make_whittle(*, slots_periodic: int, slots_predictive: int, delta: float,
                  name: str = "whittle", slots: int | None = None) -> Whittle:
    return Whittle(slots_periodic if slots is None else slots, delta, name=name)
