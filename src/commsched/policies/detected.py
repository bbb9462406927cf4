"""The adaptive scheme without the oracle: decisions per run, whenever a model is
re-identified (``[[policy]] kind = "adaptive", changes = "detected"``).

The known-change :class:`~commsched.policies.adaptive.Adaptive` decides at step 0 and at
the scenario's change steps from the plant's model, the same for every run. Without the
oracle, each run's network learns of a change only when a sensor has detected it,
re-identified its model and announced it (:mod:`commsched.detection`), and at a time that
differs from run to run. So the policy keeps one choice per run: the criterion's choice for
the model of step 0 at first, then, whenever the estimators of a run take a new model, the
criterion's choice for the models that run's network knows then. A candidate whose shapes
come from the model (an optimised periodic table, a Whittle index) is recomputed for that
run from the same models: never from the plant's.

:class:`DetectedShapes` does the same for one such scheduler with detected changes
(``[[policy]] kind = "whittle", changes = "detected"``): its shape is recomputed per run
whenever that run's estimators take a new model; :func:`detected` makes either from a
policy. The adaptive policy's own, :class:`~commsched.policies.adaptive.DetectedAdaptive`,
lives with it (its criterion simulates).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .base import Policy, PolicyContext
from .shapes import PerRun

__all__ = ["DetectedAdaptiveState", "DetectedShapes", "PerRunStages", "detected"]


@dataclass(eq=False)
class DetectedAdaptiveState:
    """State of a :class:`DetectedAdaptive` (and of :class:`DetectedShapes`, its one
    candidate the scheduler): the candidate each run follows, the candidates' states, and
    a log.

    ``choice`` (R,) indexes the policy's candidates; it is replaced (not written in
    place) at each re-evaluation. ``states`` holds each candidate's state with its shapes
    from the model of step 0, for every run; ``own`` maps a run to the state of its chosen
    candidate recomputed from that run's announced models (for candidates whose shapes
    come from the model, :attr:`~commsched.policies.base.ShapedPolicy.shape_from_model`).
    ``age`` (R, N) is the network's age of every system's last delivery, when a candidate
    ranks by age (else None). ``evaluations`` counts the criterion's evaluations and
    ``switches`` the changes of candidate; ``share`` holds ``(step, fractions)`` for step 0
    and each step from which the runs' candidates changed: the fraction of runs on each
    candidate from that step on (:meth:`share_per_step`). The log does not depend on
    which engine runs the steps.
    """

    choice: np.ndarray
    states: tuple
    context: PolicyContext
    first: dict
    own: dict = field(default_factory=dict)
    age: np.ndarray | None = None
    evaluations: int = 0
    switches: int = 0
    share: list = field(default_factory=list)

    def log_share(self, step: int, candidates: int) -> None:
        """Log the fraction of runs on each of the ``candidates`` from ``step`` on."""
        self.share.append((step, np.bincount(self.choice, minlength=candidates)
                           / self.choice.size))

    def share_per_step(self, steps: int, candidates: int) -> np.ndarray:
        """The fraction of runs on each candidate at every step, shape (steps, candidates)."""
        out = np.zeros((steps, candidates))
        starts = [start for start, _ in self.share]
        for (start, fractions), stop in zip(self.share, [*starts[1:], steps], strict=True):
            out[start:stop] = fractions
        return out

    @property
    def segments(self) -> tuple:
        """Every candidate's segments (what tells the engine whether one contends for
        the medium, so that collisions are counted)."""
        return tuple(segment for state in (*self.states, *self.own.values())
                     for segment in getattr(state, "segments", ()))


class PerRunStages:
    """The stages of a policy whose runs each follow one of ``candidates`` (shaped
    policies), with the state :class:`DetectedAdaptiveState`."""

    candidates: tuple

    @property
    def memory(self) -> int:
        """The largest of its candidates' :attr:`~commsched.Policy.memory`."""
        return max(candidate.memory for candidate in self.candidates)

    @staticmethod
    def _aged(candidate_state: Any, age: np.ndarray | None) -> Any:
        """A candidate's state with the network's ages (ages do not depend on who
        scheduled the deliveries)."""
        if age is None or getattr(candidate_state, "age", None) is None:
            return candidate_state
        return dataclasses.replace(candidate_state, age=age)

    def _stage(self, state: DetectedAdaptiveState, each: Any) -> np.ndarray:
        """One stage per run by the candidate it follows: ``each(candidate, state, rows)``
        gives a candidate's result for all runs (``rows`` None) or for one run's row."""
        out = None
        for c in np.unique(state.choice).tolist():
            result = each(self.candidates[c], self._aged(state.states[c], state.age), None)
            if out is None:
                out = result.copy()
            else:
                rows = state.choice == c
                out[rows] = result[rows]
        for run, own in state.own.items():
            age = None if state.age is None else state.age[run:run + 1]
            out[run] = each(self.candidates[state.choice[run]], self._aged(own, age),
                            slice(run, run + 1))[0]
        return out

    def transmit(self, step: int, squared_error: np.ndarray,
                 state: DetectedAdaptiveState) -> tuple[np.ndarray, DetectedAdaptiveState]:
        def each(candidate, own, rows):
            errors = squared_error if rows is None else squared_error[rows]
            return candidate.transmit(step, errors, own)[0]
        return self._stage(state, each), state

    def contend(self, step: int, transmit: np.ndarray, state: Any) -> np.ndarray:
        def each(candidate, own, rows):
            return candidate.contend(step, transmit if rows is None else transmit[rows], own)
        return self._stage(state, each)

    def lower(self, context: PolicyContext, state: DetectedAdaptiveState) -> PerRun | str:
        """Each candidate's segments and the candidate of each run (:class:`.shapes.PerRun`),
        or why the kernels cannot switch the runs: a candidate whose shape is recomputed
        per run from the announced models, or one whose shape prepares a step by its plan
        row (ranking by age or random priority, contention)."""
        recomputed = [c.name for c in self.candidates if getattr(c, "shape_from_model", False)]
        if recomputed:
            return (f"the shape of {', '.join(map(repr, recomputed))} is recomputed per run "
                    "from the announced models, in Python between steps")
        lowered = []
        for candidate, own in zip(self.candidates, state.states, strict=True):
            segments = candidate.lower(context, own)
            if isinstance(segments, str):
                return f"candidate {candidate.name!r}: {segments}"
            lowered.append(tuple(segments))
        per_run = PerRun(tuple(lowered), state.choice.copy())
        reason = per_run.switchable()
        return per_run if reason is None else reason

    @property
    def lowers_per_run(self) -> bool:
        """Whether :meth:`lower` gives a choice per run (:class:`.shapes.PerRun`): no
        candidate's shape is recomputed from the models, and each is a cyclic table or
        a top-K by the squared error (what its class declares; :meth:`lower` checks the
        shapes)."""
        return all(not getattr(c, "shape_from_model", False)
                   and getattr(c, "ranks_by", None) in (None, "squared_error")
                   and not getattr(c, "contends", False) for c in self.candidates)

    @staticmethod
    def runs_follow(state: DetectedAdaptiveState) -> np.ndarray:
        """The candidate each run follows now, shape (R,)."""
        return state.choice

    def feedback(self, step: int, delivered: np.ndarray, state: Any) -> Any:
        if state.age is not None:
            state.age = np.where(delivered, 1, state.age + 1)
        return state

    def _initial_state(self, context: PolicyContext, choice: int,
                       first: dict) -> DetectedAdaptiveState:
        """Every run on candidate ``choice``; the candidates' shapes from the model of step
        0; ages zero when a candidate ranks by age."""
        states = tuple(candidate.init(context) for candidate in self.candidates)
        ranks_by_age = any(getattr(s, "age", None) is not None for s in states)
        state = DetectedAdaptiveState(
            choice=np.full(context.runs, choice, dtype=np.int64), states=states,
            context=context, first=first,
            age=(np.zeros((context.runs, context.plant.systems), dtype=np.int64)
                 if ranks_by_age else None))
        state.log_share(0, len(self.candidates))
        return state

    @staticmethod
    def _recomputed(candidate: Any, context: PolicyContext, model: Any, channel: Any) -> Any:
        """``candidate``'s state with its shape computed from ``model`` (a run's announced
        models) and the channel in force now, from step 0 on."""
        known = dataclasses.replace(context.knowing(model),
                                    channel=() if channel is None else ((0, channel),))
        return candidate.init(known)


class DetectedShapes(PerRunStages, Policy):
    """A scheduler whose shape comes from the model, with detected changes: per run, the
    shape is recomputed from the models the run's estimators take (its sensors'
    announcements), from the step they take them.

    Made by :func:`detected` (and ``changes = "detected"``) for a
    :class:`~commsched.policies.base.ShapedPolicy` with ``shape_from_model = True``
    (``optimised-periodic``, ``whittle``). At first every run has the shape of the model of
    step 0. Runs on the numpy engine: the shapes are computed between steps.

    Parameters
    ----------
    policy : ShapedPolicy
        The scheduler (its slots, threshold and options).
    name : str
        Result name.
    """

    changes = "detected"

    def __init__(self, policy: Any, name: str) -> None:
        self.policy = policy
        self.candidates = (policy,)
        self.name, self.slots, self.delta = name, policy.slots, policy.delta

    def init(self, context: PolicyContext) -> DetectedAdaptiveState:
        return self._initial_state(context, 0, {})

    def reidentified(self, step: int, runs: np.ndarray, models: Any,
                     state: DetectedAdaptiveState) -> DetectedAdaptiveState:
        """Recompute the shape of each run in ``runs`` from its models."""
        channel = state.context.channel_at(step)
        for run in np.asarray(runs).tolist():
            state.own[int(run)] = self._recomputed(self.policy, state.context,
                                                   models(int(run)), channel)
        state.evaluations += len(runs)
        return state

    def lower(self, context: PolicyContext, state: Any) -> str:
        return (f"{self.policy.name} with changes = 'detected' recomputes its shape per run "
                "from the announced models, in Python between steps")

    def describe(self, state: DetectedAdaptiveState) -> dict[str, Any]:
        """How many shapes were recomputed, and in how many runs."""
        return {"changes": "detected", "recomputed_shapes": state.evaluations,
                "runs_recomputed": len(state.own)}


def detected(policy: Any, name: str | None = None) -> Any:
    """A copy of ``policy`` whose estimators learn changes by detection.

    Its remote estimators predict with the models the sensors re-identify and announce
    (``changes = "detected"``), instead of the plant's model. Its scheduler knows the model
    of step 0 only; one whose shape comes from the model (``shape_from_model``: an
    optimised periodic table, a Whittle index) recomputes it per run from the announced
    models (:class:`DetectedShapes`).

    Parameters
    ----------
    policy : Policy
    name : str, optional
        Result name; ``"<name>-detected"`` by default.
    """
    name = name if name is not None else f"{policy.name}-detected"
    if getattr(policy, "shape_from_model", False):
        return DetectedShapes(policy, name)
    out = copy.copy(policy)
    out.changes = "detected"
    out.name = name
    return out
