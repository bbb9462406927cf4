"""Result containers: statistics of a simulation, their summary, files and figure.

Axis order everywhere: ``[policy, run, step, system]`` (axes a statistic has averaged over
are dropped, e.g. ``mean`` is ``[policy, step]``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import progress
from .plotting import plot_mean_squared_error, save_figure
from .version import __version__

__all__ = ["SimulationResult", "confidence_interval", "load"]

SUMMARY_FILE = "summary.json"
TIMESERIES_FILE = "timeseries.parquet"
ARRAYS_FILE = "statistics.npz"
#: Largest total size of the arrays that ``save`` compresses.
_COMPRESS_BYTES = 8 << 20


def _t_quantile(runs: int) -> float:
    # scipy.special loads on the first interval (``import commsched`` does not load scipy);
    # it is a third of scipy.stats's import time, and this is all we need of it.
    from scipy.special import stdtrit
    return float(stdtrit(runs - 1, 0.975)) if runs > 1 else math.nan


def confidence_interval(mean: np.ndarray, std: np.ndarray,
                        runs: int) -> tuple[np.ndarray, np.ndarray]:
    """95% Student-t interval of a mean over ``runs`` independent replicates."""
    half = _t_quantile(runs) * np.asarray(std) / math.sqrt(runs)
    return mean - half, mean + half


def jsonable(value: Any) -> Any:
    """Make ``value`` JSON-serialisable: numpy scalars and arrays, NaN/inf as null."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Statistics of one simulation of several policies on one plant.

    Attributes
    ----------
    policies : tuple of str
        Policy names, in the order of the leading axis.
    runs, steps : int
        Replicates ``R`` and horizon ``T``.
    phase_starts : tuple of int
        First step of each phase (0 and the change steps).
    mean, std : ndarray, shape (P, T)
        Mean over runs (and its standard deviation across runs) of the mean over systems
        of ``||e_i(k)||^2``.
    transmissions : ndarray, shape (P, T)
        Mean number of transmissions (attempts) per step.
    delivered : ndarray, shape (P, T), optional
        Mean number of delivered messages per step (None: every transmission delivered,
        for results saved before channels existed).
    phase_run_mean : ndarray, shape (P, R, phases)
        Per run, the mean over a phase's steps and all systems.
    phase_system_mean : ndarray, shape (P, phases, N)
        Per system, the mean over a phase's steps and all runs.
    system_mean : ndarray, shape (P, T, N), optional
        Mean over runs per step and system (``per_system=True``).
    squared_error, transmit : ndarray, shape (P, R, T, N), optional
        Full traces (``traces=True``).
    delivered_traces : ndarray of bool, shape (P, R, T, N), optional
        Which transmissions were delivered (``traces=True`` with a lossy channel).
    collisions : ndarray, shape (P, T), optional
        Mean number of messages lost to contention per step (random access only).
    diverged_step : ndarray of int, shape (P,)
        First step with a non-finite error, -1 where the policy did not diverge.
    policy_details : tuple of dict
        What each policy reports about itself (e.g. the adaptive policy's decisions).
    metadata : dict
        Experiment information added by :func:`commsched.run` (name, seed, resolved
        scenario, per-phase bounds and criteria, the paper check).
    engine : {"numpy", "numba"}, optional
        The engine that ran the simulation.
    engine_note : str, optional
        Why the compiled engine did not run it, when it did not.
    detection : dict, optional
        Per policy that detects changes (``changes = "detected"``), the detection of each
        change, false alarms, re-identifications and announcements
        (:func:`commsched.detection.detection_statistics`): the ``detection`` block of
        ``summary.json``.
    detection_per_run : dict, optional
        The sensors' detection per run (:meth:`commsched.detection.DetectionRun.per_run`):
        each declared change's delays, (R, M) with NaN where a system was not detected,
        and the false alarms per 1000 tested system-steps, (R,). Not saved.
    gusts : list of dict, optional
        The simulation's gusts (step, stop, duration, scale, count or systems, mean); None
        without gusts.
    run_step_mean : ndarray, shape (P, R, T), optional
        Per run, the mean over systems of ``||e_i(k)||^2`` at each step (kept with gusts).
    gust_ages : tuple of ndarray, optional
        Per gust, shape (P, A): the system-steps of the gust (over all runs) by the age of
        the system's information at the step. Not saved.
    stale_age : int, optional
        The round-robin cycle ``ceil(N / K_per)``: information older than this is stale.
    gust_report : list of dict, optional
        The ``gusts`` block of a loaded ``summary.json`` (:meth:`gust_statistics` of the
        saved result).
    """

    policies: tuple[str, ...]
    runs: int
    steps: int
    phase_starts: tuple[int, ...]
    mean: np.ndarray
    std: np.ndarray
    transmissions: np.ndarray
    phase_run_mean: np.ndarray
    phase_system_mean: np.ndarray
    system_mean: np.ndarray | None = None
    squared_error: np.ndarray | None = None
    transmit: np.ndarray | None = None
    delivered: np.ndarray | None = None
    delivered_traces: np.ndarray | None = None
    collisions: np.ndarray | None = None
    diverged_step: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    policy_details: tuple[dict, ...] = ()
    metadata: dict = field(default_factory=dict)
    engine: str | None = None
    engine_note: str | None = None
    detection: dict | None = None
    detection_per_run: dict | None = None
    gusts: list | None = None
    run_step_mean: np.ndarray | None = None
    gust_ages: tuple | None = None
    stale_age: int | None = None
    gust_report: list | None = None

    # -- derived statistics -------------------------------------------------------------
    @property
    def ci_low(self) -> np.ndarray:
        """Lower end of the 95% confidence interval of ``mean``, shape (P, T)."""
        return confidence_interval(self.mean, self.std, self.runs)[0]

    @property
    def ci_high(self) -> np.ndarray:
        """Upper end of the 95% confidence interval of ``mean``, shape (P, T)."""
        return confidence_interval(self.mean, self.std, self.runs)[1]

    @property
    def phases(self) -> list[tuple[int, int]]:
        """``(start, stop)`` of each phase."""
        bounds = [*self.phase_starts, self.steps]
        return list(zip(bounds[:-1], bounds[1:]))

    @property
    def diverged(self) -> dict[str, bool]:
        """Whether each policy's errors overflowed or became NaN."""
        return {name: bool(s >= 0) for name, s in zip(self.policies, self.diverged_step)}

    def index(self, policy: str) -> int:
        """Position of ``policy`` on the leading axis."""
        try:
            return self.policies.index(policy)
        except ValueError:
            raise KeyError(f"no policy {policy!r}; have {list(self.policies)}") from None

    def phase_statistics(self) -> list[dict[str, Any]]:
        """Per phase and policy: the mean squared error with its 95% CI over runs, the worst
        system and the mean transmissions per step."""
        out = []
        for j, (start, stop) in enumerate(self.phases):
            per_run = self.phase_run_mean[:, :, j]
            with np.errstate(invalid="ignore", over="ignore"):  # diverged policies
                mean = per_run.mean(axis=1)
                std = (per_run.std(axis=1, ddof=1) if self.runs > 1
                       else np.full(len(mean), np.nan))
                low, high = confidence_interval(mean, std, self.runs)
            worst = np.nanargmax(np.where(np.isfinite(self.phase_system_mean[:, j]),
                                          self.phase_system_mean[:, j], np.inf), axis=1)
            out.append({
                "start": start,
                "stop": stop,
                "mean_squared_error": {
                    name: {"mean": mean[p], "ci95": [low[p], high[p]]}
                    for p, name in enumerate(self.policies)},
                "worst_system": {
                    name: {"system": int(worst[p]),
                           "mean_squared_error": self.phase_system_mean[p, j, worst[p]]}
                    for p, name in enumerate(self.policies)},
                "transmissions_per_step": {
                    name: self.transmissions[p, start:stop].mean()
                    for p, name in enumerate(self.policies)},
                **self._delivery(slice(start, stop)),
            })
        return out

    def gust_statistics(self, recovery: int | None = None) -> list[dict[str, Any]] | None:
        """Per gust and policy: the mean squared error during the gust and over it and the
        ``recovery`` steps after it (default: the gust's duration), each with its 95% CI
        over runs; the level before it (the mean over the ``duration`` steps before the
        gust, or fewer after a previous gust); the staleness (the largest age of any
        system's information during the gust, and the share of system-steps with an age
        above the round-robin cycle ``ceil(N / K_per)``); and the recovery time: the steps
        after the gust until the mean error (over systems and runs) is back within 10% of
        its level before it (None if it is not within the horizon, or there is no level
        before a gust at step 0). None without gusts.

        Parameters
        ----------
        recovery : int, optional
            Steps after each gust in the second window.
        """
        if self.gusts is None:
            return self.gust_report
        out = []
        previous_stop = 0
        for index, gust in enumerate(self.gusts):
            start, stop, duration = gust["step"], gust["stop"], gust["duration"]
            after = duration if recovery is None else int(recovery)
            end = min(stop + after, self.steps)
            before_start = max(previous_stop, start - duration)
            previous_stop = stop
            entry: dict[str, Any] = {**gust, "recovery_window": end - stop, "policies": {}}
            for p, name in enumerate(self.policies):
                level = (float(self.mean[p, before_start:start].mean())
                         if start > before_start else None)
                recovered = None
                if level is not None:
                    within = np.flatnonzero(self.mean[p, stop:] <= 1.1 * level)
                    recovered = int(within[0]) if within.size else None
                stats: dict[str, Any] = {
                    "mean_squared_error": self._window(p, start, stop),
                    "with_recovery": self._window(p, start, end),
                    "before": level,
                    "recovery_steps": recovered}
                if self.gust_ages is not None:
                    histogram = self.gust_ages[index][p]
                    ages = np.flatnonzero(histogram)
                    total = histogram.sum()
                    stats["max_age"] = int(ages[-1]) if ages.size else 0
                    stats["stale_share"] = (float(histogram[self.stale_age + 1:].sum() / total)
                                            if total else 0.0)
                entry["policies"][name] = stats
            if self.stale_age is not None:
                entry["stale_age"] = self.stale_age
            out.append(entry)
        return out

    def _window(self, policy: int, start: int, stop: int) -> dict[str, Any]:
        """Mean over runs of each run's mean over steps ``start .. stop - 1`` and all
        systems, with its 95% CI (from ``run_step_mean``)."""
        if self.run_step_mean is None or stop <= start:
            return {"mean": None, "ci95": [None, None]}
        with np.errstate(invalid="ignore", over="ignore"):
            per_run = self.run_step_mean[policy, :, start:stop].mean(axis=1)
            mean = float(per_run.mean())
            std = float(per_run.std(ddof=1)) if self.runs > 1 else math.nan
        low, high = confidence_interval(mean, std, self.runs)
        return {"mean": mean, "ci95": [float(low), float(high)]}

    @property
    def delivered_per_step(self) -> np.ndarray:
        """Mean number of delivered messages per step, shape (P, T)."""
        return self.transmissions if self.delivered is None else self.delivered

    def _delivery(self, steps: slice) -> dict[str, Any]:
        """``delivered_per_step`` and ``loss_rate`` (lost / attempted; None without
        attempts) over some steps, per policy."""
        attempted = self.transmissions[:, steps].sum(axis=1)
        delivered = self.delivered_per_step[:, steps].sum(axis=1)
        count = self.transmissions[:, steps].shape[1]
        out = {
            "delivered_per_step": {name: delivered[p] / max(count, 1)
                                   for p, name in enumerate(self.policies)},
            "loss_rate": {name: (1.0 - delivered[p] / attempted[p] if attempted[p] > 0
                                 else None) for p, name in enumerate(self.policies)},
        }
        if self.collisions is not None:
            out["collisions_per_step"] = {name: self.collisions[p, steps].mean()
                                          for p, name in enumerate(self.policies)}
        return out

    def summary(self) -> dict[str, Any]:
        """The content of ``summary.json``, JSON-ready."""
        meta = dict(self.metadata)
        phase_extras = meta.pop("phases", None) or [{} for _ in self.phases]
        phases = [{**stats, **extra}
                  for stats, extra in zip(self.phase_statistics(), phase_extras)]
        summary = {
            "experiment": meta.pop("experiment", None),
            "version": __version__,
            "seed": meta.pop("seed", None),
            "runs": self.runs,
            "steps": self.steps,
            "reproduces_paper": meta.pop("reproduces_paper", None),
            # Always present, null for a result not built from a scenario.
            "config": meta.pop("config", None),
            **meta,
            "policies": list(self.policies),
            "phases": phases,
            "transmissions_per_step": {name: self.transmissions[p].mean()
                                       for p, name in enumerate(self.policies)},
            **self._delivery(slice(None)),
            "diverged": self.diverged,
            "diverged_step": {name: (int(s) if s >= 0 else None)
                              for name, s in zip(self.policies, self.diverged_step)},
            "policy_details": {name: d for name, d in zip(self.policies, self.policy_details)
                               if d},
        }
        if self.detection:
            summary["detection"] = self.detection
        gusts = self.gust_statistics()
        if gusts is not None:
            summary["gusts"] = gusts
        return jsonable(summary)

    # -- tables ---------------------------------------------------------------------------
    def to_frame(self, per_system: bool = False):
        """Tidy :class:`pandas.DataFrame`, one row per policy and step (and system).

        Columns: ``policy``, ``step``, ``mean_squared_error`` (mean over systems and
        runs), ``ci_low``, ``ci_high``, ``transmissions`` (mean per step), and
        ``delivered`` (mean per step) where a channel can lose messages. With
        ``per_system=True`` one row per policy, step and system: the same columns, with
        the same meaning (the fleet's, repeated on each system's row), plus ``system`` and
        ``system_mean_squared_error`` (that system's mean over runs).
        """
        # pandas loads only for a frame (``import commsched`` does not load it).
        import pandas as pd
        return pd.DataFrame(self._columns(per_system))

    def phase_frame(self):
        """Tidy :class:`pandas.DataFrame` of :meth:`phase_statistics`, one row per phase and
        policy.

        Columns: ``phase`` (0-based), ``start`` and ``stop`` (its steps, ``stop``
        excluded), ``policy``, ``mean_squared_error`` (mean over the phase's steps, the
        systems and the runs) with ``ci_low`` and ``ci_high`` (its 95% confidence interval
        over runs), and ``transmissions`` (mean per step).
        """
        # pandas loads only for a frame (``import commsched`` does not load it).
        import pandas as pd
        rows = [{"phase": j, "start": phase["start"], "stop": phase["stop"], "policy": name,
                 "mean_squared_error": entry["mean"], "ci_low": entry["ci95"][0],
                 "ci_high": entry["ci95"][1],
                 "transmissions": phase["transmissions_per_step"][name]}
                for j, phase in enumerate(self.phase_statistics())
                for name, entry in phase["mean_squared_error"].items()]
        return pd.DataFrame(rows)

    def _columns(self, per_system: bool) -> dict[str, np.ndarray]:
        """The columns of :meth:`to_frame`, as arrays."""
        P, T = self.mean.shape
        low, high = confidence_interval(self.mean, self.std, self.runs)
        columns = {
            "policy": np.repeat(np.array(self.policies, dtype=object), T),
            "step": np.tile(np.arange(T), P),
            "mean_squared_error": self.mean.reshape(-1),
            "ci_low": low.reshape(-1),
            "ci_high": high.reshape(-1),
            "transmissions": self.transmissions.reshape(-1),
            **({} if self.delivered is None else {"delivered": self.delivered.reshape(-1)}),
        }
        if not per_system:
            return columns
        if self.system_mean is None:
            raise ValueError("per-system statistics were not recorded; simulate with "
                             "per_system=True (CLI: --per-system)")
        N = self.system_mean.shape[2]
        wide = {name: np.repeat(values, N) for name, values in columns.items()}
        return {"policy": wide.pop("policy"), "step": wide.pop("step"),
                "system": np.tile(np.arange(N), P * T), **wide,
                "system_mean_squared_error": self.system_mean.reshape(-1)}

    # -- files ----------------------------------------------------------------------------
    def save(self, directory: str | Path, *, figure: bool = True) -> Path:
        """Write ``summary.json``, ``timeseries.parquet``, ``statistics.npz`` and, with
        ``figure``, ``figure.png`` and ``figure.pdf`` into ``directory``.

        The time series is :meth:`to_frame`: one row per policy and step, or, when
        per-system statistics were recorded, one row per policy, step and system (with
        ``system`` and ``system_mean_squared_error``). The arrays are compressed while
        they are small (large per-system arrays of floats compress poorly and slowly).
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        with progress.task("saving", 4 if figure else 3, unit="file") as advance:
            # Written with pyarrow from the arrays: what to_frame().to_parquet() writes,
            # without building the frame (or importing pandas) first.
            import pyarrow as pa
            import pyarrow.parquet as pq
            columns = self._columns(per_system=self.system_mean is not None)
            table = pa.table({name: pa.array(values) for name, values in columns.items()})
            del columns
            pq.write_table(table, directory / TIMESERIES_FILE)
            del table
            advance(1)
            arrays = {name: getattr(self, name) for name in (
                "mean", "std", "transmissions", "delivered", "collisions", "phase_run_mean",
                "phase_system_mean", "system_mean", "diverged_step", "run_step_mean")
                if getattr(self, name) is not None}
            small = sum(a.nbytes for a in arrays.values()) <= _COMPRESS_BYTES
            (np.savez_compressed if small else np.savez)(directory / ARRAYS_FILE, **arrays)
            advance(1)
            (directory / SUMMARY_FILE).write_text(json.dumps(self.summary(), indent=2) + "\n")
            advance(1)
            if figure:
                save_figure(self, directory)
                advance(1)
        return directory

    def plot(self, ax=None, **kwargs):
        """Plot the mean squared error per step with 95% bands (see
        :func:`commsched.plotting.plot_mean_squared_error`)."""
        return plot_mean_squared_error(self, ax=ax, **kwargs)


def load(directory: str | Path) -> SimulationResult:
    """Load a result written by :meth:`SimulationResult.save`.

    Statistics come back exactly; traces are not saved. ``metadata`` holds the summary's
    experiment fields (``experiment``, ``seed``, ``config``, ...).

    Parameters
    ----------
    directory : str or Path
        A folder written by :meth:`SimulationResult.save`.
    """
    directory = Path(directory)
    summary = json.loads((directory / SUMMARY_FILE).read_text())
    with np.load(directory / ARRAYS_FILE) as data:
        arrays = {k: data[k] for k in data.files}
    details = summary.get("policy_details", {})
    metadata = {k: v for k, v in summary.items() if k not in {
        "version", "runs", "steps", "policies", "phases", "transmissions_per_step",
        "delivered_per_step", "loss_rate", "collisions_per_step", "diverged",
        "diverged_step", "policy_details", "detection", "gusts"}}
    metadata["phases"] = [{k: v for k, v in phase.items() if k not in {
        "start", "stop", "mean_squared_error", "worst_system", "transmissions_per_step",
        "delivered_per_step", "loss_rate", "collisions_per_step"}}
        for phase in summary["phases"]]
    return SimulationResult(
        policies=tuple(summary["policies"]), runs=summary["runs"], steps=summary["steps"],
        phase_starts=tuple(p["start"] for p in summary["phases"]),
        mean=arrays["mean"], std=arrays["std"], transmissions=arrays["transmissions"],
        delivered=arrays.get("delivered"), collisions=arrays.get("collisions"),
        phase_run_mean=arrays["phase_run_mean"], phase_system_mean=arrays["phase_system_mean"],
        system_mean=arrays.get("system_mean"), diverged_step=arrays["diverged_step"],
        policy_details=tuple(details.get(name, {}) for name in summary["policies"]),
        metadata=metadata, detection=summary.get("detection"),
        run_step_mean=arrays.get("run_step_mean"), gust_report=summary.get("gusts"))


def with_metadata(result: SimulationResult, **metadata: Any) -> SimulationResult:
    """A copy of ``result`` with ``metadata`` merged in."""
    return replace(result, metadata={**result.metadata, **metadata})
