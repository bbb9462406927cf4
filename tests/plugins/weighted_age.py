"""A scheduler of another package: the K_per slots to the systems with the largest
weighted age ``w_i * a_i(k)`` (an age-indexed score table, so both engines run it)."""

import numpy as np

from commsched import ShapedPolicy
from commsched.policies import TopK, check_slots

#: Ages beyond which the score stops growing (the table's width).
HORIZON = 64


class WeightedAge(ShapedPolicy):
    """Top ``K`` by ``w_i * min(a_i(k), HORIZON - 1)``, ties to the lowest index."""

    ranks_by = "age_lookup"

    def __init__(self, slots, delta, weights=None, name="weighted-age"):
        self.slots = check_slots("slots_periodic", slots)
        self.delta = float(delta)
        self.weights = None if weights is None else np.asarray(weights, dtype=float)
        self.name = name

    def shape(self, context):
        weights = np.ones(context.plant.systems) if self.weights is None else self.weights
        lookup = weights[:, None] * np.arange(HORIZON, dtype=float)[None, :]
        return TopK(self.slots, self.ranks_by, lookup)


def make(*, slots_periodic, slots_predictive, delta, name="weighted-age", slots=None,
         weights=None) -> WeightedAge:
    return WeightedAge(slots_periodic if slots is None else slots, delta, weights, name)
