"""Contention access: slotted ALOHA, a scheduler of the random-access shape."""

from __future__ import annotations

from ..errors import ConfigError, check_real
from .base import PolicyContext, SlottedPolicy, register_policy
from .shapes import RandomAccess

__all__ = ["Aloha"]


class Aloha(SlottedPolicy):
    """Contention without a scheduler (slotted ALOHA on ``K_per`` channels).

    Every system with ``||e_i(k)||^2 >= delta`` transmits with probability
    ``access_probability`` on one of the ``K_per`` channels, chosen uniformly at random; a
    channel that carries exactly one message delivers it, two or more collide and all of
    them are lost, and the senders learn the outcome (acknowledged). No priority exchange
    is needed, so it has all ``K_per`` channels. Collisions combine with the channel's own
    loss. At ``delta = 0`` the expected deliveries per step are
    ``K (N q / K) (1 - q / K)^(N - 1)``.

    Parameters
    ----------
    slots : int
        ``K_per``, the channels.
    delta : float
        Trigger threshold (paper eq. 3).
    access_probability : float
        ``q`` in (0, 1].
    name : str
        Result name, ``"aloha"`` by default.
    """

    contends = True

    default_name = "aloha"

    def __init__(self, slots: int, delta: float, access_probability: float = 1.0,
                 name: str = "aloha") -> None:
        super().__init__(slots, delta, name)
        self.access_probability = check_real("policy.access_probability",
                                             access_probability, minimum=0.0, strict=True)
        if self.access_probability > 1.0:
            raise ConfigError(f"policy.access_probability: expected a probability in (0, 1], "
                              f"got {self.access_probability}")

    def shape(self, context: PolicyContext) -> RandomAccess:
        return RandomAccess(self.slots, self.access_probability)


@register_policy("aloha")
def _make_aloha(*, slots_periodic: int, slots_predictive: int, delta: float,
                name: str = "aloha", slots: int | None = None,
                access_probability: float = 1.0) -> Aloha:
    return Aloha(slots_periodic if slots is None else slots, delta,
                 access_probability=access_probability, name=name)
