"""Variance-based scheduling: the slots to the largest remote error covariances.

After Trimpe and D'Andrea ("Event-based state estimation with variance-based triggering",
IEEE TAC 2014): the remote estimator's error covariance of system ``i`` depends only on
the steps since its last delivered message, the age ``a_i(k)``,

.. math::

    \\operatorname{tr} P^r_i(h) = \\operatorname{tr} \\bar P_i
    + \\sum_{j<h} \\operatorname{tr}(A_i^j Q_i A_i^{j\\top}),

with ``Q_i`` the covariance of the residual of the error the sensor knows (``Sigma_i`` for a
sensor that sees its state, ``K S K^T`` for one that measures) and ``tr Pbar_i`` its own
filter's error (zero for a sensor that sees its state). The table by age is computed offline
from the model and recomputed at every change step; the network knows every age from the
deliveries, so there is no priority exchange and the policy has all ``K_per`` slots. The
trigger ``||e_i(k)||^2 >= delta`` still applies to an awarded slot.

With ``score = "reducible"`` the ranking leaves out ``tr Pbar_i``, the part of the remote
error that no message removes: with measuring sensors whose filters differ, ranking by the
whole covariance gives the slots to the systems with the worst filters even when a message
helps them little (``docs/semantics.md``, §10.5); for sensors that see their state the two
scores are the same.
"""

from __future__ import annotations

import numpy as np

from ..bounds import age_costs
from ..errors import check_choice
from .base import PolicyContext, SlottedPolicy, register_policy
from .shapes import Segment, TopK

__all__ = ["SCORES", "VarianceBased", "remote_covariance_traces"]

#: What the scheduler ranks: the whole remote covariance, or the part a message removes.
SCORES = ("remote", "reducible")


def remote_covariance_traces(A: np.ndarray, covariance: np.ndarray, horizon: int,
                             filter_error: np.ndarray | None = None) -> np.ndarray:
    """``tr P^r_i(h)`` for ages ``h = 0 .. horizon``, shape (N, horizon + 1).

    Parameters
    ----------
    A : ndarray, shape (n, n) or (N, n, n)
    covariance : ndarray, shape (N, n, n)
        The residual covariance ``Q_i`` of the error the sensor knows.
    horizon : int
    filter_error : ndarray, shape (N,), optional
        ``tr Pbar_i`` of measuring sensors.
    """
    table = age_costs(A, covariance, horizon)
    if filter_error is not None:
        table = table + np.asarray(filter_error, dtype=float)[:, None]
    # An unstable system's covariance may overflow: it then outranks every finite one.
    top = np.finfo(float).max
    return np.clip(np.nan_to_num(table, nan=top, posinf=top), 0.0, None)


class VarianceBased(SlottedPolicy):
    """The ``K_per`` systems with the largest remote error covariance hold the slots.

    Ranks by ``tr P^r_i(a_i(k))`` (:func:`remote_covariance_traces`), ties to the lowest
    index; needs no priority exchange (the network knows the ages).

    Parameters
    ----------
    slots, delta, name : int, float, str
        ``K_per``, the trigger threshold (paper eq. 3) and the result name
        (``"variance-based"`` by default): :class:`~commsched.policies.base.SlottedPolicy`.
    score : {"remote", "reducible"}
        Rank by ``tr P^r_i(h)`` (default) or by ``tr P^r_i(h) - tr Pbar_i``.
    """

    default_name = "variance-based"
    ranks_by = "age_lookup"
    shape_from_model = True

    def __init__(self, slots: int, delta: float, name: str | None = None,
                 score: str = "remote") -> None:
        super().__init__(slots, delta, name)
        self.score = check_choice("score", score, SCORES)

    def segments(self, context: PolicyContext) -> tuple[Segment, ...]:
        out = []
        for start, parameters in context.phase_models():
            A, covariance = parameters.A, parameters.covariance
            offset = getattr(parameters, "filter_error", None) if self.score == "remote" \
                else None
            # Alike systems share one row of the table.
            alike = (A.ndim == 2 and bool(np.all(covariance == covariance[:1]))
                     and (offset is None or bool(np.all(offset == offset[0]))))
            if alike:
                covariance = covariance[:1]
                offset = None if offset is None else offset[:1]
            table = remote_covariance_traces(A, covariance, context.steps, offset)
            out.append(Segment(start, TopK(self.slots, self.ranks_by, table), self.delta))
        return tuple(out)


@register_policy("variance-based")
def _make_variance_based(*, slots_periodic: int, slots_predictive: int, delta: float,
                         name: str = "variance-based", slots: int | None = None,
                         score: str = "remote") -> VarianceBased:
    return VarianceBased(slots_periodic if slots is None else slots, delta, name=name, score=score)
