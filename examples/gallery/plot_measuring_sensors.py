"""
Sensors that measure
====================

A sensor may see only part of its state, with noise: ``y_i(k) = C_i x_i(k) + r_i(k)``,
``r_i ~ N(0, R_i)``. Each sensor then runs a Kalman filter (the steady-state one, from the
discrete algebraic Riccati equation, by default) and sends its estimate; the remote
estimator predicts with ``A`` between deliveries. The sensor knows only
``eps = x_sensor - x_remote``, so triggers and priorities use ``||eps||^2``; the reported
cost is the true ``E||x - x_remote||^2 = E||eps||^2 + tr Pbar``, where ``tr Pbar`` is the
filter's own error, a floor that no schedule can go below.

Twenty 2-dimensional systems (position and velocity), fifteen quiet and five noisy, whose
sensors measure the position only (``R = 0.01``); five slots per round. The variance-based
scheduler (Trimpe and D'Andrea) gives the slots to the largest remote error *covariance*,
which depends only on each system's steps since its last delivery: it needs no exchange of
priorities, so it has all ``K_per`` slots, and it serves the noisy systems more often than
round-robin does. **100 Monte-Carlo runs.**
"""

import matplotlib.pyplot as plt
import numpy as np

import commsched as cs
from commsched.filtering import intermittent_filter_expectation
from commsched.policies import VarianceBased

A = np.array([[0.95, 0.2], [-0.2, 0.9]])
fleet = cs.LinearFleet(A, covariance=np.array([0.01] * 15 + [0.3] * 5), C=[[1.0, 0.0]],
                       R=0.01)
policies = [cs.RoundRobin(5, 0.0), cs.Predictive(2, 0.0), VarianceBased(5, 0.0)]
result = cs.simulate(fleet, policies, runs=100, steps=200, seed=1)

floor = fleet.parameters(0).filter_error          # tr Pbar per system
phase = result.summary()["phases"][0]
for name in result.policies:
    print(f"{name:<15} mean squared error {phase['mean_squared_error'][name]['mean']:.4f}")
print(f"tr Pbar: {floor[0]:.4f} (quiet systems), {floor[-1]:.4f} (noisy ones); "
      f"fleet mean {floor.mean():.4f}")

fig, ax = plt.subplots(figsize=(8, 4.5))
result.plot(ax=ax)
ax.axhline(floor.mean(), color="0.3", linestyle=":", label="tr Pbar (fleet mean)")
ax.legend(fontsize=8, loc="upper right")
plt.show()

# %%
# The variance-based scheduler is about 11% below round-robin here; predictive triggering,
# which ranks by the errors themselves but pays for the priorities with three of the five
# slots, is lower still on this fleet. Every curve stays above the dotted floor ``tr Pbar``.
# ``fleet.sensor_filter(0)`` holds the filter (gain, prior and posterior covariances,
# innovation covariance); ``commsched advise`` prints ``tr Pbar`` per system.
#
# Filtering at the estimator instead: with ``filtering="estimator"`` the sensor sends its
# raw measurement and the remote estimator runs a Kalman filter with intermittent
# observations (its covariance follows the arrivals; the update only on delivery). Under
# round-robin with cycle ``T = N / K_per`` and Bernoulli loss ``p``, the expected error
# stays bounded if and only if ``p rho(A)^(2T) < 1`` (Sinopoli et al., 2004): for
# ``A = 1.1`` and ``T = 2`` the critical loss is ``1.1^-4 = 0.683``. The exact expectation
# (:func:`commsched.filtering.intermittent_filter_expectation`, what ``commsched advise``
# prints) against simulation (**1000 runs** per point):

scalar = dict(covariance=1.0, systems=4, C=[[1.0]], R=0.5, filtering="estimator")
fleet = cs.LinearFleet(np.array([[1.1]]), **scalar)
process = fleet.process(0)
losses = np.linspace(0.0, 0.66, 23)
exact = [intermittent_filter_expectation(process.A, process.covariance, fleet.C, fleet.R,
                                         2, p)[1].mean() for p in losses]
simulated = {}
for p in (0.1, 0.2, 0.3, 0.4):
    run = cs.simulate(fleet, [cs.RoundRobin(2, 0.0)], runs=1000, steps=200, seed=3,
                      channel=cs.Bernoulli(p))
    simulated[p] = run.mean[0, 50:].mean()

fig, ax = plt.subplots(figsize=(7, 4.5))
ax.semilogy(losses, exact, "k-", label="exact expectation")
ax.semilogy(list(simulated), list(simulated.values()), "o", color="#1f77b4",
            label="simulated (round-robin)")
ax.axvline(1.1 ** -4, color="#d62728", linestyle="--", label="critical loss 0.683")
ax.set_xlabel("loss probability p")
ax.set_ylabel("mean squared error")
ax.legend()
plt.show()
