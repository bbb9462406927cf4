"""
A sweep and its phase diagram
=============================

Where does predictive triggering beat round-robin? A sweep file is a scenario plus a
``[sweep]`` table whose axes are dotted paths of scenario fields; the grid is their
product. Here: 20 systems of which a fraction is disturbed (noise variance multiplied by a
ratio), ``K_per = 5`` against ``K_pred = 2``, over the fraction and the ratio.

A 4 x 4 grid with **40 runs per grid point** (in two tasks of 20) runs in-process in
seconds; ``examples/sweep-heterogeneity.toml`` is the full-size sweep of the
:doc:`user guide </sweeps>` (192 grid points, 400 runs each), and ``commsched sweep FILE
--scheduler tcp://HOST:8786`` runs any sweep on a Dask cluster.
"""

import tempfile
from pathlib import Path

import matplotlib.pyplot as plt

from commsched.sweeps import load_sweep, plot_phase_diagram, run_sweep

SWEEP = """
[scenario]
systems = 20
state_dim = 4
steps = 200
runs = 40
seed = 1
delta = 0.1

[dynamics]
kind = "random-uniform"
shared = true
stable = true

[noise]
kind = "two-level"
variance = 0.01
ratio = 10.0
fraction = 0.1

[network]
slots_periodic = 5
slots_predictive = 2

[[policy]]
kind = "round-robin"
[[policy]]
kind = "predictive"

[sweep]
seed = 2023
runs_per_task = 20

[sweep.axes]
"noise.fraction" = [0.05, 0.15, 0.35, 1.0]
"noise.ratio" = [1, 10, 100, 1000]

[sweep.plot]
x = "noise.fraction"
y = "noise.ratio"
"""

folder = Path(tempfile.mkdtemp())
(folder / "sweep.toml").write_text(SWEEP)
sweep = load_sweep(folder / "sweep.toml")
outcome = run_sweep(sweep, folder / "out", workers=1, progress=False, plot=False)
print(f"{outcome.tasks} tasks {outcome.executor} in {outcome.wall_time:.1f} s")

fig, ax = plt.subplots(figsize=(7, 5), layout="constrained")
plot_phase_diagram(sweep, outcome.summary, ax=ax)
plt.show()

# %%
# Red cells: predictive triggering has the lower mean squared error; blue: round-robin;
# hatched: the paired difference is not significant at 95%. The outlines mark where the
# paper's bound criterion (solid) and the simulation criterion (dashed) pick predictive
# triggering. The summary is a pandas table, one row per grid point and phase:

columns = ["noise.fraction", "noise.ratio", "winner", "relative_difference",
           "bound_choice", "simulation_choice"]
print(outcome.summary[columns].to_string(index=False))
