"""The policy contract, the policy registry and the conformance check.

A policy decides, at every step ``k``, which systems transmit. Its contract, like
Gymnasium's ``step``, is small and exact:

``state = policy.init(context)``
    called once before the first step;
``transmit, state = policy.transmit(step, squared_error, state)``
    ``squared_error`` has shape (R, N) (runs, systems) and holds ``||e_i(k)||^2``;
    ``transmit`` is a boolean array of the same shape with at most ``policy.slots`` True
    entries per row, and only where ``squared_error >= policy.delta`` (paper eq. 4).

The state is explicit, so a policy object is immutable configuration and one object can
serve several simulations.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ConfigError, check_choice
from ..systems.base import Plant

__all__ = ["Policy", "PolicyContext", "check_policy", "make_policy", "policy_kinds",
           "register_policy"]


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
    """

    plant: Plant
    runs: int
    steps: int
    seed: np.random.SeedSequence = field(default_factory=lambda: np.random.SeedSequence(0))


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
        ``||e_i(k)||^2 >= delta`` (paper eq. 4).
    """

    name: str
    slots: int
    delta: float

    def init(self, context: PolicyContext) -> Any:
        """Return the initial state (``None`` for stateless policies)."""
        return None

    @abstractmethod
    def transmit(self, step: int, squared_error: np.ndarray,
                 state: Any) -> tuple[np.ndarray, Any]:
        """Return the transmit mask, shape (R, N), and the next state."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, slots={self.slots}, delta={self.delta})"


_REGISTRY: dict[str, Callable[..., Policy]] = {}


def register_policy(kind: str) -> Callable[[Callable[..., Policy]], Callable[..., Policy]]:
    """Register a policy factory under ``kind`` for scenario files and :func:`make_policy`.

    Parameters
    ----------
    kind : str
        Value of ``kind`` in ``[[policy]]`` tables.

    Notes
    -----
    The factory is called with the keyword arguments ``slots_periodic``,
    ``slots_predictive`` and ``delta`` from the scenario, plus the options given in the
    ``[[policy]]`` table. Unknown options must raise :class:`ConfigError`.

    Examples
    --------
    >>> @register_policy("my-scheduler")          # doctest: +SKIP
    ... def _make(*, slots_periodic, slots_predictive, delta, **options):
    ...     return MyScheduler(slots_periodic, delta, **options)
    """
    def decorate(factory: Callable[..., Policy]) -> Callable[..., Policy]:
        _REGISTRY[kind] = factory
        return factory
    return decorate


def policy_kinds() -> tuple[str, ...]:
    """Registered policy kinds, in registration order."""
    return tuple(_REGISTRY)


def make_policy(kind: str, *, slots_periodic: int, slots_predictive: int, delta: float,
                field_name: str = "policy.kind", **options: Any) -> Policy:
    """Build a registered policy from scenario values and its own options.

    Parameters
    ----------
    kind : str
        A registered kind (:func:`policy_kinds`).
    slots_periodic, slots_predictive : int
        The network's ``K_per`` and ``K_pred``.
    delta : float
        Trigger threshold.
    field_name : str
        Dotted path named in error messages.
    **options
        The policy's own options from its ``[[policy]]`` table.
    """
    check_choice(field_name, kind, policy_kinds())
    try:
        return _REGISTRY[kind](slots_periodic=slots_periodic,
                               slots_predictive=slots_predictive, delta=delta, **options)
    except TypeError as exc:  # an option the factory does not take
        raise ConfigError(f"{field_name.rsplit('.', 1)[0]}: invalid options for a "
                          f"{kind!r} policy ({exc})") from None


def check_policy(policy: Policy, context: PolicyContext, *, steps: int = 50,
                 seed: int = 0) -> None:
    """Check that ``policy`` honours the contract; raise ``AssertionError`` if not.

    Checks shapes and dtype, the slot budget, the threshold, and determinism (two
    passes over the same squared errors give the same masks), on heavy-tailed random
    squared errors with ties and zeros.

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
            assert mask.sum(axis=1).max() <= policy.slots, (
                f"{policy.name}: {mask.sum(axis=1).max()} transmissions at step {step}, "
                f"budget {policy.slots}")
            assert np.all(squared[mask] >= policy.delta), (
                f"{policy.name}: transmitted below the threshold delta={policy.delta}")
            run_masks.append(mask)
        masks.append(run_masks)
    for step, (first, second) in enumerate(zip(*masks)):
        assert np.array_equal(first, second), f"{policy.name}: not deterministic at step {step}"


def check_slots(field_name: str, slots: Any, systems: int | None = None) -> int:
    """Validate a slot count ``K >= 1`` (and ``K < N`` when ``systems`` is given)."""
    from ..errors import check_int
    slots = check_int(field_name, slots, minimum=1)
    if systems is not None and slots >= systems:
        raise ConfigError(f"{field_name}: expected fewer slots than systems (K < N = "
                          f"{systems}), got {slots}")
    return slots
