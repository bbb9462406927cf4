"""
Your own scheduler
==================

A scheduler is a component: it describes itself by a *shape* that both engines implement,
so one class runs on the numpy engine (any plant) and compiled (large linear fleets) with
no edit to the engine. Here: give the ``K_per`` slots to the systems whose last delivered
message is oldest, a top-K of the age. No priority exchange is needed, so it uses all
``K_per`` slots; the trigger still applies (an awarded slot is used only if
``||e||^2 >= delta``). :doc:`/extending` explains every shape.

**100 Monte-Carlo runs** on a fleet of twelve systems, four of them ten times noisier.
"""

import matplotlib.pyplot as plt
import numpy as np

import commsched as cs
from commsched.policies import TopK, check_slots


class OldestFirst(cs.ShapedPolicy):
    """The K systems with the oldest delivered message hold the slots."""

    def __init__(self, slots, delta, name="oldest-first"):
        self.slots = check_slots("slots_periodic", slots)
        self.delta = float(delta)
        self.name = name

    def shape(self, context):
        return TopK(self.slots, score="age")


# %%
# Registered under a kind, it can be used from scenario files too
# (``[[policy]] kind = "oldest-first"``); the factory's keyword arguments are its options.

@cs.register_policy("oldest-first")
def make_oldest_first(*, slots_periodic, slots_predictive, delta, name="oldest-first",
                      slots=None):
    return OldestFirst(slots_periodic if slots is None else slots, delta, name=name)


# %%
# Side by side with round-robin and predictive triggering, on the same noise:

variance = np.where(np.arange(12) < 4, 0.1, 0.01)
fleet = cs.LinearFleet(0.95 * np.eye(2), covariance=variance, systems=12)
policies = [cs.RoundRobin(3, 0.02), cs.Predictive(2, 0.02), OldestFirst(3, 0.02)]
result = cs.simulate(fleet, policies, runs=100, steps=300, seed=1)

fig, ax = plt.subplots(figsize=(8, 4.5))
result.plot(ax=ax)
plt.show()

summary = result.summary()
for name in result.policies:
    entry = summary["phases"][0]["mean_squared_error"][name]
    print(f"{name:<14} {entry['mean']:.4f}  transmissions/step "
          f"{summary['transmissions_per_step'][name]:.2f}")

# %%
# The policy contract that every built-in scheduler passes (slot budget, threshold,
# determinism, shapes) checks a new one too:

context = cs.PolicyContext(plant=fleet, runs=4, steps=50)
cs.check_policy(OldestFirst(3, 0.02), context)
print("OldestFirst passes check_policy")
