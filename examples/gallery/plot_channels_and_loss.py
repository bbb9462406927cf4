"""
Channels and message loss
=========================

Every transmitted message goes through a channel. Delivery is acknowledged: on a loss the
sensor knows that its estimator kept predicting, and the error is not reset. Loss draws
have their own random stream, common to all policies, so the same (run, system, step) sees
the same channel under every policy.

Ten 2-dimensional systems, round-robin with 3 slots against predictive triggering with 2, at
``delta = 0`` (every awarded slot is used), under Bernoulli loss from 0 to 40%. Round-robin's
long-run mean under Bernoulli loss is known exactly
(:func:`commsched.bounds.schedule_expectation`): the simulated points should lie on it.
**50 Monte-Carlo runs** per loss probability.
"""

import matplotlib.pyplot as plt
import numpy as np

import commsched as cs
from commsched.bounds import schedule_expectation

A = np.array([[0.95, 0.1], [0.0, 0.9]])
systems, burn_in = 10, 100
fleet = cs.LinearFleet(A, covariance=0.01, systems=systems)
policies = [cs.RoundRobin(3, 0.0), cs.Predictive(2, 0.0)]
losses = [0.0, 0.1, 0.2, 0.3, 0.4]

simulated = {name: [] for name in ("round-robin", "predictive")}
for loss in losses:
    channel = cs.Bernoulli(loss) if loss else cs.Ideal()
    result = cs.simulate(fleet, policies, runs=50, steps=400, seed=1, channel=channel)
    for name in simulated:
        simulated[name].append(result.mean[result.index(name), burn_in:].mean())

covariance = np.broadcast_to(0.01 * np.eye(2), (systems, 2, 2))
table = cs.RoundRobin(3, 0.0).table(systems)
exact = [schedule_expectation(A, covariance, table, loss=loss).mean() for loss in losses]

fig, ax = plt.subplots(figsize=(7, 4.5))
ax.plot(losses, exact, "k-", label="round-robin, exact long-run mean")
ax.plot(losses, simulated["round-robin"], "o", color="#1f77b4", label="round-robin, simulated")
ax.plot(losses, simulated["predictive"], "s-", color="#d62728", label="predictive, simulated")
ax.set_xlabel("loss probability")
ax.set_ylabel(f"mean squared error (steps {burn_in}-399)")
ax.legend()
plt.show()

# %%
# Loss moves the balance towards predictive triggering: a lost message is retried at the
# sender's next chance, which predictive triggering offers at once to the largest errors and
# round-robin only a cycle later.
#
# Bursty loss: the Gilbert-Elliott channel has a good and a bad state per system and run
# (here: good to bad with probability 0.05 per step, back with 0.3; every message in the bad
# state is lost, none in the good one). The summary reports attempts, deliveries and the
# loss rate per policy:

channel = cs.GilbertElliott(0.05, 0.3)
result = cs.simulate(fleet, policies, runs=50, steps=400, seed=1, channel=channel)
summary = result.summary()
for name in result.policies:
    print(f"{name:<12} mean squared error {summary['phases'][0]['mean_squared_error'][name]['mean']:.4f}"
          f"  attempts/step {summary['transmissions_per_step'][name]:.2f}"
          f"  delivered/step {summary['delivered_per_step'][name]:.2f}"
          f"  loss rate {summary['loss_rate'][name]:.3f}")
