"""The work of one sweep task: pure computation, no I/O, so it runs on any Dask worker.

Two kinds of task (see :class:`commsched.sweeps.Task`):

``compute_criteria``
    once per grid point: per phase, the paper's bound criterion (with Prop. 1 and every
    Lemma 1 variant), the simulation criterion, and the decisions of every adaptive policy
    of the scenario. Deterministic given its seeds.
``compute_runs``
    one chunk of Monte-Carlo runs of a grid point, all replicates in one engine call (the
    compiled engine where it applies). Per run, phase and policy: the mean squared error
    over the phase's steps and systems; per chunk, phase and policy the mean number of
    transmissions per step (the engines count transmissions per step, not per run); for
    detecting policies, the sensors' detection of the phase's change and the false alarms
    (:data:`DETECTION_COLUMNS`). Adaptive policies that know the changes follow the
    decisions of their point's criteria task (their ``decisions`` option), so every chunk
    of a point uses the same schedule.

Both return plain columns (``dict`` of arrays or a list of records) that the client writes.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..channels import channel_timeline
from ..criteria import bound_verdict, phase_bounds
from ..engine import simulate
from ..errors import CommschedError, DivergenceWarning
from ..experiments.scenario import Scenario, build_plant, build_policies, engine_options
from ..policies.adaptive import Adaptive
from ..policies.base import Policy

__all__ = ["CRITERIA_COLUMNS", "DETECTION_COLUMNS", "RUN_COLUMNS", "compute_criteria",
           "compute_runs"]

#: Of the change at the phase's start (if any) and the run, for detecting policies.
DETECTION_COLUMNS = ("changed_systems", "detections", "detection_delay_sum",
                     "detection_delay_sum_sq", "false_alarms_per_1000_system_steps")
#: Columns of a runs part, one row per (policy, run, phase) in that order.
RUN_COLUMNS = ("point", "chunk", "run", "phase", "policy", "mean_squared_error",
               "chunk_transmissions_per_step", *DETECTION_COLUMNS)
#: Columns of a criteria part, one row per phase.
CRITERIA_COLUMNS = (
    "point", "phase", "start", "bound_choice", "periodic_worst", "predictive_bound",
    "predictive_bound_printed", "predictive_bound_group_max", "assumption1_violations",
    "simulation_choice", "simulation_round_robin", "simulation_round_robin_ci_low",
    "simulation_round_robin_ci_high", "simulation_predictive", "simulation_predictive_ci_low",
    "simulation_predictive_ci_high", "simulation_objective", "simulation_horizon",
    "simulation_runs", "decisions")


def _decides_per_point(policy: Policy) -> bool:
    """An adaptive policy that knows the changes: it decides per grid point, the same for
    every chunk (one with detected changes decides per run, inside each chunk)."""
    return isinstance(policy, Adaptive) and policy.changes == "known"


def _settings(policy: Adaptive) -> tuple:
    """What an adaptive policy's decision depends on besides the model and the seed."""
    if policy.criterion == "bound":
        return ("bound", policy.variant, policy.candidate_key)
    return ("simulation", policy.horizon, policy.criterion_runs, policy.objective,
            policy.candidate_key)


def _simulation_reference(scenario: Scenario, policies: Sequence[Policy]) -> Adaptive:
    """The simulation criterion recorded per point: that of the scenario's first adaptive
    policy with the simulation criterion between the paper's two schemes, else the
    defaults of :class:`Adaptive`."""
    for policy in policies:
        if _decides_per_point(policy) and policy.criterion == "simulation" and \
                policy.default_candidates:
            return policy
    network = scenario.network
    return Adaptive(network.slots_periodic, network.slots_predictive, scenario.scenario.delta,
                    criterion="simulation")


def compute_criteria(scenario: Scenario, point: int,
                     seeds: Sequence[np.random.SeedSequence]) -> list[dict[str, Any]]:
    """The criteria of one grid point, one record per phase (keys: :data:`CRITERIA_COLUMNS`).

    Parameters
    ----------
    scenario : Scenario
        The grid point's scenario.
    point : int
        Its index (copied into the records).
    seeds : sequence of SeedSequence
        One per phase, for the simulation criterion and every adaptive policy.

    Returns
    -------
    list of dict
        ``bound_choice`` is the paper's criterion (Sec. 3.3: predictive iff the precise
        Lemma 1 bound is below the worst Prop. 1 bound); ``simulation_choice`` the
        simulation criterion (simulate both schemes on the model); ``decisions`` a JSON
        object mapping each adaptive policy's name to its choice for the phase.
    """
    plant = build_plant(scenario)
    policies = build_policies(scenario)
    adaptive = [p for p in policies if _decides_per_point(p)]
    reference = _simulation_reference(scenario, policies)
    delta = scenario.scenario.delta
    network = scenario.network
    starts = (0, *plant.change_steps)
    if len(seeds) != len(starts):
        raise CommschedError(f"compute_criteria: expected {len(starts)} seeds (one per "
                             f"phase), got {len(seeds)}")
    options = engine_options(scenario)
    timeline = channel_timeline(options.get("channel"))
    records = []
    for phase, start in enumerate(starts):
        parameters = plant.parameters(start)
        channel = [c for s, c in timeline if s <= start][-1]
        # Adaptive policies with equal settings share one decision (and its cost).
        decided: dict[tuple, tuple[str, dict[str, Any]]] = {}
        for policy in [reference, *(p for p in adaptive if p.decisions is None)]:
            if _settings(policy) not in decided:
                decided[_settings(policy)] = policy.decide(
                    parameters, seeds[phase], channel, options.get("reset", "noise"))
        values = phase_bounds(parameters, delta, network.slots_periodic,
                              network.slots_predictive)
        worst = values["periodic_worst"]
        bound_choice = bound_verdict(values)
        simulation_choice, simulated = decided[_settings(reference)]
        rr, pred = simulated["round-robin"], simulated["predictive"]
        records.append({
            "point": point, "phase": phase, "start": int(start),
            "bound_choice": bound_choice,
            "periodic_worst": np.nan if worst is None else float(worst),
            "predictive_bound": float(values["predictive"]),
            "predictive_bound_printed": float(values["predictive_printed"]),
            "predictive_bound_group_max": float(values["predictive_group_max"]),
            "assumption1_violations": int(values["assumption1_violations"]),
            "simulation_choice": simulation_choice,
            "simulation_round_robin": rr["mean"],
            "simulation_round_robin_ci_low": rr["ci95"][0],
            "simulation_round_robin_ci_high": rr["ci95"][1],
            "simulation_predictive": pred["mean"],
            "simulation_predictive_ci_low": pred["ci95"][0],
            "simulation_predictive_ci_high": pred["ci95"][1],
            "simulation_objective": simulated["objective"],
            "simulation_horizon": int(simulated["horizon"]),
            "simulation_runs": int(simulated["runs"]),
            "decisions": json.dumps({p.name: p.decisions[phase] if p.decisions is not None
                                     else decided[_settings(p)][0] for p in adaptive}),
        })
    return records


def _with_decisions(scenario: Scenario, criteria: Sequence[dict[str, Any]] | None
                    ) -> list[Policy]:
    """The scenario's policies, adaptive ones fixed to their point's decisions."""
    policies = build_policies(scenario)
    adaptive = {i: p.name for i, p in enumerate(policies) if _decides_per_point(p)}
    if not adaptive:
        return policies
    if criteria is None:
        raise CommschedError(f"compute_runs: policy {next(iter(adaptive.values()))!r} is "
                             "adaptive; its decisions come from the point's criteria, none "
                             "given")
    decided = [json.loads(record["decisions"]) for record in criteria]
    return build_policies(scenario.replace({
        f"policy.{i}.decisions": [phase[name] for phase in decided]
        for i, name in adaptive.items()}))


def compute_runs(scenario: Scenario, point: int, chunk: int, first_run: int, runs: int,
                 seed: np.random.SeedSequence,
                 criteria: Sequence[dict[str, Any]] | None = None) -> dict[str, np.ndarray]:
    """Simulate one chunk of runs of a grid point, every policy, one engine call.

    Parameters
    ----------
    scenario : Scenario
        The grid point's scenario.
    point, chunk, first_run, runs : int
        The task (:class:`commsched.sweeps.Task`); rows are numbered ``first_run ..``.
    seed : SeedSequence
        The chunk's seed (:meth:`commsched.sweeps.Sweep.runs_seed`).
    criteria : list of dict, optional
        The point's :func:`compute_criteria` records; required when the scenario has
        adaptive policies.

    Returns
    -------
    dict of ndarray
        The columns :data:`RUN_COLUMNS`, ``P * runs * phases`` rows in (policy, run, phase)
        order. ``chunk_transmissions_per_step`` is the chunk's mean over runs, repeated on
        each of its runs' rows (so a plain mean over rows weights chunks by their runs).
        Diverged runs hold non-finite errors.
    """
    plant = build_plant(scenario)
    policies = _with_decisions(scenario, criteria)
    steps = scenario.scenario.steps
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DivergenceWarning)  # kept as non-finite values
        result = simulate(plant, policies, runs=runs, steps=steps, seed=seed,
                          **engine_options(scenario))
    P, R, J = result.phase_run_mean.shape
    transmissions = np.array([result.transmissions[:, start:stop].mean(axis=1)
                              for start, stop in result.phases]).T       # (P, J)
    rows = P * R * J
    detection = _detection_columns(result, R, J)
    return {
        "point": np.full(rows, point, dtype=np.int32),
        "chunk": np.full(rows, chunk, dtype=np.int32),
        "run": np.tile(np.repeat(np.arange(first_run, first_run + R, dtype=np.int32), J), P),
        "phase": np.tile(np.arange(J, dtype=np.int32), P * R),
        "policy": np.repeat(np.array(result.policies, dtype=object), R * J),
        "mean_squared_error": result.phase_run_mean.reshape(-1),
        "chunk_transmissions_per_step": np.repeat(transmissions[:, None, :], R,
                                                  axis=1).reshape(-1),
        **detection,
    }


def _detection_columns(result: Any, runs: int, phases: int) -> dict[str, np.ndarray]:
    """The sensors' detection per (policy, run, phase) row: of the change at the phase's
    start, the systems it changed, how many of them the run detected and the sums of
    their delays (and squares); the run's false alarms per 1000 tested system-steps.
    The sensors are common to the detecting policies; the other policies' rows hold NaN."""
    P = len(result.policies)
    shape = (P, runs, phases)
    out = {name: np.full(shape, np.nan) for name in DETECTION_COLUMNS}
    found = result.detection_per_run
    if found is None:
        return {name: values.reshape(-1) for name, values in out.items()}
    by_step = {change["step"]: change["delays"] for change in found["changes"]}
    columns = np.zeros((4, runs, phases))
    for j, (start, _) in enumerate(result.phases):
        delays = by_step.get(start)
        if delays is not None:
            hit = np.isfinite(delays)
            columns[0, :, j] = delays.shape[1]
            columns[1, :, j] = hit.sum(axis=1)
            columns[2, :, j] = np.where(hit, delays, 0.0).sum(axis=1)
            columns[3, :, j] = np.where(hit, delays * delays, 0.0).sum(axis=1)
    false = np.repeat(found["false_alarms_per_1000_system_steps"][:, None], phases, axis=1)
    for p, name in enumerate(result.policies):
        if name in (result.detection or {}):
            for k, column in enumerate(DETECTION_COLUMNS[:4]):
                out[column][p] = columns[k]
            out["false_alarms_per_1000_system_steps"][p] = false
    return {name: values.reshape(-1) for name, values in out.items()}
