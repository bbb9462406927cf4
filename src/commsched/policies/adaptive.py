"""The adaptive scheme: pick round-robin or predictive triggering whenever the dynamics change.

As in the paper (Sec. 4.1), change times are known (detected, the systems re-identified), so
the choice is made at step 0 and at every change step, from the model in force then. Two
criteria:

``"bound"``
    the paper's: predictive iff Lemma 1's bound is below the worst Prop. 1 bound
    (:func:`commsched.bounds.bound_criterion`);
``"simulation"``
    beyond the paper (:mod:`commsched.criteria`): simulate both schemes on the current model for a
    short horizon and take the one with the lower mean (or worst-system) squared error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..bounds import LEMMA_VARIANTS, bound_criterion
from ..criteria import CRITERIA, OBJECTIVES, simulation_criterion
from ..errors import ConfigError, check_choice, check_int
from ..seeding import child_seed
from ..systems.base import SystemParameters
from .base import (
    Policy,
    PolicyContext,
    ShapedPolicy,
    _SegmentedState,
    access_keys,
    initial_age,
    register_policy,
)
from .schedulers import Predictive, RoundRobin
from .shapes import Segment

__all__ = ["Adaptive", "AdaptiveState", "simulation_criterion"]

@dataclass(frozen=True, eq=False)
class AdaptiveState(_SegmentedState):
    """Decisions of an adaptive policy: from ``steps[j]`` on it follows ``choices[j]``.

    ``segments`` are the chosen schemes' shapes from each decision step on (what both
    engines run); ``age`` as in :class:`~commsched.policies.base.ShapedState`.
    """

    steps: np.ndarray
    choices: tuple[str, ...]
    details: tuple[dict, ...]
    segments: tuple[Segment, ...] = ()
    age: np.ndarray | None = None
    keys: np.ndarray | None = None

    def segment_at(self, step: int) -> Segment:
        """The segment in force at ``step``."""
        j = int(np.searchsorted(self.steps, step, side="right")) - 1
        return self.segments[max(j, 0)]


class Adaptive(ShapedPolicy):
    """Switch between round-robin and predictive triggering by a criterion.

    Parameters
    ----------
    slots_periodic, slots_predictive : int
        ``K_per`` and ``K_pred``.
    delta : float
        Trigger threshold of both schemes.
    criterion : {"bound", "simulation"}
    name : str, optional
        Defaults to ``"adaptive-<criterion>"``.
    variant : {"precise", "printed", "group-max"}
        Lemma 1 variant used by the bound criterion.
    horizon, runs, objective
        Settings of the simulation criterion (:func:`simulation_criterion`).
    decisions : sequence of {"round-robin", "predictive"}, optional
        Choices already made, one per decision step (step 0 and each change step): the
        criterion is not evaluated. A sweep decides once per grid point and hands the
        decisions to every chunk of runs, so all chunks follow the same schedule.
    changes : {"known", "detected"}
        How the policy learns of a change: ``"known"`` (the paper's oracle: the change
        steps and the new model are given) or ``"detected"`` (the sensors detect and
        re-identify, :mod:`commsched.detection`; the criterion is re-evaluated per run
        whenever a model is re-identified, see
        :class:`~commsched.policies.detected.DetectedAdaptive`). Default name with
        ``"detected"``: ``"adaptive-detected"`` (simulation criterion) or
        ``"adaptive-bound-detected"``.
    """

    def __new__(cls, *args: Any, changes: str = "known", **kwargs: Any) -> Adaptive:
        # Detection makes another policy of the same options (decisions per run).
        if cls is Adaptive and changes == "detected":
            from .detected import DetectedAdaptive
            return super().__new__(DetectedAdaptive)
        return super().__new__(cls)

    def __init__(self, slots_periodic: int, slots_predictive: int, delta: float,
                 criterion: str = "simulation", name: str | None = None,
                 variant: str = "precise", horizon: int = 200, runs: int | None = None,
                 objective: str = "mean", decisions: Sequence[str] | None = None,
                 changes: str = "known") -> None:
        from ..detection import CHANGES
        self.changes = check_choice("policy.changes", changes, CHANGES)
        self.criterion = check_choice("policy.criterion", criterion, CRITERIA)
        self.variant = check_choice("policy.variant", variant, LEMMA_VARIANTS)
        self.objective = check_choice("policy.objective", objective, OBJECTIVES)
        self.horizon = check_int("policy.horizon", horizon, minimum=2)
        self.criterion_runs = None if runs is None else check_int("policy.runs", runs,
                                                                  minimum=2)
        self.round_robin = RoundRobin(slots_periodic, delta)
        self.predictive = Predictive(slots_predictive, delta)
        self.delta = self.round_robin.delta
        self.slots = max(self.round_robin.slots, self.predictive.slots)
        self.name = name or f"adaptive-{criterion}"
        if changes == "detected":
            self.name = name or ("adaptive-detected" if criterion == "simulation"
                                 else f"adaptive-{criterion}-detected")
            if decisions is not None:
                raise ConfigError("policy.decisions: not with changes = 'detected' (the "
                                  "policy decides per run, whenever a model is "
                                  "re-identified)")
        if decisions is not None and (isinstance(decisions, str)
                                      or not isinstance(decisions, Sequence)):
            raise ConfigError(f"policy.decisions: expected a list of 'round-robin' or "
                              f"'predictive', one per decision step, got {decisions!r}")
        self.decisions = None if decisions is None else tuple(
            check_choice(f"policy.decisions[{i}]", choice, ("round-robin", "predictive"))
            for i, choice in enumerate(decisions))

    def decide(self, parameters: SystemParameters, seed: np.random.SeedSequence,
               channel: Any = None, reset: str = "noise") -> tuple[str, dict[str, Any]]:
        """The criterion's choice for a model, with the numbers it compared.

        The simulation criterion simulates over ``channel`` (a
        :class:`~commsched.channels.Channel`, None for the ideal one) with ``reset``; the
        bound criterion is the paper's and knows no channel.
        """
        if self.criterion == "bound":
            return bound_criterion(parameters.A, parameters.covariance, self.delta,
                                   self.round_robin.slots, self.predictive.slots,
                                   self.variant)
        return simulation_criterion(parameters, self.delta, self.round_robin.slots,
                                    self.predictive.slots, horizon=self.horizon,
                                    runs=self.criterion_runs, objective=self.objective,
                                    seed=seed, channel=channel, reset=reset)

    def init(self, context: PolicyContext) -> AdaptiveState:
        decision_steps = [0, *(s for s in context.plant.change_steps if s < context.steps)]
        if self.decisions is not None:
            if len(self.decisions) != len(decision_steps):
                raise ConfigError(f"policy.decisions: expected {len(decision_steps)} choices "
                                  f"(step 0 and each change step), got {len(self.decisions)}")
            choices = self.decisions
            details = tuple({"given": True} for _ in decision_steps)
        else:
            choices, found = [], []
            for j, step in enumerate(decision_steps):
                # Derived, not spawned: init must give the same decisions every time.
                seed = child_seed(context.seed, j)
                choice, info = self.decide(context.plant.parameters(step), seed,
                                           context.channel_at(step), context.reset)
                choices.append(choice)
                found.append(info)
            choices, details = tuple(choices), tuple(found)
        schemes = {"round-robin": self.round_robin, "predictive": self.predictive}
        segments = tuple(Segment(step, schemes[choice].shape(context), self.delta)
                         for step, choice in zip(decision_steps, choices, strict=True))
        return AdaptiveState(np.asarray(decision_steps), tuple(choices), details, segments,
                             initial_age(segments, context), access_keys(context))

    def scheme_at(self, step: int, state: AdaptiveState) -> Policy:
        """The scheme in force at ``step``."""
        j = int(np.searchsorted(state.steps, step, side="right")) - 1
        return self.round_robin if state.choices[j] == "round-robin" else self.predictive

    def describe(self, state: AdaptiveState) -> dict[str, Any]:
        """The decisions taken, for the summary."""
        return {"criterion": self.criterion, "decisions": [
            {"step": int(s), "choice": c, "details": d}
            for s, c, d in zip(state.steps, state.choices, state.details)]}


@register_policy("adaptive")
def _make_adaptive(*, slots_periodic: int, slots_predictive: int, delta: float,
                   changes: str = "known", **options: Any) -> Adaptive:
    allowed = {"criterion", "name", "variant", "horizon", "runs", "objective", "decisions"}
    unknown = set(options) - allowed
    if unknown:
        raise ConfigError(f"policy.{sorted(unknown)[0]}: unknown option of an adaptive "
                          f"policy; expected one of {sorted(allowed | {'changes'})}")
    return Adaptive(slots_periodic, slots_predictive, delta, changes=changes, **options)
