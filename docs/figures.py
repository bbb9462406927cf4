"""The figures of the README and the documentation site, and every number quoted beside
them, from one script.

Run from the repository root::

    python -m docs.figures                 # run everything (a few minutes on 2 cores) and
                                           # write docs/images/*.png, docs/images/numbers.json
                                           # and the figure captions of the pages
    python -m docs.figures --check         # run again, compare with what is written (exit 1
                                           # on a difference); writes nothing
    python -m docs.figures --captions      # only re-render the captions from numbers.json
    python -m docs.figures --only paper-synthetic     # a subset (repeatable)

Each figure is what its caption's command writes as ``figure.png`` (the sweep's
``phase_diagram.png``). The captions are rendered from the numbers, comparisons included
("lower", "higher", "close"), into the pages (the README and ``docs/*.md``) between
``<!-- figures:NAME -->`` and ``<!-- /figures:NAME -->``, wherever such a block stands: edit
the templates here, not the pages. ``tests/test_figures.py`` checks the pages against
``numbers.json`` and ``numbers.json`` against a fresh run of the parts that fit in the test
suite's time (see there).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import re
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
IMAGES = ROOT / "docs" / "images"
NUMBERS = IMAGES / "numbers.json"
README = ROOT / "README.md"
#: The pages that may hold caption blocks and figures.
PAGES = (README, *sorted((ROOT / "docs").glob("*.md")))
SWEEP_FILE = "examples/sweep-heterogeneity.toml"
SCHEDULERS_SWEEP_FILE = "examples/sweep-schedulers.toml"
DETECTION_SWEEP_FILE = "examples/sweep-detection.toml"

__all__ = ["CAPTIONS", "FIGURES", "compute", "render_captions", "sweep_cells"]


# -- runs ------------------------------------------------------------------------------------

def _run(scenario, runs: int, seed: int, directory: Path | None, image: str | None):
    """``commsched run``: the run, its files, and its figure copied to docs/images."""
    import commsched
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # divergence would be in the numbers
        result = commsched.run(scenario, runs=runs, seed=seed)
    if directory is not None and image is not None:
        result.save(directory / "run")
        shutil.copyfile(directory / "run" / "figure.png", IMAGES / image)
    return result


def _run_numbers(result, **settings: Any) -> dict[str, Any]:
    """Per phase and policy: the mean squared error and its 95% CI; the adaptive choices."""
    summary = result.summary()
    phases = []
    for phase in summary["phases"]:
        phases.append({
            "start": phase["start"], "stop": phase["stop"],
            "mean_squared_error": {name: entry["mean"]
                                   for name, entry in phase["mean_squared_error"].items()},
            "ci95": {name: entry["ci95"] for name, entry in phase["mean_squared_error"].items()},
        })
    decisions = {name: [d["choice"] for d in details["decisions"]]
                 for name, details in summary["policy_details"].items()
                 if "decisions" in details}
    balance = (summary.get("plant") or {}).get("balance") or {}
    # Per detecting policy: each change's detection (the least-detected changed system,
    # the mean delay) and the false alarms.
    detection = {
        name: {"changes": [{"step": c["step"], "systems": c["systems"],
                            "min_detected_fraction": c["min_detected_fraction"],
                            "mean_delay": c["delay"]["mean"]} for c in block["changes"]],
               "false_alarms_per_1000_system_steps":
                   block["false_alarms_per_1000_system_steps"]["mean"],
               "false_alarms_per_1000_system_steps_initial_model":
                   block["false_alarms_per_1000_system_steps_initial_model"]["mean"],
               "reidentifications": block["reidentifications"]}
        for name, block in (summary.get("detection") or {}).items()}
    return {"settings": {"runs": result.runs, "steps": result.steps, **settings},
            "phases": phases, "decisions": decisions, "detection": detection,
            "diverged": [name for name, flag in summary["diverged"].items() if flag],
            "all_balanced": balance.get("all_balanced"),
            "reproduces_paper": summary["reproduces_paper"]}


def _false_alarm_rate(name: str) -> float:
    import commsched
    return commsched.get_experiment(name)["detection"]["false_alarm_rate"]


def paper_synthetic(directory: Path | None) -> dict[str, Any]:
    result = _run("paper-synthetic", 500, 1, directory, "paper_synthetic.png")
    return _run_numbers(result, experiment="paper-synthetic", seed=1,
                        false_alarm_rate=_false_alarm_rate("paper-synthetic"))


def paper_cartpole(directory: Path | None) -> dict[str, Any]:
    result = _run("paper-cartpole", 50, 1, directory, "paper_cartpole.png")
    numbers = _run_numbers(result, experiment="paper-cartpole", seed=1,
                           false_alarm_rate=_false_alarm_rate("paper-cartpole"))
    # Where the phase-2 gap between the schemes lies: the share in the first 50 steps.
    start = numbers["phases"][1]["start"]
    gap = (result.mean[result.index("round-robin"), start:]
           - result.mean[result.index("predictive"), start:])
    numbers["gap_share_first_50_steps"] = float(gap[:50].sum() / gap.sum())
    return numbers


def paper_cartpole_measured(directory: Path | None) -> dict[str, Any]:
    """paper-cartpole with sensors that measure position and angle (a filter each)."""
    result = _run("paper-cartpole-measured", 50, 1, directory, "paper_cartpole_measured.png")
    numbers = _run_numbers(result, experiment="paper-cartpole-measured", seed=1)
    sensing = result.summary()["plant"]["sensing"]
    numbers["filter_error_model"] = [float(np.mean(values))
                                     for values in sensing["filter_error_model"]]
    numbers["filter_error_realised"] = float(np.mean(sensing["filter_error_realised"]))
    return numbers


def mager_disturbance(directory: Path | None) -> dict[str, Any]:
    result = _run("mager-disturbance", 50, 1, directory, "mager_disturbance.png")
    return _run_numbers(result, experiment="mager-disturbance", seed=1)


def cartpole_sine(directory: Path | None) -> dict[str, Any]:
    """paper-cartpole with the sine fitted as a known input (no figure)."""
    import commsched
    scenario = commsched.get_experiment("paper-cartpole").replace(
        {"dynamics.identify_with_sine": True})
    result = _run(scenario, 20, 1, None, None)
    return _run_numbers(result, experiment="paper-cartpole", seed=1,
                        identify_with_sine=True)


def schedulers(directory: Path | None) -> dict[str, Any]:
    """Every scheduler on one fleet; the optimised tables' exact costs beside the means."""
    result = _run("schedulers", 200, 1, directory, "schedulers.png")
    numbers = _run_numbers(result, experiment="schedulers", seed=1)
    details = result.summary()["policy_details"]["optimised-periodic"]
    numbers["optimised_cost"] = [
        {"cycle": p["schedule"]["cycle"], "cost": p["schedule"]["cost"],
         "round_robin_cost": p["schedule"]["round_robin_cost"]} for p in details["phases"]]
    return numbers


#: The gust scales of the swarm's breadth index, and the runs of its `commsched run`.
SWARM_SCALES = (2.0, 5.0, 10.0, 20.0)
SWARM_RUNS = 50


def swarm_gust(directory: Path | None) -> dict[str, Any]:
    """The swarm's breadth index (its figure) and its run under gusts of growing breadth."""
    import commsched
    from commsched.experiments.robustness import breadth_index
    from commsched.plotting import save_breadth
    scenario = commsched.get_experiment("swarm-gust")
    report = breadth_index(scenario, SWARM_SCALES)
    if directory is not None:
        save_breadth(report, directory / "robustness")
        shutil.copyfile(directory / "robustness" / "robustness.png", IMAGES / "swarm_gust.png")
    result = _run(scenario, SWARM_RUNS, 1, None, None)
    summary = result.summary()
    gusts = [{"step": g["step"], "count": g["count"], "scale": g["scale"],
              "duration": g["duration"],
              "policies": {name: {"during": stats["mean_squared_error"]["mean"],
                                  "with_recovery": stats["with_recovery"]["mean"],
                                  "recovery_steps": stats["recovery_steps"],
                                  "stale_share": stats["stale_share"]}
                           for name, stats in g["policies"].items()}}
             for g in summary["gusts"]]
    decisions = {name: [d["choice"] for d in details["decisions"]]
                 for name, details in summary["policy_details"].items()
                 if "decisions" in details and details.get("changes") != "detected"}
    return {"settings": {"runs": report["runs"], "run_runs": SWARM_RUNS, "seed": 1,
                         "systems": report["systems"], **report["gust"],
                         "slots_periodic": scenario.network.slots_periodic,
                         "slots_predictive": scenario.network.slots_predictive},
            "breadth": [{"scale": e["scale"], "m_star": e["m_star"], "bracket": e["bracket"]}
                        for e in report["scales"]],
            "gusts": gusts, "decisions": decisions}


# -- the sweep -------------------------------------------------------------------------------

def _cell_rows(sweep, summary) -> list[dict[str, Any]]:
    """The phase diagram's cells: axes, the winner, the means and the criteria's choices."""
    rows = []
    selected = summary[summary["phase"] == sweep.plot.phase]
    for _, row in selected.sort_values("point").iterrows():
        rows.append({
            "point": int(row["point"]),
            **{axis.path: _plain(row[axis.path]) for axis in sweep.axes},
            "winner": row["winner"],
            "relative_difference": float(row["relative_difference"]),
            "round_robin": float(row["mean_squared_error[round-robin]"]),
            "predictive": float(row["mean_squared_error[predictive]"]),
            "bound_choice": row["bound_choice"],
            "simulation_choice": row["simulation_choice"],
        })
    return rows


def _plain(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


def _counts(cells: list[dict[str, Any]], slots_axis: str = "network.slots_predictive",
            ratio_axis: str = "noise.ratio") -> dict[str, Any]:
    """What the caption says about the cells, counted from them."""
    def count(condition: Callable[[dict], bool]) -> int:
        return sum(1 for c in cells if condition(c))

    decided = [c for c in cells if c["winner"] in ("predictive", "round-robin")]
    slots = sorted({c[slots_axis] for c in cells})
    homogeneous = [c for c in cells if c[ratio_axis] == 1]
    return {
        "cells": len(cells),
        "predictive_better": count(lambda c: c["winner"] == "predictive"),
        "round_robin_better": count(lambda c: c["winner"] == "round-robin"),
        "not_significant": count(lambda c: c["winner"] == "tie"),
        "bound_picks_predictive": count(lambda c: c["bound_choice"] == "predictive"),
        "simulation_picks_predictive": count(lambda c: c["simulation_choice"] == "predictive"),
        "decided": len(decided),
        "simulation_picks_winner": sum(c["simulation_choice"] == c["winner"] for c in decided),
        "fewest_slots": slots[0],
        "cells_with_fewest_slots": count(lambda c: c[slots_axis] == slots[0]),
        "predictive_better_with_fewest_slots": count(
            lambda c: c[slots_axis] == slots[0] and c["winner"] == "predictive"),
        # Equal variances: every fraction is the same fleet, so one winner per K_pred.
        "homogeneous_winner": {str(k): (winners.pop() if len(winners := {
            c["winner"] for c in homogeneous if c[slots_axis] == k}) == 1 else "mixed")
            for k in slots},
    }


def _sweep(file: str, image: str, directory: Path | None, workers: int | None):
    """``commsched sweep FILE`` into a fresh folder (never a stale, resumed sweep); with
    ``directory``, its phase diagram copied to docs/images/``image``."""
    from commsched.sweeps import load_sweep, run_sweep
    sweep = load_sweep(ROOT / file)
    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch) / "sweep"
        outcome = run_sweep(sweep, out, workers=workers, progress=sys.stderr.isatty(),
                            plot=directory is not None)
        if directory is not None:
            shutil.copyfile(out / "phase_diagram.png", IMAGES / image)
    return sweep, outcome


def sweep_heterogeneity(directory: Path | None, workers: int | None = None) -> dict[str, Any]:
    sweep, outcome = _sweep(SWEEP_FILE, "phase_diagram.png", directory, workers)
    cells = _cell_rows(sweep, outcome.summary)
    settings = {"file": SWEEP_FILE, "phase": sweep.plot.phase,
                "slots_periodic": sweep.base.network.slots_periodic}
    return {"settings": settings, **_counts(cells), "cell_table": cells}


def sweep_cells(points: list[int], file: str = SWEEP_FILE) -> list[dict[str, Any]]:
    """The cells of some grid points of a sweep (the heterogeneity one by default),
    computed afresh in this process with the sweep's own seeds (what the sweep gives for
    them, whatever else it runs)."""
    import pandas as pd

    from commsched.sweeps import compute_criteria, compute_runs, load_sweep, summarise
    sweep = load_sweep(ROOT / file)
    runs, criteria = [], []
    for task in sweep.tasks():
        if task.point not in points:
            continue
        scenario = sweep.points[task.point]
        if task.kind == "criteria":
            seeds = [sweep.criteria_seed(task.point, j)
                     for j in range(1 + len(scenario.change_steps))]
            criteria.extend(compute_criteria(scenario, task.point, seeds))
        else:
            runs.append(pd.DataFrame(compute_runs(
                scenario, task.point, task.chunk, task.first_run, task.runs,
                sweep.runs_seed(task.point, task.chunk))))
    summary = summarise(sweep, pd.concat(runs, ignore_index=True), pd.DataFrame(criteria))
    rows = {"best": _best_rows, "detection": _detection_rows}.get(sweep.plot.show, _cell_rows)
    return rows(sweep, summary)


def _best_rows(sweep, summary) -> list[dict[str, Any]]:
    """The categorical diagram's cells: axes, the best policy, its margin, all means."""
    selected = summary[summary["phase"] == sweep.plot.phase]
    names = [c[len("mean_squared_error["):-1] for c in summary.columns
             if c.startswith("mean_squared_error[")]
    return [{"point": int(row["point"]),
             **{axis.path: _plain(row[axis.path]) for axis in sweep.axes},
             "best": row["best"], "runner_up": row["runner_up"],
             "best_significant": bool(row["best_significant"]),
             "mean_squared_error": {n: float(row[f"mean_squared_error[{n}]"]) for n in names}}
            for _, row in selected.sort_values("point").iterrows()]


def _best_counts(cells: list[dict[str, Any]]) -> dict[str, Any]:
    """Cells won per policy (and significantly won), in the order of most cells."""
    won: dict[str, int] = {}
    for c in cells:
        won[c["best"]] = won.get(c["best"], 0) + 1
    clear = {name: sum(1 for c in cells if c["best"] == name and c["best_significant"])
             for name in won}
    order = sorted(won, key=lambda name: (-won[name], name))
    return {"cells": len(cells), "best": {n: won[n] for n in order},
            "significant": {n: clear[n] for n in order}}


def sweep_schedulers(directory: Path | None, workers: int | None = None) -> dict[str, Any]:
    sweep, outcome = _sweep(SCHEDULERS_SWEEP_FILE, "schedulers_map.png", directory, workers)
    cells = _best_rows(sweep, outcome.summary)
    return {"settings": {"file": SCHEDULERS_SWEEP_FILE, "phase": sweep.plot.phase},
            **_best_counts(cells), "cell_table": cells}


def _detection_rows(sweep, summary) -> list[dict[str, Any]]:
    """The detection diagram's cells: axes, the share of runs and changed systems
    detected, the mean delay and the false alarms per 1000 system-steps."""
    selected = summary[summary["phase"] == sweep.plot.phase]
    return [{"point": int(row["point"]),
             **{axis.path: _plain(row[axis.path]) for axis in sweep.axes},
             "detected_fraction": float(row["detected_fraction"]),
             "detection_delay": float(row["detection_delay"]),
             "false_alarms_per_1000_system_steps":
                 float(row["false_alarms_per_1000_system_steps"])}
            for _, row in selected.sort_values("point").iterrows()]


def _detection_counts(cells: list[dict[str, Any]]) -> dict[str, Any]:
    """Per window: the delay at the lowest and the highest false-alarm rate and the
    lowest delay (and its rate); the largest relative gap between the measured false
    alarms and the configured rate; the cells where some run missed the change."""
    rate, window = "detection.false_alarm_rate", "detection.window"
    by_window = {}
    for w in sorted({c[window] for c in cells}):
        row = sorted((c for c in cells if c[window] == w), key=lambda c: c[rate])
        best = min(row, key=lambda c: c["detection_delay"])
        gap = max(abs(c["false_alarms_per_1000_system_steps"] / (1000 * c[rate]) - 1)
                  for c in row)
        by_window[str(w)] = {"lowest_rate": row[0][rate], "highest_rate": row[-1][rate],
                             "delay_at_lowest_rate": row[0]["detection_delay"],
                             "delay_at_highest_rate": row[-1]["detection_delay"],
                             "fastest_rate": best[rate], "fastest_delay": best["detection_delay"],
                             "false_alarm_gap": gap}
    return {"cells": len(cells), "by_window": by_window,
            "cells_missing_a_detection": sum(1 for c in cells if c["detected_fraction"] < 1)}


def sweep_detection(directory: Path | None, workers: int | None = None) -> dict[str, Any]:
    sweep, outcome = _sweep(DETECTION_SWEEP_FILE, "detection_map.png", directory, workers)
    cells = _detection_rows(sweep, outcome.summary)
    change = sweep.base.change[0]
    settings = {"file": DETECTION_SWEEP_FILE, "phase": sweep.plot.phase,
                "runs": sweep.base.scenario.runs, "change_step": change.step,
                "changed_systems": list(change.systems),
                "variance_ratio": change.variance / sweep.base.noise.variance}
    return {"settings": settings, **_detection_counts(cells), "cell_table": cells}


# -- captions --------------------------------------------------------------------------------

def _f(value: float) -> str:
    """Three significant digits, trailing zeros kept (0.110, 0.00109, 1.45)."""
    return f"{value:#.3g}".rstrip(".")


def _compare(a: str, x: float, b: str, y: float, *, close: float = 0.05,
             why: str = "") -> str:
    """"A is lower (x vs y)" or "the schemes are close (x vs y)", from the numbers;
    ``why`` goes inside the parentheses."""
    why = f": {why}" if why else ""
    if abs(x - y) <= close * max(abs(x), abs(y)):
        return f"the schemes are close ({_f(x)} vs {_f(y)}{why})"
    low = a if x < y else b
    return f"{low} is lower ({_f(min(x, y))} vs {_f(max(x, y))}{why})"


def _phase(numbers: dict, j: int, policy: str) -> float:
    return numbers["phases"][j]["mean_squared_error"][policy]


def _better(numbers: dict, j: int) -> str:
    rr, pred = _phase(numbers, j, "round-robin"), _phase(numbers, j, "predictive")
    return "round-robin" if rr <= pred else "predictive"


def _follows(numbers: dict, policy: str) -> str:
    choices = numbers["decisions"][policy]
    better = [_better(numbers, j) for j in range(len(numbers["phases"]))]
    hits = sum(c == b for c, b in zip(choices, better))
    if len(set(choices)) == 1:
        what = f"stays on {choices[0]}"
    else:
        what = "picks " + ", then ".join(choices)
    return f"{what}, the lower scheme in {hits} of {len(better)} phases"


def _without_oracle(numbers: dict, who: str, changed: list[str],
                    oracle: str = "adaptive-simulation") -> str:
    """What the detecting adaptive policy's sensors found, and its error against the
    oracle's per phase; ``changed`` names each change's systems."""
    block = numbers["detection"][who]
    found = [f"{label} {_share_of_runs(c['min_detected_fraction'])} after"
             f" {c['mean_delay']:.2f} steps on average"
             for label, c in zip(changed, block["changes"], strict=True)]
    values = [f"{_phase(numbers, j, who) / _phase(numbers, j, oracle):.2f}"
              for j in range(len(numbers["phases"]))]
    ratios = ", ".join(values[:-1]) + " and " + values[-1] if len(values) > 1 else values[0]
    rate = numbers["settings"].get("false_alarm_rate")
    configured = f" (configured: {1000 * rate:g})" if rate is not None else ""
    return (f"Without the oracle ({who}, squares) the sensors detect "
            + " and ".join(found)
            + f" (dotted lines: the mean detection times), with"
            f" {_f(block['false_alarms_per_1000_system_steps'])} false alarms per 1000"
            f" system-steps{configured}; re-evaluating its criterion at each new model, its"
            f" error is {ratios} times the oracle's in the {len(numbers['phases'])} phases"
            " (each from its change on, the detection delay included).")


def _share_of_runs(fraction: float) -> str:
    return "in every run" if fraction == 1.0 else f"in at least {100 * fraction:.0f}% of runs"


def caption_paper_synthetic(n: dict) -> str:
    s = n["paper-synthetic"]
    settings = s["settings"]
    rr = "round-robin"
    pr = "predictive triggering"
    return (
        f"*`commsched run paper-synthetic --runs {settings['runs']} --seed {settings['seed']}`:"
        " mean squared error per step (95% confidence bands over runs; dashed vertical lines:"
        " the dynamics change). Steps 0-99: "
        + _compare(rr, _phase(s, 0, "round-robin"), pr, _phase(s, 0, "predictive"))
        + "; after system 19 becomes noisy (step 100) "
        + _compare(rr, _phase(s, 1, "round-robin"), pr, _phase(s, 1, "predictive"))
        + "; after 15 systems become noisier (step 200) "
        + _compare(rr, _phase(s, 2, "round-robin"), pr, _phase(s, 2, "predictive"))
        + ". The adaptive scheme with the simulation criterion (circles) "
        + _follows(s, "adaptive-simulation")
        + "; with the paper's bound criterion (triangles) it "
        + _follows(s, "adaptive-bound")
        + ' (see "Bounds" in the user guide). '
        + _without_oracle(s, "adaptive-detected", ["system 19's change", "the 15 systems'"])
        + " Adaptive curves are drawn beneath the others, their markers on the curve they"
        " follow.*")


def _detected_carts(c: dict) -> str:
    """The cart-poles' detection: the mass change of the light carts, without the oracle."""
    block = c["detection"]["adaptive-detected"]
    change = block["changes"][0]
    after = {name: _phase(c, 1, name)
             for name in ("adaptive-detected", "round-robin", "predictive")}
    return (f"Without the oracle (adaptive-detected, squares; detectors calibrated by"
            f" simulation) the sensors detect the change of the five light carts"
            f" {_share_of_runs(change['min_detected_fraction'])}, after"
            f" {change['mean_delay']:.2f} steps on average, with"
            f" {_f(block['false_alarms_per_1000_system_steps'])} false alarms per 1000"
            f" system-steps"
            f" ({_f(block['false_alarms_per_1000_system_steps_initial_model'])} on the model of"
            f" step 0, the one calibrated; configured:"
            f" {1000 * c['settings']['false_alarm_rate']:g}); after"
            f" the change its error is {_f(after['adaptive-detected'])}, against round-robin's"
            f" {_f(after['round-robin'])} and predictive's {_f(after['predictive'])}.")


def caption_paper_cartpole(n: dict) -> str:
    c, m, s = n["paper-cartpole"], n["mager-disturbance"], n["cartpole-sine"]
    rr, pr = "round-robin", "predictive triggering"
    mager_rr, mager_pr = _phase(m, 0, "round-robin"), _phase(m, 0, "predictive")
    reduction = 1 - mager_pr / mager_rr
    mager = (f"predictive triggering is {100 * reduction:.0f}% lower than round-robin"
             if reduction > 0 else
             f"predictive triggering is {100 * -reduction:.0f}% higher than round-robin")
    sine_before, sine_after = (
        _compare(rr, _phase(s, j, "round-robin"), pr, _phase(s, j, "predictive"))
        .replace("the schemes are close", "they are close") for j in (0, 1))
    return (
        f"*`commsched run paper-cartpole --runs {c['settings']['runs']} --seed "
        f"{c['settings']['seed']}`: five carts lighter by a factor of 3 at step 100. Before the"
        " change "
        + _compare(rr, _phase(c, 0, "round-robin"), pr, _phase(c, 0, "predictive"),
                   why="errors are mostly below delta = 0.01, so little is sent")
        + "; after it "
        + _compare(rr, _phase(c, 1, "round-robin"), pr, _phase(c, 1, "predictive"))
        + f", {100 * c['gap_share_first_50_steps']:.0f}% of the gap in the 50 steps after"
        " the change. "
        + _detected_carts(c)
        + " In `mager-disturbance` (cart 19 held at 1 m by a force its estimator"
        f" does not model; K_pred = 2, K_per = 3; {m['settings']['runs']} runs) {mager}"
        f" ({_f(mager_pr)} vs {_f(mager_rr)}). The paper gives no physical, controller or"
        " noise values: ours are documented in `commsched.systems.cartpole`. With the sine"
        " fitted as a known input instead (`identify_with_sine = true` in `[dynamics]`,"
        f" {s['settings']['runs']} runs), the estimators, which predict without it, carry the"
        f" sine in every cart's error (round-robin {_f(_phase(s, 0, 'round-robin'))} before"
        f" and {_f(_phase(s, 1, 'round-robin'))} after the change, against"
        f" {_f(_phase(c, 0, 'round-robin'))} and {_f(_phase(c, 1, 'round-robin'))} with the"
        f" default fit); before the change {sine_before}, after it {sine_after}: which scheme"
        " wins depends on what the estimator is assumed to know."
        + "".join(f" In {x['settings']['experiment']}"
                  + (" with the sine fitted" if x["settings"].get("identify_with_sine") else "")
                  + " a pole left its angle bound in some run (see its summary.json)."
                  for x in (c, m, s) if x["all_balanced"] is False) + "*")


def caption_phase_diagram(n: dict) -> str:
    s = n["sweep-heterogeneity"]
    cells = s["cells"]
    matched = ("every cell with a significant winner" if s["simulation_picks_winner"]
               == s["decided"] else f"{s['simulation_picks_winner']} of {s['decided']} "
               "cells with a significant winner")

    def listed(winner: str) -> str:
        values = [k for k, w in s["homogeneous_winner"].items() if w == winner]
        return " and ".join(values) if values else "none"

    return (
        f"*`commsched sweep {s['settings']['file']}`, phase {s['settings']['phase']}. Red:"
        " predictive triggering lower (paired difference relative to the larger mean;"
        f" {s['predictive_better']} of {cells} cells); blue: round-robin lower"
        f" ({s['round_robin_better']}); hatched: not significant at 95%"
        f" ({s['not_significant']}). Solid outline: the paper's bound criterion picks"
        f" predictive ({s['bound_picks_predictive']} of {cells} cells); dashed: the simulation"
        f" criterion picks predictive ({s['simulation_picks_predictive']} cells; it picks the"
        f" lower scheme in {matched}). Heterogeneity (few, strongly disturbed systems)"
        " favours predictive triggering: with K_pred ="
        f" {s['fewest_slots']} against K_per = {s['settings']['slots_periodic']} it is lower"
        f" in {s['predictive_better_with_fewest_slots']} of {s['cells_with_fewest_slots']}"
        " cells. In homogeneous fleets (variance ratio 1) round-robin is lower with K_pred ="
        f" {listed('round-robin')} and predictive triggering with K_pred ="
        f" {listed('predictive')}"
        + (f"; mixed with K_pred = {listed('mixed')}" if "mixed" in
           s["homogeneous_winner"].values() else "") + ".*")


def _ranking(numbers: dict, j: int) -> str:
    means = numbers["phases"][j]["mean_squared_error"]
    plain = [name for name in means if name not in numbers["decisions"]]
    order = sorted(plain, key=lambda name: means[name])
    return ", ".join(f"{name} {_f(means[name])}" for name in order)


def caption_schedulers(n: dict) -> str:
    s, m = n["schedulers"], n["sweep-schedulers"]
    phases = s["phases"]
    choices = s["decisions"]["adaptive-any"]
    costs = s["optimised_cost"]
    won = ", ".join(f"{name} in {count} (significantly in {m['significant'][name]})"
                    for name, count in m["best"].items())
    return (
        f"*Left: `commsched run schedulers --runs {s['settings']['runs']}`: twenty systems,"
        " each with its own stable A, five of them disturbed; 10% message loss; systems 0..9"
        f" ten times noisier from step {phases[1]['start']}. Mean squared error, lowest first,"
        f" steps {phases[0]['start']}-{phases[0]['stop'] - 1}: {_ranking(s, 0)}; after the"
        f" change: {_ranking(s, 1)}. The optimised table's exact long-run mean at delta = 0"
        f" is {_f(costs[0]['cost'])} then {_f(costs[1]['cost'])} (round-robin's"
        f" {_f(costs[0]['round_robin_cost'])} and {_f(costs[1]['round_robin_cost'])}). The"
        " adaptive policy over four candidates (simulation criterion) picks "
        + ", then ".join(choices) + "."
        f" Right: `commsched sweep {m['settings']['file']}`, the policy with the lowest error"
        f" per cell ({m['cells']} cells; hatched: not significantly better than the"
        f" runner-up): {won}.*")


def _scales(entries: list[dict]) -> str:
    return " or ".join(f"{e['scale']:g}" for e in entries)


def caption_swarm_gust(n: dict) -> str:
    g = n["swarm-gust"]
    s = g["settings"]
    found = [e for e in g["breadth"] if e["m_star"] is not None]
    never = [e for e in g["breadth"] if e["m_star"] is None]
    scales = ",".join(f"{e['scale']:g}" for e in g["breadth"])
    stars = "; ".join(f"m*({e['scale']:g}) = {e['m_star']}, bracket"
                      f" [{e['bracket'][0]}, {e['bracket'][1]}]" for e in found)
    narrow, wide = g["gusts"][0], g["gusts"][-1]

    def pair(gust: dict) -> str:
        p = gust["policies"]
        return _compare("predictive triggering", p["predictive"]["with_recovery"],
                        "round-robin", p["round-robin"]["with_recovery"],
                        why=f"over the gust and {gust['duration']} steps after it")

    robust = g["decisions"].get("adaptive-robust", ["?"])[0]
    mean = g["decisions"].get("adaptive-simulation", ["?"])[0]
    rec = wide["policies"]
    return (
        f"*`commsched robustness swarm-gust --scales {scales}`: {s['systems']} alike drones"
        f" (double integrators under local feedback), K_per = {s['slots_periodic']},"
        f" K_pred = {s['slots_predictive']}; a gust from step {s['step']} for"
        f" {s['duration']} steps, compared over it and {s['recovery']} steps after it,"
        f" {s['runs']} runs. The breadth index: {stars}"
        + (f"; a gust of {_scales(never)} times the noise never makes round-robin better,"
           " even on every drone" if never else "")
        + f". `commsched run swarm-gust --runs {s['run_runs']}`: gusts of"
        f" {narrow['scale']:g} times the noise on {narrow['count']}, then up to"
        f" {wide['count']} drones. On {narrow['count']} drones {pair(narrow)}; on all"
        f" {wide['count']}, {pair(wide)},"
        f" and predictive triggering needs {rec['predictive']['recovery_steps']} steps to"
        f" recover against round-robin's {rec['round-robin']['recovery_steps']}. The adaptive"
        f" policy with the simulation criterion picks {mean}, with the robust criterion"
        f" {robust}; the detecting one, whose sensors take the gusts for changes, has"
        f" {_f(rec['adaptive-detected']['with_recovery'])} over the widest gust.*")


def caption_detection_map(n: dict) -> str:
    d = n["sweep-detection"]
    s = d["settings"]
    windows = list(d["by_window"].items())
    (short, a), (long, b) = windows[0], windows[-1]
    missed = d["cells_missing_a_detection"]
    return (
        f"*`commsched sweep {s['file']}`: predictive triggering whose sensors detect the"
        f" change of system {', '.join(map(str, s['changed_systems']))} (its noise variance"
        f" {s['variance_ratio']:g} times larger from step {s['change_step']}), per"
        f" false-alarm rate and re-identification window, {s['runs']} runs per cell. Colour"
        " and first line: the mean detection delay; second line: the false alarms per 1000"
        " system-steps, within"
        f" {100 * max(v['false_alarm_gap'] for _, v in windows[1:]):.0f}% of the configured"
        f" rate with windows of {' and '.join(w for w, _ in windows[1:])} steps and within"
        f" {100 * a['false_alarm_gap']:.0f}% with {short} (detectors on models re-identified"
        f" from {short} steps of data raise more). With a {short}-step window the delay falls from"
        f" {_f(a['delay_at_lowest_rate'])} steps at rate {a['lowest_rate']:g} to"
        f" {_f(a['delay_at_highest_rate'])} at {a['highest_rate']:g}; with {long} steps it is"
        f" lowest, {_f(b['fastest_delay'])}, at {b['fastest_rate']:g} and"
        f" {_f(b['delay_at_highest_rate'])} at {b['highest_rate']:g}: a detector collecting a"
        " false alarm's window does not test, so it sees the change only after that window."
        + (" Every run of every cell detected the change.*" if missed == 0 else
           f" In {missed} of {d['cells']} cells some run missed the change (hatched).*"))


def caption_paper_cartpole_measured(n: dict) -> str:
    m, c = n["paper-cartpole-measured"], n["paper-cartpole"]
    rr, pr = "round-robin", "predictive triggering"
    return (
        f"*`commsched run paper-cartpole-measured --runs {m['settings']['runs']} --seed "
        f"{m['settings']['seed']}`: the cart-poles of `paper-cartpole`, whose sensors measure"
        " only the cart position (standard deviation 5 mm) and the pole angle (2 mrad) and"
        " run the steady-state Kalman filter of their identified model. The errors add the"
        " model's tr Pbar (a fleet mean of"
        f" {_f(m['filter_error_model'][0])} before the change and"
        f" {_f(m['filter_error_model'][1])} after it); the filters' realised error along the"
        f" MuJoCo trajectories was {_f(m['filter_error_realised'])}: the identified model"
        " is approximate, so these errors understate the true ones. Before the change "
        + _compare(rr, _phase(m, 0, "round-robin"), pr, _phase(m, 0, "predictive"))
        + "; after it "
        + _compare(rr, _phase(m, 1, "round-robin"), pr, _phase(m, 1, "predictive"))
        + f" (with sensors that see the state: {_f(_phase(c, 0, 'round-robin'))} and"
        f" {_f(_phase(c, 1, 'round-robin'))} under round-robin).*")


@dataclass(frozen=True)
class Figure:
    """One computation of the script: its numbers, and the image it writes (if any)."""

    key: str
    image: str | None
    compute: Callable[..., dict[str, Any]]


FIGURES: dict[str, Figure] = {f.key: f for f in [
    Figure("paper-synthetic", "paper_synthetic.png", paper_synthetic),
    Figure("paper-cartpole", "paper_cartpole.png", paper_cartpole),
    Figure("paper-cartpole-measured", "paper_cartpole_measured.png", paper_cartpole_measured),
    Figure("mager-disturbance", "mager_disturbance.png", mager_disturbance),
    Figure("cartpole-sine", None, cartpole_sine),
    Figure("sweep-heterogeneity", "phase_diagram.png", sweep_heterogeneity),
    Figure("schedulers", "schedulers.png", schedulers),
    Figure("sweep-schedulers", "schedulers_map.png", sweep_schedulers),
    Figure("sweep-detection", "detection_map.png", sweep_detection),
    Figure("swarm-gust", "swarm_gust.png", swarm_gust),
]}

#: Caption blocks: name -> (the computations it quotes, its template).
CAPTIONS: dict[str, tuple[tuple[str, ...], Callable[[dict], str]]] = {
    "paper-synthetic": (("paper-synthetic",), caption_paper_synthetic),
    "paper-cartpole": (("paper-cartpole", "mager-disturbance", "cartpole-sine"),
                       caption_paper_cartpole),
    "paper-cartpole-measured": (("paper-cartpole-measured", "paper-cartpole"),
                                caption_paper_cartpole_measured),
    "phase-diagram": (("sweep-heterogeneity",), caption_phase_diagram),
    "schedulers": (("schedulers", "sweep-schedulers"), caption_schedulers),
    "detection-map": (("sweep-detection",), caption_detection_map),
    "swarm-gust": (("swarm-gust",), caption_swarm_gust),
}

_BLOCK = re.compile(r"<!-- figures:(?P<name>[\w-]+) -->\n(?P<body>.*?)\n"
                    r"<!-- /figures:(?P=name) -->", re.S)


def readme_captions(text: str) -> dict[str, str]:
    """The caption blocks of a page's text, by name."""
    return {m["name"]: m["body"] for m in _BLOCK.finditer(text)}


def _wrap(text: str, width: int = 92) -> str:
    """Wrap at spaces outside backticks (Markdown joins the lines again)."""
    lines, line = [], ""
    for word in re.findall(r"(?:`[^`]*`|\S)+", text):
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    return "\n".join([*lines, line])


def render_captions(numbers: dict[str, Any]) -> dict[str, str]:
    """Every caption block whose computations are in ``numbers``, wrapped as in the pages."""
    return {name: _wrap(template(numbers)) for name, (needs, template) in CAPTIONS.items()
            if all(key in numbers for key in needs)}


def page_captions(pages=PAGES) -> dict[Path, dict[str, str]]:
    """The caption blocks of every page that holds some, by page and name."""
    found = {path: readme_captions(path.read_text()) for path in pages}
    return {path: blocks for path, blocks in found.items() if blocks}


def caption_problems(expected: dict[str, str], pages=PAGES) -> list[str]:
    """Where the pages' caption blocks differ from ``expected``, and the captions that no
    page shows."""
    held = page_captions(pages)
    problems = [f"{path.relative_to(ROOT)}: caption {name!r} is not what the numbers give"
                for path, blocks in held.items() for name, text in blocks.items()
                if name in expected and text != expected[name]]
    shown = {name for blocks in held.values() for name in blocks}
    problems += [f"no page holds a <!-- figures:{name} --> block" for name in expected
                 if name not in shown]
    return problems


def write_captions(captions: dict[str, str], pages=PAGES) -> list[Path]:
    """Render ``captions`` into every page's blocks of those names; returns the pages
    written."""
    held = page_captions(pages)
    missing = sorted(set(captions) - {name for blocks in held.values() for name in blocks})
    if missing:
        raise SystemExit(f"no page has a <!-- figures:{missing[0]} --> block to write into")

    def replace(match: re.Match) -> str:
        body = captions.get(match["name"], match["body"])
        return f"<!-- figures:{match['name']} -->\n{body}\n<!-- /figures:{match['name']} -->"

    for path in held:
        path.write_text(_BLOCK.sub(replace, path.read_text()))
    return list(held)


# -- comparing -------------------------------------------------------------------------------

#: Computations whose detection numbers depend on the CPU. The cart-poles' models are
#: fitted by least squares on long simulated logs; the linear algebra library picks its
#: kernels by the CPU, so the fitted matrices differ in their last bits from one x86-64 CPU
#: to another, and the detectors' few borderline alarms (a statistic within rounding of its
#: threshold) go the other way, and with them the re-identifications that follow. Measured:
#: an AMD EPYC against the machine that wrote numbers.json (20 runs of cartpole-sine): 157
#: against 160 re-identifications, 2.0055 against 2.0310 false alarms per 1000
#: system-steps (1.3% to 1.9%), the detecting policy's error 0.060986 against 0.060980
#: (1e-4). Every other number agreed to 1e-9.
CPU_DEPENDENT = ("paper-cartpole", "mager-disturbance", "cartpole-sine",
                 "paper-cartpole-measured")
#: Relative tolerances for those (path patterns, fnmatch): 5% for the detection's rates
#: and counts (a fresh Monte-Carlo sample of 20 runs differs by about 12%, so a real change
#: of the detector still shows), 1e-3 for the errors of the detecting policy (its 95%
#: interval is about 6e-3 wide, relative).
CPU_TOLERANCES = (("*detection.*.false_alarms_per_1000_system_steps*", 0.05),
                  ("*detection.*.reidentifications", 0.05),
                  ("*detection.*.mean_delay", 0.05),
                  ("*detection.*.min_detected_fraction", 0.05),
                  ("*phases.*.adaptive-detected*", 1e-3))


def tolerances(key: str) -> tuple[tuple[str, float], ...]:
    """The path tolerances of computation ``key`` (:data:`CPU_TOLERANCES` for the
    cart-poles' computations, none for the others)."""
    return CPU_TOLERANCES if key in CPU_DEPENDENT else ()


def differences(stored: Any, fresh: Any, path: str = "", rtol: float = 1e-9,
                tolerant: tuple[tuple[str, float], ...] = ()) -> list[str]:
    """Where two numbers records differ (floats to ``rtol``, numbers on a path that matches
    a pattern of ``tolerant`` to its tolerance), as "path: stored != fresh"."""
    if isinstance(stored, dict) and isinstance(fresh, dict):
        out = []
        for key in sorted(set(stored) | set(fresh)):
            if key not in stored or key not in fresh:
                out.append(f"{path}{key}: only in {'fresh' if key in fresh else 'stored'}")
            else:
                out.extend(differences(stored[key], fresh[key], f"{path}{key}.", rtol,
                                       tolerant))
        return out
    if isinstance(stored, list) and isinstance(fresh, list):
        if len(stored) != len(fresh):
            return [f"{path.rstrip('.')}: {len(stored)} entries != {len(fresh)}"]
        return [d for j, (a, b) in enumerate(zip(stored, fresh))
                for d in differences(a, b, f"{path}{j}.", rtol, tolerant)]
    where = path.rstrip(".")
    numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool)
                  for v in (stored, fresh))
    allowed = [tolerance for pattern, tolerance in tolerant
               if fnmatch.fnmatchcase(where, pattern)]
    if numbers and allowed:
        if math.isclose(stored, fresh, rel_tol=max(allowed), abs_tol=1e-300):
            return []
    elif isinstance(stored, float) or isinstance(fresh, float):
        if numbers and math.isclose(stored, fresh, rel_tol=rtol, abs_tol=1e-300):
            return []
    elif stored == fresh:
        return []
    return [f"{where}: stored {stored!r} != fresh {fresh!r}"]


def compute(keys: list[str], directory: Path | None, workers: int | None = None,
            log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the computations ``keys``; with ``directory``, also write their images."""
    numbers = {}
    for key in keys:
        started = time.perf_counter()
        figure = FIGURES[key]
        options = {"workers": workers} if key.startswith("sweep-") else {}
        numbers[key] = figure.compute(directory, **options)
        log(f"{key}: {time.perf_counter() - started:.1f} s"
            + (f", wrote docs/images/{figure.image}" if directory and figure.image else ""))
    return numbers


def _names(paths: list[Path]) -> str:
    return ", ".join(str(path.relative_to(ROOT)) for path in paths)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m docs.figures", description=(
        "Regenerate the figures (docs/images/*.png), the numbers quoted beside them "
        "(docs/images/numbers.json) and the captions of the README and docs/*.md."))
    parser.add_argument("--only", action="append", choices=sorted(FIGURES),
                        help="run only this computation (repeatable)")
    parser.add_argument("--check", action="store_true",
                        help="compare a fresh run with numbers.json and the pages; write "
                             "nothing; exit 1 on a difference")
    parser.add_argument("--captions", action="store_true",
                        help="only re-render the pages' captions from numbers.json")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes for the sweep (default: as commsched sweep)")
    args = parser.parse_args(argv)
    stored = json.loads(NUMBERS.read_text()) if NUMBERS.exists() else {}
    stored.pop("about", None)
    if args.captions:
        written = write_captions(render_captions(stored))
        print(f"wrote the captions of {_names(written)} from {NUMBERS.relative_to(ROOT)}")
        return 0
    keys = args.only or list(FIGURES)
    if args.check:
        fresh = compute(keys, None, args.workers)
        problems = [d for key in keys
                    for d in differences(stored.get(key), fresh[key], f"{key}.",
                                         tolerant=tolerances(key))]
        problems += caption_problems(render_captions({**stored, **fresh}))
        for problem in problems:
            print(problem)
        print("numbers.json and the pages' captions match a fresh run" if not problems
              else f"{len(problems)} difference(s)")
        return 1 if problems else 0
    import matplotlib
    matplotlib.use("Agg")
    IMAGES.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch:
        fresh = compute(keys, Path(scratch), args.workers)
    import commsched
    numbers = {**stored, **fresh}
    about = {"generated_by": "python -m docs.figures", "commsched": commsched.__version__,
             "note": "every number quoted in the figure captions of the README and the "
                     "documentation pages; the captions "
                     "are rendered from these"}
    NUMBERS.write_text(json.dumps({"about": about, **{k: numbers[k] for k in FIGURES
                                                      if k in numbers}}, indent=1) + "\n")
    written = write_captions(render_captions(numbers))
    print(f"wrote {NUMBERS.relative_to(ROOT)} and the captions of {_names(written)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
