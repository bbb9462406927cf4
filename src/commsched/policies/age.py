"""Age-based schedulers: the oldest information first, and the Whittle index of the age.

Both rank systems by what the scheduler knows from the deliveries it received: the age
``a_i(k)`` (steps since system ``i``'s last delivered message; ``a_i(0) = 0``). No priority
exchange is needed, so both have all ``K_per`` slots; the trigger ``||e_i(k)||^2 >= delta``
still applies to an awarded slot.
"""

from __future__ import annotations

import numpy as np

from ..bounds import age_costs, age_table
from ..channels import Bernoulli, GilbertElliott
from .base import PolicyContext, SlottedPolicy, register_policy
from .shapes import Segment, TopK

__all__ = ["MaxAge", "Whittle", "age_costs", "channel_loss_rate", "whittle_index"]

#: Relative size below which the loss series of the lossy-channel index is cut off.
_SERIES_TOLERANCE = 1e-17


def whittle_index(costs: np.ndarray, loss: float | np.ndarray = 0.0) -> np.ndarray:
    r"""The age-based Whittle index from the costs by age, on a reliable or lossy channel.

    For a source whose cost at age :math:`h` is a non-decreasing :math:`f(h)`, whose age
    returns to 1 after a delivered message and whose messages are lost independently with
    probability :math:`p` (success :math:`s = 1 - p`), a charge :math:`C` per transmission
    makes "transmit at every step once the age reaches :math:`H`" optimal for the
    single-source problem. A renewal cycle visits the ages :math:`1, \dots, H - 1` and then
    :math:`H, H + 1, \dots` until a delivery, :math:`G \sim \mathrm{Geometric}(s)`
    attempts, so with :math:`F(a) = \sum_{j \ge 0} p^j f(a + j)` its mean cost and length are
    :math:`S(H) + C / s` and :math:`L(H) = H - 1 + 1/s`, :math:`S(H) = \sum_{k<H} f(k) + F(H)`,
    and the average cost is :math:`J(H) = (S(H) + C/s) / L(H)`. The index at age :math:`h`
    is the charge at which :math:`H = h` and :math:`H = h + 1` are equally good; since
    :math:`L(h+1) - L(h) = 1` and :math:`S(h+1) - S(h) = s F(h+1)`,

    .. math:: W(h) = s \left[ s\, L(h)\, F(h + 1) - S(h) \right] \ \ge 0, \qquad W(0) = 0.

    At :math:`p = 0` this is :math:`W(h) = h f(h+1) - \sum_{k=1}^{h} f(k)`, the index of
    Tripathi and Modiano ("A Whittle Index Approach to Minimizing Functions of Age of
    Information", Allerton 2019); for the linear cost :math:`f(h) = h` it is
    :math:`\tfrac{s h}{2}(h + 2/s - 1)`, the index of Kadota, Sinha, Uysal-Biyikoglu, Singh
    and Modiano ("Scheduling Policies for Minimizing Age of Information in Broadcast
    Wireless Networks", IEEE/ACM Trans. Networking 2018) for unreliable channels.

    Parameters
    ----------
    costs : ndarray, shape (..., M + 1)
        ``f(0) .. f(M)`` (:func:`age_costs`). With loss, the series :math:`F` needs ages
        beyond the index's: ``M`` must exceed the last index age by enough terms for
        :math:`p^j` to vanish (:class:`Whittle` chooses it); past ``M`` the cost is taken
        as settled at ``f(M)``.
    loss : float or ndarray broadcasting to ``costs.shape[:-1]``
        Loss probability per message; a source with loss 1 gets index 0.

    Returns
    -------
    ndarray, shape (..., M)
        ``W(0) .. W(M - 1)`` (for lossy rows, the last ages lean on the settled tail).
    """
    costs = np.asarray(costs, dtype=float)
    loss = np.asarray(loss, dtype=float)
    ages = np.arange(costs.shape[-1] - 1)
    accumulated = np.cumsum(costs[..., 1:], axis=-1)           # sum_{k=1}^{h} f(k), h >= 1
    index = np.zeros(costs.shape[:-1] + (costs.shape[-1] - 1,))
    with np.errstate(over="ignore", invalid="ignore"):
        if not np.any(loss):
            index[..., 1:] = ages[1:] * costs[..., 2:] - accumulated[..., :-1]
        else:
            dead = np.broadcast_to(loss >= 1.0, costs.shape[:-1])
            p = np.where(dead, 0.0, np.broadcast_to(loss, costs.shape[:-1]))[..., None]
            success = 1.0 - p
            # F(a) = f(a) + p F(a + 1), from a settled tail F(M) = f(M) / (1 - p).
            series = np.empty_like(costs)
            series[..., -1] = costs[..., -1] / success[..., 0]
            for a in range(costs.shape[-1] - 2, -1, -1):
                series[..., a] = costs[..., a] + p[..., 0] * series[..., a + 1]
            h = ages[1:]
            before = accumulated[..., :-1] - costs[..., 1:-1]      # sum_{k=1}^{h-1} f(k)
            cycle_cost = before + series[..., 1:-1]                # S(h)
            length = h - 1 + 1.0 / success                         # L(h)
            index[..., 1:] = success * (success * length * series[..., 2:] - cycle_cost)
            index[dead] = 0.0        # a message that is always lost is never worth a slot
    # Overflow (a fast-growing unstable system, or a loss series that diverges): the
    # largest finite index, so that such a system still outranks every finite one.
    top = np.finfo(float).max
    return np.clip(np.nan_to_num(index, nan=top, posinf=top), 0.0, None)


def channel_loss_rate(channel, systems: int) -> tuple[np.ndarray, str | None]:
    """The loss probability per system that the lossy-channel index uses, and a note.

    Bernoulli loss enters exactly; a Gilbert-Elliott channel by its stationary loss rate
    (the index has no closed form for correlated losses: a stated approximation); other
    channels as ideal, with a note.
    """
    if channel is None or getattr(channel, "kind", "ideal") == "ideal":
        return np.zeros(1), None
    if isinstance(channel, Bernoulli):
        return np.asarray(channel.loss, dtype=float), None
    if isinstance(channel, GilbertElliott):
        to_bad, to_good = channel.good_to_bad, channel.bad_to_good
        rate = (to_good * channel.loss_good + to_bad * channel.loss_bad) / (to_bad + to_good)
        return rate, "Gilbert-Elliott loss taken at its stationary rate"
    return np.zeros(1), f"no loss model of a {channel.kind!r} channel: the reliable index"


class MaxAge(SlottedPolicy):
    """The ``K_per`` systems with the largest age hold the slots, ties to the lowest index.

    Greedy oldest-first: optimal for symmetric networks (Kadota et al. 2018).

    """

    default_name = "max-age"
    ranks_by = "age"


class Whittle(SlottedPolicy):
    """The ``K_per`` systems with the largest age-based Whittle index hold the slots.

    The index (:func:`whittle_index`) comes from each system's model through its cost by
    age, :func:`age_costs`, and from the channel in force (Bernoulli loss exactly, a
    Gilbert-Elliott channel by its stationary loss rate, :func:`channel_loss_rate`); it is
    recomputed from the new model and channel at every change step.

    """

    default_name = "whittle"
    ranks_by = "age_lookup"
    shape_from_model = True

    def segments(self, context: PolicyContext) -> tuple[Segment, ...]:
        out = []
        for start, parameters in context.phase_models():
            A, covariance = parameters.A, parameters.covariance
            loss, _ = channel_loss_rate(context.channel_at(start), parameters.systems)
            # Alike systems (one A, one covariance, one loss) share one row of the table.
            alike = ((A.ndim == 2) and bool(np.all(covariance == covariance[:1]))
                     and loss.size == 1)
            covariance = covariance[:1] if alike else covariance
            if not np.any(loss):
                costs = age_costs(A, covariance, context.steps + 1)
            else:
                # Further ages for the loss series F(a) = sum_j p^j f(a + j), until p^j is
                # negligible (at most four horizons; past them the cost counts as settled).
                lossy = loss[loss < 1.0]
                worst = float(lossy.max()) if lossy.size else 0.0
                terms = (int(np.ceil(np.log(_SERIES_TOLERANCE) / np.log(worst)))
                         if worst > 0 else 1)
                costs = age_table(A, covariance,
                                   context.steps + 1 + min(terms, 4 * (context.steps + 1)))
            index = whittle_index(costs, loss)[..., :context.steps + 1]
            out.append(Segment(start, TopK(self.slots, self.ranks_by, index), self.delta))
        return tuple(out)


@register_policy("max-age")
def _make_max_age(*, slots_periodic: int, slots_predictive: int, delta: float,
                  name: str = "max-age", slots: int | None = None) -> MaxAge:
    return MaxAge(slots_periodic if slots is None else slots, delta, name=name)


@register_policy("whittle")
def _make_whittle(*, slots_periodic: int, slots_predictive: int, delta: float,
                  name: str = "whittle", slots: int | None = None) -> Whittle:
    return Whittle(slots_periodic if slots is None else slots, delta, name=name)
