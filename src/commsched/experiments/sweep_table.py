"""The ``[sweep]`` table's records: the grid's axes and the plot settings (read by
:mod:`commsched.sweeps`, described by the scenario files' JSON Schema)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError
from .config import Choice, Integer, Record, Table, Text, Value, entry

__all__ = ["SCALES", "SHOWS", "Axes", "Axis", "PlotSettings", "SweepSection", "axis_field",
           "canonical"]

SCALES = ("relative", "absolute")
#: What the diagram shows: the paired difference round-robin minus predictive triggering,
#: which of the sweep's policies has the lowest error (a categorical map), or how fast the
#: sensors of detecting policies detect a change (and their false alarms).
SHOWS = ("difference", "best", "detection")


def canonical(value: Any) -> str:
    """JSON text that is equal exactly when two values are equal (dict order aside)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def axis_field(path: str) -> str:
    return f'sweep.axes."{path}"'


@dataclass(frozen=True)
class Axis:
    """One swept scenario field: a dotted path and its values, in file order."""

    path: str
    values: tuple[Any, ...]


@dataclass(frozen=True, eq=False)
class PlotSettings(Record):
    """``[sweep.plot]``: what the phase diagram shows.

    Attributes
    ----------
    x, y : str or None
        Axis paths on the horizontal and vertical axes (``y`` is None for a one-axis sweep,
        both for a single point). Further axes become one panel per combination.
    phase : int
        Phase (interval between change steps, 0-based) whose errors are compared.
    scale : {"relative", "absolute"}
        Colour by ``(RR - pred) / max(RR, pred)`` or by the difference itself.
    show : {"difference", "best", "detection"}
        The round-robin minus predictive difference (needs policies of those names),
        which policy has the lowest error in each cell (any two or more policies), or the
        sensors' mean detection delay of the change at the phase's start and their false
        alarms (needs a policy with ``changes = "detected"`` and a change).
    """

    x: str | None = entry(Text(), None, doc="axis on the horizontal axis (default: the first)")
    y: str | None = entry(Text(), None, doc="axis on the vertical axis (default: the second)")
    phase: int = entry(Integer(minimum=0), 0, doc="phase whose errors are compared")
    scale: str = entry(Choice(SCALES), "relative",
                       doc="colour by the relative or the absolute difference")
    show: str = entry(Choice(SHOWS), "difference",
                      doc="the round-robin minus predictive difference, the best policy, "
                          "or the detection of a change")


class Axes(Value):
    """``[sweep.axes]``: dotted scenario paths to non-empty lists of distinct values."""

    def check(self, field: str, value: Any) -> tuple[Axis, ...]:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{field}: expected a table of dotted scenario paths to value "
                              f"lists, got {type(value).__name__}")
        axes = []
        for path, values in value.items():
            name = axis_field(path)
            if not isinstance(values, list):
                raise ConfigError(f"{name}: expected a list of values, got {values!r}")
            if not values:
                raise ConfigError(f"{name}: expected a non-empty list of values, got []")
            seen: set[str] = set()
            for item in values:
                key = canonical(item)
                if key in seen:
                    raise ConfigError(f"{name}: expected distinct values, got {item!r} twice")
                seen.add(key)
            axes.append(Axis(str(path), tuple(values)))
        return tuple(axes)

    def schema(self) -> dict[str, Any]:
        return {"type": "object",
                "propertyNames": {"pattern": r"^[a-z_]+(\.[A-Za-z0-9_]+)+$"},
                "additionalProperties": {"type": "array", "minItems": 1}}


@dataclass(frozen=True, kw_only=True, eq=False)
class SweepSection(Record):
    """``[sweep]``: the grid over scenario fields, its seed, its task size and its plot.

    Attributes
    ----------
    seed : int, optional
        Monte-Carlo seed of the whole sweep (default: ``scenario.seed``).
    runs_per_task : int, optional
        Replicates simulated together in one task (default: sized).
    axes : tuple of Axis
    plot : PlotSettings, optional
    """

    seed: int | None = entry(Integer(minimum=0), None,
                             doc="Monte-Carlo seed of the sweep (default: scenario.seed)")
    runs_per_task: int | None = entry(Integer(minimum=1), None,
                                      doc="replicates per task (default: sized to the work)")
    axes: tuple[Axis, ...] = entry(Axes(), (), doc="dotted scenario paths -> values; the "
                                                   "grid is their product")
    plot: Any = entry(Table(PlotSettings.schema), None, doc="what the phase diagram shows")
