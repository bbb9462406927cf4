"""The phase diagram: who wins where, and where the two criteria say predictive triggering.

Cells are grid points on two chosen axes (values at equal spacing, in file order, so log
grids read naturally). The colour is the paired mean difference round-robin minus
predictive triggering (relative to the larger of the two means by default): red where
predictive triggering has the lower error, blue where round-robin has. Hatched cells: the
95% interval of the difference contains 0. A thick black outline surrounds the cells where
the paper's bound criterion picks predictive triggering, a dashed one (drawn a little
inside the cells) those where the simulation criterion does. Further axes make one panel
per combination of their values.

With ``[sweep.plot] show = "best"`` the diagram is categorical instead: each cell has the
colour of the policy with the lowest mean error there, and is hatched where the paired 95%
interval of the runner-up minus the best contains 0 (the best is not significantly better
than the runner-up, whose name is written under the best's).

With ``show = "detection"`` it maps the sensors of the detecting policies: the colour is the
mean delay of the detection of the change at the phase's start (the first phase with a
change when the chosen one has none), each cell also gives the false alarms per 1000
system-steps, and cells where a changed system went undetected in some run are hatched.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pandas as pd
from matplotlib import patheffects
from matplotlib.colors import Normalize
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from ..plotting import POLICY_STYLES, pyplot
from .spec import Sweep

__all__ = ["best_diagram", "detection_diagram", "phase_diagram", "plot_best_diagram",
           "plot_detection_diagram", "plot_phase_diagram"]

#: Readable names of commonly swept fields (the axis label also shows the path).
LABELS = {
    "noise.fraction": "fraction of disturbed systems",
    "noise.ratio": "variance ratio, disturbed / nominal",
    "noise.variance": "noise variance",
    "network.slots_predictive": "slots of predictive triggering $K_\\mathrm{pred}$",
    "network.slots_periodic": "slots of round-robin $K_\\mathrm{per}$",
    "scenario.delta": "trigger threshold $\\delta$",
    "scenario.systems": "systems $N$",
    "scenario.state_dim": "state dimension $n$",
    "dynamics.spectral_radius": "spectral radius of $A$",
    "channel.loss": "message loss probability",
    "detection.false_alarm_rate": "false-alarm rate per system-step",
    "detection.window": "re-identification window (steps)",
    "detection.shift": "covariance ratio the CUSUM is tuned to",
}
#: Short names for panel titles.
SYMBOLS = {"noise.fraction": "fraction", "noise.ratio": "ratio", "noise.variance": "variance",
           "network.slots_predictive": "K_pred", "network.slots_periodic": "K_per",
           "scenario.delta": "δ", "scenario.systems": "N", "scenario.state_dim": "n",
           "dynamics.spectral_radius": "ρ(A)", "channel.loss": "loss",
           "detection.false_alarm_rate": "false-alarm rate", "detection.window": "window",
           "detection.shift": "shift"}
_BOUND_STYLE = {"colors": "black", "linewidths": 2.6, "linestyles": ["solid"]}
_SIMULATION_STYLE = {"colors": "black", "linewidths": 1.6, "linestyles": [(0, (3, 1.6))]}
_HATCH = "////"


def _defaults(sweep: Sweep, x: str | None, y: str | None, phase: int | None
              ) -> tuple[str | None, str | None, int]:
    """``x``, ``y`` and ``phase``, each defaulting to the sweep's ``[sweep.plot]``."""
    settings = sweep.plot
    return (settings.x if x is None else x, settings.y if y is None else y,
            settings.phase if phase is None else phase)


def _format(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _label(path: str) -> str:
    return f"{LABELS[path]}\n[{path}]" if path in LABELS else path


def _outline(ax, mask: np.ndarray, inset: float, style: dict[str, Any]):
    """Draw the boundary of the True cells of a (rows, cols) mask, ``inset`` cells inside.

    The mask is refined to sub-cells and eroded by the inset, and the boundary is the 0.5
    contour of that: lines along cell edges (an inset keeps a second outline visible where
    both regions share an edge), closed at the border of the grid.
    """
    fine = 20
    grid = np.pad(np.kron(mask, np.ones((fine, fine), dtype=bool)), 1)
    for _ in range(round(inset * fine)):
        grid = grid & np.roll(grid, 1, 0) & np.roll(grid, -1, 0) & np.roll(grid, 1, 1) \
            & np.roll(grid, -1, 1)
    if not grid.any():
        return None
    rows, cols = grid.shape
    x = (np.arange(cols) - 0.5) / fine - 0.5
    y = (np.arange(rows) - 0.5) / fine - 0.5
    contour = ax.contour(x, y, grid.astype(float), levels=[0.5], zorder=3, **style)
    contour.set(path_effects=[patheffects.withStroke(linewidth=style["linewidths"] + 1.6,
                                                     foreground="white")])
    return contour


def _panel_rows(sweep: Sweep, summary: pd.DataFrame, x: str | None, y: str | None,
                phase: int, where: dict[str, Any] | None
                ) -> tuple[int, int, list[tuple[tuple[int, int], dict[str, Any]]]]:
    """A panel's size (``ny``, ``nx``: the y and x axes' values) and its summary rows of
    ``phase``, each with its cell (row, column): the points whose other axes are at
    ``where``."""
    paths = [a.path for a in sweep.axes]
    nx = len(sweep.axes[paths.index(x)].values) if x else 1
    ny = len(sweep.axes[paths.index(y)].values) if y else 1
    out = []
    for row in summary[summary["phase"] == phase].itertuples(index=False):
        record = row._asdict()
        index = (dict(zip(paths, np.unravel_index(int(record["point"]), sweep.shape),
                          strict=True)) if paths else {})
        if any(index[p] != i for p, i in (where or {}).items()):
            continue
        out.append(((index[y] if y else 0, index[x] if x else 0), record))
    return ny, nx, out


def _cells(sweep: Sweep, summary: pd.DataFrame, x: str | None, y: str | None, phase: int,
           where: dict[str, Any], scale: str) -> dict[str, np.ndarray]:
    """The panel's arrays, shape (rows = y values, cols = x values)."""
    ny, nx, rows = _panel_rows(sweep, summary, x, y, phase, where)
    cells = {"value": np.full((ny, nx), np.nan), "significant": np.zeros((ny, nx), bool),
             "bound": np.zeros((ny, nx), bool), "simulation": np.zeros((ny, nx), bool),
             "present": np.zeros((ny, nx), bool)}
    column = "relative_difference" if scale == "relative" else "difference"
    for cell, record in rows:
        cells["value"][cell] = record[column]
        cells["significant"][cell] = record["significant"]
        cells["bound"][cell] = record["bound_choice"] == "predictive"
        cells["simulation"][cell] = record["simulation_choice"] == "predictive"
        cells["present"][cell] = True
    return cells


def plot_phase_diagram(sweep: Sweep, summary: pd.DataFrame, ax=None, *, x: str | None = None,
                       y: str | None = None, phase: int | None = None,
                       scale: str | None = None, where: dict[str, int] | None = None,
                       limit: float | None = None, annotate: bool | None = None
                       ) -> dict[str, Any]:
    """Draw one panel of the phase diagram.

    Parameters
    ----------
    sweep : Sweep
    summary : DataFrame
        From :func:`commsched.sweeps.summarise`.
    ax : matplotlib.axes.Axes, optional
        A new figure when omitted.
    x, y, phase, scale
        Default to the sweep's ``[sweep.plot]`` settings.
    where : dict, optional
        For the axes other than ``x`` and ``y``: the index of the value to show.
    limit : float, optional
        Colour range ``[-limit, limit]``; by default the largest finite ``|value|``.
    annotate : bool, optional
        Write the value into each cell (default: when the panel has at most 120 cells).

    Returns
    -------
    dict
        ``{"mesh", "hatches", "texts", "bound", "simulation"}``: the matplotlib artists
        (the outlines are contour sets, None where the criterion never picks predictive).
    """
    x, y, phase = _defaults(sweep, x, y, phase)
    scale = sweep.plot.scale if scale is None else scale
    if ax is None:
        plt = pyplot()
        _, ax = plt.subplots(figsize=(7, 5), layout="constrained")
    cells = _cells(sweep, summary, x, y, phase, where or {}, scale)
    value = cells["value"]
    ny, nx = value.shape
    if limit is None:
        limit = _largest(value)
    cmap = pyplot().get_cmap("RdBu_r").with_extremes(bad="0.6")  # diverged cells
    mesh = ax.pcolormesh(np.arange(nx + 1) - 0.5, np.arange(ny + 1) - 0.5,
                         np.ma.masked_invalid(value), cmap=cmap,
                         norm=Normalize(-limit, limit), edgecolors="white", linewidth=0.5)
    hatches = []
    for i, j in zip(*np.nonzero(cells["present"] & ~cells["significant"]
                                & np.isfinite(value)), strict=True):
        patch = Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch=_HATCH,
                          edgecolor="0.35", linewidth=0)
        ax.add_patch(patch)
        hatches.append(patch)
    texts = []
    if annotate is None:
        annotate = nx * ny <= 120
    if annotate:
        size = 8 if nx <= 8 else 6.5
        for i, j in itertools.product(range(ny), range(nx)):
            v = value[i, j]
            if not cells["present"][i, j]:
                continue
            label = ("diverged" if not np.isfinite(v) else
                     f"{100 * v:+.0f}%" if scale == "relative" else f"{v:+.2g}")
            dark = np.isfinite(v) and abs(v) > 0.6 * limit
            texts.append(ax.text(j, i, label, ha="center", va="center", fontsize=size,
                                 color="white" if dark else "black"))
    bound = _outline(ax, cells["bound"], 0.0, _BOUND_STYLE)
    simulation = _outline(ax, cells["simulation"], 0.12, _SIMULATION_STYLE)
    _set_ticks(ax, sweep, x, y, nx, ny)
    return {"mesh": mesh, "hatches": hatches, "texts": texts, "bound": bound,
            "simulation": simulation}


def _fixed_description(sweep: Sweep) -> str:
    s, network = sweep.base.scenario, sweep.base.network
    swept = {a.path for a in sweep.axes}
    parts = []
    for path, text in (("scenario.systems", f"N = {s.systems}"),
                       ("scenario.state_dim", f"n = {s.state_dim}"),
                       ("network.slots_periodic", f"K_per = {network.slots_periodic}"),
                       ("network.slots_predictive", f"K_pred = {network.slots_predictive}"),
                       ("scenario.delta", f"δ = {s.delta:g}"),
                       ("scenario.steps", f"{s.steps} steps"),
                       ("scenario.runs", f"{s.runs} runs per cell")):
        if path not in swept:
            parts.append(text)
    return ", ".join(parts)


def _short(name: str) -> str:
    """A policy name that fits a cell: long hyphenated names break at their hyphens."""
    return name.replace("-", "-\n") if len(name) > 11 else name


def _policy_order(summary: pd.DataFrame) -> list[str]:
    """The policies of a summary, in the scenario's order (that of its columns)."""
    prefix = "mean_squared_error["
    return [c[len(prefix):-1] for c in summary.columns if c.startswith(prefix)]


def _policy_colours(policies: list[str]) -> dict[str, Any]:
    """One colour per policy: the built-in styles' colours first, then a qualitative map."""
    plt = pyplot()
    # tab20 hues other than the built-in styles' blue, red, green and grey, dark then light.
    palette = [plt.get_cmap("tab20")(i) for i in (8, 2, 18, 10, 12, 16, 9, 3, 19, 11, 13, 17)]
    colours, spare = {}, iter(palette * 3)
    for name in policies:
        colours[name] = POLICY_STYLES.get(name, {}).get("color") or next(spare)
    return colours


def _panel_grid(sweep: Sweep, x: str | None, y: str | None):
    """The figure and axes of one panel per combination of the axes other than x and y."""
    plt = pyplot()
    others = [a for a in sweep.axes if a.path not in (x, y)]
    combos = list(itertools.product(*(range(len(a.values)) for a in others)))
    columns = len(combos) if len(combos) <= 3 else math.ceil(math.sqrt(len(combos)))
    rows = math.ceil(len(combos) / columns)
    nx = len(next(a for a in sweep.axes if a.path == x).values) if x else 1
    ny = len(next(a for a in sweep.axes if a.path == y).values) if y else 1
    width = float(np.clip(1.0 + 0.5 * nx, 3.0, 5.0))    # inches per panel
    height = float(np.clip(0.9 + 0.42 * ny, 2.4, 4.5))
    fig, grid = plt.subplots(rows, columns, squeeze=False, layout="constrained",
                             sharex=True, sharey=True,
                             figsize=(max(7.0, width * columns + 1.8), height * rows + 1.6))
    return fig, grid, others, combos, columns


def _panels(sweep: Sweep, x: str | None, y: str | None, draw: Any):
    """A figure of one panel per combination of the axes other than x and y, each drawn by
    ``draw(ax, where)``; returns the figure, its axes, their columns and the last panel's
    artists."""
    fig, grid, others, combos, columns = _panel_grid(sweep, x, y)
    artists = None
    for ax, combo in zip(grid.flat, combos, strict=False):
        artists = draw(ax, {a.path: i for a, i in zip(others, combo, strict=True)})
    _label_panels(grid, others, combos, columns)
    return fig, grid, columns, artists


def _largest(values: Any) -> float:
    """The largest finite ``|value|`` (1 when there is none above 0): a colour range."""
    values = np.abs(np.asarray(values, dtype=float))
    finite = values[np.isfinite(values)]
    return float(finite.max()) if finite.size and finite.max() > 0 else 1.0


def _label_panels(grid, others, combos, columns) -> None:
    """Panel titles, outer axis labels only, unused panels hidden."""
    for index, (ax, combo) in enumerate(zip(grid.flat, combos, strict=False)):
        if others:
            ax.set_title(", ".join(f"{SYMBOLS.get(a.path, a.path)} = {_format(a.values[i])}"
                                   for a, i in zip(others, combo, strict=True)), fontsize=9)
        # A panel with no panel below it (the last row may be short) keeps its tick labels.
        if index + columns < len(combos):
            ax.set_xlabel("")
        else:
            ax.xaxis.set_tick_params(labelbottom=True)
        if index % columns:
            ax.set_ylabel("")
    for ax in list(grid.flat)[len(combos):]:
        ax.set_visible(False)


def _set_ticks(ax, sweep: Sweep, x: str | None, y: str | None, nx: int, ny: int) -> None:
    paths = [a.path for a in sweep.axes]
    ax.set_xlim(-0.5, nx - 0.5)
    ax.set_ylim(-0.5, ny - 0.5)
    ax.set_xticks(range(nx))
    ax.set_xticklabels([_format(v) for v in sweep.axes[paths.index(x)].values] if x else [""])
    ax.set_yticks(range(ny))
    ax.set_yticklabels([_format(v) for v in sweep.axes[paths.index(y)].values] if y else [""])
    if x:
        ax.set_xlabel(_label(x))
    if y:
        ax.set_ylabel(_label(y))
    ax.tick_params(length=0)


def plot_best_diagram(sweep: Sweep, summary: pd.DataFrame, ax=None, *, x: str | None = None,
                      y: str | None = None, phase: int | None = None,
                      where: dict[str, int] | None = None,
                      colours: dict[str, Any] | None = None,
                      annotate: bool | None = None) -> dict[str, Any]:
    """Draw one panel of the categorical diagram: the best policy per cell.

    Parameters
    ----------
    sweep, summary, ax, x, y, phase, where, annotate
        As for :func:`plot_phase_diagram`.
    colours : dict, optional
        Policy name -> colour (default: one per policy of the summary).

    Returns
    -------
    dict
        ``{"patches", "hatches", "texts", "best"}``: the cell rectangles, the hatches of the
        cells where the best is not significantly better than the runner-up, the labels,
        and the (rows, cols) array of best policy names (None where there is no cell).
    """
    x, y, phase = _defaults(sweep, x, y, phase)
    colours = colours or _policy_colours(_policy_order(summary))
    if ax is None:
        _, ax = pyplot().subplots(figsize=(7, 5), layout="constrained")
    ny, nx, rows = _panel_rows(sweep, summary, x, y, phase, where)
    best = np.full((ny, nx), None, dtype=object)
    runner = np.full((ny, nx), None, dtype=object)
    significant = np.zeros((ny, nx), bool)
    for cell, record in rows:
        best[cell], runner[cell] = record["best"], record["runner_up"]
        significant[cell] = record["best_significant"]
    if annotate is None:
        annotate = nx * ny <= 120
    patches, hatches, texts = [], [], []
    for i, j in itertools.product(range(ny), range(nx)):
        name = best[i, j]
        if name is None:
            continue
        colour = colours.get(name, "0.6")
        patches.append(ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, facecolor=colour,
                                              edgecolor="white", linewidth=0.8)))
        if not significant[i, j]:
            hatches.append(ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False,
                                                  hatch=_HATCH, edgecolor="0.3",
                                                  linewidth=0)))
        if annotate:
            label = _short(name) if significant[i, j] else \
                f"{_short(name)}\n≈ {_short(runner[i, j])}"
            size = 6.5 if nx <= 6 else 5.5
            texts.append(ax.text(j, i, label, ha="center", va="center", fontsize=size,
                                 bbox={"facecolor": "white", "alpha": 0.75, "linewidth": 0,
                                       "boxstyle": "round,pad=0.15"}))
    _set_ticks(ax, sweep, x, y, nx, ny)
    return {"patches": patches, "hatches": hatches, "texts": texts, "best": best}


def best_diagram(sweep: Sweep, summary: pd.DataFrame, *, x: str | None = None,
                 y: str | None = None, phase: int | None = None):
    """The whole categorical diagram: one panel per combination of the other axes and a
    legend with the number of cells each policy wins.

    Returns
    -------
    matplotlib.figure.Figure
    """
    x, y, phase = _defaults(sweep, x, y, phase)
    policies = _policy_order(summary)
    colours = _policy_colours(policies)
    fig, _, columns, _ = _panels(sweep, x, y, lambda ax, where: plot_best_diagram(
        sweep, summary, ax, x=x, y=y, phase=phase, where=where, colours=colours))
    selected = summary[summary["phase"] == phase]
    counts = selected["best"].value_counts()
    clear = selected[selected["best_significant"]]["best"].value_counts()
    handles = [Patch(facecolor=colours[name], label=f"{name} ({counts.get(name, 0)} cells, "
                     f"{clear.get(name, 0)} significant)")
               for name in policies if counts.get(name, 0)]
    handles.append(Patch(facecolor="white", edgecolor="0.3", hatch=_HATCH,
                         label="not significantly better than the runner-up (95%)"))
    fig.legend(handles=handles, loc="outside lower center", ncols=2 if columns > 1 else 1,
               fontsize=8, frameon=False)
    title = f"Which policy has the lowest mean squared error?  ({len(selected)} cells"
    starts = selected["start"].unique()
    if len(starts) == 1:
        title += f", phase {phase}: steps {int(starts[0])}–{int(selected['stop'].iloc[0]) - 1}"
    fig.suptitle(f"{title})\n{_fixed_description(sweep)}", fontsize=10)
    return fig


def _detection_phase(summary: pd.DataFrame, phase: int) -> int:
    """``phase`` if the detection of a change at its start is in the summary, else the
    first phase where it is."""
    if "detected_fraction" not in summary:
        raise ValueError("the summary has no detection columns: no policy detects changes, "
                         "or parts of the sweep were written by a version that did not "
                         "record detection (run it again with --force)")
    found = summary.loc[np.isfinite(summary["detected_fraction"].to_numpy(dtype=float)),
                        "phase"]
    if found.empty:
        raise ValueError("the summary has no detected change (no phase starts with one)")
    return phase if phase in set(found) else int(found.min())


def plot_detection_diagram(sweep: Sweep, summary: pd.DataFrame, ax=None, *,
                           x: str | None = None, y: str | None = None,
                           phase: int | None = None, where: dict[str, int] | None = None,
                           limit: float | None = None, annotate: bool | None = None
                           ) -> dict[str, Any]:
    """Draw one panel of the detection diagram: per cell the mean detection delay of the
    change at the phase's start (colour) and the false alarms per 1000 system-steps.

    Parameters
    ----------
    sweep, summary, ax, x, y, where, annotate
        As for :func:`plot_phase_diagram`.
    phase : int, optional
        The phase whose starting change is shown (default: the sweep's, or the first phase
        with a change).
    limit : float, optional
        Colour range ``[0, limit]`` in steps; by default the largest mean delay.

    Returns
    -------
    dict
        ``{"mesh", "hatches", "texts", "delay", "false_alarms"}``: the artists and the
        (rows, cols) arrays shown.
    """
    x, y, phase = _defaults(sweep, x, y, phase)
    phase = _detection_phase(summary, phase)
    if ax is None:
        _, ax = pyplot().subplots(figsize=(7, 5), layout="constrained")
    ny, nx, rows = _panel_rows(sweep, summary, x, y, phase, where)
    delay, alarms, found = (np.full((ny, nx), np.nan) for _ in range(3))
    for cell, record in rows:
        delay[cell] = record["detection_delay"]
        alarms[cell] = record["false_alarms_per_1000_system_steps"]
        found[cell] = record["detected_fraction"]
    if limit is None:
        limit = _largest(delay)
    cmap = pyplot().get_cmap("cividis").with_extremes(bad="0.6")   # nothing detected
    mesh = ax.pcolormesh(np.arange(nx + 1) - 0.5, np.arange(ny + 1) - 0.5,
                         np.ma.masked_invalid(delay), cmap=cmap, norm=Normalize(0, limit),
                         edgecolors="white", linewidth=0.5)
    hatches = []
    for i, j in zip(*np.nonzero(np.isfinite(found) & (found < 1.0)), strict=True):
        hatches.append(ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False,
                                              hatch=_HATCH, edgecolor="0.35", linewidth=0)))
    texts = []
    if annotate is None:
        annotate = nx * ny <= 120
    if annotate:
        size = 7.5 if nx <= 8 else 6
        for i, j in itertools.product(range(ny), range(nx)):
            if not np.isfinite(found[i, j]):
                continue
            if np.isfinite(delay[i, j]):
                steps = f"{delay[i, j]:.3g}"
                label = f"{steps} {'step' if steps == '1' else 'steps'}"
                if found[i, j] < 1.0:
                    label += f" ({100 * found[i, j]:.0f}%)"
            else:
                label = "not detected"
            label += f"\n{alarms[i, j]:.3g} ‰"
            dark = np.isfinite(delay[i, j]) and delay[i, j] < 0.45 * limit
            texts.append(ax.text(j, i, label, ha="center", va="center", fontsize=size,
                                 color="white" if dark else "black"))
    _set_ticks(ax, sweep, x, y, nx, ny)
    return {"mesh": mesh, "hatches": hatches, "texts": texts, "delay": delay,
            "false_alarms": alarms}


def detection_diagram(sweep: Sweep, summary: pd.DataFrame, *, x: str | None = None,
                      y: str | None = None, phase: int | None = None):
    """The whole detection diagram: one panel per combination of the other axes, a
    colour bar of the mean delay and a legend.

    Returns
    -------
    matplotlib.figure.Figure
    """
    x, y, phase = _defaults(sweep, x, y, phase)
    phase = _detection_phase(summary, phase)
    selected = summary[summary["phase"] == phase]
    limit = _largest(selected["detection_delay"])
    fig, grid, _, artists = _panels(sweep, x, y, lambda ax, where: plot_detection_diagram(
        sweep, summary, ax, x=x, y=y, phase=phase, where=where, limit=limit))
    bar = fig.colorbar(artists["mesh"], ax=grid.ravel().tolist(), shrink=0.9, pad=0.02)
    bar.set_label("mean detection delay (steps)")
    missed = int((selected["detected_fraction"] < 1.0).sum())
    handles = [Patch(facecolor="white", edgecolor="0.35", hatch=_HATCH,
                     label=f"a changed system undetected in some runs ({missed} of "
                           f"{len(selected)} cells; the share detected in brackets)"),
               Patch(facecolor="white", edgecolor="white",
                     label="second line: false alarms per 1000 system-steps (‰)")]
    fig.legend(handles=handles, loc="outside lower center", ncols=1, fontsize=8,
               frameon=False)
    start = int(selected["start"].iloc[0]) if len(selected["start"].unique()) == 1 else None
    title = "How fast do the sensors detect the change"
    title += f" at step {start}?" if start is not None else f" at phase {phase}'s start?"
    fig.suptitle(f"{title}  ({len(selected)} cells)\n{_fixed_description(sweep)}",
                 fontsize=10)
    return fig


def phase_diagram(sweep: Sweep, summary: pd.DataFrame, *, x: str | None = None,
                  y: str | None = None, phase: int | None = None, scale: str | None = None,
                  show: str | None = None):
    """The whole phase diagram: one panel per combination of the other axes, a colour bar
    and a legend with the cell counts (or, with ``show = "best"``, :func:`best_diagram`;
    with ``show = "detection"``, :func:`detection_diagram`).

    Parameters
    ----------
    sweep : Sweep
    summary : DataFrame
        From :func:`commsched.sweeps.summarise`.
    x, y, phase, scale
        As for :func:`plot_phase_diagram`; default to the sweep's ``[sweep.plot]``.
    show : {"difference", "best", "detection"}, optional
        Default: the sweep's ``[sweep.plot] show``.

    Returns
    -------
    matplotlib.figure.Figure
    """
    x, y, phase = _defaults(sweep, x, y, phase)
    scale = sweep.plot.scale if scale is None else scale
    show = sweep.plot.show if show is None else show
    if show == "best":
        return best_diagram(sweep, summary, x=x, y=y, phase=phase)
    if show == "detection":
        return detection_diagram(sweep, summary, x=x, y=y, phase=phase)
    plt = pyplot()
    selected = summary[summary["phase"] == phase]
    column = "relative_difference" if scale == "relative" else "difference"
    limit = _largest(selected[column])
    fig, grid, columns, artists = _panels(sweep, x, y, lambda ax, where: plot_phase_diagram(
        sweep, summary, ax, x=x, y=y, phase=phase, scale=scale, where=where, limit=limit))
    bar = fig.colorbar(artists["mesh"], ax=grid.ravel().tolist(), shrink=0.9, pad=0.02)
    bar.set_label("round-robin − predictive\n(relative to the larger mean)" if
                  scale == "relative" else "round-robin − predictive\n(mean squared error)")
    bar.ax.text(0.5, 1.02, "predictive\nbetter", transform=bar.ax.transAxes, ha="center",
                va="bottom", fontsize=8)
    bar.ax.text(0.5, -0.02, "round-robin\nbetter", transform=bar.ax.transAxes, ha="center",
                va="top", fontsize=8)
    if scale == "relative":
        bar.formatter = plt.FuncFormatter(lambda v, _: f"{100 * v:+.0f}%")
        bar.update_ticks()
    cells = len(selected)
    counts = {
        "predictive": int((selected["winner"] == "predictive").sum()),
        "round-robin": int((selected["winner"] == "round-robin").sum()),
        "tie": int((~selected["significant"] & np.isfinite(selected["difference"])).sum()),
        "bound": int((selected["bound_choice"] == "predictive").sum()),
        "simulation": int((selected["simulation_choice"] == "predictive").sum()),
    }
    handles = [
        Patch(facecolor=plt.get_cmap("RdBu_r")(0.85), label=f"predictive better "
              f"({counts['predictive']} of {cells})"),
        Patch(facecolor=plt.get_cmap("RdBu_r")(0.15), label=f"round-robin better "
              f"({counts['round-robin']})"),
        Patch(facecolor="white", edgecolor="0.35", hatch=_HATCH,
              label=f"not significant at 95% ({counts['tie']})"),
        Line2D([], [], color=_BOUND_STYLE["colors"], lw=_BOUND_STYLE["linewidths"],
               label=f"bound criterion (paper) picks predictive ({counts['bound']})"),
        Line2D([], [], color=_SIMULATION_STYLE["colors"], lw=_SIMULATION_STYLE["linewidths"],
               linestyle=_SIMULATION_STYLE["linestyles"][0],
               label=f"simulation criterion picks predictive ({counts['simulation']})"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncols=3 if columns > 1 else 2,
               fontsize=8, frameon=False)
    start = int(selected["start"].iloc[0]) if cells else 0
    stop = int(selected["stop"].iloc[0]) if cells else 0
    title = "Where does predictive triggering beat round-robin?"
    if len(selected["start"].unique()) == 1:
        title += f"  (phase {phase}: steps {start}–{stop - 1})"
    fig.suptitle(f"{title}\n{_fixed_description(sweep)}", fontsize=10)
    return fig
