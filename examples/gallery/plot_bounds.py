"""
The paper's bounds, and where Lemma 1 fails
===========================================

:mod:`commsched.bounds` holds the paper's bounds as pure functions on arrays: Prop. 1 for
round-robin (in its correct squared form), the exact expectation of round-robin at
``delta = 0``, and Lemma 1 for predictive triggering in three variants. Lemma 1 is not a
valid bound in general. The counterexample: ``A_i = I`` (n = 4), variance 0.01 for 19
systems and 1 for one, ``delta = 0.1``, ``N = 20``, ``K_pred = 2``. The noisy system's
expected squared error is at least ``Tr Sigma = 4`` at every step after the first, whatever
the scheduler; Lemma 1's ``"precise"`` form gives 0.5.

**200 Monte-Carlo runs** of predictive triggering check it.
"""

import matplotlib.pyplot as plt
import numpy as np

import commsched as cs
from commsched import bounds

systems, n = 20, 4
variance = np.full(systems, 0.01)
variance[19] = 1.0
A = np.eye(n)
covariance = variance[:, None, None] * np.eye(n)

for variant in ("precise", "printed", "group-max"):
    print(f"Lemma 1, {variant:<9}: {bounds.predictive_bound(A, covariance, 0.1, 2, variant):.3f}")
print("Prop. 1, worst system:", bounds.periodic_bound(A, covariance, 0.1, 5).max())

# %%
# The simulation: the noisy system's squared error per step under predictive triggering,
# against the bound and ``Tr Sigma``. ``per_system=True`` keeps every system's mean per step.

fleet = cs.LinearFleet(A, covariance=variance, systems=systems)
result = cs.simulate(fleet, [cs.Predictive(2, 0.1)], runs=200, steps=100, seed=1,
                     per_system=True)
noisy = result.system_mean[0, :, 19]

fig, ax = plt.subplots(figsize=(7.5, 4.2))
ax.plot(noisy, label="system 19 under predictive triggering (simulated)")
ax.axhline(4.0, color="k", linestyle="--", label="Tr Sigma = 4")
ax.axhline(bounds.predictive_bound(A, covariance, 0.1, 2), color="#d62728", linestyle=":",
           label="Lemma 1, precise form")
ax.set_xlabel("step")
ax.set_ylabel("mean squared error")
ax.set_yscale("log")
ax.legend()
plt.show()

print(f"system 19, mean over steps 1-99 and runs: {noisy[1:].mean():.2f} (Lemma 1: 0.5)")

# %%
# The ``"group-max"`` variant (each group represented by its largest gain) held in every
# case tried, but is unproved. This is why the adaptive policy's default criterion is the
# simulation criterion: simulate both schemes on the current model and pick the lower
# mean, what the paper's discussion asks for.
