"""Figures. Plot functions take an optional ``ax`` and return the artists they drew."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_mean_squared_error", "save_figure", "POLICY_STYLES"]

#: Colours and line styles of the built-in policy names (the paper's three schemes).
POLICY_STYLES: dict[str, dict[str, Any]] = {
    "round-robin": {"color": "#1f77b4", "linestyle": "-"},
    "predictive": {"color": "#d62728", "linestyle": "-"},
    "adaptive-bound": {"color": "#7f7f7f", "linestyle": ":"},
    "adaptive-simulation": {"color": "#2ca02c", "linestyle": "--"},
    "adaptive-detected": {"color": "#ff7f0e", "linestyle": "-."},
    "adaptive-bound-detected": {"color": "#8c564b", "linestyle": "-."},
}
_FALLBACK = ["#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf", "#ff7f0e"]


def _pyplot():
    import matplotlib
    if matplotlib.get_backend().lower() not in {"agg", "pdf", "svg"}:
        try:
            matplotlib.use("Agg")
        except Exception:  # an interactive session chose its backend already
            pass
    import matplotlib.pyplot as plt
    return plt


def plot_mean_squared_error(result, ax=None, *, policies=None, bands: bool = True,
                            log: bool = False, title: str | None = None) -> dict[str, list]:
    """Mean quadratic error per step with 95% confidence bands, like the paper's Fig. 2.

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

    Returns
    -------
    dict
        ``{"lines": [...], "bands": [...], "changes": [...], "detections": [...]}`` of
        matplotlib artists. A policy that diverged is drawn up to its divergence step and
        marked in the legend. Where policies detect changes (``result.detection``), each
        change's mean detection time (change step plus mean delay) is marked by a dotted
        line.
    """
    if ax is None:
        plt = _pyplot()
        _, ax = plt.subplots(figsize=(8.5, 3.6), layout="constrained")
    names = list(result.policies if policies is None else policies)
    steps = np.arange(result.steps)
    low, high = result.ci_low, result.ci_high
    artists: dict[str, list] = {"lines": [], "bands": [], "changes": [], "detections": []}
    for number, name in enumerate(names):
        p = result.index(name)
        style = dict(POLICY_STYLES.get(name, {"color": _FALLBACK[number % len(_FALLBACK)]}))
        stop = result.steps
        label = name
        if result.diverged_step[p] >= 0:
            stop = int(result.diverged_step[p])
            label = f"{name} (diverged at step {stop})"
        (line,) = ax.plot(steps[:stop], result.mean[p, :stop], label=label, linewidth=1.3,
                          **style)
        artists["lines"].append(line)
        if bands and result.runs > 1:
            artists["bands"].append(ax.fill_between(
                steps[:stop], low[p, :stop], high[p, :stop], color=style["color"],
                alpha=0.2, linewidth=0))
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
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small",
              frameon=False)
    if title is None:
        experiment = result.metadata.get("experiment")
        title = (f"{experiment}: " if experiment else "") + \
            f"mean over {result.runs} runs, 95% CI bands"
    ax.set_title(title, fontsize="medium")
    return artists


def save_figure(result, directory: str | Path, stem: str = "figure") -> list[Path]:
    """Write ``figure.png`` and ``figure.pdf`` of :func:`plot_mean_squared_error`."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 3.6), layout="constrained")
    plot_mean_squared_error(result, ax=ax)
    paths = [Path(directory) / f"{stem}.png", Path(directory) / f"{stem}.pdf"]
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths
