"""What a simulation's detectors did: every alarm classified against the declared
changes (detections, repeats, false alarms), delays and the summary's block."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..results import confidence_interval
from ..systems.base import Plant
from .windows import OUTCOMES, RESCALED

__all__ = ["DetectionLog", "declared_changes", "detection_delays", "detection_statistics",
           "mean_ci"]


class DetectionLog:
    """What the detectors of one simulation did, as the run records it step by step.

    ``alarms``: ``(runs, systems, step)`` of the alarms raised for a step; ``windows``:
    ``(runs, systems, kinds, step, starts)`` of the windows closed (or extended) at a step,
    ``kinds`` their outcomes (:data:`~commsched.detection.windows.OUTCOMES`); ``spans``:
    ``(runs, systems, starts, step)`` of the finished windows; ``paused``: system-steps
    without a test per run; ``postponed_first``: ``(run, system, step, length)`` of the
    first postponed re-identification, or None.
    """

    def __init__(self, runs: int) -> None:
        self.alarms: list[tuple[np.ndarray, np.ndarray, int]] = []
        self.windows: list[tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]] = []
        self.spans: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []
        self.paused = np.zeros(runs)
        self.postponed_first: tuple[int, int, int, int] | None = None
        self.analysis: tuple | None = None    # the alarms classified (_analysed)

    def finished(self, rows: np.ndarray, cols: np.ndarray, logged: np.ndarray, step: int,
                 starts: np.ndarray) -> None:
        """Windows of sensors ``(rows, cols)`` opened at ``starts`` finished at ``step``."""
        self.windows.append((rows, cols, logged, step + 1, starts))
        np.add.at(self.paused, rows, step + 1 - starts)
        self.spans.append((rows, cols, starts, step + 1))


def declared_changes(plant: Plant) -> list[tuple[int, tuple[int, ...]]]:
    """The plant's changes of dynamics as ``(step, systems)``, one entry per step.

    A :class:`~commsched.LinearFleet` lists its :class:`~commsched.Change` s (a change of
    nothing, which only marks a phase of the channel, is left out); the cart-pole fleet
    its mass changes and holds; any other plant every system whose model differs between
    consecutive phases.
    """
    found: dict[int, set[int]] = {}
    systems = plant.systems
    changes = getattr(plant, "changes", None)
    masses = getattr(plant, "mass_changes", None)
    if changes is not None and masses is None:
        for change in changes:
            if all(getattr(change, key) is None for key in ("A", "variance", "covariance",
                                                              "mean")):
                continue
            members = range(systems) if change.systems is None else change.systems
            found.setdefault(change.step, set()).update(int(i) for i in members)
    elif masses is not None:
        for change in masses:
            found.setdefault(change.step, set()).update(change.systems)
        for hold in getattr(plant, "holds", ()):
            if hold.step > 0:
                found.setdefault(hold.step, set()).add(hold.system)
    else:
        for step in plant.change_steps:
            before, after = plant.parameters(step - 1), plant.parameters(step)
            differs = (np.any(before.A_per_system != after.A_per_system, axis=(1, 2))
                       | np.any(before.covariance != after.covariance, axis=(1, 2))
                       | np.any(before.mean != after.mean, axis=1))
            if differs.any():
                found[step] = set(np.flatnonzero(differs).tolist())
    return [(step, tuple(sorted(found[step]))) for step in sorted(found)]


def mean_ci(values: np.ndarray) -> dict[str, Any]:
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return {"mean": None, "ci95": None}
    mean = float(values.mean())
    if values.size < 2:
        return {"mean": mean, "ci95": None}
    low, high = confidence_interval(mean, float(values.std(ddof=1)), values.size)
    return {"mean": mean, "ci95": [float(low), float(high)]}


@dataclass(frozen=True, eq=False)
class _AlarmAnalysis:
    """Every alarm of a simulation classified (:func:`detection_statistics`)."""

    detection_time: dict      # (run, system, change step) -> step of the detection
    kind: np.ndarray          # per alarm: 0 false, 1 detection, 2 repeat
    alarm_time: np.ndarray
    false_per_run: np.ndarray           # false alarms per 1000 tested system-steps (R,)
    false_per_run_initial: np.ndarray   # the same, sensors on the model of step 0
    initial: np.ndarray                 # per alarm: a false alarm on the model of step 0
    tested: np.ndarray                  # tested system-steps per run (R,)
    tested_initial: np.ndarray


def _analyse_alarms(run: Any,
                    changes: Sequence[tuple[int, tuple[int, ...]]]) -> _AlarmAnalysis:
    """The classification of :func:`detection_statistics` (its docstring defines it)."""
    R, N, T = run.runs, run.systems, run.steps
    log = run.log
    if log.alarms:
        a_run = np.concatenate([rows for rows, _, _ in log.alarms])
        a_sys = np.concatenate([cols for _, cols, _ in log.alarms])
        a_time = np.concatenate([np.full(rows.size, t) for rows, _, t in log.alarms])
    else:
        a_run = a_sys = a_time = np.zeros(0, dtype=np.int64)
    changed_at: dict[int, list[int]] = {}
    for step, members in changes:
        for i in members:
            changed_at.setdefault(i, []).append(step)
    kind = np.zeros(a_time.size, dtype=np.int64)           # 0 false, 1 detection, 2 repeat
    detection_time: dict[tuple[int, int, int], int] = {}
    if changed_at:
        # New models of changed systems: (close step, window start) per (run, system).
        model_times: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for rows, cols, kinds, t, starts in log.windows:
            new = (kinds >= RESCALED) & np.isin(cols, list(changed_at))
            for r, i, start in zip(rows[new].tolist(), cols[new].tolist(),
                                   starts[new].tolist()):
                model_times.setdefault((r, i), []).append((t, start))
        # A window open at a change that re-identified the model detects it at its close
        # (its detector was waiting, so no alarm could).
        for (r, i), events in model_times.items():
            for s in changed_at[i]:
                later = [t for t, start in events if start <= s < t]
                if later:
                    detection_time[(r, i, s)] = min(later)
        by_window = dict(detection_time)
        candidates = np.flatnonzero(np.isin(a_sys, list(changed_at)))
        order = candidates[np.lexsort((a_time[candidates], a_sys[candidates],
                                       a_run[candidates]))]
        for j in order.tolist():
            r, i, t = int(a_run[j]), int(a_sys[j]), int(a_time[j])
            before = [s for s in changed_at[i] if s < t]
            if not before:
                continue
            s = before[-1]
            key = (r, i, s)
            found = detection_time.get(key)
            if found is None or (key in by_window and t < found):
                detection_time[key] = t
                by_window.pop(key, None)
                kind[j] = 1
                continue
            models = [m for m, _ in model_times.get((r, i), [])]
            first = found if key not in by_window else found - 1
            if t > found and not any(first < m <= t for m in models):
                kind[j] = 2
    false = kind == 0
    # Steps at which a detector tested: all but those of windows (open ones to the end).
    paused = log.paused.copy()
    open_rows, open_cols, open_starts = run.open_windows()
    np.add.at(paused, open_rows, T - open_starts)
    tested = N * T - paused
    per_run = np.bincount(a_run[false], minlength=R) / np.maximum(tested, 1) * 1000.0
    # The calibrated part: sensors still on the model of step 0, before any change of
    # their system (afterwards the model is an estimate, and its detector less calibrated).
    bound = np.full((R, N), T, dtype=np.int64)
    for i, steps_changed in changed_at.items():
        bound[:, i] = min(steps_changed)
    for rows, cols, kinds, t, _ in log.windows:
        new = kinds >= RESCALED
        np.minimum.at(bound, (rows[new], cols[new]), t)
    spans = [(r, i, start, np.full(r.size, close)) for r, i, start, close in log.spans]
    if open_rows.size:
        spans.append((open_rows, open_cols, open_starts, np.full(open_rows.size, T)))
    paused_initial = np.zeros(R)
    for r, i, start, close in spans:
        overlap = np.clip(np.minimum(close, bound[r, i]) - start, 0, None)
        np.add.at(paused_initial, r, overlap)
    tested_initial = bound.sum(axis=1) - paused_initial
    initial = false & (a_time <= bound[a_run, a_sys])
    per_run_initial = np.bincount(a_run[initial], minlength=R) \
        / np.maximum(tested_initial, 1) * 1000.0
    return _AlarmAnalysis(detection_time, kind, a_time, per_run, per_run_initial, initial,
                          tested, tested_initial)


def _analysed(run: Any, changes: Sequence[tuple[int, tuple[int, ...]]]
              ) -> _AlarmAnalysis:
    """:func:`_analyse_alarms` once per finished run and changes (the summary's block and
    the per-run delays share it)."""
    key = tuple((int(step), tuple(int(i) for i in members)) for step, members in changes)
    log = run.log
    cached = log.analysis
    if cached is None or cached[0] != key or cached[1] != len(log.alarms):
        log.analysis = (key, len(log.alarms), _analyse_alarms(run, changes))
    return log.analysis[2]


def detection_delays(run: Any, changes: Sequence[tuple[int, tuple[int, ...]]]
                     ) -> tuple[list[np.ndarray], np.ndarray]:
    """Per run: each change's detection delays and the false alarms.

    Returns
    -------
    delays : list of ndarray, shape (R, M)
        Per change of ``changes``, the delay of each of its ``M`` systems in each run (as
        in :func:`detection_statistics`; NaN where it was not detected).
    false_alarms : ndarray, shape (R,)
        False alarms per 1000 tested system-steps, per run.
    """
    found = _analysed(run, changes)
    delays = []
    for step, members in changes:
        out = np.full((run.runs, len(members)), np.nan)
        for j, i in enumerate(members):
            for r in range(run.runs):
                t = found.detection_time.get((r, i, step))
                if t is not None:
                    out[r, j] = t - step
        delays.append(out)
    return delays, found.false_per_run


def detection_statistics(run: Any,
                         changes: Sequence[tuple[int, tuple[int, ...]]]) -> dict[str, Any]:
    """Detection of each change, false alarms and re-identifications of one simulation.

    An alarm at step ``t`` (raised on the residual of step ``t - 1``) is the *detection*
    of a change of its system at step ``s`` if it is that system's first alarm after
    ``s`` (and at or before its next change); the delay is ``t - s >= 1``. A system whose
    window was collecting at ``s`` (its detector waiting) detects the change when that
    window re-identifies its model, if no alarm came first. Alarms of a
    system after its detection and before its sensor's next new model are *repeats* (the
    old model still in force). Every other alarm is a *false alarm*: those of unchanged
    systems, of changed ones before their change, and after their model was
    re-identified. False alarms are counted per 1000 *tested* system-steps: a detector
    waits while its window collects data. ``..._initial_model`` counts only the sensors
    still on the model of step 0 before any change of their system: the part the
    calibration is for (a re-identified model is an estimate).
    """
    found = _analysed(run, changes)
    R = run.runs
    detection_time, kind, a_time = found.detection_time, found.kind, found.alarm_time
    per_run, per_run_initial = found.false_per_run, found.false_per_run_initial
    initial, tested, tested_initial = found.initial, found.tested, found.tested_initial
    false = kind == 0
    out_changes = []
    for step, members in changes:
        entries, delays_all, hits_all = [], [], []
        for i in members:
            delays = np.array([detection_time[(r, i, step)] - step for r in range(R)
                               if (r, i, step) in detection_time], dtype=float)
            entries.append({"system": int(i), "detected_fraction": delays.size / R,
                            "delay": mean_ci(delays)})
            delays_all.append(delays)
            hits_all.append(delays.size)
        delays = np.concatenate(delays_all) if delays_all else np.zeros(0)
        out_changes.append({
            "step": int(step), "systems": [int(i) for i in members],
            "detected_fraction": float(sum(hits_all)) / (R * len(members)),
            "min_detected_fraction": float(min(hits_all) / R) if hits_all else None,
            "delay": mean_ci(delays), "per_system": entries})
    kinds = np.concatenate([k for _, _, k, _, _ in run.log.windows]) if run.log.windows \
        else np.zeros(0, dtype=np.int64)
    counts = {name: int(np.sum(kinds == code)) for code, name in OUTCOMES.items()}
    # Refined models are re-identifications too (each is announced).
    return {
        "settings": run.settings.to_dict(),
        "calibration": {"by": ("chi-square distribution of the normalised squared "
                               "residual under the model (Markov-chain average run length)"
                               if run.settings.calibration == "chi-square" else
                               "simulation of the plant without its changes under its "
                               "model of step 0"),
                        **run.calibration_report,
                        "degrees_of_freedom": run.design.state_dim,
                        "reference_up": run.design.reference_up,
                        "threshold_up": run.design.threshold_up,
                        "reference_low": run.design.reference_low,
                        "threshold_low": run.design.threshold_low},
        "changes": out_changes,
        "false_alarms_per_1000_system_steps": mean_ci(per_run),
        "false_alarms_per_1000_system_steps_initial_model": mean_ci(per_run_initial),
        "false_alarms_initial_model": int(initial.sum()),
        "tested_system_steps_initial_model": float(tested_initial.sum()),
        "alarms": int(a_time.size),
        "false_alarms": int(false.sum()),
        "tested_fraction": float(tested.sum() / (R * run.systems * run.steps)),
        "repeated_alarms": int(np.sum(kind == 2)),
        "reidentifications": counts["rescaled"] + counts["refitted"] + counts["refined"],
        "windows": counts,
    }
