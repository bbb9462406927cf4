"""
The cart-poles
==============

Twenty cart-poles in one MuJoCo model, each balanced by a local LQR with a sine and noise
on its input (the paper's Sec. 4.2). The estimators predict with closed-loop matrices
identified by least squares before and after the change: the carts of systems 15 to 19 get
three times lighter at step 100.

This page runs **3 Monte-Carlo runs** (the physics is simulated, not only the error); the
figure of the :doc:`paper's experiments </paper>` uses 50 (``commsched run paper-cartpole
--runs 50 --seed 1``).
"""

import matplotlib.pyplot as plt

import commsched as cs

result = cs.run("paper-cartpole", runs=3, seed=1)
result.plot(title="paper-cartpole, 3 runs")
plt.show()

# %%
# The identified models and the balance check of every pole in every run are in the
# summary, under ``plant``; the mean squared error of each policy, phase by phase, in the
# result's phase table:

print("every pole balanced:", result.summary()["plant"]["balance"]["all_balanced"])
print(result.phase_frame().pivot(index="policy", columns="start",
                                 values="mean_squared_error").round(5))
