"""The adaptive scheme without the oracle: decisions per run, whenever a model is
re-identified (``[[policy]] kind = "adaptive", changes = "detected"``).

The known-change :class:`~commsched.policies.adaptive.Adaptive` decides at step 0 and at
the scenario's change steps from the plant's model, the same for every run. Without the
oracle, each run's network learns of a change only when a sensor has detected it,
re-identified its model and announced it (:mod:`commsched.detection`), and at a time that
differs from run to run. So the policy keeps one choice per run: the criterion's choice for
the model of step 0 at first, then, whenever the estimators of a run take a new model, the
criterion's choice for the models that run's network knows then.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import progress
from ..criteria import simulation_criterion_batch
from ..seeding import child_seed
from .adaptive import Adaptive
from .base import PolicyContext

__all__ = ["DetectedAdaptive", "DetectedAdaptiveState"]

#: Spawn key, below the policy's seed, of the criterion's evaluations at re-identifications.
_REEVALUATION_STREAM = 0x44455445


@dataclass(eq=False)
class DetectedAdaptiveState:
    """State of a :class:`DetectedAdaptive`: per run whether it follows predictive
    triggering (else round-robin), the two schemes' own states, and a log.

    ``predictive`` (R,) is replaced (not written in place) at each re-evaluation;
    ``evaluations`` counts the criterion's evaluations and ``switches`` the changes of
    scheme; ``share`` holds, per step, the fraction of runs on predictive triggering.
    """

    predictive: np.ndarray
    round_robin: Any
    scheme: Any
    context: PolicyContext
    first: dict
    evaluations: int = 0
    switches: int = 0
    share: list = field(default_factory=list)


class DetectedAdaptive(Adaptive):
    """Switch between round-robin and predictive triggering per run, at re-identifications.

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
        return DetectedAdaptiveState(
            predictive=np.full(context.runs, choice == "predictive"),
            round_robin=self.round_robin.init(context), scheme=self.predictive.init(context),
            context=context, first={"step": 0, "choice": choice, "details": details})

    def transmit(self, step: int, squared_error: np.ndarray,
                 state: DetectedAdaptiveState) -> tuple[np.ndarray, DetectedAdaptiveState]:
        periodic, _ = self.round_robin.transmit(step, squared_error, state.round_robin)
        triggered, _ = self.predictive.transmit(step, squared_error, state.scheme)
        state.share.append(float(state.predictive.mean()))
        return np.where(state.predictive[:, None], triggered, periodic), state

    def contend(self, step: int, transmit: np.ndarray, state: Any) -> np.ndarray:
        return transmit

    def feedback(self, step: int, delivered: np.ndarray, state: Any) -> Any:
        return state

    def reidentified(self, step: int, runs: np.ndarray, models: Any,
                     state: DetectedAdaptiveState) -> DetectedAdaptiveState:
        """Re-evaluate the criterion for each run in ``runs`` on the models its network
        knows from ``step`` on."""
        context = state.context
        predictive = state.predictive.copy()
        runs = [int(run) for run in np.asarray(runs).tolist()]
        seeds = [child_seed(context.seed, _REEVALUATION_STREAM, run, int(step))
                 for run in runs]
        channel = context.channel_at(step)
        # The criterion's own simulations are no steps of the running one: they report
        # nothing (a stage opened inside a running one would advance it).
        with progress.reporting(None):
            choices = self._choices(runs, models, seeds, channel, context.reset)
        for run, choice in zip(runs, choices, strict=True):
            predictive[run] = choice == "predictive"
        state.switches += int(np.sum(predictive != state.predictive))
        state.evaluations += len(runs)
        state.predictive = predictive
        return state

    def _choices(self, runs: list[int], models: Any, seeds: list, channel: Any,
                 reset: str) -> list[str]:
        """The criterion's choice for each run in ``runs`` on its models."""
        if self.criterion == "simulation":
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
        """The first decision, the re-evaluations and the share of runs on predictive
        triggering, for the summary."""
        share = np.asarray(state.share)
        return {"criterion": self.criterion, "changes": "detected",
                "decisions": [state.first],
                "reevaluations": state.evaluations, "switches": state.switches,
                "predictive_share": {"first_step": float(share[0]) if share.size else None,
                                     "last_step": float(share[-1]) if share.size else None,
                                     "mean": float(share.mean()) if share.size else None},
                "predictive_share_per_step": share.tolist()}
