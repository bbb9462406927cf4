"""
Robustness: how many systems may a gust hit?
============================================

The paper's discussion expects event-based triggering to react at once to a disturbance,
but periodic triggering to win when a disturbance hits many systems at once (a wind gust
hitting a swarm of drones): round-robin sends more messages per round. The *breadth index*
``m*(r)`` makes this a number: the smallest count of disturbed systems at which predictive
triggering's mean squared error, over a gust of ``r`` times the noise covariance and the
steps after it, is no longer below round-robin's.

The ``swarm-gust`` experiment: sixty alike drones (double integrators under local feedback,
step 0.1 s), round-robin with 15 slots against predictive triggering with 6, gusts of 20
steps. Each ``m`` is simulated with common random numbers and nested sets of disturbed
systems, each comparison decided by a paired 95% interval, and ``m*`` found by bisection
over ``m`` (``commsched robustness swarm-gust`` does the same from the command line).
**200 Monte-Carlo runs** per evaluated ``m``.
"""

import matplotlib.pyplot as plt

import commsched as cs
from commsched.experiments import build_plant
from commsched.experiments.robustness import breadth_index
from commsched.plotting import plot_breadth

scenario = cs.get_experiment("swarm-gust")
report = breadth_index(scenario, scales=[2.0, 5.0, 10.0], grid=6)
for entry in report["scales"]:
    print(f"gust scale {entry['scale']:>4g}: m* = {entry['m_star']}, "
          f"bracket {entry['bracket']}")
fig = plot_breadth(report)
plt.show()

# %%
# Left of the dashed line predictive triggering is significantly lower; from ``m*`` on it is
# not. ``report`` is JSON-ready (``commsched robustness --json`` prints each scale's
# ``scale``, ``m_star`` and ``bracket``).
#
# A gust in a simulation: the ``[[gust]]`` table of a scenario file, or
# :class:`commsched.Gust` in Python. Here 30 of the 60 drones, drawn per run (the same ones
# under every policy of a run), see ten times the noise for 20 steps from step 40; the
# summary's gust statistics give each policy's staleness and recovery (**100 runs**).

fleet = build_plant(scenario.replace({"gust": []}))
policies = [cs.RoundRobin(15, 0.1), cs.Predictive(6, 0.1)]
result = cs.simulate(fleet, policies, runs=100, steps=120, seed=2,
                     gusts=[cs.Gust(step=40, duration=20, scale=10.0, count=30)])
(gust,) = result.summary()["gusts"]
for name, stats in gust["policies"].items():
    print(f"{name:<12} error during the gust {stats['mean_squared_error']['mean']:.3f} "
          f"(before it {stats['before']:.3f}); largest age {stats['max_age']} steps, "
          f"{100 * stats['stale_share']:.0f}% of system-steps older than the cycle "
          f"({gust['stale_age']} steps); back within 10% after {stats['recovery_steps']} "
          "steps")
