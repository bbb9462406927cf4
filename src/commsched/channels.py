"""Channels: the pipeline stage between the trigger and the reset (is a message delivered?).

A channel is immutable configuration. It *lowers* itself to one of the shapes the engines
know, and both engines derive their behaviour from that shape, so a channel is written once:

:class:`IndependentLoss`
    every transmitted message of system ``i`` is lost with probability ``loss[i]``;
:class:`MarkovLoss`
    per system and run a two-state medium (good, bad) that moves every step whether or not
    anyone transmits; a message sent in state ``s`` is lost with probability ``loss_s``.

The ideal channel lowers to ``None`` and draws no random numbers, so a simulation with it
gives the same bits as one without any channel.

Delivery is acknowledged: the sensor learns whether its message arrived, so sensor and
estimator keep the same prediction and the error resets only on delivery.

Randomness is common to all policies of a simulation: the uniform number of ``(step, run,
system)`` is a counter-based hash of the channel's key and that triple (the SplitMix64
output function applied to ``key + c * golden`` with ``c`` the triple's linear index). The
same message slot therefore sees the same outcome under every policy, whichever of them
transmits, and the engines need to draw numbers only for the messages actually sent.

Add a channel of a known shape by subclassing :class:`Channel` (implement :meth:`lower`)
and registering a factory with :func:`register_channel`; see ``docs/extending.md``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError, check_choice, check_real
from .registry import CHANNELS

__all__ = ["Bernoulli", "Channel", "ChannelContext", "GilbertElliott", "Ideal",
           "IndependentLoss", "MarkovLoss", "channel_kinds", "channel_uniforms",
           "make_channel", "register_channel"]

#: Offsets of the hash streams of one channel key (loss draws, medium moves, medium start).
LOSS_STREAM, MOVE_STREAM, START_STREAM = 0, 1, 2
GOLDEN = np.uint64(0x9E3779B97F4A7C15)
MIX1 = np.uint64(0xBF58476D1CE4E5B9)
MIX2 = np.uint64(0x94D049BB133111EB)


def channel_uniforms(key: np.uint64, step: int, runs: int, systems: int,
                     run: np.ndarray, system: np.ndarray) -> np.ndarray:
    """Uniform numbers in [0, 1) of the messages ``(step, run[j], system[j])``.

    ``u = (mix(key + c * golden) >> 11) / 2**53`` with ``c = ((step + 1) runs + run) N +
    system``, ``mix`` the SplitMix64 output function: element ``c`` of a SplitMix64 stream.
    The compiled engine computes the very same numbers.

    Parameters
    ----------
    key : numpy.uint64
        The stream's key.
    step : int
        Step ``k >= -1`` (-1 is the medium's start).
    runs, systems : int
        ``R`` and ``N`` of the simulation (they fix the linear index).
    run, system : ndarray of int
        Indices of the messages, same shape.
    """
    with np.errstate(over="ignore"):
        index = ((np.uint64(step + 1) * np.uint64(runs) + run.astype(np.uint64))
                 * np.uint64(systems) + system.astype(np.uint64))
        z = np.uint64(key) + index * GOLDEN
        z = (z ^ (z >> np.uint64(30))) * MIX1
        z = (z ^ (z >> np.uint64(27))) * MIX2
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


@dataclass(frozen=True)
class ChannelContext:
    """What a channel's numpy form knows before the first step.

    Attributes
    ----------
    runs, systems : int
        ``R`` and ``N``.
    keys : ndarray of uint64, shape (3,)
        Keys of the loss, medium-move and medium-start streams.
    """

    runs: int
    systems: int
    keys: np.ndarray


def _per_system(field: str, value: Any, *, maximum: float | None = 1.0) -> np.ndarray:
    """One probability or a list of them, as a float array of shape (1,) or (N,)."""
    if isinstance(value, (list, tuple, np.ndarray)):
        items = list(np.asarray(value, dtype=object).ravel()) if isinstance(
            value, np.ndarray) else list(value)
        if not items:
            raise ConfigError(f"{field}: expected a probability or a non-empty list of them, "
                              "got an empty list")
        values = [check_real(f"{field}[{i}]", v, minimum=0.0) for i, v in enumerate(items)]
    else:
        values = [check_real(field, value, minimum=0.0)]
    array = np.asarray(values, dtype=float)
    if maximum is not None and np.any(array > maximum):
        bad = float(array[np.argmax(array > maximum)])
        raise ConfigError(f"{field}: expected a probability in [0, {maximum}], got {bad}")
    return array


def _check_width(field: str, array: np.ndarray, systems: int) -> None:
    if array.shape[0] not in (1, systems):
        raise ConfigError(f"{field}: expected one value or a list of {systems} (one per "
                          f"system), got a list of {array.shape[0]}")


# -- shapes: what the engines implement ----------------------------------------------------

@dataclass(frozen=True, eq=False)
class IndependentLoss:
    """Each transmitted message of system ``i`` is lost with probability ``loss[i]``.

    Attributes
    ----------
    loss : ndarray, shape (1,) or (N,)
    """

    loss: np.ndarray

    def init(self, context: ChannelContext) -> None:
        """No state."""
        return None

    def deliver(self, step: int, transmit: np.ndarray, state: Any,
                context: ChannelContext) -> tuple[np.ndarray, Any]:
        """Delivered messages of one step; ``transmit`` has shape (P, R, N)."""
        sent = np.nonzero(transmit.any(axis=0))             # (run, system) of any policy
        lost = np.zeros(transmit.shape[1:], dtype=bool)
        if sent[0].size:
            u = channel_uniforms(context.keys[LOSS_STREAM], step, context.runs,
                                 context.systems, sent[0], sent[1])
            probability = self.loss[sent[1]] if self.loss.shape[0] > 1 else self.loss[0]
            lost[sent] = u < probability
        return transmit & ~lost, state


@dataclass(frozen=True, eq=False)
class MarkovLoss:
    """A two-state (good/bad) medium per system and run, started from its stationary law.

    At step ``k`` a message is lost with probability ``loss_good`` or ``loss_bad`` by the
    medium's state at ``k``; then the medium moves (good -> bad with ``good_to_bad``,
    bad -> good with ``bad_to_good``), whether or not anyone transmitted.

    Attributes
    ----------
    good_to_bad, bad_to_good, loss_good, loss_bad : ndarray, shape (1,) or (N,)
    """

    good_to_bad: np.ndarray
    bad_to_good: np.ndarray
    loss_good: np.ndarray
    loss_bad: np.ndarray

    @property
    def stationary_bad(self) -> np.ndarray:
        """Stationary probability of the bad state, per system (shape (1,) or (N,))."""
        total = self.good_to_bad + self.bad_to_good
        return np.divide(self.good_to_bad, total, out=np.zeros(np.broadcast(
            self.good_to_bad, total).shape), where=total > 0)

    def table(self, systems: int) -> np.ndarray:
        """The parameters as one array of shape (5, S): the four fields and the
        stationary probability of the bad state; ``S`` is 1 when all systems are alike."""
        fields = [self.good_to_bad, self.bad_to_good, self.loss_good, self.loss_bad,
                  self.stationary_bad]
        width = max(f.shape[0] for f in fields)
        return np.stack([np.broadcast_to(f, (width,)) for f in fields]).astype(np.float64)

    def _pick(self, values: np.ndarray, system: np.ndarray) -> np.ndarray:
        return values[system] if values.shape[0] > 1 else values[0]

    def init(self, context: ChannelContext) -> np.ndarray:
        """The medium at step 0, bad (True) or good, shape (R, N)."""
        runs, systems = np.indices((context.runs, context.systems)).reshape(2, -1)
        u = channel_uniforms(context.keys[START_STREAM], -1, context.runs, context.systems,
                             runs, systems)
        bad = u < self._pick(self.stationary_bad, systems)
        return bad.reshape(context.runs, context.systems)

    def deliver(self, step: int, transmit: np.ndarray, state: np.ndarray,
                context: ChannelContext) -> tuple[np.ndarray, np.ndarray]:
        """Delivered messages of one step, and the medium of the next step."""
        sent = np.nonzero(transmit.any(axis=0))
        lost = np.zeros(transmit.shape[1:], dtype=bool)
        if sent[0].size:
            u = channel_uniforms(context.keys[LOSS_STREAM], step, context.runs,
                                 context.systems, sent[0], sent[1])
            probability = np.where(state[sent], self._pick(self.loss_bad, sent[1]),
                                   self._pick(self.loss_good, sent[1]))
            lost[sent] = u < probability
        runs, systems = np.indices(state.shape).reshape(2, -1)
        u = channel_uniforms(context.keys[MOVE_STREAM], step, context.runs, context.systems,
                             runs, systems).reshape(state.shape)
        columns = np.arange(context.systems)
        move = np.where(state, u < self._pick(self.bad_to_good, columns),
                        u < self._pick(self.good_to_bad, columns))
        return transmit & ~lost, state ^ move


Shape = IndependentLoss | MarkovLoss


# -- channels ------------------------------------------------------------------------------

class Channel(ABC):
    """Base class of channels: immutable configuration that lowers to a :data:`Shape`.

    Subclasses implement :meth:`lower`; both engines then follow the shape. ``kind`` is the
    name in scenario files and summaries.
    """

    kind: str = "channel"

    @abstractmethod
    def lower(self, systems: int) -> Shape | None:
        """The channel as a shape for a fleet of ``systems``, or None for the ideal one.

        Parameters
        ----------
        systems : int
            ``N``; per-system values must have length 1 or ``N``.
        """

    def describe(self) -> dict[str, Any]:
        """The channel's fields, JSON-ready (for summaries)."""
        return {"kind": self.kind}

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in self.describe().items() if k != "kind")
        return f"{type(self).__name__}({fields})"


class Ideal(Channel):
    """Every transmitted message is delivered; no random numbers are drawn."""

    kind = "ideal"

    def lower(self, systems: int) -> None:
        return None


class Bernoulli(Channel):
    """Each transmitted message is lost independently with probability ``loss``.

    Parameters
    ----------
    loss : float or sequence of float
        One probability for all systems or one per system.
    """

    kind = "bernoulli"

    def __init__(self, loss: float | Sequence[float]) -> None:
        self.loss = _per_system("channel.loss", loss)

    def lower(self, systems: int) -> IndependentLoss:
        _check_width("channel.loss", self.loss, systems)
        return IndependentLoss(self.loss)

    def describe(self) -> dict[str, Any]:
        loss = self.loss.tolist()
        return {"kind": self.kind, "loss": loss[0] if len(loss) == 1 else loss}


class GilbertElliott(Channel):
    """Bursty loss: a good and a bad state per system and run (Gilbert-Elliott model).

    Parameters
    ----------
    good_to_bad, bad_to_good : float or sequence of float
        Probabilities per step of leaving the good and the bad state.
    loss_good, loss_bad : float or sequence of float
        Loss probabilities in each state (defaults 0 and 1).

    Notes
    -----
    The stationary loss rate is ``pi_good loss_good + pi_bad loss_bad`` with
    ``pi_bad = good_to_bad / (good_to_bad + bad_to_good)``; with the default losses a
    burst of losses of a system that transmits every step lasts ``1 / bad_to_good`` steps
    on average.
    """

    kind = "gilbert-elliott"

    def __init__(self, good_to_bad: float | Sequence[float],
                 bad_to_good: float | Sequence[float],
                 loss_good: float | Sequence[float] = 0.0,
                 loss_bad: float | Sequence[float] = 1.0) -> None:
        self.good_to_bad = _per_system("channel.good_to_bad", good_to_bad)
        self.bad_to_good = _per_system("channel.bad_to_good", bad_to_good)
        self.loss_good = _per_system("channel.loss_good", loss_good)
        self.loss_bad = _per_system("channel.loss_bad", loss_bad)

    def lower(self, systems: int) -> MarkovLoss:
        for name in ("good_to_bad", "bad_to_good", "loss_good", "loss_bad"):
            _check_width(f"channel.{name}", getattr(self, name), systems)
        return MarkovLoss(self.good_to_bad, self.bad_to_good, self.loss_good, self.loss_bad)

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind}
        for name in ("good_to_bad", "bad_to_good", "loss_good", "loss_bad"):
            values = getattr(self, name).tolist()
            out[name] = values[0] if len(values) == 1 else values
        return out


# -- registry ------------------------------------------------------------------------------

def register_channel(kind: str, options: Sequence[str] | None = None
                     ) -> Callable[[Callable[..., Channel]], Callable[..., Channel]]:
    """Register a channel factory under ``kind`` for ``[channel]`` tables
    (:data:`commsched.registry.CHANNELS`; another package registers through the
    ``commsched.channels`` entry-point group instead).

    The factory's keyword arguments are the channel's options; any other is refused with
    the list of these.

    Parameters
    ----------
    kind : str
        Value of ``channel.kind``.
    options : sequence of str, optional
        The options, if spelled out: they must be the factory's keyword arguments.
    """
    def decorate(factory: Callable[..., Channel]) -> Callable[..., Channel]:
        CHANNELS.register(kind, factory)
        if options is not None and tuple(options) != CHANNELS.options(kind):
            raise TypeError(f"register_channel({kind!r}): options {tuple(options)} are not "
                            f"the factory's keyword arguments {CHANNELS.options(kind)}")
        return factory
    return decorate


def channel_kinds() -> tuple[str, ...]:
    """Registered channel kinds, in registration order (then those of installed packages'
    entry points)."""
    return CHANNELS.kinds()


def channel_options(kind: str) -> tuple[str, ...]:
    """The options of a registered channel kind (its factory's keyword arguments)."""
    return CHANNELS.options(kind) or ()


def make_channel(kind: str = "ideal", *, field_name: str = "channel",
                 **options: Any) -> Channel:
    """Build a registered channel from its ``[channel]`` table.

    Parameters
    ----------
    kind : str
        A registered kind (:func:`channel_kinds`).
    field_name : str
        Dotted path named in error messages.
    **options
        The channel's fields.

    Raises
    ------
    ConfigError
        For an unknown kind, an unknown option (the message lists the valid ones) or an
        invalid value.
    """
    check_choice(f"{field_name}.kind", kind, channel_kinds())
    factory, allowed = CHANNELS.factory(kind), channel_options(kind)
    for key in options:
        if key not in allowed:
            listed = ", ".join(allowed) if allowed else "none"
            raise ConfigError(f"{field_name}.{key}: unknown option of a {kind!r} channel; "
                              f"expected one of: kind, {listed}")
    try:
        return factory(**options)
    except ConfigError as exc:
        message = str(exc)
        if message.startswith("channel.") and field_name != "channel":
            message = field_name + message[len("channel"):]
            raise ConfigError(message) from None
        raise
    except TypeError as exc:   # a required option is missing
        raise ConfigError(f"{field_name}: invalid options for a {kind!r} channel ({exc}); "
                          f"expected: {', '.join(allowed)}") from None


@register_channel("ideal")
def _make_ideal() -> Ideal:
    return Ideal()


@register_channel("bernoulli")
def _make_bernoulli(loss: Any = None) -> Bernoulli:
    if loss is None:
        raise ConfigError("channel.loss: required field is missing (a probability or a list "
                          "of N)")
    return Bernoulli(loss)


@register_channel("gilbert-elliott")
def _make_gilbert_elliott(good_to_bad: Any = None, bad_to_good: Any = None,
                          loss_good: Any = 0.0, loss_bad: Any = 1.0) -> GilbertElliott:
    for name, value in (("good_to_bad", good_to_bad), ("bad_to_good", bad_to_good)):
        if value is None:
            raise ConfigError(f"channel.{name}: required field is missing (a probability "
                              "per step or a list of N)")
    return GilbertElliott(good_to_bad, bad_to_good, loss_good, loss_bad)


def channel_timeline(channel: Channel | Sequence[tuple[int, Channel]] | None
                     ) -> tuple[tuple[int, Channel], ...]:
    """Normalise ``simulate``'s ``channel`` argument to ``((0, c0), (s1, c1), ...)``.

    Parameters
    ----------
    channel : Channel, sequence of (step, Channel), or None
        None is the ideal channel; a sequence gives the channel in force from each step.
    """
    if channel is None:
        return ((0, Ideal()),)
    if isinstance(channel, Channel):
        return ((0, channel),)
    items = list(channel)
    if not items or not all(isinstance(item, tuple) and len(item) == 2
                            and isinstance(item[1], Channel) for item in items):
        raise ConfigError("channel: expected a Channel or a list of (step, Channel) pairs, "
                          f"got {channel!r}")
    steps = [int(step) for step, _ in items]
    if steps[0] != 0 or any(b <= a for a, b in zip(steps, steps[1:])):
        raise ConfigError(f"channel: expected (step, Channel) pairs with increasing steps "
                          f"starting at 0, got steps {steps}")
    return tuple((int(step), ch) for step, ch in items)
