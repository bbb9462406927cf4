"""The policy contract, the policy registry and the conformance check.

A policy decides, at every step ``k``, which systems transmit. Its contract, like
Gymnasium's ``step``, is small and exact:

``state = policy.init(context)``
    called once before the first step;
``transmit, state = policy.transmit(step, squared_error, state)``
    ``squared_error`` has shape (R, N) (runs, systems) and holds ``||e_i(k)||^2``;
    ``transmit`` is a boolean array of the same shape with at most ``policy.slots`` True
    entries per row, and only where ``squared_error >= policy.delta`` (paper eq. 3).

The state is explicit, so a policy object is immutable configuration and one object can
serve several simulations.
"""

from __future__ import annotations

import dataclasses
import inspect
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from ..errors import ConfigError, check_int, check_real
from ..registry import POLICIES
from ..seeding import child_seed
from ..systems.base import Plant
from .shapes import CyclicTable, RandomAccess, Segment, TopK, score_memory

__all__ = ["KnownModel", "Policy", "PolicyContext", "ShapedPolicy", "ShapedState",
           "SlottedPolicy", "check_policy",
           "CHANGES", "policy_budget", "policy_kinds", "policy_options", "register_policy"]


@dataclass(frozen=True)
class PolicyContext:
    """What a policy may know before the first step.

    Attributes
    ----------
    plant : Plant
        The fleet; ``plant.parameters(k)`` is the model at step ``k`` (known change times).
    runs : int
        Number of Monte-Carlo replicates ``R`` simulated side by side.
    steps : int
        Horizon of the simulation.
    seed : numpy.random.SeedSequence
        Source of randomness for policies that need it (e.g. the simulation criterion).
    channel : tuple of (int, Channel)
        The channel in force from each step on (empty: the ideal channel).
    reset : {"noise", "zero"}
        The reset convention of the simulation.
    """

    plant: Plant
    runs: int
    steps: int
    seed: np.random.SeedSequence = field(default_factory=lambda: np.random.SeedSequence(0))
    channel: tuple = ()
    reset: str = "noise"

    def channel_at(self, step: int):
        """The channel in force at ``step`` (None for the ideal channel)."""
        current = None
        for start, channel in self.channel:
            if start <= step:
                current = channel
        return current

    @property
    def phase_starts(self) -> list[int]:
        """The steps at which a model comes into force within the run: 0 and every change
        step of the plant before ``steps``."""
        return [0, *(s for s in self.plant.change_steps if s < self.steps)]

    def phase_models(self) -> list[tuple[int, Any]]:
        """``(start, parameters)`` for every model of the run: each of
        :attr:`phase_starts` with the plant's :class:`~commsched.SystemParameters` from
        then on."""
        return [(start, self.plant.parameters(start)) for start in self.phase_starts]

    def knowing(self, parameters: Any) -> PolicyContext:
        """The context with the plant replaced by a model that never changes,
        ``parameters`` (a :class:`~commsched.SystemParameters`): what a network that
        detects changes knows (the model of step 0 at first, later what its sensors
        announced), instead of the plant's model at every step."""
        return dataclasses.replace(self, plant=KnownModel(parameters))


@dataclass(frozen=True, eq=False)
class KnownModel:
    """A plant as a policy with ``changes = "detected"`` knows it: one model, no change
    times. It answers what schedulers ask of a plant (``systems``, ``state_dim``,
    ``change_steps``, ``parameters(k)``), not the engine: it simulates nothing."""

    model: Any

    @property
    def systems(self) -> int:
        return self.model.systems

    @property
    def state_dim(self) -> int:
        return self.model.state_dim

    @property
    def change_steps(self) -> tuple[int, ...]:
        return ()

    def parameters(self, step: int) -> Any:
        """The known model, whatever the step."""
        return self.model


#: Values of a policy's ``changes`` option: how its estimators learn of a change.
CHANGES = ("known", "detected")


class Policy(ABC):
    """Base class of schedulers with a threshold trigger.

    Attributes
    ----------
    name : str
        Name used in results, summaries and figures.
    slots : int
        Maximum number ``K`` of transmissions per step.
    delta : float
        Trigger threshold: a system with an awarded slot transmits iff
        ``||e_i(k)||^2 >= delta`` (paper eq. 3).
    """

    name: str
    slots: int
    delta: float
    #: How the policy's remote estimators learn of a change of the dynamics: ``"known"``
    #: (the plant's model at every step, the paper's assumption) or ``"detected"`` (the
    #: sensors detect and re-identify, :mod:`commsched.detection`).
    changes: str = "known"
    #: The ``[network]`` slot counts the policy draws on: ``("slots_periodic",)`` (no
    #: priority exchange), ``("slots_predictive",)`` (the squared errors are exchanged, as
    #: for predictive triggering, which costs bandwidth: ``K_pred <= K_per``), or both (the
    #: adaptive policy, whose candidates draw on either). A class attribute, so that a
    #: scenario is checked before its policies are built.
    budget: tuple[str, ...] = ("slots_periodic",)
    #: The score the policy's top-K ranks by (one of :data:`.shapes.SCORES`), or None
    #: where it ranks none (a cyclic table, random access).
    ranks_by: str | None = None
    #: Whether the policy's systems contend for the medium (random access) instead of
    #: holding slots.
    contends: bool = False

    @property
    def memory(self) -> int:
        """Bytes per run and system that the compiled engine keeps for the policy besides
        its errors (its score and the ages it follows, :func:`.shapes.score_memory`)."""
        return score_memory(self.ranks_by)

    def init(self, context: PolicyContext) -> Any:
        """Return the initial state (``None`` for stateless policies)."""
        return None

    @abstractmethod
    def transmit(self, step: int, squared_error: np.ndarray,
                 state: Any) -> tuple[np.ndarray, Any]:
        """Return the transmit mask, shape (R, N), and the next state.

        The scheduler and trigger stages of the step pipeline: who holds a slot, and which
        slot holders have ``||e_i(k)||^2 >= delta``.
        """

    def contend(self, step: int, transmit: np.ndarray, state: Any) -> np.ndarray:
        """The access stage, for schedulers without slots: which of the transmitted
        messages (R, N) survive contention for the medium (default: all of them)."""
        return transmit

    def feedback(self, step: int, delivered: np.ndarray, state: Any) -> Any:
        """Return the state after the channel stage: ``delivered`` (R, N) holds the
        messages of ``step`` that arrived (acknowledged delivery). The default ignores it."""
        return state

    def reidentified(self, step: int, runs: np.ndarray, models: Callable[[int], Any],
                     state: Any) -> Any:
        """Return the state after the estimators of ``runs`` took new models (for a
        policy with ``changes = "detected"``): in force from ``step`` on; ``models(run)``
        gives a run's models as :class:`~commsched.SystemParameters`. The default ignores
        it (the schedule does not depend on the models)."""
        return state

    def lower(self, context: PolicyContext, state: Any) -> tuple[Segment, ...] | str:
        """The policy as shapes the compiled engine knows, or the reason it has none.

        Returns a tuple of :class:`~commsched.policies.shapes.Segment` (the shape and
        threshold in force from each segment's start step), or a string saying why the
        policy cannot be lowered; the simulation then runs on the numpy engine.
        """
        return f"{type(self).__name__} does not lower itself to a shape of the compiled engine"

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, slots={self.slots}, delta={self.delta})"


#: Spawn keys, below the policies' seed, of the random-access draws and of the
#: random-priority draws (each common to all policies of a simulation).
ACCESS_STREAM = 0x41434345
PRIORITY_STREAM = 0x5052494F


def detects_changes(policy: Any) -> bool:
    """Whether ``policy`` learns changes of the dynamics by detection (``changes =
    "detected"``) rather than being told them."""
    return getattr(policy, "changes", "known") == "detected"


def reacts_to_models(policy: Any) -> bool:
    """Whether ``policy`` changes its state when its estimators take re-identified models
    (it overrides :meth:`Policy.reidentified`): that runs in Python between steps."""
    return type(policy).reidentified is not Policy.reidentified


def reacts_in_python(policy: Any) -> bool:
    """Whether ``policy`` reacts to re-identified models in a way only the numpy engine
    runs: it does (:func:`reacts_to_models`) and does not lower to a choice per run among
    candidates the kernels switch between (``lowers_per_run``, :class:`.shapes.PerRun`)."""
    return reacts_to_models(policy) and not getattr(policy, "lowers_per_run", False)


def access_keys(context: PolicyContext) -> np.ndarray:
    """The three hash keys of the shapes' own draws, shape (3,): transmit or not and which
    channel (random access), and the random-priority draws (:func:`.shapes.priority_keys`).
    """
    access = child_seed(context.seed, ACCESS_STREAM).generate_state(2, np.uint64)
    priority = child_seed(context.seed, PRIORITY_STREAM).generate_state(1, np.uint64)
    return np.concatenate([access, priority])


@dataclass(frozen=True, eq=False)
class ShapedState:
    """State of a :class:`ShapedPolicy`: its segments; when a segment ranks by age, the
    ages ``a_i(k)`` of shape (R, N) (else None); the hash keys of the shapes' draws
    (:func:`access_keys`)."""

    segments: tuple[Segment, ...]
    age: np.ndarray | None
    keys: np.ndarray | None = None

    def segment_at(self, step: int) -> Segment:
        """The segment in force at ``step``."""
        for segment in reversed(self.segments):
            if segment.start <= step:
                return segment
        return self.segments[0]


def initial_age(segments: tuple[Segment, ...], context: PolicyContext) -> np.ndarray | None:
    """Ages ``a_i(0) = 0`` of shape (R, N) when a segment ranks by age, else None."""
    if any(isinstance(s.shape, TopK) and s.shape.score in ("age", "age_lookup")
           for s in segments):
        return np.zeros((context.runs, context.plant.systems), dtype=np.int64)
    return None


class SegmentedState:
    """Marker base of states that carry segments besides :class:`ShapedState`."""


class ShapedPolicy(Policy):
    """A policy defined by the shapes it lowers to; both engines derive it from them.

    Subclasses implement :meth:`segments` (or, for one shape from step 0 on,
    :meth:`shape`); the numpy form (:meth:`transmit`, :meth:`feedback`) and the compiled
    form (:meth:`lower`) follow from it. See ``docs/extending.md``.
    """

    #: Whether the shapes are computed from the plant's model (an optimised table, an
    #: index), not from its size alone. With ``changes = "detected"`` such a policy's
    #: shapes come from the model its network knows (:meth:`PolicyContext.knowing`), and
    #: an adaptive policy recomputes a chosen one per run from the announced models.
    shape_from_model: bool = False

    def shape(self, context: PolicyContext) -> CyclicTable | TopK:
        """The policy's one shape (used by the default :meth:`segments`)."""
        raise NotImplementedError(f"{type(self).__name__} must implement shape() or "
                                  "segments()")

    def segments(self, context: PolicyContext) -> tuple[Segment, ...]:
        """The shapes in force from each start step (the first starts at 0)."""
        return (Segment(0, self.shape(context), self.delta),)

    def init(self, context: PolicyContext) -> ShapedState:
        segments = tuple(self.segments(context))
        return ShapedState(segments, initial_age(segments, context), access_keys(context))

    def transmit(self, step: int, squared_error: np.ndarray,
                 state: ShapedState) -> tuple[np.ndarray, ShapedState]:
        if state is None:
            # Called without init (a stateless use, e.g. one step in a test or a script):
            # the shapes for a fleet of this width, ages zero.
            runs, systems = squared_error.shape
            context = SimpleNamespace(plant=SimpleNamespace(systems=systems), runs=runs,
                                      steps=step + 1)
            state = ShapedState(tuple(self.segments(context)), None)
        segment = state.segment_at(step)
        shape = segment.shape
        if isinstance(shape, RandomAccess):
            keys = state.keys if state.keys is not None else np.zeros(3, np.uint64)
            return shape.attempts(step, squared_error, segment.delta, keys), state
        if isinstance(shape, CyclicTable):
            holders = shape.holders(step)[None, :]
        else:
            age = state.age if state.age is not None else np.zeros(squared_error.shape,
                                                                      dtype=np.int64)
            holders = shape.holders(squared_error, age, step, state.keys)
        return holders & (squared_error >= segment.delta), state

    def contend(self, step: int, transmit: np.ndarray, state: ShapedState) -> np.ndarray:
        # A subclass with a state of its own (its own init) keeps the default stages.
        if not isinstance(state, (ShapedState, SegmentedState)):
            return transmit
        shape = state.segment_at(step).shape
        if isinstance(shape, RandomAccess):
            return shape.survivors(step, transmit, state.keys)
        return transmit

    def feedback(self, step: int, delivered: np.ndarray, state: ShapedState) -> ShapedState:
        if getattr(state, "age", None) is None:
            return state
        return dataclasses.replace(state, age=np.where(delivered, 1, state.age + 1))

    def lower(self, context: PolicyContext, state: ShapedState) -> tuple[Segment, ...] | str:
        cls = type(self)
        for method in ("transmit", "contend", "feedback"):
            if getattr(cls, method) is not getattr(ShapedPolicy, method):
                return (f"{cls.__name__} overrides {method}(), so its shapes may not say "
                        "what it does")
        # A subclass may change the rules through any method its parent's shape relies on:
        # only a class that states its own shape is taken at its word, or the score its
        # top-K ranks by where the shape is the slotted policies' top-K of that score.
        own = vars(cls)
        from_score = ("ranks_by" in own and cls.shape is SlottedPolicy.shape
                      and cls.segments is ShapedPolicy.segments)
        if not from_score and not any(name in own for name in ("shape", "segments", "init")):
            return (f"{cls.__name__} inherits its shape from {cls.__mro__[1].__name__}; "
                    f"define shape() or segments() in {cls.__name__} to run it compiled")
        return state.segments


#: The parameters of :class:`SlottedPolicy`'s constructor, for the docstrings of the
#: subclasses that keep it.
_SLOTTED_PARAMETERS = """

Parameters
----------
slots : int
    ``{symbol}``, the slots per step (``network.{field}`` in a scenario file).
delta : float
    Trigger threshold (paper eq. 3).
name : str, optional
    Result name, ``"{name}"`` when omitted.
"""
_SLOT_SYMBOLS = {"slots_periodic": "K_per", "slots_predictive": "K_pred"}


class SlottedPolicy(ShapedPolicy):
    """A shaped policy with a slot count, a threshold and a name: the constructor that the
    built-in schedulers share.

    Parameters
    ----------
    slots : int
        ``K``, named ``slots_field`` (the network field the slots come from) in messages.
    delta : float
        Trigger threshold (paper eq. 3).
    name : str, optional
        Result name; the class's ``default_name`` when omitted.
    """

    #: The network field the slots come from (the policy's :attr:`~Policy.budget`).
    slots_field = "slots_periodic"
    default_name = "policy"

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "budget" not in cls.__dict__:
            cls.budget = (cls.slots_field,)
        # A subclass that keeps this constructor documents its parameters from it.
        if "__init__" not in cls.__dict__ and cls.__doc__ and "Parameters\n" not in cls.__doc__:
            cls.__doc__ = inspect.cleandoc(cls.__doc__) + _SLOTTED_PARAMETERS.format(
                symbol=_SLOT_SYMBOLS.get(cls.slots_field, "K"), field=cls.slots_field,
                name=cls.default_name)

    def shape(self, context: PolicyContext) -> CyclicTable | TopK:
        """A top-K of the class's :attr:`~Policy.ranks_by` score (a subclass that ranks
        nothing, or needs a lookup table, gives its own shape)."""
        if self.ranks_by is None:
            raise NotImplementedError(f"{type(self).__name__} gives no shape")
        return TopK(self.slots, self.ranks_by)

    def __init__(self, slots: int, delta: float, name: str | None = None) -> None:
        self.slots = check_slots(self.slots_field, slots)
        self.delta = check_real("delta", delta, minimum=0.0)
        self.name = self.default_name if name is None else name


def register_policy(kind: str) -> Callable[[Callable[..., Policy]], Callable[..., Policy]]:
    """Register a policy factory under ``kind`` for scenario files and :func:`make_policy`
    (:data:`commsched.registry.POLICIES`; another package registers through the
    ``commsched.policies`` entry-point group instead).

    Parameters
    ----------
    kind : str
        Value of ``kind`` in ``[[policy]]`` tables.

    Notes
    -----
    The factory is called with the keyword arguments ``slots_periodic``,
    ``slots_predictive`` and ``delta`` from the scenario, plus the options given in the
    ``[[policy]]`` table. Unknown options must raise :class:`ConfigError`. Where its return
    annotation names the policy's class, that class's :attr:`Policy.budget` says which
    slot counts the policy draws on before it is built.

    Examples
    --------
    >>> @register_policy("my-scheduler")          # doctest: +SKIP
    ... def _make(*, slots_periodic, slots_predictive, delta, **options):
    ...     return MyScheduler(slots_periodic, delta, **options)
    """
    return POLICIES.decorator(kind)


def policy_kinds() -> tuple[str, ...]:
    """Registered policy kinds: the paper's (round-robin, predictive, adaptive), the others
    in registration order, then those of installed packages' entry points."""
    return POLICIES.kinds()


def policy_options(kind: str) -> tuple[str, ...] | None:
    """The options a registered policy kind takes in its ``[[policy]]`` table (besides
    ``kind``), or None when its factory accepts any keyword.

    Parameters
    ----------
    kind : str
        A registered kind (:func:`policy_kinds`).
    """
    options = POLICIES.options(kind)
    return None if options is None else tuple(o for o in options if o != "changes")


def policy_budget(kind: str) -> tuple[str, ...]:
    """The ``[network]`` slot counts a policy of ``kind`` draws on (:attr:`Policy.budget`
    of the class its factory builds; ``("slots_periodic",)`` where that is not known).

    Parameters
    ----------
    kind : str
        A registered kind (:func:`policy_kinds`).
    """
    return tuple(POLICIES.fact(kind, "budget", ("slots_periodic",)))


def check_policy(policy: Policy, context: PolicyContext, *, steps: int = 50,
                 seed: int = 0) -> None:
    """Check that ``policy`` honours the contract; raise ``AssertionError`` if not.

    Checks shapes and dtype, the slot budget (of the messages that survive contention),
    the threshold, and determinism (two passes over the same squared errors give the same
    masks), on heavy-tailed random squared errors with ties and zeros.

    Parameters
    ----------
    policy : Policy
    context : PolicyContext
        Gives the number of runs and systems.
    steps : int
        Steps of random squared errors to feed.
    seed : int
        Seed of those squared errors.
    """
    rng = np.random.default_rng(seed)
    runs, systems = context.runs, context.plant.systems
    inputs = []
    for _ in range(steps):
        squared = rng.exponential(size=(runs, systems)) ** 2
        squared[rng.random((runs, systems)) < 0.1] = 0.0
        squared[:, : systems // 2] = np.round(squared[:, : systems // 2], 1)  # ties
        inputs.append(squared)
    masks = []
    for _ in range(2):
        state = policy.init(context)
        run_masks = []
        for step, squared in enumerate(inputs):
            mask, state = policy.transmit(step, squared.copy(), state)
            mask = np.asarray(mask)
            assert mask.shape == (runs, systems), (
                f"{policy.name}: mask shape {mask.shape}, expected {(runs, systems)}")
            assert mask.dtype == bool, f"{policy.name}: mask dtype {mask.dtype}, expected bool"
            # The budget holds for what uses the medium: the messages that survive
            # contention (all of them for a scheduler with slots).
            survivors = np.asarray(policy.contend(step, mask, state))
            assert not np.any(survivors & ~mask), (
                f"{policy.name}: contend() added messages at step {step}")
            assert survivors.sum(axis=1).max() <= policy.slots, (
                f"{policy.name}: {survivors.sum(axis=1).max()} messages on the medium at "
                f"step {step}, budget {policy.slots}")
            assert np.all(squared[mask] >= policy.delta), (
                f"{policy.name}: transmitted below the threshold delta={policy.delta}")
            run_masks.append(mask)
        masks.append(run_masks)
    for step, (first, second) in enumerate(zip(*masks)):
        assert np.array_equal(first, second), f"{policy.name}: not deterministic at step {step}"


def check_slots(field_name: str, slots: Any, systems: int | None = None) -> int:
    """Validate a slot count ``K >= 1`` (and ``K < N`` when ``systems`` is given).

    Parameters
    ----------
    field_name : str
        Dotted path named in error messages.
    slots : int
        The slot count.
    systems : int, optional
        ``N``, when known.
    """
    slots = check_int(field_name, slots, minimum=1)
    if systems is not None and slots >= systems:
        raise ConfigError(f"{field_name}: expected fewer slots than systems (K < N = "
                          f"{systems}), got {slots}")
    return slots
