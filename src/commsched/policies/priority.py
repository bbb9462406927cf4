"""Random priority: the ``K_pred`` slots drawn at random with probabilities proportional to
the squared errors (the error-dependent randomised scheduler of Mamduhi et al., the "ET2"
scheduler of josem93/resource_constrained_predictive_triggering)."""

from __future__ import annotations

from .base import SlottedPolicy, register_policy

__all__ = ["RandomPriority"]


class RandomPriority(SlottedPolicy):
    """``K_pred`` slots drawn without replacement with probabilities proportional to
    ``||e_i(k)||^2``.

    At every step the slots go to ``K_pred`` systems drawn one after the other, each with
    probability ``||e_i(k)||^2 / sum_j ||e_j(k)||^2`` over the systems not yet drawn.
    Systems with zero error are drawn only when fewer than ``K_pred`` have a positive one,
    lowest index first. A drawn system transmits iff ``||e_i(k)||^2 >= delta``. The
    scheduler needs every squared error (a priority exchange, as predictive triggering),
    so it has the ``K_pred`` slots.

    The draw is the top ``K_pred`` of the keys ``||e_i(k)||^2 / E_i(k)`` with ``E_i(k)``
    standard exponential (:func:`commsched.policies.shapes.priority_keys`): the uniforms
    come from a hash of ``(k, r, i)`` under a key of the simulation, common to every policy
    (two random-priority policies of one simulation see the same draws), so both engines
    reproduce them bit for bit.

    """

    slots_field = "slots_predictive"
    default_name = "random-priority"
    ranks_by = "random_priority"


@register_policy("random-priority")
def _make_random_priority(*, slots_periodic: int, slots_predictive: int, delta: float,
                          name: str = "random-priority",
                          slots: int | None = None) -> RandomPriority:
    return RandomPriority(slots_predictive if slots is None else slots, delta, name=name)
