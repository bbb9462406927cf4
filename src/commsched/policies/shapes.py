"""The scheduler shapes both engines implement, each with its numpy form.

A scheduler lowers itself (:meth:`commsched.Policy.lower`) to a sequence of
:class:`Segment` s, each a shape in force from a step on with its threshold. The numpy
engine runs a lowered policy through the shapes' methods below; the compiled engine
(:mod:`commsched._fast`) implements the same shapes in its kernels. A new scheduler of one
of these shapes therefore runs in both engines without touching either:

:class:`CyclicTable`
    a static periodic schedule: row ``k mod L`` of the table holds the slots of step
    ``k`` (global clock). Round-robin in both orders, and any offline schedule.
:class:`TopK`
    the ``K`` systems with the largest per-system score, ties to the lowest index; the
    score is the squared error (predictive triggering), the age (steps since the last
    delivered message), a value looked up from the age in a per-system table, or a random
    key that turns the top ``K`` into a draw without replacement with probabilities
    proportional to the squared errors (:func:`priority_keys`).
:class:`RandomAccess`
    contention without a scheduler: every triggered system transmits with a probability on
    one of ``K`` channels chosen uniformly; a channel that carries exactly one message
    delivers it, two or more collide and all are lost.

Ages follow the pipeline: ``a_i(0) = 0``; ``a_i(k+1) = 1`` if system ``i``'s message of
step ``k`` was delivered, else ``a_i(k) + 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..channels import channel_uniforms

__all__ = ["SCORES", "CyclicTable", "PerRun", "RandomAccess", "Segment", "TopK",
           "exponentials", "priority_keys", "top_k_mask"]

#: Scores a :class:`TopK` shape can rank by.
SCORES = ("squared_error", "age", "age_lookup", "random_priority")


def score_memory(score: str | None) -> int:
    """Bytes per run and system that the compiled engine keeps for a top-K of ``score``
    besides the errors: the score itself unless it is the squared error (float64), and
    the ages where it follows them (int64)."""
    if score is None or score == "squared_error":
        return 0
    return 16 if score in ("age", "age_lookup") else 8

# -ln(1 - u) in basic arithmetic only (+, -, *, / and an exact frexp), which numpy and the
# compiled kernels round identically; the libraries' own log may differ in the last bit.
# The polynomial is fdlibm's for ln on [sqrt(1/2), sqrt(2)) (error below one ulp).
LN2 = 0.6931471805599453
SQRT_HALF = 0.7071067811865476
LG = (6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01,
       2.222219843214978396e-01, 1.818357216161805012e-01, 1.531383769920937332e-01,
       1.479819860511658591e-01)


def exponentials(uniform: np.ndarray) -> np.ndarray:
    """``-ln(1 - u)``: standard exponential draws from uniforms ``u`` in [0, 1).

    Computed with the very operations of the compiled kernels (an exact ``frexp``, then
    fdlibm's polynomial for the logarithm of the mantissa), so both engines get the same
    bits; ``u`` must be a multiple of 2^-53 (as :func:`commsched.channels.channel_uniforms`
    gives), so that ``1 - u`` is exact. ``u = 0`` gives 0.

    Parameters
    ----------
    uniform : ndarray of float64

    Returns
    -------
    ndarray of float64, same shape, in [0, 53 ln 2].
    """
    mantissa, exponent = np.frexp(1.0 - np.asarray(uniform, dtype=np.float64))
    low = mantissa < SQRT_HALF
    mantissa = np.where(low, mantissa * 2.0, mantissa)
    exponent = np.where(low, exponent - 1, exponent)
    t = mantissa - 1.0
    s = t / (2.0 + t)
    z = s * s
    w = z * z
    # fdlibm's split into even and odd terms (two short chains instead of one long one).
    r = z * (LG[0] + w * (LG[2] + w * (LG[4] + w * LG[6]))) \
        + w * (LG[1] + w * (LG[3] + w * LG[5]))
    half = 0.5 * t * t
    log_mantissa = t - (half - s * (half + r))
    return (-exponent).astype(np.float64) * LN2 - log_mantissa


def priority_keys(squared_error: np.ndarray, step: int, key: np.uint64) -> np.ndarray:
    """Keys of a draw without replacement with probabilities proportional to the weights.

    ``key_i = w_i / E_i`` with ``w_i = ||e_i(k)||^2`` and ``E_i = -ln(1 - u_i)`` standard
    exponential, ``u_i`` the uniform of ``(k, r, i)`` in the SplitMix64 stream ``key``
    (:func:`commsched.channels.channel_uniforms`). The ``K`` largest keys are a sample of
    ``K`` systems drawn one after the other with probabilities proportional to the weights
    of those not yet drawn (Efraimidis and Spirakis, 2006: ``E_i / w_i`` are exponential
    clocks of rates ``w_i``, and the first to ring is ``i`` with probability
    ``w_i / sum w``). A zero weight has key 0: such systems are drawn only when fewer than
    ``K`` weights are positive, lowest index first.

    Parameters
    ----------
    squared_error : ndarray, shape (R, N)
    step : int
    key : numpy.uint64

    Returns
    -------
    ndarray, shape (R, N)
    """
    runs, systems = squared_error.shape
    run, system = np.indices((runs, systems)).reshape(2, -1)
    u = channel_uniforms(key, step, runs, systems, run, system).reshape(runs, systems)
    with np.errstate(divide="ignore", invalid="ignore"):
        keys = squared_error / exponentials(u)
    return np.where(squared_error == 0.0, 0.0, keys)


def top_k_mask(values: np.ndarray, k: int) -> np.ndarray:
    """Boolean mask of the ``k`` largest entries of each row, ties to the lowest index.

    NaN counts as the largest value (as in ``numpy.partition``).

    Parameters
    ----------
    values : ndarray, shape (R, N)
    k : int

    Returns
    -------
    ndarray of bool, shape (R, N), exactly ``min(k, N)`` True entries per row.
    """
    runs, systems = values.shape
    if k >= systems:
        return np.ones_like(values, dtype=bool)
    # The k-th largest value of each row; entries above it are in, ties at it are
    # filled in index order (a stable rule that argpartition alone does not give).
    kth = np.partition(values, systems - k, axis=1)[:, systems - k, None]
    above = values > kth
    tied = values == kth
    missing = k - above.sum(axis=1, keepdims=True)
    return above | (tied & (np.cumsum(tied, axis=1) <= missing))


@dataclass(frozen=True, eq=False)
class CyclicTable:
    """A static periodic schedule: the slot holders of step ``k`` are row ``k mod L``.

    Stored as runs of consecutive systems (compact for round-robin, whose rows are one or
    two runs): row ``j`` is the ranges ``row_start[j] .. row_start[j + 1] - 1``, range
    ``m`` the systems ``low[m] .. high[m] - 1``. Build it with :meth:`from_rows`,
    :meth:`blocks` or :meth:`circular`.

    Attributes
    ----------
    row_start : ndarray of int64, shape (L + 1,)
    low, high : ndarray of int64, shape (ranges,)
        Sorted, disjoint, non-adjacent ranges within each row.
    systems : int
        ``N``.
    """

    row_start: np.ndarray
    low: np.ndarray
    high: np.ndarray
    systems: int

    @classmethod
    def from_rows(cls, rows, systems: int) -> CyclicTable:
        """Build from ``L`` collections of slot holders (sorted and made unique here).

        Parameters
        ----------
        rows : iterable of iterables of int
        systems : int
        """
        row_start, low, high = [0], [], []
        for row in rows:
            row = np.unique(np.asarray(row, dtype=np.int64))
            if row.size:
                if row[0] < 0 or row[-1] >= systems:
                    raise ValueError(f"slot holders must lie in 0..{systems - 1}, got "
                                     f"{row.tolist()}")
                breaks = np.flatnonzero(np.diff(row) != 1) + 1
                starts = np.concatenate([[0], breaks]).astype(np.int64)
                stops = np.concatenate([breaks, [row.size]]).astype(np.int64)
                low.extend(row[starts].tolist())
                high.extend((row[stops - 1] + 1).tolist())
            row_start.append(len(low))
        if len(row_start) == 1:
            raise ValueError("a cyclic table needs at least one row")
        return cls(np.asarray(row_start, dtype=np.int64), np.asarray(low, dtype=np.int64),
                   np.asarray(high, dtype=np.int64), systems)

    @classmethod
    def blocks(cls, systems: int, slots: int) -> CyclicTable:
        """Round-robin in blocks: row ``b`` holds systems ``b K .. min(b K + K, N) - 1``,
        ``L = ceil(N / K)`` (the last block is partly empty when ``K`` does not divide
        ``N``)."""
        period = -(-systems // slots)
        low = np.arange(period, dtype=np.int64) * slots
        return cls(np.arange(period + 1, dtype=np.int64), low,
                   np.minimum(low + slots, systems), systems)

    @classmethod
    def circular(cls, systems: int, slots: int) -> CyclicTable:
        """Round-robin in circular order: row ``k`` holds systems ``(k K + j) mod N``,
        ``j = 0 .. K - 1``, every slot used; ``L = N / gcd(N, K)``."""
        if slots >= systems:
            return cls.blocks(systems, slots)
        cycle = systems // math.gcd(systems, slots)
        first = (np.arange(cycle, dtype=np.int64) * slots) % systems
        end = first + slots
        wraps = end > systems
        counts = 1 + wraps.astype(np.int64)
        row_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        low = np.empty(int(counts.sum()), dtype=np.int64)
        high = np.empty_like(low)
        # A wrapping row is two ranges, the one from 0 first (rows are sorted).
        head = row_start[:-1]
        low[head] = np.where(wraps, 0, first)
        high[head] = np.where(wraps, end - systems, end)
        tail = head[wraps] + 1
        low[tail] = first[wraps]
        high[tail] = systems
        return cls(row_start, low, high, systems)

    @property
    def cycle(self) -> int:
        """``L``, the number of rows."""
        return self.row_start.shape[0] - 1

    @property
    def slots(self) -> int:
        """The largest number of slot holders in one row."""
        rows = np.repeat(np.arange(self.cycle), np.diff(self.row_start))
        return int(np.bincount(rows, weights=self.high - self.low,
                               minlength=self.cycle).max())

    def row(self, step: int) -> np.ndarray:
        """The systems holding a slot at ``step``, ascending."""
        j = step % self.cycle
        parts = [np.arange(lo, hi) for lo, hi in zip(
            self.low[self.row_start[j]:self.row_start[j + 1]],
            self.high[self.row_start[j]:self.row_start[j + 1]], strict=True)]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)

    def holders(self, step: int) -> np.ndarray:
        """Boolean mask of shape (N,) of the systems holding a slot at ``step``."""
        mask = np.zeros(self.systems, dtype=bool)
        j = step % self.cycle
        for m in range(self.row_start[j], self.row_start[j + 1]):
            mask[self.low[m]:self.high[m]] = True
        return mask


@dataclass(frozen=True, eq=False)
class TopK:
    """The ``slots`` systems with the largest score, ties to the lowest index.

    Attributes
    ----------
    slots : int
        ``K``.
    score : {"squared_error", "age", "age_lookup", "random_priority"}
        What is ranked: ``||e_i(k)||^2``, the age ``a_i(k)``, ``lookup[i, min(a_i(k),
        H - 1)]``, or the random key of :func:`priority_keys` (a draw without replacement
        with probabilities proportional to ``||e_i(k)||^2``).
    lookup : ndarray, shape (1 or N, H), optional
        Non-negative scores by age (row 0 for every system when it has one row); only
        for ``"age_lookup"``.
    """

    slots: int
    score: Literal["squared_error", "age", "age_lookup", "random_priority"] = "squared_error"
    lookup: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.score not in SCORES:
            raise ValueError(f"score must be one of {SCORES}, got {self.score!r}")
        if (self.score == "age_lookup") != (self.lookup is not None):
            raise ValueError("a lookup table is given exactly for score='age_lookup'")
        if self.lookup is not None:
            lookup = np.ascontiguousarray(self.lookup, dtype=np.float64)
            if lookup.ndim != 2 or lookup.shape[1] < 1:
                raise ValueError("the lookup table must have shape (1 or N, H)")
            if np.any(lookup < 0) or not np.all(np.isfinite(lookup)):
                raise ValueError("lookup scores must be finite and non-negative")
            object.__setattr__(self, "lookup", lookup)

    def scores(self, squared_error: np.ndarray, age: np.ndarray, step: int = 0,
               keys: np.ndarray | None = None) -> np.ndarray:
        """The ranked values, shape (R, N), from the squared errors and the ages (and, for
        ``"random_priority"``, the step and the shapes' hash keys: ``keys[2]`` is its
        stream)."""
        if self.score == "squared_error":
            return squared_error
        if self.score == "random_priority":
            key = np.uint64(0) if keys is None else keys[2]
            return priority_keys(squared_error, step, key)
        if self.score == "age":
            return age.astype(np.float64)
        lookup = self.lookup
        column = np.minimum(age, lookup.shape[1] - 1)
        return lookup[0][column] if lookup.shape[0] == 1 else np.take_along_axis(
            lookup, column.T, axis=1).T

    def holders(self, squared_error: np.ndarray, age: np.ndarray, step: int = 0,
                keys: np.ndarray | None = None) -> np.ndarray:
        """Boolean mask of shape (R, N) of the slot holders (arguments as :meth:`scores`)."""
        return top_k_mask(self.scores(squared_error, age, step, keys), self.slots)


@dataclass(frozen=True, eq=False)
class RandomAccess:
    """Contention (slotted ALOHA): who transmits is decided by each sensor alone.

    Every system with ``||e_i(k)||^2 >= delta`` transmits with probability
    ``access_probability`` on one of ``channels`` channels chosen uniformly at random; a
    message is delivered only if it is alone on its channel (acknowledged, so the senders
    learn the outcome). The draws of ``(step, run, system)`` are hashes of the
    simulation's access keys, common to every policy.

    Attributes
    ----------
    channels : int
        ``K``, the channels per step.
    access_probability : float
        ``q``, in (0, 1].
    """

    channels: int
    access_probability: float = 1.0

    def __post_init__(self) -> None:
        if self.channels < 1:
            raise ValueError("a random-access shape needs at least one channel")
        if not 0.0 < self.access_probability <= 1.0:
            raise ValueError("access_probability must lie in (0, 1]")

    def attempts(self, step: int, squared_error: np.ndarray, delta: float,
                 keys: np.ndarray) -> np.ndarray:
        """Boolean mask (R, N) of the messages sent at ``step``."""
        runs, systems = squared_error.shape
        triggered = np.nonzero(squared_error >= delta)
        sent = np.zeros((runs, systems), dtype=bool)
        if triggered[0].size:
            u = channel_uniforms(keys[0], step, runs, systems, *triggered)
            sent[triggered] = u < self.access_probability
        return sent

    def survivors(self, step: int, sent: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """The sent messages that are alone on their channel, shape (R, N)."""
        runs, systems = sent.shape
        run, system = np.nonzero(sent)
        alone = np.zeros_like(sent)
        if run.size:
            u = channel_uniforms(keys[1], step, runs, systems, run, system)
            channel = np.minimum((u * self.channels).astype(np.int64), self.channels - 1)
            slot = run * self.channels + channel
            counts = np.bincount(slot, minlength=runs * self.channels)
            alone[run, system] = counts[slot] == 1
        return alone


Shape = CyclicTable | TopK | RandomAccess


@dataclass(frozen=True, eq=False)
class Segment:
    """A lowered policy from step ``start`` on: its shape and its threshold ``delta``."""

    start: int
    shape: Shape
    delta: float


@dataclass(frozen=True, eq=False)
class PerRun:
    """A policy lowered to a choice per run among candidates, each a sequence of segments.

    ``candidates[j]`` is candidate ``j``'s segments and ``choice`` (R,) the candidate each
    run follows at first. A policy that lowers to this implements ``runs_follow(state)``,
    the candidate of each run after a :meth:`~commsched.Policy.reidentified`; the compiled
    engine reads it between steps and moves those runs to the new candidate's plan row.
    The kernels switch a run between cyclic tables and top-K by the squared error (the
    step a shape prepares for the next does not depend on the row then).
    """

    candidates: tuple[tuple[Segment, ...], ...]
    choice: np.ndarray

    def switchable(self) -> str | None:
        """Why a run cannot switch between these candidates in the kernels, or None."""
        for j, segments in enumerate(self.candidates):
            for segment in segments:
                shape = segment.shape
                if not (isinstance(shape, CyclicTable) or (
                        isinstance(shape, TopK) and shape.score == "squared_error")):
                    return (f"candidate {j} lowers to a {type(shape).__name__}"
                            + (f" ranking by {shape.score}" if isinstance(shape, TopK)
                               else "") + "; the kernels switch runs between cyclic "
                            "tables and top-K by the squared error only")
        return None
