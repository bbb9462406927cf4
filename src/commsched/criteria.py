"""The criteria that choose a scheme for a model: the paper's bound criterion and the
simulation criterion. One module gives both verdicts to the runner, the sweeps, ``advise``
and the adaptive policy.

``"bound"``
    the paper's (Sec. 3.3): predictive iff Lemma 1's bound is below the worst Prop. 1
    bound (ties: round-robin);
``"simulation"``
    beyond the paper: simulate both schemes on the model in force for a short horizon
    (common random numbers) and take the one with the lower mean (or worst-system) squared
    error; this is the "average performance measure" the paper's discussion asks for.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from . import bounds
from .errors import check_choice
from .systems.base import SystemParameters

__all__ = ["CRITERIA", "OBJECTIVES", "bound_verdict", "phase_bounds", "simulation_criterion"]

CRITERIA = ("bound", "simulation")
OBJECTIVES = ("mean", "worst")
#: Largest N * T_per for which Prop. 1 is evaluated per system (powers cost N T_per n^3).
_BOUND_BUDGET = 5_000_000
#: System-replicates simulated per step by the simulation criterion when runs are automatic.
_CRITERION_BUDGET = 200_000


def phase_bounds(parameters: SystemParameters, delta: float, slots_periodic: int,
                 slots_predictive: int) -> dict[str, Any]:
    """Prop. 1 (worst system) and Lemma 1 (each variant) for one model, JSON-ready.

    Prop. 1 is skipped, with a note, when ``N T_per`` is too large to form the powers of
    per-system matrices.

    Parameters
    ----------
    parameters : SystemParameters
        The model in force.
    delta : float
        Trigger threshold.
    slots_periodic, slots_predictive : int
        ``K_per`` and ``K_pred``.
    """
    N = parameters.systems
    out: dict[str, Any] = {}
    if parameters.shared or N * bounds.periodic_period(N, slots_periodic) <= _BOUND_BUDGET:
        periodic = bounds.periodic_bound(parameters.A, parameters.covariance, delta,
                                         slots_periodic)
        out["periodic_worst"] = float(np.max(periodic))
        out["periodic_worst_system"] = int(np.argmax(periodic))
    else:
        out["periodic_worst"] = None
        out["note"] = "Prop. 1 not evaluated: N * T_per too large for per-system powers"
    for variant in bounds.LEMMA_VARIANTS:
        key = "predictive" if variant == "precise" else f"predictive_{variant.replace('-', '_')}"
        out[key] = bounds.predictive_bound(parameters.A, parameters.covariance, delta,
                                           slots_predictive, variant)
    out["assumption1_violations"] = int(np.sum(~bounds.assumption1_holds(
        parameters.A, parameters.covariance)))
    return out


def bound_verdict(values: dict[str, Any], variant: str = "precise") -> str:
    """The bound criterion's choice from :func:`phase_bounds` values.

    Predictive iff the Lemma 1 bound of ``variant`` is below the worst Prop. 1 bound; ties,
    and a Prop. 1 bound that was not evaluated, go to round-robin.

    Parameters
    ----------
    values : dict
        The output of :func:`phase_bounds`.
    variant : {"precise", "printed", "group-max"}
        The Lemma 1 variant compared.
    """
    check_choice("variant", variant, bounds.LEMMA_VARIANTS)
    key = "predictive" if variant == "precise" else f"predictive_{variant.replace('-', '_')}"
    worst = values.get("periodic_worst")
    return "predictive" if worst is not None and values[key] < worst else "round-robin"


def simulation_criterion(parameters: SystemParameters, delta: float, slots_periodic: int,
                         slots_predictive: int, *, horizon: int = 200,
                         runs: int | None = None, objective: str = "mean",
                         seed: int | np.random.SeedSequence = 0, channel: Any = None,
                         reset: str = "noise", schemes: Sequence[Any] | None = None
                         ) -> tuple[str, dict[str, Any]]:
    """Choose the scheme with the lower simulated error on a fixed model.

    The schemes (round-robin and predictive triggering unless ``schemes`` are given) are
    simulated (common random numbers) on ``parameters`` from zero error for ``horizon``
    steps; the first ``min(horizon // 2, 2 T_pred)`` steps are a burn-in.
    ``objective="mean"`` compares the mean over steps, systems and runs; ``"worst"`` the
    largest per-system mean. Ties go to the scheme listed first (round-robin).

    Parameters
    ----------
    parameters : SystemParameters
        The model (A, noise covariance and mean) in force.
    delta : float
    slots_periodic, slots_predictive : int
    horizon : int
    runs : int, optional
        Replicates; by default ``min(100, max(4, 200000 // N))`` so large fleets stay cheap.
    objective : {"mean", "worst"}
    seed : int or SeedSequence
    channel : Channel, optional
        The channel both schemes are simulated over (default: ideal).
    reset : {"noise", "zero"}
        The reset convention.
    schemes : sequence of Policy, optional
        The policies compared, with distinct names (default: ``RoundRobin(slots_periodic,
        delta)`` and ``Predictive(slots_predictive, delta)``).

    Returns
    -------
    choice : str
        The name of the chosen scheme (``"round-robin"`` or ``"predictive"`` by default).
    details : dict
        The compared values with 95% confidence intervals, the horizon and the runs.
    """
    from .engine import simulate
    from .policies.schedulers import Predictive, RoundRobin
    from .systems.linear import Change, LinearFleet

    check_choice("objective", objective, OBJECTIVES)
    systems = parameters.systems
    if runs is None:
        runs = int(min(100, max(4, _CRITERION_BUDGET // systems)))
    burn_in = max(1, min(horizon // 2, 2 * bounds.predictive_period(systems,
                                                                    slots_predictive)))
    # A change that changes nothing marks the start of the measuring window.
    fleet = LinearFleet(parameters.A, covariance=parameters.covariance, mean=parameters.mean,
                        systems=systems, changes=[Change(step=burn_in)])
    if schemes is None:
        schemes = [RoundRobin(slots_periodic, delta), Predictive(slots_predictive, delta)]
    result = simulate(fleet, list(schemes), runs=runs, steps=horizon, seed=seed,
                      channel=channel, reset=reset)
    window = result.phase_statistics()[1]
    values: dict[str, Any] = {}
    for p, name in enumerate(result.policies):
        entry = window["mean_squared_error"][name]
        values[name] = {"mean": float(entry["mean"]),
                        "ci95": [float(v) for v in entry["ci95"]],
                        "worst_system_mean": float(result.phase_system_mean[p, 1].max())}
    key = "mean" if objective == "mean" else "worst_system_mean"
    choice = result.policies[0]
    for name in result.policies[1:]:          # strictly lower wins: ties to the first
        if values[name][key] < values[choice][key]:
            choice = name
    return choice, {**values, "objective": objective, "horizon": horizon, "runs": runs,
                    "burn_in": burn_in}
