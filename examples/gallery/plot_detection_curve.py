"""
Change detection and its operating curve
========================================

Without an oracle that says when the dynamics change, each sensor tests the one-step
residual of its current model with a two-sided CUSUM, calibrated to a false-alarm rate per
system and step; on an alarm it re-identifies its model from a window of data. A lower
false-alarm rate means later detection: the operating curve shows the trade-off, the mean
detection delay of each change against the false alarms measured.

The scenario is the paper's synthetic example (system 19 noisier at step 100, fifteen
systems at step 200), **20 runs** per false-alarm rate (``commsched detect-curve FILE``
does the same from the command line).
"""

import matplotlib.pyplot as plt

from commsched.detect_curve import detection_curve, plot_detection_curve

curve = detection_curve("paper-synthetic", rates=(1e-4, 1e-3, 1e-2, 3e-2), runs=20, seed=1)
fig, ax = plt.subplots(figsize=(7.5, 4.5), layout="constrained")
plot_detection_curve(curve, ax=ax)
plt.show()

# %%
# Per configured rate: the false alarms measured and each change's detected fraction and
# mean delay.

for point in curve["points"]:
    alarms = point["false_alarms_per_1000_system_steps"]["mean"]
    changes = "; ".join(f"step {c['step']}: {c['detected_fraction']:.0%} detected, "
                        f"{c['delay']['mean']:.2f} steps" for c in point["changes"])
    print(f"rate {point['false_alarm_rate']:g}: {alarms:.2f} per 1000 system-steps; {changes}")

# %%
# In a simulation, any policy can detect instead of being told: ``changes = "detected"``
# in a scenario's ``[[policy]]`` table (the ``adaptive-detected`` policy of the
# :doc:`synthetic example <plot_paper_synthetic>`), with the detector's settings in a
# ``[detection]`` table.
