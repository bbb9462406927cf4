"""
The paper's synthetic example
=============================

Twenty 4-dimensional linear systems share one stable random matrix ``A``; round-robin has
``K_per = 5`` slots per step, predictive triggering ``K_pred = 2`` (the rest of its
bandwidth goes to the priority exchange), and a transmission happens only when the squared
error is at least ``delta = 0.1``. System 19 becomes noisy at step 100, fifteen more systems
at step 200 (the paper's Sec. 4.1, in the reading that reproduces its described behaviour).

This page runs **20 Monte-Carlo runs** so that it takes seconds; the figures of the
:doc:`paper's experiments </paper>` use 500 (``commsched run paper-synthetic --runs 500
--seed 1``).
"""

import matplotlib.pyplot as plt

import commsched as cs

result = cs.run("paper-synthetic", runs=20, seed=1)
result.plot(title="paper-synthetic, 20 runs")
plt.show()

# %%
# Per phase (the steps between two changes), the mean squared error of each policy with
# its 95% confidence interval over the runs, and the scheme each criterion picks:

summary = result.summary()
for phase in summary["phases"]:
    print(f"steps {phase['start']}-{phase['stop'] - 1}: criteria pick {phase['criterion']}")
    for name, entry in phase["mean_squared_error"].items():
        low, high = entry["ci95"]
        print(f"  {name:<20} {entry['mean']:.3f}  [{low:.3f}, {high:.3f}]")

# %%
# The adaptive policies switch between the schemes. ``adaptive-simulation`` knows the
# change steps and simulates both schemes on the new model (the simulation criterion);
# ``adaptive-bound`` picks by the paper's bounds; ``adaptive-detected`` is not told when the
# dynamics change: its sensors detect the changes from their residuals.

print(summary["reproduces_paper"])
for name, details in summary["policy_details"].items():
    if "decisions" in details:
        print(name, [d["choice"] for d in details["decisions"]])
