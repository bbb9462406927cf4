"""The adaptive scheme: pick a scheduler whenever the dynamics change.

As in the paper (Sec. 4.1), change times are known (detected, the systems re-identified), so
the choice is made at step 0 and at every change step, from the model in force then. The
candidates are the paper's two schemes, round-robin and predictive triggering, unless
``candidates`` names others (any registered kind with a shape, with its options). Two
criteria:

``"bound"``
    the paper's: predictive iff Lemma 1's bound is below the worst Prop. 1 bound
    (:func:`commsched.bounds.bound_criterion`); defined for the paper's two schemes only;
``"simulation"``
    beyond the paper (:mod:`commsched.criteria`): simulate every candidate on the current
    model for a short horizon and take the one with the lower mean (or worst-system) squared
    error;
``"robust"``
    simulate every candidate under gusts of up to ``count_max`` systems whose noise is
    ``gust_scale`` times larger for ``gust_duration`` steps, and take the one with the
    lowest worst case (:func:`commsched.criteria.robust_criterion`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import progress
from ..bounds import LEMMA_VARIANTS, bound_criterion
from ..criteria import (
    CRITERIA,
    OBJECTIVES,
    compiled_criterion,
    robust_criterion,
    simulation_criterion,
    simulation_criterion_batch,
)
from ..errors import CommschedError, ConfigError, check_choice, check_int, check_real
from ..seeding import child_seed
from ..systems.base import SystemParameters
from .base import (
    CHANGES,
    Policy,
    PolicyContext,
    SegmentedState,
    ShapedPolicy,
    access_keys,
    initial_age,
    policy_kinds,
    register_policy,
)
from .detected import DetectedAdaptiveState, PerRunStages
from .factory import make_policy
from .shapes import Segment

__all__ = ["DEFAULT_CANDIDATES", "Adaptive", "AdaptiveState", "DetectedAdaptive",
           "simulation_criterion"]

#: The candidates of an adaptive policy by default: the paper's two schemes.
DEFAULT_CANDIDATES = ("round-robin", "predictive")

@dataclass(frozen=True, eq=False)
class AdaptiveState(SegmentedState):
    """Decisions of an adaptive policy: from ``steps[j]`` on it follows ``choices[j]``.

    ``segments`` are the chosen candidates' shapes from each decision step on (what both
    engines run); ``age`` as in :class:`~commsched.policies.base.ShapedState`;
    ``schedules`` what the chosen candidate reports of its phase (an optimised table), or
    None, per decision.
    """

    steps: np.ndarray
    choices: tuple[str, ...]
    details: tuple[dict, ...]
    segments: tuple[Segment, ...] = ()
    age: np.ndarray | None = None
    keys: np.ndarray | None = None
    schedules: tuple = ()

    def segment_at(self, step: int) -> Segment:
        """The segment in force at ``step``."""
        for segment in reversed(self.segments):
            if segment.start <= step:
                return segment
        return self.segments[0]


class Adaptive(ShapedPolicy):
    """Switch between schedulers by a criterion at step 0 and every change step.

    Parameters
    ----------
    slots_periodic, slots_predictive : int
        ``K_per`` and ``K_pred``; each candidate takes the slots of its kind.
    delta : float
        Trigger threshold of the candidates.
    criterion : {"bound", "simulation", "robust"}
    name : str, optional
        Defaults to ``"adaptive-<criterion>"``.
    variant : {"precise", "printed", "group-max"}
        Lemma 1 variant used by the bound criterion.
    horizon, runs, objective
        Settings of the simulation criterion (:func:`simulation_criterion`).
    decisions : sequence of str, optional
        Choices already made (candidate names), one per decision step (step 0 and each
        change step): the criterion is not evaluated. A sweep decides once per grid point
        and hands the decisions to every chunk of runs, so all chunks follow the same
        schedule.
    candidates : sequence of str or mapping, optional
        The schedulers to choose from: registered kinds (``"max-age"``), or tables with a
        ``kind`` and that kind's options (``{"kind": "optimised-periodic", "objective":
        "worst"}``); at least two, with distinct names. Default: round-robin and
        predictive triggering. Only the simulation criterion takes other candidates.
    gust_scale, gust_duration, count_max
        The disturbance family of the robust criterion: gusts of up to ``count_max``
        systems (default: all) whose noise covariance is multiplied by ``gust_scale``
        (default 10) for ``gust_duration`` steps (default 20).
    changes : {"known", "detected"}
        How the policy learns of a change: ``"known"`` (the paper's oracle: the change
        steps and the new model are given) or ``"detected"`` (the sensors detect and
        re-identify, :mod:`commsched.detection`; the criterion is re-evaluated per run
        whenever a model is re-identified, see
        :class:`DetectedAdaptive`). Default name with
        ``"detected"``: ``"adaptive-detected"`` (simulation criterion) or
        ``"adaptive-bound-detected"``.
    """

    #: Its candidates draw on either slot count (predictive triggering on ``K_pred``).
    budget = ("slots_periodic", "slots_predictive")

    @property
    def memory(self) -> int:
        """The largest of its candidates' :attr:`~commsched.Policy.memory`."""
        return max(candidate.memory for candidate in self.candidates)

    def __new__(cls, *args: Any, changes: str = "known", **kwargs: Any) -> Adaptive:
        # Detection makes another policy of the same options (decisions per run).
        if cls is Adaptive and changes == "detected":
            return super().__new__(DetectedAdaptive)
        return super().__new__(cls)

    def __init__(self, slots_periodic: int, slots_predictive: int, delta: float,
                 criterion: str = "simulation", name: str | None = None,
                 variant: str = "precise", horizon: int = 200, runs: int | None = None,
                 objective: str = "mean", decisions: Sequence[str] | None = None,
                 candidates: Sequence[str | Mapping[str, Any]] | None = None,
                 changes: str = "known", gust_scale: float = 10.0, gust_duration: int = 20,
                 count_max: int | None = None) -> None:
        self.changes = check_choice("policy.changes", changes, CHANGES)
        self.criterion = check_choice("policy.criterion", criterion, CRITERIA)
        self.variant = check_choice("policy.variant", variant, LEMMA_VARIANTS)
        self.objective = check_choice("policy.objective", objective, OBJECTIVES)
        self.horizon = check_int("policy.horizon", horizon, minimum=2)
        self.gust_scale = check_real("policy.gust_scale", gust_scale, minimum=0.0)
        self.gust_duration = check_int("policy.gust_duration", gust_duration, minimum=1)
        self.count_max = None if count_max is None else check_int("policy.count_max",
                                                                  count_max, minimum=1)
        self.criterion_runs = None if runs is None else check_int("policy.runs", runs,
                                                                  minimum=2)
        self.candidate_specs = _candidate_specs(candidates)
        self.candidates = tuple(
            _build_candidate(i, kind, options, slots_periodic, slots_predictive, delta)
            for i, (kind, options) in enumerate(self.candidate_specs))
        names = [c.name for c in self.candidates]
        for i, candidate_name in enumerate(names):
            if names.index(candidate_name) != i:
                raise ConfigError(f"policy.candidates[{i}]: a second candidate named "
                                  f"{candidate_name!r}; give one of them its own name")
        kinds = sorted(kind for kind, _ in self.candidate_specs)
        if self.criterion == "bound" and kinds != sorted(DEFAULT_CANDIDATES):
            raise ConfigError(
                f"policy.candidates: the bound criterion compares round-robin and predictive "
                f"triggering only (Prop. 1 against Lemma 1); expected exactly those two "
                f"kinds, got {[kind for kind, _ in self.candidate_specs]}; use criterion = "
                f"'simulation' to choose among other schedulers")
        by_kind = {kind: c for (kind, _), c in zip(self.candidate_specs, self.candidates)}
        # The paper's pair, for the bound criterion (and code that asks for them).
        self.round_robin = by_kind.get("round-robin")
        self.predictive = by_kind.get("predictive")
        # A candidate's table may set its own threshold; none transmits below the lowest.
        self.delta = min(c.delta for c in self.candidates)
        self.network_slots = (slots_periodic, slots_predictive)
        self.slots = max(c.slots for c in self.candidates)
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
            raise ConfigError(f"policy.decisions: expected a list of candidate names "
                              f"({', '.join(map(repr, names))}), one per decision step, got "
                              f"{decisions!r}")
        self.decisions = None if decisions is None else tuple(
            check_choice(f"policy.decisions[{i}]", choice, tuple(names))
            for i, choice in enumerate(decisions))

    @property
    def candidate_key(self) -> tuple:
        """The candidates' kinds and options as a hashable value (lists as tuples)."""
        return _hashable(self.candidate_specs)

    @property
    def default_candidates(self) -> bool:
        """Whether the candidates are the paper's two schemes with their defaults."""
        return self.candidate_specs == tuple((kind, ()) for kind in DEFAULT_CANDIDATES)

    def decide(self, parameters: SystemParameters, seed: np.random.SeedSequence,
               channel: Any = None, reset: str = "noise") -> tuple[str, dict[str, Any]]:
        """The criterion's choice (a candidate's name) for a model, with the numbers it
        compared.

        The simulation criterion simulates every candidate over ``channel`` (a
        :class:`~commsched.channels.Channel`, None for the ideal one) with ``reset``; the
        bound criterion is the paper's and knows no channel.
        """
        if self.criterion == "bound":
            kind, values = bound_criterion(parameters.A, parameters.covariance, self.delta,
                                           self.round_robin.slots, self.predictive.slots,
                                           self.variant, parameters.filter_error)
            chosen = self.round_robin if kind == "round-robin" else self.predictive
            return chosen.name, values
        if self.criterion == "robust":
            count_max = self.count_max
            if count_max is not None and count_max > parameters.systems:
                raise ConfigError(f"policy.count_max: expected at most the fleet's "
                                  f"{parameters.systems} systems, got {count_max}")
            return robust_criterion(parameters, self.delta, *self.network_slots,
                                    scale=self.gust_scale, duration=self.gust_duration,
                                    count_max=count_max, runs=self.criterion_runs,
                                    seed=seed, channel=channel, reset=reset,
                                    schemes=self.candidates)
        # The paper's pair with its defaults is the criterion's own pair, which a large
        # fleet of alike systems simulates on a smaller fleet of the same make-up; other
        # candidates keep their slots and are simulated on the whole fleet.
        schemes = None if self.default_candidates else self.candidates
        return simulation_criterion(parameters, self.delta, *self.network_slots,
                                    horizon=self.horizon, runs=self.criterion_runs,
                                    objective=self.objective, seed=seed, channel=channel,
                                    reset=reset, schemes=schemes)

    def init(self, context: PolicyContext) -> AdaptiveState:
        decision_steps = context.phase_starts
        if self.decisions is not None:
            if len(self.decisions) != len(decision_steps):
                raise ConfigError(f"policy.decisions: expected {len(decision_steps)} choices "
                                  f"(step 0 and each change step), got {len(self.decisions)}")
            choices = self.decisions
            details = tuple({"given": True} for _ in decision_steps)
        else:
            choices, found = [], []
            # The criterion's simulations report into one stage, in their steps.
            stage = (progress.task("criterion", len(decision_steps) * self.horizon)
                     if self.criterion == "simulation" else nullcontext())
            with stage:
                for j, step in enumerate(decision_steps):
                    # Derived, not spawned: init must give the same decisions every time.
                    seed = child_seed(context.seed, j)
                    choice, info = self.decide(context.plant.parameters(step), seed,
                                               context.channel_at(step), context.reset)
                    choices.append(choice)
                    found.append(info)
            choices, details = tuple(choices), tuple(found)
        # Each phase runs the chosen candidate's own lowering for that phase (a candidate
        # that recomputes itself at changes brings the shape of the new model).
        lowered: dict[str, tuple[tuple[Segment, ...], dict[str, Any]]] = {}
        for choice in dict.fromkeys(choices):
            candidate = self.candidate(choice)
            state = candidate.init(context)
            segments = candidate.lower(context, state)
            if isinstance(segments, str):
                raise CommschedError(f"{self.name}: candidate {choice!r} has no shape to "
                                     f"switch to: {segments}")
            about = candidate.describe(state) if hasattr(candidate, "describe") else {}
            lowered[choice] = (tuple(segments), about)
        stops = [*decision_steps[1:], context.steps]
        segments: list[Segment] = []
        for start, stop, choice in zip(decision_steps, stops, choices, strict=True):
            own = lowered[choice][0]
            for index, segment in enumerate(own):
                end = own[index + 1].start if index + 1 < len(own) else context.steps
                if segment.start < stop and end > start:
                    segments.append(Segment(max(start, segment.start), segment.shape,
                                            segment.delta))
        schedules = tuple(_phase_entry(lowered[c][1], s)
                          for s, c in zip(decision_steps, choices, strict=True))
        segments = tuple(segments)
        return AdaptiveState(np.asarray(decision_steps), tuple(choices), details, segments,
                             initial_age(segments, context), access_keys(context),
                             schedules)

    def candidate(self, name: str) -> ShapedPolicy:
        """The candidate called ``name``."""
        for candidate in self.candidates:
            if candidate.name == name:
                return candidate
        raise KeyError(f"no candidate {name!r}; have {[c.name for c in self.candidates]}")

    def scheme_at(self, step: int, state: AdaptiveState) -> Policy:
        """The candidate in force at ``step``."""
        j = int(np.searchsorted(state.steps, step, side="right")) - 1
        return self.candidate(state.choices[max(j, 0)])

    def describe(self, state: AdaptiveState) -> dict[str, Any]:
        """The decisions taken, for the summary (and the candidates, when not the
        paper's two)."""
        out: dict[str, Any] = {"criterion": self.criterion}
        if not self.default_candidates:
            out["candidates"] = [c.name for c in self.candidates]
        schedules = state.schedules or (None,) * len(state.choices)
        out["decisions"] = [{"step": int(s), "choice": c, "details": d,
                             **({"schedule": e} if e is not None else {})}
                            for s, c, d, e in zip(state.steps, state.choices, state.details,
                                                  schedules)]
        return out


def _phase_entry(about: dict[str, Any], step: int) -> Any:
    """A candidate's own report for the phase from ``step`` (its ``phases`` entry's
    ``schedule``), or None."""
    for entry in about.get("phases", ()):
        if entry.get("step") == step and "schedule" in entry:
            return entry["schedule"]
    return None


def _candidate_specs(candidates: Any) -> tuple[tuple[str, tuple], ...]:
    """``(kind, options)`` of each candidate, options as sorted ``(key, value)`` pairs."""
    if candidates is None:
        return tuple((kind, ()) for kind in DEFAULT_CANDIDATES)
    if isinstance(candidates, (str, Mapping)) or not isinstance(candidates, Sequence):
        raise ConfigError(f"policy.candidates: expected a list of policy kinds or tables "
                          f"with a kind, got {candidates!r}")
    if len(candidates) < 2:
        raise ConfigError(f"policy.candidates: expected at least two candidates to choose "
                          f"from, got {len(candidates)}")
    specs = []
    for i, entry in enumerate(candidates):
        if isinstance(entry, str):
            specs.append((entry, ()))
        elif isinstance(entry, Mapping):
            if "kind" not in entry:
                raise ConfigError(f"policy.candidates[{i}].kind: required field is missing")
            options = {k: v for k, v in entry.items() if k != "kind"}
            specs.append((entry["kind"], tuple(sorted(options.items()))))
        else:
            raise ConfigError(f"policy.candidates[{i}]: expected a policy kind or a table "
                              f"with a kind, got {entry!r}")
    return tuple(specs)


def _hashable(value: Any) -> Any:
    """Lists as tuples and tables as sorted pairs, so that candidates can be compared."""
    if isinstance(value, Mapping):
        return tuple(sorted((k, _hashable(v)) for k, v in value.items()))
    if isinstance(value, (list, tuple)):
        return tuple(_hashable(v) for v in value)
    return value


def _build_candidate(index: int, kind: Any, options: tuple, slots_periodic: int,
                     slots_predictive: int, delta: float) -> ShapedPolicy:
    field = f"policy.candidates[{index}]"
    kinds = tuple(k for k in policy_kinds() if k != "adaptive")
    if kind == "adaptive":
        raise ConfigError(f"{field}.kind: an adaptive policy cannot be a candidate of "
                          f"another; expected one of {', '.join(kinds)}")
    check_choice(f"{field}.kind", kind, kinds)
    policy = make_policy(kind, slots_periodic=slots_periodic,
                         slots_predictive=slots_predictive, delta=delta,
                         field_name=f"{field}.kind", **dict(options))
    if not isinstance(policy, ShapedPolicy):
        raise ConfigError(f"{field}.kind: a {kind!r} policy has no shape the adaptive "
                          f"policy can switch to (it is not a ShapedPolicy)")
    return policy


@register_policy("adaptive")
def _make_adaptive(*, slots_periodic: int, slots_predictive: int, delta: float,
                   changes: str = "known", **options: Any) -> Adaptive:
    allowed = {"criterion", "name", "variant", "horizon", "runs", "objective", "decisions",
               "candidates", "gust_scale", "gust_duration", "count_max"}
    unknown = set(options) - allowed
    if unknown:
        raise ConfigError(f"policy.{sorted(unknown)[0]}: unknown option of an adaptive "
                          f"policy; expected one of {sorted(allowed | {'changes'})}")
    return Adaptive(slots_periodic, slots_predictive, delta, changes=changes, **options)


#: Spawn key, below the policy's seed, of the criterion's evaluations at re-identifications.
_REEVALUATION_STREAM = 0x44455445


class DetectedAdaptive(PerRunStages, Adaptive):
    """Switch between the candidates per run, at re-identifications.

    Made by ``Adaptive(..., changes="detected")`` (same options as
    :class:`~commsched.policies.adaptive.Adaptive`, without ``decisions``). Its criterion
    runs between steps, for each run whose models changed; with the default candidates (or
    any that are cyclic tables or top-K by the squared error) the steps run on either
    engine, the compiled one switching each run's plan row.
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
        # The criterion's own simulations are no steps of the running one: they report no
        # stage (one opened inside a running one would advance it), only their notes.
        with progress.stages_hidden():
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
        state.log_share(step, len(self.candidates))
        return state

    def kernels_ahead(self, context: PolicyContext) -> list[tuple[str, str, tuple]]:
        """The compiled criterion's kernels its re-evaluations take, as the call that
        compiles them (:func:`~commsched.criteria.compile_batch_kernels`): the compiled
        engine has another process make it while it compiles its own kernels."""
        systems = context.plant.systems
        if not (self.criterion == "simulation" and self.default_candidates
                and compiled_criterion(self.objective, context.channel_at(0), systems)):
            return []
        return [("commsched.criteria", "compile_batch_kernels",
                 (systems, context.plant.state_dim, self.round_robin.slots,
                  self.predictive.slots, float(self.delta), context.reset))]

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

    def describe(self, state: DetectedAdaptiveState) -> dict[str, Any]:
        """The first decision, the re-evaluations and the share of runs on each
        candidate (predictive triggering's, for the paper's two), for the summary."""
        share = state.share_per_step(state.context.steps, len(self.candidates))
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
