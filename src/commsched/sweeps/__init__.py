"""Parameter sweeps: grids of scenarios on Dask, reproducible and resumable, with a phase
diagram of where predictive triggering beats round-robin (``commsched sweep``).

See ``docs/sweeps.md`` for the file format and how to run on a cluster::

    from commsched.sweeps import load_sweep, run_sweep
    outcome = run_sweep(load_sweep("examples/sweep-heterogeneity.toml"), "results/sweep")
    outcome.summary[["noise.fraction", "noise.ratio", "winner"]]
"""

from .analysis import summarise
from .execute import SweepOutcome, run_sweep
from .plot import phase_diagram, plot_phase_diagram
from .spec import Axis, PlotSettings, Sweep, Task, load_sweep
from .store import SweepStore
from .tasks import compute_criteria, compute_runs

__all__ = [
    "Axis",
    "PlotSettings",
    "Sweep",
    "SweepOutcome",
    "SweepStore",
    "Task",
    "compute_criteria",
    "compute_runs",
    "load_sweep",
    "phase_diagram",
    "plot_phase_diagram",
    "run_sweep",
    "summarise",
]
