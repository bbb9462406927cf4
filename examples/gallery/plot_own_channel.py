"""
Your own channel
================

Sensors far from the gateway lose more messages: system ``i`` at distance ``d_i`` loses a
message with probability ``1 - exp(-d_i / reach)``. That is independent loss with a
per-system probability, so the channel lowers itself to ``IndependentLoss``, one of the
shapes both engines implement. Loss draws come from the channel's own random stream,
common to all policies, so the comparison stays paired. See :doc:`/extending`.

**100 Monte-Carlo runs** on twelve systems placed from 0 to 8 distance units away.
"""

import matplotlib.pyplot as plt
import numpy as np

import commsched as cs
from commsched.channels import Channel, IndependentLoss, register_channel


class DistanceLoss(Channel):
    """Loss probability 1 - exp(-distance / reach), per system."""

    kind = "distance-loss"

    def __init__(self, distances, reach=10.0):
        self.distances = np.asarray(distances, dtype=float)
        self.reach = float(reach)

    def lower(self, systems):
        if self.distances.shape != (systems,):
            raise cs.ConfigError(f"channel.distances: expected {systems} distances (one "
                                 f"per system), got {self.distances.size}")
        return IndependentLoss(1.0 - np.exp(-self.distances / self.reach))

    def describe(self):
        return {"kind": self.kind, "distances": self.distances.tolist(),
                "reach": self.reach}


@register_channel("distance-loss", options=("distances", "reach"))
def make_distance_loss(distances, reach=10.0):
    return DistanceLoss(distances, reach)


# %%
# Per system: the loss rate measured under round-robin, against the configured
# probability, and each system's mean squared error under both schemes (far systems lose
# more, and predictive triggering gives them their retries sooner).

distances = np.linspace(0.0, 8.0, 12)
fleet = cs.LinearFleet(0.95 * np.eye(2), covariance=0.05, systems=12)
policies = [cs.RoundRobin(3, 0.0), cs.Predictive(2, 0.0)]
channel = DistanceLoss(distances)
result = cs.simulate(fleet, policies, runs=100, steps=300, seed=1, channel=channel)

fig, ax = plt.subplots(figsize=(7, 4.5))
for name, marker in (("round-robin", "o"), ("predictive", "s")):
    ax.plot(distances, result.phase_system_mean[result.index(name), 0], marker=marker,
            label=name)
ax.set_xlabel("distance to the gateway")
ax.set_ylabel("mean squared error of the system")
ax.legend()
plt.show()

summary = result.summary()
print("configured loss:", np.round(1 - np.exp(-distances / 10.0), 3))
for name in result.policies:
    print(f"{name:<12} loss rate {summary['loss_rate'][name]:.3f}, "
          f"mean squared error {summary['phases'][0]['mean_squared_error'][name]['mean']:.4f}")
