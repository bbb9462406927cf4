"""The detectors' operating characteristic: mean detection delay against false alarms.

``commsched detect-curve FILE`` runs the sensors' detectors and re-identification of a
scenario (:func:`commsched.detection.run_detectors`, without any policy: what the sensors
do does not depend on the scheduler) for several false-alarm rates, on one draw of the
plant's trajectory, and plots for every change of the scenario the mean delay of its
detection against the false alarms per 1000 tested system-steps: the curve a user picks a
``[detection] false_alarm_rate`` from.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .detection import DetectionSettings, run_detectors
from .errors import ConfigError, check_int, check_real
from .experiments.runner import resolve
from .experiments.scenario import build_plant, scenario_seed
from .plotting import pyplot
from .results import jsonable

__all__ = ["DEFAULT_RATES", "detection_curve", "plot_detection_curve", "save_detection_curve"]

#: False-alarm rates (per system per step) swept by default.
DEFAULT_RATES = (1e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2)


def detection_curve(scenario: Any, rates: Sequence[float] = DEFAULT_RATES, *,
                    runs: int | None = None, seed: int | None = None) -> dict[str, Any]:
    """Sweep the false-alarm rate of a scenario's detectors.

    Parameters
    ----------
    scenario : Scenario or str
        A scenario, or a registered experiment's name; its ``[detection]`` table (or the
        defaults) gives every setting but the rate.
    rates : sequence of float
        False-alarm rates per system per step.
    runs, seed : int, optional
        Override ``scenario.runs`` and ``scenario.seed``.

    Returns
    -------
    dict
        JSON-ready: the scenario's name, runs, steps, the settings, and ``points``: per
        rate the configured rate, the measured false alarms per 1000 tested system-steps
        (mean, 95% CI) and per change its step, systems, detected fraction and delay
        (mean, 95% CI).
    """
    scenario = resolve(scenario, runs, seed)
    if not rates:
        raise ConfigError("rates: expected at least one false-alarm rate, got none")
    rates = sorted(check_real(f"rates[{j}]", rate, minimum=0.0, strict=True)
                   for j, rate in enumerate(rates))
    base = scenario.detection.build() if scenario.detection is not None \
        else DetectionSettings()
    settings = [dataclasses.replace(base, false_alarm_rate=rate) for rate in rates]
    plant = build_plant(scenario)
    steps = scenario.scenario.steps
    runs = check_int("runs", scenario.scenario.runs, minimum=1)
    statistics = run_detectors(plant, settings, runs=runs, steps=steps,
                               seed=scenario_seed(scenario, 1))
    points = []
    for rate, stats in zip(rates, statistics, strict=True):
        points.append({
            "false_alarm_rate": rate,
            "false_alarms_per_1000_system_steps": stats["false_alarms_per_1000_system_steps"],
            "tested_fraction": stats["tested_fraction"],
            "reidentifications": stats["reidentifications"],
            "changes": [{"step": c["step"], "systems": c["systems"],
                         "detected_fraction": c["detected_fraction"],
                         "min_detected_fraction": c["min_detected_fraction"],
                         "delay": c["delay"]} for c in stats["changes"]]})
    return {"experiment": scenario.name, "runs": runs, "steps": steps,
            "seed": scenario.scenario.seed, "settings": base.to_dict(),
            "changes": [{"step": c["step"], "systems": c["systems"]}
                        for c in (statistics[0]["changes"] if statistics else [])],
            "points": points}


def _label(change: dict[str, Any]) -> str:
    systems = change["systems"]
    text = (f"{systems[0]}-{systems[-1]}" if len(systems) > 2
            and systems == list(range(systems[0], systems[-1] + 1))
            else ", ".join(str(i) for i in systems))
    return f"change at step {change['step']} (systems {text})"


def plot_detection_curve(curve: dict[str, Any], ax=None) -> dict[str, list]:
    """Mean detection delay against false alarms per 1000 system-steps, one line per
    change, each point marked with its configured rate.

    Parameters
    ----------
    curve : dict
        The output of :func:`detection_curve`.
    ax : matplotlib.axes.Axes, optional

    Returns
    -------
    dict
        ``{"lines": [...], "labels": [...]}`` of matplotlib artists.
    """
    if ax is None:
        plt = pyplot()
        _, ax = plt.subplots(figsize=(7.5, 4.2), layout="constrained")
    artists: dict[str, list] = {"lines": [], "labels": []}
    points = curve["points"]
    alarms = np.array([p["false_alarms_per_1000_system_steps"]["mean"] or np.nan
                       for p in points], dtype=float)
    for j, change in enumerate(curve["changes"]):
        delays = np.array([p["changes"][j]["delay"]["mean"] if p["changes"][j]["delay"]
                           ["mean"] is not None else np.nan for p in points], dtype=float)
        (line,) = ax.plot(alarms, delays, marker="o", label=_label(change))
        artists["lines"].append(line)
        if j == 0:
            for point, x, y in zip(points, alarms, delays, strict=True):
                if np.isfinite(x) and np.isfinite(y):
                    artists["labels"].append(ax.annotate(
                        f"{point['false_alarm_rate']:g}", (x, y), textcoords="offset points",
                        xytext=(4, 4), fontsize="x-small"))
    finite = alarms[np.isfinite(alarms) & (alarms > 0)]
    if finite.size:
        ax.set_xscale("log")
    ax.set_xlabel("false alarms per 1000 tested system-steps (measured)")
    ax.set_ylabel("mean detection delay [steps]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", frameon=False)
    ax.set_title(f"{curve['experiment']}: delay against false alarms, {curve['runs']} runs "
                 "(labels: configured rate)", fontsize="medium")
    return artists


def save_detection_curve(curve: dict[str, Any], directory: str | Path) -> list[Path]:
    """Write ``detect_curve.json``, ``detect_curve.csv`` and ``detect_curve.png/.pdf``."""
    # pandas loads only when the curve is saved.
    import pandas as pd

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = [directory / "detect_curve.json", directory / "detect_curve.csv",
             directory / "detect_curve.png", directory / "detect_curve.pdf"]
    paths[0].write_text(json.dumps(jsonable(curve), indent=2) + "\n")
    rows = []
    for point in curve["points"]:
        alarms = point["false_alarms_per_1000_system_steps"]
        for change in point["changes"]:
            rows.append({"false_alarm_rate": point["false_alarm_rate"],
                         "false_alarms_per_1000_system_steps": alarms["mean"],
                         "change_step": change["step"],
                         "detected_fraction": change["detected_fraction"],
                         "min_detected_fraction": change["min_detected_fraction"],
                         "mean_delay": change["delay"]["mean"]})
    pd.DataFrame(rows).to_csv(paths[1], index=False)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.2), layout="constrained")
    plot_detection_curve(curve, ax=ax)
    fig.savefig(paths[2], dpi=150)
    fig.savefig(paths[3])
    plt.close(fig)
    return paths
