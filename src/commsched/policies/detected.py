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
whenever that run's estimators take a new model.
"""

from __future__ import annotations

import dataclasses
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import progress
from ..criteria import simulation_criterion_batch
from ..seeding import child_seed
from .adaptive import Adaptive
from .base import Policy, PolicyContext

__all__ = ["DetectedAdaptive", "DetectedAdaptiveState", "DetectedShapes"]

#: Spawn key, below the policy's seed, of the criterion's evaluations at re-identifications.
_REEVALUATION_STREAM = 0x44455445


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
    ``switches`` the changes of candidate; ``share`` holds, per step, the fraction of runs
    on each candidate.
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

    @property
    def segments(self) -> tuple:
        """Every candidate's segments (what tells the engine whether one contends for
        the medium, so that collisions are counted)."""
        return tuple(segment for state in (*self.states, *self.own.values())
                     for segment in getattr(state, "segments", ()))


class _PerRunStages:
    """The stages of a policy whose runs each follow one of ``candidates`` (shaped
    policies), with the state :class:`DetectedAdaptiveState`."""

    candidates: tuple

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
        return DetectedAdaptiveState(
            choice=np.full(context.runs, choice, dtype=np.int64), states=states,
            context=context, first=first,
            age=(np.zeros((context.runs, context.plant.systems), dtype=np.int64)
                 if ranks_by_age else None))

    @staticmethod
    def _recomputed(candidate: Any, context: PolicyContext, model: Any, channel: Any) -> Any:
        """``candidate``'s state with its shape computed from ``model`` (a run's announced
        models) and the channel in force now, from step 0 on."""
        known = dataclasses.replace(context.knowing(model),
                                    channel=() if channel is None else ((0, channel),))
        return candidate.init(known)


class DetectedAdaptive(_PerRunStages, Adaptive):
    """Switch between the candidates per run, at re-identifications.

    Made by ``Adaptive(..., changes="detected")`` (same options as
    :class:`~commsched.policies.adaptive.Adaptive`, without ``decisions``). Runs on the
    numpy engine: its criterion runs between steps, for each run whose models changed.
    """

    def init(self, context: PolicyContext) -> DetectedAdaptiveState:
        # The first decision's simulations report as the criterion's, like the
        # known-change policy's.
        stage = (progress.task("criterion", self.horizon) if self.criterion == "simulation"
                 else nullcontext())
        with stage:
            choice, details = self.decide(context.plant.parameters(0),
                                          child_seed(context.seed, 0), context.channel_at(0),
                                          context.reset)
        return self._initial_state(context, self._index(choice),
                                   {"step": 0, "choice": choice, "details": details})

    def transmit(self, step: int, squared_error: np.ndarray,
                 state: DetectedAdaptiveState) -> tuple[np.ndarray, DetectedAdaptiveState]:
        state.share.append(np.bincount(state.choice, minlength=len(self.candidates))
                           / state.choice.size)
        return super().transmit(step, squared_error, state)

    def _index(self, name: str) -> int:
        return [c.name for c in self.candidates].index(name)

    def reidentified(self, step: int, runs: np.ndarray, models: Any,
                     state: DetectedAdaptiveState) -> DetectedAdaptiveState:
        """Re-evaluate the criterion for each run in ``runs`` on the models its network
        knows from ``step`` on; a chosen candidate whose shapes come from the model is
        recomputed from them."""
        context = state.context
        choice = state.choice.copy()
        runs = [int(run) for run in np.asarray(runs).tolist()]
        seeds = [child_seed(context.seed, _REEVALUATION_STREAM, run, int(step))
                 for run in runs]
        channel = context.channel_at(step)
        # The criterion's own simulations are no steps of the running one: they report
        # nothing (a stage opened inside a running one would advance it).
        with progress.reporting(None):
            choices = self._choices(runs, models, seeds, channel, context.reset)
            for run, name in zip(runs, choices, strict=True):
                choice[run] = self._index(name)
                state.own.pop(run, None)
                candidate = self.candidates[choice[run]]
                if getattr(candidate, "shape_from_model", False):
                    state.own[run] = self._recomputed(candidate, context, models(run),
                                                      channel)
        state.switches += int(np.sum(choice != state.choice))
        state.evaluations += len(runs)
        state.choice = choice
        return state

    def _choices(self, runs: list[int], models: Any, seeds: list, channel: Any,
                 reset: str) -> list[str]:
        """The criterion's choice for each run in ``runs`` on its models."""
        if self.criterion == "simulation" and self.default_candidates:
            # One simulation for all these runs' models (each with its own noise).
            return [choice for choice, _ in simulation_criterion_batch(
                [models(run) for run in runs], self.delta, self.round_robin.slots,
                self.predictive.slots, seeds=seeds, horizon=self.horizon,
                runs=self.criterion_runs, objective=self.objective, channel=channel,
                reset=reset)]
        return [self.decide(models(run), seed, channel, reset)[0]
                for run, seed in zip(runs, seeds, strict=True)]

    def lower(self, context: PolicyContext, state: Any) -> str:
        return ("adaptive with changes = 'detected' decides per run whenever a model is "
                "re-identified (its criterion runs in Python between steps)")

    def describe(self, state: DetectedAdaptiveState) -> dict[str, Any]:
        """The first decision, the re-evaluations and the share of runs on each
        candidate (predictive triggering's, for the paper's two), for the summary."""
        share = np.asarray(state.share).reshape(-1, len(self.candidates))
        names = [c.name for c in self.candidates]

        def summary(column: np.ndarray) -> dict[str, float | None]:
            return {"first_step": float(column[0]) if column.size else None,
                    "last_step": float(column[-1]) if column.size else None,
                    "mean": float(column.mean()) if column.size else None}

        out: dict[str, Any] = {"criterion": self.criterion, "changes": "detected"}
        if not self.default_candidates:
            out["candidates"] = names
        out.update({"decisions": [state.first], "reevaluations": state.evaluations,
                    "switches": state.switches})
        if self.default_candidates:
            predictive = share[:, names.index(self.predictive.name)]
            out["predictive_share"] = summary(predictive)
            out["predictive_share_per_step"] = predictive.tolist()
        else:
            out["shares"] = {name: summary(share[:, j]) for j, name in enumerate(names)}
            out["share_per_step"] = {name: share[:, j].tolist()
                                     for j, name in enumerate(names)}
        return out


class DetectedShapes(_PerRunStages, Policy):
    """A scheduler whose shape comes from the model, with detected changes: per run, the
    shape is recomputed from the models the run's estimators take (its sensors'
    announcements), from the step they take them.

    Made by :func:`commsched.detection.detected` (and ``changes = "detected"``) for a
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
