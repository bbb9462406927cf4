"""From the per-run parts to one row per grid point and phase: who wins where.

The comparison is paired, as in :func:`commsched.experiments.compare_schemes`: every run
simulates all policies on the same noise (common random numbers), so the per-run
differences round-robin minus predictive get a Student-t 95% interval over the runs.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pandas as pd

from ..experiments.scenario import build_policies
from ..results import confidence_interval
from .spec import COMPARED, Sweep

__all__ = ["summarise"]


def _axis_column(value: Any) -> Any:
    """Scalars stay as they are; lists (e.g. per-system variances) become JSON text."""
    return value if isinstance(value, (bool, int, float, str)) else json.dumps(value)


def _interval(mean: Any, std: Any, runs: Any) -> tuple[np.ndarray, ...]:
    """Student-t 95% intervals of means over ``runs`` values each (NaN below 2)."""
    mean, std = np.asarray(mean, dtype=float), np.asarray(std, dtype=float)
    runs = np.asarray(runs, dtype=float)
    low, high = np.full(len(mean), np.nan), np.full(len(mean), np.nan)
    for count in np.unique(runs[np.isfinite(runs) & (runs >= 2)]):
        rows = runs == count       # one t quantile per distinct number of runs
        low[rows], high[rows] = confidence_interval(mean[rows], std[rows], int(count))
    return low, high


def _pair_columns(table: pd.DataFrame, errors: pd.DataFrame, groups: list[str]) -> None:
    """The paired comparison round-robin minus predictive triggering."""
    first, second = COMPARED
    difference = (errors[first] - errors[second]).groupby(level=groups)
    mean, std = difference.mean(), difference.std(ddof=1)
    low, high = _interval(mean, std, table["runs"])
    table["difference"] = mean
    table["difference_ci_low"], table["difference_ci_high"] = low, high
    larger = np.maximum(table[f"mean_squared_error[{first}]"],
                        table[f"mean_squared_error[{second}]"])
    with np.errstate(invalid="ignore", divide="ignore"):
        table["relative_difference"] = np.where(larger > 0, mean / larger, 0.0)
    finite = np.isfinite(mean) & np.isfinite(low) & np.isfinite(high)
    table["significant"] = finite & ((low > 0) | (high < 0))
    table["winner"] = np.select(
        [~np.isfinite(mean), table["significant"] & (low > 0),
         table["significant"] & (high < 0)],
        ["undecided (diverged)", second, first], default="tie")


def _best_columns(table: pd.DataFrame, errors: pd.DataFrame, groups: list[str],
                  policies: list[str]) -> None:
    """Which policy has the lowest mean, and whether it beats the runner-up.

    The margin is the paired mean difference runner-up minus best over the runs, with its
    Student-t 95% interval; ``best_significant`` when that interval excludes 0. A policy
    whose mean is not finite (it diverged) is never best unless every one diverged, then
    ``best`` is ``"undecided (diverged)"``.
    """
    means = np.column_stack([table[f"mean_squared_error[{p}]"].to_numpy() for p in policies])
    finite = np.isfinite(means)
    ranked = np.argsort(np.where(finite, means, np.inf), axis=1, kind="stable")
    names = np.asarray(policies, dtype=object)
    best, second = ranked[:, 0], ranked[:, 1]
    values = errors[policies].to_numpy()
    codes = table.index  # the (point, phase) of each row, in the table's order
    position = errors.index.droplevel([n for n in errors.index.names if n not in groups])
    row_of = pd.Series(np.arange(len(codes)), index=codes).reindex(position).to_numpy()
    pick = np.arange(len(values))
    margin = values[pick, second[row_of]] - values[pick, best[row_of]]
    grouped = pd.Series(margin, index=errors.index).groupby(level=groups)
    mean, std = grouped.mean().reindex(codes), grouped.std(ddof=1).reindex(codes)
    low, high = _interval(mean, std, table["runs"])
    decided = finite[np.arange(len(best)), best]
    table["best"] = np.where(decided, names[best], "undecided (diverged)")
    table["runner_up"] = names[second]
    table["best_margin"] = mean.to_numpy()
    table["best_margin_ci_low"], table["best_margin_ci_high"] = low, high
    table["best_significant"] = decided & np.isfinite(low) & (low > 0)


def _detection_columns(table: pd.DataFrame, runs: pd.DataFrame, groups: list[str]) -> None:
    """The sensors' detection per point and phase, from the rows of one detecting policy
    (the sensors are common to all): the fraction of the phase's changed systems detected,
    the mean delay over the detections with its 95% interval, and the false alarms per
    1000 tested system-steps (mean over runs, 95% interval)."""
    if "false_alarms_per_1000_system_steps" not in runs:
        return
    rows = runs[np.isfinite(runs["false_alarms_per_1000_system_steps"])]
    if rows.empty:
        return
    rows = rows[rows["policy"] == rows["policy"].iloc[0]]
    grouped = rows.groupby(groups)
    sums = grouped[["changed_systems", "detections", "detection_delay_sum",
                    "detection_delay_sum_sq"]].sum().reindex(table.index)
    count = sums["detections"].to_numpy(dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        table["detected_fraction"] = np.where(sums["changed_systems"] > 0,
                                              count / sums["changed_systems"], np.nan)
        mean = np.where(count > 0, sums["detection_delay_sum"] / count, np.nan)
        spread = np.where(count > 1, (sums["detection_delay_sum_sq"] - count * mean * mean)
                          / (count - 1), np.nan)
    std = np.sqrt(np.clip(spread, 0.0, None))
    table["detection_delay"] = mean
    table["detection_delay_ci_low"], table["detection_delay_ci_high"] = \
        _interval(mean, std, count)
    false = grouped["false_alarms_per_1000_system_steps"]
    mean = false.mean().reindex(table.index).to_numpy()
    std = false.std(ddof=1).reindex(table.index).to_numpy()
    table["false_alarms_per_1000_system_steps"] = mean
    table["false_alarms_ci_low"], table["false_alarms_ci_high"] = _interval(
        mean, std, false.size().reindex(table.index).to_numpy(dtype=float))


def summarise(sweep: Sweep, runs: pd.DataFrame, criteria: pd.DataFrame) -> pd.DataFrame:
    """One row per grid point and phase.

    Parameters
    ----------
    sweep : Sweep
    runs : DataFrame
        The ``runs`` dataset (columns :data:`commsched.sweeps.tasks.RUN_COLUMNS`).
    criteria : DataFrame
        The ``criteria`` dataset.

    Returns
    -------
    DataFrame
        Columns: ``point``, one column per axis (named by its path), ``phase``, ``start``,
        ``stop``, ``runs``; per policy ``mean_squared_error[<policy>]`` with ``ci_low[...]``,
        ``ci_high[...]`` and ``transmissions_per_step[...]``; the paired comparison
        ``difference`` (round-robin minus predictive, where the sweep has policies of
        those names), ``difference_ci_low``,
        ``difference_ci_high``, ``relative_difference`` (difference over the larger mean),
        ``significant`` (the 95% interval excludes 0) and ``winner`` (``"predictive"``,
        ``"round-robin"``, ``"tie"`` or ``"undecided (diverged)"``); the policy with the
        lowest mean ``best``, the ``runner_up``, the paired margin ``best_margin`` (runner-up
        minus best) with ``best_margin_ci_low``/``_high`` and ``best_significant`` (its 95%
        interval excludes 0); with policies that detect changes, the sensors'
        ``detected_fraction`` of the change at the phase's start, its mean
        ``detection_delay`` (``_ci_low``/``_ci_high``) and the
        ``false_alarms_per_1000_system_steps`` (``false_alarms_ci_low``/``_high``); then the
        criteria columns (``bound_choice``, ``simulation_choice``, the bounds and simulated
        means).
    """
    per_run = runs.set_index(["point", "phase", "run", "policy"])
    groups = ["point", "phase"]
    errors = per_run["mean_squared_error"].unstack("policy")
    # The scenario's order (round-robin, predictive, ...), not the parts' sorted order.
    order = [policy.name for policy in build_policies(sweep.base)]
    present = set(runs["policy"])
    policies = [name for name in order if name in present] + sorted(present - set(order))
    table = pd.DataFrame(index=errors.groupby(level=groups).size().index)
    table["runs"] = errors.groupby(level=groups).size()
    transmissions = per_run["chunk_transmissions_per_step"].unstack("policy")
    for policy in policies:
        grouped = errors[policy].groupby(level=groups)
        mean, std = grouped.mean(), grouped.std(ddof=1)
        low, high = _interval(mean, std, table["runs"])
        table[f"mean_squared_error[{policy}]"] = mean
        table[f"ci_low[{policy}]"], table[f"ci_high[{policy}]"] = low, high
        table[f"transmissions_per_step[{policy}]"] = \
            transmissions[policy].groupby(level=groups).mean()
    if all(name in policies for name in COMPARED):
        _pair_columns(table, errors, groups)
    if len(policies) > 1:        # a sweep of one policy (a detection map) has no best
        _best_columns(table, errors, groups, policies)
    _detection_columns(table, runs, groups)
    table = table.reset_index()

    axes = pd.DataFrame([{"point": i, **{path: _axis_column(v)
                                         for path, v in sweep.values(i).items()}}
                         for i in range(len(sweep.points))])
    phases = pd.DataFrame([
        {"point": i, "phase": j, "start": start, "stop": stop}
        for i, scenario in enumerate(sweep.points)
        for j, (start, stop) in enumerate(zip((0, *scenario.change_steps),
                                              (*scenario.change_steps,
                                               scenario.scenario.steps), strict=True))])
    extra = criteria.drop(columns=["start"])
    out = axes.merge(phases, on="point").merge(table, on=["point", "phase"]) \
        .merge(extra, on=["point", "phase"])
    return out.sort_values(["point", "phase"], ignore_index=True)
