"""Running a scenario end to end, and the per-phase analysis that goes into the summary."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from .. import bounds
from ..channels import IndependentLoss
from ..criteria import bound_verdict, phase_bounds, simulation_criterion
from ..engine import simulate
from ..errors import check_int
from ..filtering import intermittent_filter_expectation
from ..policies.adaptive import Adaptive
from ..policies.periodic import OptimisedPeriodic
from ..policies.schedulers import RoundRobin
from ..results import SimulationResult, confidence_interval, with_metadata
from ..systems.base import Plant, SystemParameters
from .config import ExpectSection
from .registry import get_experiment
from .scenario import Scenario, build_plant, build_policies, engine_options, scenario_seed

__all__ = ["analyse_model", "compare_schemes", "paper_check", "phase_bounds", "resolve", "run"]


def resolve(scenario: Scenario | str, runs: int | None = None,
            seed: int | None = None) -> Scenario:
    """A scenario (or a registered experiment by name) with ``runs`` and ``seed`` overridden.

    Parameters
    ----------
    scenario : Scenario or str
    runs, seed : int, optional
        New ``scenario.runs`` and ``scenario.seed``; validated like the file's fields.
    """
    if isinstance(scenario, str):
        scenario = get_experiment(scenario)
    updates: dict[str, Any] = {}
    if runs is not None:
        updates["scenario.runs"] = check_int("runs", runs, minimum=1)
    if seed is not None:
        updates["scenario.seed"] = check_int("seed", seed, minimum=0)
    return scenario.replace(updates) if updates else scenario


def compare_schemes(result: SimulationResult, phase: int, tie_tolerance: float = 0.1,
                    first: str = "round-robin", second: str = "predictive") -> dict[str, Any]:
    """Compare two policies over one phase with the paired (common random numbers) test.

    The difference ``first - second`` of the per-run phase means gets a 95% CI. The
    ``observed`` winner is the policy with the lower mean when the CI excludes 0, else
    ``"tie"``; ``close`` says whether the relative difference (to the larger mean) is
    below ``tie_tolerance``.

    Parameters
    ----------
    result : SimulationResult
    phase : int
        Index of the phase.
    tie_tolerance : float
        Relative difference below which the schemes count as close.
    first, second : str
        The policies compared.
    """
    a, b = result.index(first), result.index(second)
    runs_a = result.phase_run_mean[a, :, phase]
    runs_b = result.phase_run_mean[b, :, phase]
    difference = runs_a - runs_b
    mean = float(difference.mean())
    std = float(difference.std(ddof=1)) if result.runs > 1 else math.nan
    low, high = confidence_interval(mean, std, result.runs)
    larger = max(float(runs_a.mean()), float(runs_b.mean()))
    relative = abs(mean) / larger if larger > 0 else 0.0
    if not np.isfinite(mean):
        observed = "undecided (diverged)"
    elif low > 0:
        observed = second
    elif high < 0:
        observed = first
    else:
        observed = "tie"
    return {"difference": mean, "difference_ci95": [float(low), float(high)],
            "relative_difference": relative, "observed": observed,
            "close": bool(relative < tie_tolerance)}


def paper_check(result: SimulationResult, expect: ExpectSection | Mapping[str, Any] | None
                ) -> dict[str, Any] | None:
    """Check a result against the expected winners of a scenario's ``[expect]`` table.

    Returns ``None`` when there is nothing to check. Per phase: an expected ``"tie"``
    holds when the two schemes are close (relative difference below the tolerance); an
    expected winner holds when it is significantly lower (paired 95% CI, see
    :func:`compare_schemes`) and every adaptive policy with the simulation criterion is
    within the tolerance of the better scheme. ``holds`` is the conjunction.

    Parameters
    ----------
    result : SimulationResult
    expect : ExpectSection, mapping or None
        The scenario's ``[expect]`` record (or its table: ``winners``, ``tie_tolerance``,
        ``claim``).
    """
    if isinstance(expect, Mapping):
        expect = ExpectSection(**ExpectSection.read("expect", expect)) if expect else None
    if expect is None or "round-robin" not in result.policies or \
            "predictive" not in result.policies:
        return None
    tolerance = expect.tie_tolerance
    # The paper's claim is about the scheme that knows the changes.
    adaptive = [name for name, details in zip(result.policies, result.policy_details)
                if details.get("criterion") == "simulation"
                and details.get("changes") != "detected"]
    phases = []
    for j, expected in enumerate(expect.winners):
        comparison = compare_schemes(result, j, tolerance)
        holds = comparison["close"] if expected == "tie" else \
            comparison["observed"] == expected
        entry = {"expected": expected, **comparison}
        means = result.phase_run_mean[:, :, j].mean(axis=1)
        best = min(means[result.index("round-robin")], means[result.index("predictive")])
        if expected != "tie":
            for name in adaptive:
                tracks = bool(means[result.index(name)] <= best * (1 + tolerance))
                entry[f"{name}_tracks_better"] = tracks
                holds = holds and tracks
        entry["holds"] = bool(holds)
        phases.append(entry)
    return {"claim": expect.claim, "tie_tolerance": tolerance, "phases": phases,
            "holds": all(p["holds"] for p in phases)}


#: Largest fleet whose summary lists tr Pbar of every system (larger ones: the distinct
#: values' range).
_LISTED_SYSTEMS = 1000


def sensing_summary(filter_error: np.ndarray) -> dict[str, Any]:
    """What a summary says about measuring sensors in one phase: ``tr Pbar_i``, the mean
    squared error of each sensor's own Kalman filter (part of every reported error), per
    system for fleets of up to 1000 systems, and its fleet mean and range."""
    values = np.asarray(filter_error, dtype=float)
    out: dict[str, Any] = {"filter_error_mean": float(values.mean()),
                           "filter_error_min": float(values.min()),
                           "filter_error_max": float(values.max())}
    if values.size <= _LISTED_SYSTEMS:
        out["filter_error"] = [float(v) for v in values]
    return out


#: Largest fleet for which the exact round-robin mean under loss is evaluated per system.
_MEAN_SYSTEMS = 2000


def analyse_model(parameters: SystemParameters, delta: float, slots_periodic: int,
                  slots_predictive: int, *, seed: np.random.SeedSequence | int = 0,
                  simulate_schemes: bool = True, channel: Any = None, reset: str = "noise",
                  order: str = "blocks", periodic: Mapping[str, Any] | None = None
                  ) -> dict[str, Any]:
    """Everything ``commsched advise`` reports about one model, JSON-ready.

    Per system the gain, the Assumption 1 check, the Prop. 1 bound, the exact periodic
    expectation at ``delta = 0`` just before a slot (ideal channel), the exact long-run
    mean of round-robin at ``delta = 0`` over the channel (where a closed form exists: the
    ideal and the Bernoulli channel) and that of the optimised periodic schedule
    (:func:`commsched.policies.optimise_schedule`); Lemma 1 in each variant; the
    simulated mean error of each scheme with its CI (over the channel); the verdict of
    each criterion.

    Parameters
    ----------
    parameters : SystemParameters
        The model (A, noise covariance and mean).
    delta : float
        Trigger threshold.
    slots_periodic, slots_predictive : int
        ``K_per`` and ``K_pred``.
    seed : int or SeedSequence
        Seed of the simulated comparison.
    simulate_schemes : bool
        Also simulate both schemes (the simulation criterion); bounds only otherwise.
    channel : Channel, optional
        The channel in force (default: ideal).
    reset : {"noise", "zero"}
        The reset convention.
    order : {"blocks", "circular"}
        Round-robin's order, for its exact mean.
    periodic : mapping, optional
        Options of the optimised periodic schedule (``slots``, ``cycle``, ``objective``;
        default: ``K_per`` slots and the defaults).
    """
    A, covariance = parameters.A, parameters.covariance
    bound_values = phase_bounds(parameters, delta, slots_periodic, slots_predictive)
    systems: list[dict[str, Any]] = []
    gains = bounds.gain(A, covariance, delta)
    holds = bounds.assumption1_holds(A, covariance)
    measurement = parameters.measurement
    period = bounds.periodic_period(parameters.systems, slots_periodic)
    if bound_values.get("periodic_worst") is not None:
        periodic_values = bounds.periodic_bound(A, covariance, delta, slots_periodic)
        if measurement is None:
            exact = bounds.periodic_expectation(A, covariance, slots_periodic,
                                                parameters.mean, reset=reset)
        else:      # the remote filter's exact expectation, ideal channel
            exact = intermittent_filter_expectation(A, covariance, *measurement,
                                                           period)[0]
    else:
        periodic_values = exact = np.full(parameters.systems, np.nan)
    shape = None if channel is None else channel.lower(parameters.systems)
    mean_note = None
    if shape is not None and not isinstance(shape, IndependentLoss):
        mean_note = f"no closed form for a {channel.kind!r} channel"
    elif parameters.systems > _MEAN_SYSTEMS:
        mean_note = f"not evaluated for more than {_MEAN_SYSTEMS} systems"
    elif np.any(parameters.mean):
        mean_note = "the closed form assumes zero-mean noise"
    elif measurement is not None and order == "circular" and \
            parameters.systems % slots_periodic:
        mean_note = "no closed form for the circular order with uneven slots"
    if mean_note is None and measurement is not None:
        loss = 0.0 if shape is None else shape.loss
        long_run = intermittent_filter_expectation(A, covariance, *measurement,
                                                          period, loss)[1]
    elif mean_note is None:
        loss = 0.0 if shape is None else shape.loss
        table = RoundRobin(slots_periodic, 0.0, order=order).table(parameters.systems)
        long_run = bounds.schedule_expectation(A, covariance, table, loss=loss, reset=reset)
    else:
        long_run = np.full(parameters.systems, np.nan)
    options = dict(periodic or {})
    optimiser = OptimisedPeriodic(options.pop("slots", slots_periodic), 0.0, **options)
    schedule = optimiser.schedule(parameters, channel, reset)
    offset = parameters.filter_error
    if offset is not None:
        # Measuring sensors: the true error adds the filter's own, tr Pbar, per system.
        periodic_values, exact, long_run = (periodic_values + offset, exact + offset,
                                            long_run + offset)
        schedule = dataclasses.replace(
            schedule, system_costs=schedule.system_costs + offset,
            round_robin_costs=schedule.round_robin_costs + offset)
    optimised = schedule.system_costs
    for i in range(parameters.systems):
        systems.append({"system": i, "gain": float(gains[i]),
                        "assumption1": bool(holds[i]),
                        **({} if offset is None else {"filter_error": float(offset[i])}),
                        "periodic_bound": float(periodic_values[i]),
                        "periodic_expectation_delta0": float(exact[i]),
                        "periodic_mean_delta0": float(long_run[i]),
                        "optimised_periodic_mean_delta0": float(optimised[i])})
    bound_choice, _ = bounds.bound_criterion(A, covariance, delta, slots_periodic,
                                             slots_predictive,
                                             filter_error=parameters.filter_error)
    verdict = {"bound": bound_choice}
    simulated = None
    if simulate_schemes:
        choice, simulated = simulation_criterion(parameters, delta, slots_periodic,
                                                 slots_predictive, seed=seed,
                                                 channel=channel, reset=reset)
        verdict["simulation"] = choice
    return {"systems": systems,
            "predictive_bound": {k: v for k, v in bound_values.items()
                                 if k.startswith("predictive")},
            "periodic_worst": bound_values.get("periodic_worst"),
            "periodic_mean": {"fleet_delta0": float(np.mean(long_run)),
                              "order": order, "reset": reset,
                              "channel": "ideal" if channel is None else channel.kind,
                              **({"note": mean_note} if mean_note else {})},
            "optimised_periodic": {"slots": optimiser.slots, **schedule.describe()},
            "simulated": simulated, "verdict": verdict}


def _phase_metadata(plant: Plant, scenario: Scenario, result: SimulationResult,
                    policies: list) -> list[dict[str, Any]]:
    delta, network = scenario.scenario.delta, scenario.network
    decisions: dict[str, dict[int, str]] = {}
    chosen: dict[str, dict[int, str]] = {}
    for policy, details in zip(policies, result.policy_details):
        # With detected changes the decisions are per run (DetectedAdaptive.describe).
        if isinstance(policy, Adaptive) and policy.changes == "known":
            steps = {d["step"]: d["choice"] for d in details["decisions"]}
            chosen[policy.name] = steps
            # The criteria's verdicts between the paper's two schemes.
            if policy.default_candidates:
                decisions.setdefault(policy.criterion, steps)
    out = []
    for start, _ in result.phases:
        parameters = plant.parameters(start)
        entry: dict[str, Any] = {"bounds": phase_bounds(
            parameters, delta, network.slots_periodic, network.slots_predictive)}
        if parameters.filter_error is not None:
            entry["sensing"] = sensing_summary(parameters.filter_error)
        bound_choice = bound_verdict(entry["bounds"])
        entry["criterion"] = {"bound": decisions.get("bound", {}).get(start, bound_choice)}
        if "simulation" in decisions:
            entry["criterion"]["simulation"] = decisions["simulation"][start]
        if chosen:
            entry["adaptive"] = {name: steps[start] for name, steps in chosen.items()}
        out.append(entry)
    return out


def run(scenario: Scenario | str, *, runs: int | None = None, seed: int | None = None,
        per_system: bool | None = None, traces: bool = False) -> SimulationResult:
    """Run a scenario (or a registered experiment by name) and analyse it.

    Parameters
    ----------
    scenario : Scenario or str
        A scenario, or the name of a registered experiment (``commsched list``).
    runs, seed : int, optional
        Override ``scenario.runs`` and ``scenario.seed``.
    per_system : bool, optional
        Keep per-system statistics (default: ``scenario.per_system``).
    traces : bool
        Keep full traces (memory grows with runs, steps and systems).

    Returns
    -------
    SimulationResult
        With ``metadata``: the experiment name, seed, resolved config, per-phase bounds
        and criterion verdicts, the paper check and ``reproduces_paper``.

    Examples
    --------
    >>> import commsched
    >>> result = commsched.run("paper-synthetic", runs=50)        # doctest: +SKIP
    >>> result.summary()["phases"][1]["mean_squared_error"]       # doctest: +SKIP
    """
    scenario = resolve(scenario, runs, seed)
    settings = scenario.scenario
    plant = build_plant(scenario)
    policies = build_policies(scenario)
    result = simulate(plant, policies, runs=settings.runs, steps=settings.steps,
                      seed=scenario_seed(scenario, 1),
                      per_system=settings.per_system if per_system is None else per_system,
                      traces=traces, **engine_options(scenario))
    check = paper_check(result, scenario.expect)
    metadata: dict[str, Any] = {
        "experiment": scenario.name,
        "seed": settings.seed,
        "description": settings.description,
        "reproduces_paper": None if check is None else check["holds"],
        "paper_check": check,
        "config": scenario.to_dict(),
        "phases": _phase_metadata(plant, scenario, result, policies),
    }
    # Plants may report on themselves (identification fit, balance checks): see Plant docs.
    report = getattr(plant, "report", None)
    if callable(report):
        metadata["plant"] = report()
        # A run whose plant left its operating range (a fallen pole) checks no claim.
        balance = metadata["plant"].get("balance", {})
        if metadata["plant"].get("valid") is False or balance.get("all_balanced") is False:
            metadata["reproduces_paper"] = False if check is not None else None
            metadata["invalid_run"] = ("the plant left its operating range (see "
                                       "plant.warnings); statistics are not comparable")
    return with_metadata(result, **metadata)
