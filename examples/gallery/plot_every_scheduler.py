"""
Every scheduler on one fleet
============================

The ``schedulers`` experiment runs every built-in scheduler on the same fleet, channel and
random numbers: twenty systems, each with its own stable ``A``, five of them disturbed,
10% message loss, and systems 0 to 9 ten times noisier from step 150. The schedulers differ
in the bandwidth they need and in what they must know (see :doc:`/schedulers`):

* ``round-robin`` and ``optimised-periodic`` (a cyclic table computed from the models),
* ``predictive`` and ``random-priority`` (priorities from the squared errors, at the cost of
  a priority exchange),
* ``max-age`` and ``whittle`` (the age of the information, and a Whittle index of it),
* ``aloha`` (no scheduler: random access with collisions),
* an adaptive policy that picks among four of them by simulation.

This page runs **20 Monte-Carlo runs**; the user guide's figure uses 200 (``commsched run
schedulers --runs 200``).
"""

import matplotlib.pyplot as plt

import commsched as cs

result = cs.run("schedulers", runs=20, seed=1)
result.plot(title="every scheduler, 20 runs")
plt.show()

# %%
# Lowest mean squared error first, per phase (the steps between two changes), with the
# 95% confidence interval over the runs:

table = result.phase_frame().sort_values(["phase", "mean_squared_error"])
for (start, stop), rows in table.groupby(["start", "stop"]):
    print(f"steps {start}-{stop - 1}")
    print(rows[["policy", "mean_squared_error", "ci_low", "ci_high"]]
          .to_string(index=False, float_format="{:.3f}".format))
