"""Sweep files: a base scenario plus a ``[sweep]`` table, validated once, and the task list.

A sweep file is a scenario file with one more table::

    [sweep]
    seed = 7                 # Monte-Carlo seed of the whole sweep (default: scenario.seed)
    runs_per_task = 100      # replicates simulated together in one task (default: sized)
    [sweep.axes]             # dotted scenario paths -> values; the grid is their product
    "noise.fraction" = [0.05, 0.1, 0.2]
    "noise.ratio" = [1, 10, 100]
    [sweep.plot]             # optional: what the phase diagram shows
    x = "noise.fraction"
    y = "noise.ratio"
    phase = 0
    scale = "relative"       # or "absolute"
    show = "difference"      # or "best": which policy has the lowest error, per cell

Grid points are numbered in the order of :func:`itertools.product` over the axes in file
order (the last axis varies fastest). Every point is validated as a full scenario before
anything runs; a value that makes a scenario invalid is refused naming the axis and value.

Seeds (same seed, same numbers whatever the workers): the runs of chunk
``c`` of point ``p`` use ``SeedSequence(seed, spawn_key=(0, p, c))``, the simulation
criterion of phase ``j`` of point ``p`` uses ``SeedSequence(seed, spawn_key=(1, p, j))``.
Random matrices (``dynamics.kind = "random-uniform"``) come from ``scenario.seed`` as in
:func:`commsched.run`, so every grid point sees the same draw unless ``scenario.seed`` is an
axis.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..experiments.scenario import Scenario, build_policies, read_toml
from ..experiments.sweep_table import (
    Axis,
    PlotSettings,
    SweepSection,
    axis_field,
    canonical,
)
from ..policies.base import detects_changes
from ..seeding import stream

__all__ = ["Axis", "PlotSettings", "SweepSection", "Sweep", "Task", "load_sweep"]

#: Version of the output layout and of the seeding scheme; part of the sweep digest.
FORMAT = 1
#: Policies every sweep compares (the phase diagram is round-robin minus predictive).
COMPARED = ("round-robin", "predictive")
#: Default task size in system-steps (runs x steps x systems x policies): about 0.15 s in
#: the compiled engine (5e7 system-steps/s measured) and 0.5 s in numpy (1.5e7). The fixed
#: cost of a task measured on the 2-core machine is about 15 ms (Dask about 4 ms, writing
#: and fsyncing its part about 4 ms, the engine's cost per call about 7 ms), so it stays
#: near 10% or below, and a sweep still has many tasks to spread over the workers.
TASK_SYSTEM_STEPS = 8_000_000
_STREAM_RUNS, _STREAM_CRITERIA = 0, 1


@dataclass(frozen=True)
class Task:
    """One unit of work: the criteria of a grid point, or one chunk of its runs.

    Attributes
    ----------
    kind : {"criteria", "runs"}
    point : int
        Grid point index.
    chunk : int
        Chunk index within the point (``-1`` for a criteria task).
    first_run, runs : int
        Replicates ``first_run .. first_run + runs - 1`` of the point (runs tasks).
    """

    kind: str
    point: int
    chunk: int = -1
    first_run: int = 0
    runs: int = 0

    @property
    def id(self) -> str:
        """Stable name, also the part file's name: ``p000012-c0003`` or ``p000012-criteria``."""
        if self.kind == "criteria":
            return f"p{self.point:06d}-criteria"
        return f"p{self.point:06d}-c{self.chunk:04d}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for the manifest."""
        return {"id": self.id, "kind": self.kind, "point": self.point, "chunk": self.chunk,
                "first_run": self.first_run, "runs": self.runs}


def _sweepable(scenario: Scenario, show: str = "difference") -> Scenario:
    """Check what a sweep needs beyond a valid scenario; return the scenario."""
    runs = scenario.scenario.runs
    if runs < 2:
        raise ConfigError(f"scenario.runs: expected at least 2 runs per grid point (the "
                          f"phase diagram's confidence intervals need them), got {runs}")
    policies = build_policies(scenario)
    names = [policy.name for policy in policies]
    if show == "detection":
        if not any(detects_changes(p) for p in policies):
            raise ConfigError(f"policy: sweep.plot.show = 'detection' maps the sensors' "
                              f"detection; expected a policy with changes = \"detected\", "
                              f"got {names}")
        if not scenario.change_steps:
            raise ConfigError("change: sweep.plot.show = 'detection' maps the detection of "
                              "a change; expected at least one [[change]]")
        return scenario
    if show == "best":
        if len(names) < 2:
            raise ConfigError(f"policy: sweep.plot.show = 'best' compares policies; "
                              f"expected at least 2, got {names}")
        return scenario
    missing = [name for name in COMPARED if name not in names]
    if missing:
        raise ConfigError(f"policy: a sweep compares round-robin and predictive triggering; "
                          f"expected policies named {' and '.join(map(repr, COMPARED))}, "
                          f"missing {', '.join(map(repr, missing))} (have {names}); or set "
                          f"sweep.plot.show = \"best\" to map which policy is best")
    return scenario


def _check_point(base: Scenario, assignment: dict[str, Any], point: int,
                 show: str = "difference") -> Scenario:
    """The scenario of one grid point, or a ConfigError naming the axis and value."""
    try:
        return _sweepable(base.replace(assignment), show)
    except ConfigError as exc:
        if not assignment:
            raise
        # Name the axis value that is invalid on its own if there is one; otherwise the
        # combination is at fault (e.g. K_pred > K_per only with both axes' values).
        for path, value in assignment.items():
            try:
                _sweepable(base.replace({path: value}), show)
            except ConfigError as alone:
                raise ConfigError(f"{axis_field(path)} = {value!r}: makes the scenario "
                                  f"invalid: {alone}") from None
        combination = ", ".join(f"{p} = {v!r}" for p, v in assignment.items())
        raise ConfigError(f"sweep.axes: grid point {point} ({combination}) makes the "
                          f"scenario invalid: {exc}") from None


def _default_runs_per_task(base: Scenario) -> int:
    settings = base.scenario
    cost = settings.steps * settings.systems * len(base.policy)
    target = max(1, TASK_SYSTEM_STEPS // cost)
    # Equal chunks (e.g. 2 x 100 rather than 166 + 34) keep the task times even.
    chunks = math.ceil(settings.runs / target)
    return math.ceil(settings.runs / chunks)


def _parse_plot(raw: Any, axes: tuple[Axis, ...], phases: int) -> PlotSettings:
    given = PlotSettings(**PlotSettings.read("sweep.plot", raw))
    paths = [axis.path for axis in axes]
    chosen = {}
    for key, default in (("x", 0), ("y", 1)):
        value = getattr(given, key)
        if value is None:
            value = paths[default] if len(paths) > default else None
        elif value not in paths:
            raise ConfigError(f"sweep.plot.{key}: expected one of the axes "
                              f"{', '.join(map(repr, paths)) or '(none)'}, got {value!r}")
        chosen[key] = value
    if chosen["x"] is not None and chosen["x"] == chosen["y"]:
        raise ConfigError(f"sweep.plot.y: expected an axis other than sweep.plot.x = "
                          f"{chosen['x']!r}, got the same")
    if chosen["y"] is not None and chosen["x"] is None:
        raise ConfigError("sweep.plot.x: required when sweep.plot.y is given")
    if given.phase >= phases:
        raise ConfigError(f"sweep.plot.phase: expected a phase in 0..{phases - 1} (every "
                          f"grid point has {phases} phases), got {given.phase}")
    return PlotSettings(chosen["x"], chosen["y"], given.phase, given.scale, given.show)


@dataclass(frozen=True, eq=False)
class Sweep:
    """A validated sweep: base scenario, axes, seed, task size and the scenario per point.

    Make one with :meth:`from_dict` or :func:`load_sweep`.

    Attributes
    ----------
    base : Scenario
        The scenario without the ``[sweep]`` table.
    axes : tuple of Axis
    seed : int
        Monte-Carlo seed of the sweep.
    runs_per_task : int
        Replicates per runs task (the last chunk of a point may be smaller).
    plot : PlotSettings
    points : tuple of Scenario
        The validated scenario of every grid point, in grid order.
    source : str or None
        The file it was read from.
    """

    base: Scenario
    axes: tuple[Axis, ...]
    seed: int
    runs_per_task: int
    plot: PlotSettings
    points: tuple[Scenario, ...]
    source: str | None = None

    @classmethod
    def from_dict(cls, mapping: Mapping[str, Any], source: str | None = None) -> Sweep:
        """Validate a parsed sweep file (a scenario mapping with a ``sweep`` table).

        Raises
        ------
        ConfigError
            naming the field (``sweep.axes."network.slots_predictive" = 20: ...``).
        """
        raw = dict(mapping)
        table = raw.pop("sweep", None)
        if table is None:
            raise ConfigError("sweep: required table is missing; a sweep file is a scenario "
                              "plus a [sweep] table with [sweep.axes]")
        settings = SweepSection(**SweepSection.read("sweep", table))
        base = Scenario.from_dict(raw)
        seed = base.scenario.seed if settings.seed is None else settings.seed
        axes = settings.axes
        show = PlotSettings(**PlotSettings.read("sweep.plot", settings.plot or {})).show
        points = []
        for index, values in enumerate(itertools.product(*(a.values for a in axes))):
            assignment = {axis.path: value for axis, value in zip(axes, values, strict=True)}
            points.append(_check_point(base, assignment, index, show))
        runs_per_task = (_default_runs_per_task(base) if settings.runs_per_task is None
                         else settings.runs_per_task)
        phases = min(1 + len(p.change_steps) for p in points)
        plot = _parse_plot(settings.plot or {}, axes, phases)
        return cls(base, axes, seed, runs_per_task, plot, tuple(points), source)

    @classmethod
    def from_file(cls, path: str | Path) -> Sweep:
        """Read and validate a TOML sweep file."""
        return load_sweep(path)

    # -- the grid ---------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        """Number of values per axis; the grid has ``prod(shape)`` points."""
        return tuple(len(axis.values) for axis in self.axes)

    def values(self, point: int) -> dict[str, Any]:
        """The axis values of grid point ``point``, by axis path."""
        index = np.unravel_index(point, self.shape) if self.axes else ()
        return {axis.path: axis.values[i] for axis, i in zip(self.axes, index, strict=True)}

    def tasks(self) -> tuple[Task, ...]:
        """Every task, grouped by point: its criteria task, then its chunks of runs."""
        return self._tasks

    @functools.cached_property
    def _tasks(self) -> tuple[Task, ...]:
        out = []
        for point, scenario in enumerate(self.points):
            out.append(Task("criteria", point))
            runs = scenario.scenario.runs
            for chunk, first in enumerate(range(0, runs, self.runs_per_task)):
                out.append(Task("runs", point, chunk, first,
                                min(self.runs_per_task, runs - first)))
        return tuple(out)

    # -- seeds ------------------------------------------------------------------------------
    def runs_seed(self, point: int, chunk: int) -> np.random.SeedSequence:
        """Seed of the Monte-Carlo runs of one chunk of one grid point."""
        return stream(self.seed, _STREAM_RUNS, point, chunk)

    def criteria_seed(self, point: int, phase: int) -> np.random.SeedSequence:
        """Seed of the simulation criterion for one phase of one grid point."""
        return stream(self.seed, _STREAM_CRITERIA, point, phase)

    # -- identity ---------------------------------------------------------------------------
    def resolved(self) -> dict[str, Any]:
        """Everything that determines the results, JSON-ready (the manifest's ``sweep``).

        The plot settings are left out on purpose: changing them re-plots finished
        results instead of invalidating them.
        """
        return {"format": FORMAT, "base": self.base.to_dict(), "seed": self.seed,
                "runs_per_task": self.runs_per_task,
                "axes": [{"path": a.path, "values": list(a.values)} for a in self.axes]}

    @functools.cached_property
    def digest(self) -> str:
        """SHA-256 of :meth:`resolved` (canonical JSON): equal exactly for equal sweeps."""
        return hashlib.sha256(canonical(self.resolved()).encode()).hexdigest()


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a TOML sweep file.

    Parameters
    ----------
    path : str or Path
        A scenario file with a ``[sweep]`` table (see the module docstring).

    Returns
    -------
    Sweep

    Raises
    ------
    ConfigError
        Naming the file (unreadable, invalid TOML) or the field and value.
    """
    return Sweep.from_dict(read_toml(path, "sweep"), source=str(path))
