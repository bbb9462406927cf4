"""Figures. Plot functions take an optional ``ax`` and return the artists they drew."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["OFF_SCALE_RATIO", "POLICY_STYLES", "figure_title", "plot_breadth",
           "plot_mean_squared_error", "save_breadth", "save_figure"]

#: Colours and line styles of the built-in policy names (the paper's three schemes). The
#: adaptive policies follow one of the others, so they also carry hollow markers and are
#: drawn beneath the others: the line they follow stays whole, ringed by their markers.
POLICY_STYLES: dict[str, dict[str, Any]] = {
    "round-robin": {"color": "#1f77b4", "linestyle": "-"},
    "predictive": {"color": "#d62728", "linestyle": "-"},
    "adaptive-bound": {"color": "#7f7f7f", "linestyle": ":", "marker": "v"},
    "adaptive-simulation": {"color": "#2ca02c", "linestyle": "--", "marker": "o"},
    "adaptive-detected": {"color": "#ff7f0e", "linestyle": "-.", "marker": "s"},
    "adaptive-bound-detected": {"color": "#8c564b", "linestyle": "-.", "marker": "D"},
}
_FALLBACK = ["#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf", "#ff7f0e"]
_FOLLOWER_MARKERS = ["s", "D", "^", "P", "X"]
#: A policy whose curve peaks this many times above the next lower one's leaves the axis
#: (as does a diverged one), so that it does not flatten the others.
OFF_SCALE_RATIO = 1e3


def pyplot():
    """``matplotlib.pyplot``, imported on first use, on the Agg backend unless a session
    chose its own (figures are written to files, never shown)."""
    # matplotlib loads on the first figure (``import commsched`` does not load it), and
    # pyplot only after the backend is chosen.
    import matplotlib
    if matplotlib.get_backend().lower() not in {"agg", "pdf", "svg"}:
        try:
            matplotlib.use("Agg")
        except Exception:  # an interactive session chose its backend already
            pass
    import matplotlib.pyplot as plt  # after the backend is chosen
    return plt


def _follows_another(result, p: int, name: str) -> bool:
    """Whether policy ``p`` switches between the others (an adaptive policy)."""
    details = result.policy_details[p] if p < len(result.policy_details) else {}
    return "decisions" in (details or {}) or name.startswith("adaptive")


def _marker_steps(values: np.ndarray, offset: int, width: int, every: int) -> list[int]:
    """One marker per window of ``width`` steps, the windows starting every ``every``
    steps from ``offset``. It sits at the window's largest value where the curve moves
    within the window by more than 5% (on a saw-tooth the markers sit on the teeth, clear
    of a flatter curve below), else mid-window (evenly spaced on a flat stretch)."""
    out = []
    for start in range(offset, len(values), every):
        window = values[start:start + width]
        if not np.isfinite(window).any():
            continue
        top, bottom = np.nanmax(window), np.nanmin(window)
        moving = top - bottom > 0.05 * abs(top)
        out.append(start + (int(np.nanargmax(window)) if moving
                            else min(width // 2, len(window) - 1)))
    return out


def _styles(result, names: list[str], means: list[np.ndarray]) -> list[dict[str, Any]]:
    """Line keyword arguments per drawn policy (``means``: the drawn values): colours,
    dashes, and for the policies that follow another one staggered hollow markers."""
    followers = [name for name in names if _follows_another(result, result.index(name), name)]
    # About 20 markers per follower; follower j marks in the j-th part of each period,
    # so that no two followers mark the same step.
    every = max(len(followers), round(result.steps / 20), 1)
    width = every // max(len(followers), 1)
    styles = []
    for number, (name, values) in enumerate(zip(names, means)):
        style = {"linewidth": 1.3,
                 **POLICY_STYLES.get(name, {"color": _FALLBACK[number % len(_FALLBACK)]})}
        if name in followers:
            j = followers.index(name)
            style.setdefault("linestyle", "--")
            style.setdefault("marker", _FOLLOWER_MARKERS[j % len(_FOLLOWER_MARKERS)])
            # Beneath the other curves (which stay whole), hollow markers wider than the
            # line they ring.
            style.update(linewidth=1.0, zorder=1.5, markersize=5, markerfacecolor="none",
                         markeredgewidth=1.0,
                         markevery=_marker_steps(values, j * width, width, every))
        styles.append(style)
    return styles


def _off_scale(peaks: list[float]) -> list[bool]:
    """Which curves to leave off the y axis: those whose peak is more than
    :data:`OFF_SCALE_RATIO` times the next lower peak, and every curve above them (a curve
    without a finite value has nothing to show)."""
    off = [not np.isfinite(peak) for peak in peaks]
    order = sorted((i for i in range(len(peaks)) if not off[i]), key=peaks.__getitem__)
    for position in range(1, len(order)):
        lower, current = peaks[order[position - 1]], peaks[order[position]]
        if lower > 0 and current > OFF_SCALE_RATIO * lower:
            for index in order[position:]:
                off[index] = True
            break
    return off


def figure_title(result, bands: bool = True) -> str:
    """The title of :func:`plot_mean_squared_error`: the scenario's name, or for a scenario
    without one its size and network, then the runs (and the bands, when drawn).

    Parameters
    ----------
    result : SimulationResult
    bands : bool
        Whether the figure shades the 95% confidence bands.
    """
    runs = (f"mean over {result.runs} runs" + (", 95% CI bands" if bands else "")
            if result.runs > 1 else "one run")
    metadata = result.metadata
    config = metadata.get("config") or {}
    settings, network = config.get("scenario") or {}, config.get("network") or {}
    name = settings.get("name") if config else metadata.get("experiment")
    if name:
        return f"{name}: {runs}"
    if settings.get("systems") and network:
        return (f"{settings['systems']} systems, K_per = {network.get('slots_periodic')}, "
                f"K_pred = {network.get('slots_predictive')}, "
                rf"$\delta$ = {settings.get('delta'):g}: {runs}")
    return runs[0].upper() + runs[1:]


def plot_mean_squared_error(result, ax=None, *, policies=None, bands: bool = True,
                            log: bool = False, title: str | None = None) -> dict[str, list]:
    """Mean quadratic error per step with 95% confidence bands, like the paper's Fig. 2.

    Adaptive policies (which follow one of the others) are drawn beneath the others,
    thinner and dashed, with hollow markers at staggered steps: the line they follow stays
    whole and is ringed by their markers, and they show where they leave it. A policy
    that diverged is drawn up to its divergence step and marked in the legend. A curve
    that peaks more than :data:`OFF_SCALE_RATIO` times above the next lower one (a
    diverging policy's curve reaches 1e300) does not set the y axis, so that the others
    are not flattened: it is clipped where it leaves the axis (a triangle on the top
    edge), drawn without its band, and its legend entry and a note beside the legend say
    so and give its peak.

    Parameters
    ----------
    result : SimulationResult
    ax : matplotlib.axes.Axes, optional
        Axes to draw into; a new figure when omitted.
    policies : sequence of str, optional
        Subset and order of the policies to draw.
    bands : bool
        Shade the 95% confidence interval over runs.
    log : bool
        Logarithmic y axis.
    title : str, optional
        Default: :func:`figure_title` (the scenario's name, or its size and network).

    Returns
    -------
    dict
        ``{"lines": [...], "bands": [...], "changes": [...], "detections": [...],
        "clipped": [...], "notes": [...]}`` of matplotlib artists (``clipped``: the
        triangles where an off-scale curve leaves the axis; ``notes``: the text saying so).
        A policy that diverged is drawn up to its divergence step and marked in the legend.
        Where policies detect changes (``result.detection``), each change's mean detection
        time (change step plus mean delay) is marked by a dotted line.
    """
    if ax is None:
        plt = pyplot()
        _, ax = plt.subplots(figsize=(8.5, 3.6), layout="constrained")
    names = list(result.policies if policies is None else policies)
    steps = np.arange(result.steps)
    with np.errstate(invalid="ignore", over="ignore"):
        low, high = result.ci_low, result.ci_high
    artists: dict[str, list] = {"lines": [], "bands": [], "changes": [], "detections": [],
                                "clipped": [], "notes": []}
    curves = []  # (p, stop, mean, low, high) with non-finite values as NaN
    for name in names:
        p = result.index(name)
        stop = int(result.diverged_step[p]) if result.diverged_step[p] >= 0 else result.steps
        finite = [np.where(np.isfinite(a[p, :stop]), a[p, :stop], np.nan)
                  for a in (result.mean, low, high)]
        curves.append((p, stop, *finite))
    peaks = [float(np.nanmax(c[2])) if np.isfinite(c[2]).any() else np.nan for c in curves]
    off = _off_scale(peaks)
    clipping = any(off) and not all(off)

    styles = _styles(result, names, [c[2] for c in curves])
    for (p, stop, mean, lo, hi), name, style, is_off, peak in zip(
            curves, names, styles, off, peaks):
        label = name
        if result.diverged_step[p] >= 0:
            label = f"{name} (diverged at step {stop})"
        if is_off and clipping:
            label += f"\n  off the axis, peak {peak:.2g}"
        (line,) = ax.plot(steps[:stop], mean, label=label, **style)
        artists["lines"].append(line)
        if bands and result.runs > 1 and not is_off:
            artists["bands"].append(ax.fill_between(
                steps[:stop], lo, hi, color=style["color"], alpha=0.2, linewidth=0))

    for change in result.phase_starts[1:]:
        artists["changes"].append(ax.axvline(change, color="black", linestyle="--",
                                             linewidth=0.8, alpha=0.6))
    if artists["changes"]:
        artists["changes"][0].set_label("change step")
    detection = getattr(result, "detection", None) or {}
    if detection:
        block = next(iter(detection.values()))       # the sensors' part is shared
        for change in block.get("changes", []):
            delay = change.get("delay", {}).get("mean")
            if delay is None:
                continue
            artists["detections"].append(ax.axvline(
                change["step"] + delay, color="#ff7f0e", linestyle=":", linewidth=1.2,
                alpha=0.9))
        if artists["detections"]:
            artists["detections"][0].set_label("detected (mean delay)")
    ax.set_xlabel("time step k")
    ax.set_ylabel(r"mean of $\|e_i(k)\|^2$ over systems")
    ax.set_xlim(0, result.steps - 1)
    if log:
        ax.set_yscale("log")
    else:
        ax.set_ylim(bottom=0)

    if clipping:
        # The axis spans the curves that are on it (and their bands); the others leave it.
        kept = [c for c, o in zip(curves, off) if not o]
        shown = np.concatenate([c[2] for c in kept] + (
            [c[4] for c in kept] if bands and result.runs > 1 else []))
        top = np.nanmax(shown)  # the kept means are finite somewhere
        if top <= 0:
            top = 1.0
        if log:
            bottom = min(np.nanmin(np.where(c[2] > 0, c[2], np.nan)) for c in kept)
            ax.set_ylim(bottom / 2 if np.isfinite(bottom) else None, top * 2)
        else:
            ax.set_ylim(0, top * 1.08)
        limit = ax.get_ylim()[1]
        clipped = []
        for (_, _, mean, *_), name, is_off, style in zip(curves, names, off, styles):
            if not is_off:
                continue
            above = np.flatnonzero(mean > limit)
            if above.size:
                (marker,) = ax.plot([above[0]], [limit], marker="^", color=style["color"],
                                    markersize=7, linestyle="none", clip_on=False, zorder=4)
                artists["clipped"].append(marker)
            clipped.append(name)
        artists["notes"].append(ax.text(
            1.01, 0.0, "y axis clipped to the other curves:\n" + "\n".join(
                f"{name} leaves it" for name in clipped),
            transform=ax.transAxes, fontsize="x-small", va="bottom", ha="left"))

    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small",
              frameon=False)
    ax.set_title(figure_title(result, bands) if title is None else title, fontsize="medium")
    return artists


def save_figure(result, directory: str | Path, stem: str = "figure") -> list[Path]:
    """Write ``figure.png`` and ``figure.pdf`` of :func:`plot_mean_squared_error`."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 3.6), layout="constrained")
    plot_mean_squared_error(result, ax=ax)
    paths = [Path(directory) / f"{stem}.png", Path(directory) / f"{stem}.pdf"]
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


def plot_breadth(report: dict[str, Any], axes=None):
    """Each policy's mean squared error over the gust window against the number of
    disturbed systems ``m``, one panel per gust scale, the crossover ``m*`` marked (a
    :func:`commsched.experiments.robustness.breadth_index` report).

    The second policy's points are the evaluated ``m`` with their 95% intervals; the first
    policy's line is exact for every ``m`` where the report says so, else its points.
    Returns the figure.
    """
    plt = pyplot()
    scales = report["scales"]
    if axes is None:
        fig, axes = plt.subplots(1, len(scales), figsize=(3.2 * len(scales) + 0.6, 3.2),
                                 layout="constrained", squeeze=False)
        axes = axes[0]
    else:
        fig = axes[0].figure
    first, second = report["policies"]
    for ax, entry in zip(axes, scales):
        rows = entry["evaluations"]
        m = np.array([row["count"] for row in rows])
        for key, name, colour, marker in (("first", first, "C0", "s"),
                                          ("second", second, "C1", "o")):
            if key == "first" and "first_exact" in entry:
                exact = np.asarray(entry["first_exact"])
                ax.plot(np.arange(exact.size)[1:], exact[1:], color=colour,
                        label=f"{name} (exact)")
                continue
            mean = np.array([row[key]["mean"] for row in rows])
            low = np.array([row[key]["ci95"][0] for row in rows])
            high = np.array([row[key]["ci95"][1] for row in rows])
            ax.errorbar(m, mean, yerr=[mean - low, high - mean], color=colour, fmt=marker,
                        ms=4, capsize=2, linestyle="-", linewidth=0.8, label=name)
        if entry["m_star"] is not None:
            ax.axvline(entry["m_star"], color="0.3", linestyle="--", linewidth=1)
            ax.annotate(f"m* = {entry['m_star']}", (entry["m_star"], 1.0),
                        xycoords=("data", "axes fraction"), xytext=(3, -12),
                        textcoords="offset points", fontsize=8)
        ax.set_title(f"gust scale {entry['scale']:g}", fontsize=9)
        ax.set_xlabel("disturbed systems m")
        ax.set_xlim(0, report["systems"] + 1)
    axes[0].set_ylabel("mean squared error over the gust window")
    axes[0].legend(fontsize=8, loc="upper left")
    return fig


def save_breadth(report: dict[str, Any], directory: str | Path,
                 stem: str = "robustness") -> list[Path]:
    """Write ``robustness.png`` and ``robustness.pdf`` of :func:`plot_breadth`."""
    plt = pyplot()
    fig = plot_breadth(report)
    Path(directory).mkdir(parents=True, exist_ok=True)
    paths = [Path(directory) / f"{stem}.png", Path(directory) / f"{stem}.pdf"]
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths
