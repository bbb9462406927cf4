"""The phase diagram: who wins where, and where the two criteria say predictive triggering.

Cells are grid points on two chosen axes (values at equal spacing, in file order, so log
grids read naturally). The colour is the paired mean difference round-robin minus
predictive triggering (relative to the larger of the two means by default): red where
predictive triggering has the lower error, blue where round-robin has. Hatched cells: the
95% interval of the difference contains 0. A thick black outline surrounds the cells where
the paper's bound criterion picks predictive triggering, a dashed one (drawn a little
inside the cells) those where the simulation criterion does. Further axes make one panel
per combination of their values.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pandas as pd

from ..plotting import _pyplot
from .spec import Sweep

__all__ = ["phase_diagram", "plot_phase_diagram"]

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
}
#: Short names for panel titles.
SYMBOLS = {"noise.fraction": "fraction", "noise.ratio": "ratio", "noise.variance": "variance",
           "network.slots_predictive": "K_pred", "network.slots_periodic": "K_per",
           "scenario.delta": "δ", "scenario.systems": "N", "scenario.state_dim": "n",
           "dynamics.spectral_radius": "ρ(A)"}
_BOUND_STYLE = {"colors": "black", "linewidths": 2.6, "linestyles": ["solid"]}
_SIMULATION_STYLE = {"colors": "black", "linewidths": 1.6, "linestyles": [(0, (3, 1.6))]}
_HATCH = "////"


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
    from matplotlib import patheffects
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


def _cells(sweep: Sweep, summary: pd.DataFrame, x: str | None, y: str | None, phase: int,
           where: dict[str, Any], scale: str) -> dict[str, np.ndarray]:
    """The panel's arrays, shape (rows = y values, cols = x values)."""
    paths = [a.path for a in sweep.axes]
    nx = len(sweep.axes[paths.index(x)].values) if x else 1
    ny = len(sweep.axes[paths.index(y)].values) if y else 1
    cells = {"value": np.full((ny, nx), np.nan), "significant": np.zeros((ny, nx), bool),
             "bound": np.zeros((ny, nx), bool), "simulation": np.zeros((ny, nx), bool),
             "present": np.zeros((ny, nx), bool)}
    rows = summary[summary["phase"] == phase]
    column = "relative_difference" if scale == "relative" else "difference"
    for row in rows.itertuples(index=False):
        point = int(row.point)
        index = dict(zip(paths, np.unravel_index(point, sweep.shape), strict=True)) if paths else {}
        if any(index[p] != i for p, i in where.items()):
            continue
        cell = (index[y] if y else 0, index[x] if x else 0)
        record = row._asdict()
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
    from matplotlib.colors import Normalize
    from matplotlib.patches import Rectangle
    settings = sweep.plot
    x = settings.x if x is None else x
    y = settings.y if y is None else y
    phase = settings.phase if phase is None else phase
    scale = settings.scale if scale is None else scale
    if ax is None:
        plt = _pyplot()
        _, ax = plt.subplots(figsize=(7, 5), layout="constrained")
    cells = _cells(sweep, summary, x, y, phase, where or {}, scale)
    value = cells["value"]
    ny, nx = value.shape
    if limit is None:
        finite = np.abs(value[np.isfinite(value)])
        limit = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
    cmap = _pyplot().get_cmap("RdBu_r").with_extremes(bad="0.6")  # diverged cells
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


def phase_diagram(sweep: Sweep, summary: pd.DataFrame, *, x: str | None = None,
                  y: str | None = None, phase: int | None = None, scale: str | None = None):
    """The whole phase diagram: one panel per combination of the other axes, a colour bar
    and a legend with the cell counts.

    Parameters
    ----------
    sweep : Sweep
    summary : DataFrame
        From :func:`commsched.sweeps.summarise`.
    x, y, phase, scale
        As for :func:`plot_phase_diagram`; default to the sweep's ``[sweep.plot]``.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    settings = sweep.plot
    x = settings.x if x is None else x
    y = settings.y if y is None else y
    phase = settings.phase if phase is None else phase
    scale = settings.scale if scale is None else scale
    plt = _pyplot()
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
    selected = summary[summary["phase"] == phase]
    column = "relative_difference" if scale == "relative" else "difference"
    finite = np.abs(selected[column][np.isfinite(selected[column])])
    limit = float(finite.max()) if len(finite) and finite.max() > 0 else 1.0
    artists = None
    for index, (ax, combo) in enumerate(zip(grid.flat, combos, strict=False)):
        where = {a.path: i for a, i in zip(others, combo, strict=True)}
        artists = plot_phase_diagram(sweep, summary, ax, x=x, y=y, phase=phase, scale=scale,
                                     where=where, limit=limit)
        if others:
            ax.set_title(", ".join(f"{SYMBOLS.get(a.path, a.path)} = {_format(a.values[i])}"
                                   for a, i in zip(others, combo, strict=True)), fontsize=9)
        # Axis labels on the outer panels only; a panel with no panel below it (the last
        # row may be short) keeps its tick labels.
        if index + columns < len(combos):
            ax.set_xlabel("")
        else:
            ax.xaxis.set_tick_params(labelbottom=True)
        if index % columns:
            ax.set_ylabel("")
    for ax in list(grid.flat)[len(combos):]:
        ax.set_visible(False)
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
