"""The step pipeline's stages for one system, as the kernels inline them (numba).

Each repeats its numpy form (:mod:`commsched.engine`, :mod:`commsched.channels`,
:mod:`commsched.policies.shapes`) operation for operation: sums left to right, no fused
multiply-add (numba's default without ``fastmath``), so that both engines give the same
bits. The kernels compose them (:mod:`commsched._fast.pipeline`), each only where the
configuration of a run needs it.

Hot loops index whole arrays (``error[p, r, i, j]``) and never take views of one element
(``error[p, r, i]``): each view costs an atomic reference count that numba does not always
remove, and that alone made the loops several times slower.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .codes import (
    CHANNEL_IDEAL,
    CHANNEL_INDEPENDENT,
    CYCLIC,
    EVERYONE,
    PLAN_INDEX,
    PLAN_SCORE,
    PLAN_SHAPE,
    RANGES,
    SCORE_AGE,
    SCORE_LOOKUP,
    SCORE_RANDOM,
    THRESHOLD,
    WINDOW,
)
from .rng import channel_uniform

# -- the plant's residual ------------------------------------------------------------------


@njit(inline="always")
def matrix4(A, a):
    """The entries of ``A[a]`` (4 x 4), row by row, as a tuple that lives in registers
    (the error's update and the detectors' use it)."""
    return (A[a, 0, 0], A[a, 0, 1], A[a, 0, 2], A[a, 0, 3],
            A[a, 1, 0], A[a, 1, 1], A[a, 1, 2], A[a, 1, 3],
            A[a, 2, 0], A[a, 2, 1], A[a, 2, 2], A[a, 2, 3],
            A[a, 3, 0], A[a, 3, 1], A[a, 3, 2], A[a, 3, 3])


@njit(inline="always")
def copy_residuals(given, source, k, run, lo, hi, buffer):
    """Residuals drawn by numpy (``given[source, k, run]``) into ``buffer``."""
    n = buffer.shape[0]
    for i in range(lo, hi):
        for j in range(n):
            buffer[j, i - lo] = given[source, k, run, i, j]


# -- reset and propagate -------------------------------------------------------------------

# The state dimension of the paper's systems (and of a cart-pole) is 4: a path with the
# matrix and the vectors in registers, about twice as fast as the sweep's loops over any n,
# and the very same operations in the same order.

@njit(inline="always")
def propagate4(M, e0, e1, e2, e3, b0, b1, b2, b3, delivered, reset_zero, blend):
    """The reset and propagation of one system for ``n = 4`` on values in registers (the
    sweep writes out the loops of any ``n``): the error ``e``, the residual
    ``b``, ``A`` as :func:`matrix4`'s ``M``; returns the new error. ``blend`` computes the
    prediction for every system and selects (no branch): for deliveries scattered at
    random, such as a top-K's.

    Scalars in and out, no arrays: an array handed to an inlined function inside a loop
    costs an atomic reference count per call where the function branches (numba's pruning
    of reference counts does not see through it), which made the loop twice as slow and
    kept a second thread from helping (both threads counting on one cache line)."""
    if blend:
        y0 = M[0] * e0 + M[1] * e1 + M[2] * e2 + M[3] * e3 + b0
        y1 = M[4] * e0 + M[5] * e1 + M[6] * e2 + M[7] * e3 + b1
        y2 = M[8] * e0 + M[9] * e1 + M[10] * e2 + M[11] * e3 + b2
        y3 = M[12] * e0 + M[13] * e1 + M[14] * e2 + M[15] * e3 + b3
        if reset_zero:
            b0 = b1 = b2 = b3 = 0.0
        return (b0 if delivered else y0, b1 if delivered else y1,
                b2 if delivered else y2, b3 if delivered else y3)
    if delivered:
        if reset_zero:
            return 0.0, 0.0, 0.0, 0.0
        return b0, b1, b2, b3
    return (M[0] * e0 + M[1] * e1 + M[2] * e2 + M[3] * e3 + b0,
            M[4] * e0 + M[5] * e1 + M[6] * e2 + M[7] * e3 + b1,
            M[8] * e0 + M[9] * e1 + M[10] * e2 + M[11] * e3 + b2,
            M[12] * e0 + M[13] * e1 + M[14] * e2 + M[15] * e3 + b3)


# -- the scheduler -------------------------------------------------------------------------

@njit(inline="always")
def cyclic_decision(k, index, lo, schedule):
    """``(mode, low, high, cursor)`` of cyclic table ``index`` at step ``k`` for systems
    from ``lo`` on: one range is a window, several are walked from the first that reaches
    ``lo``."""
    tables, row_start = schedule.tables, schedule.row_start
    range_low, range_high = schedule.range_low, schedule.range_high
    table_row = tables[index, 0] + k % tables[index, 1]
    row_first, row_stop = row_start[table_row], row_start[table_row + 1]
    if row_stop - row_first == 1:
        return WINDOW, range_low[row_first], range_high[row_first], 0
    if row_stop == row_first:
        return WINDOW, 0, 0, 0
    walk = row_first
    while walk < row_stop and range_high[walk] <= lo:
        walk += 1
    return RANGES, 0, row_stop, walk


@njit(inline="always")
def holds_slot(mode, i, low, high, v, threshold, quota, cursor, top_k):
    """Whether system ``i`` holds a slot under a window, a threshold or everyone (a row of
    several ranges: walked in the sweep); returns ``(slot, cursor)``, ``cursor`` counting
    the ties taken so far. ``top_k``: whether the configuration has top-K shapes."""
    if mode == WINDOW:
        return low <= i < high, cursor
    if top_k and mode == THRESHOLD:
        # Without branches: with many ties at the threshold (ages) they mispredict.
        tie = (v == threshold) & (cursor < quota)
        return (v > threshold) | tie, cursor + tie
    return mode == EVERYONE, cursor


@njit
def remember_score(p, r, i, a, score, next_score, next_index, lookup):
    """The score the next step ranks by, of a system of age ``a`` after the step's
    delivery, where that score follows the age (``SCORE_AGE`` or ``SCORE_LOOKUP``)."""
    if next_score == SCORE_AGE:
        score[p, r, i] = float(a)
    elif next_score == SCORE_LOOKUP:
        score[p, r, i] = lookup[next_index, i if lookup.shape[1] > 1 else 0,
                                min(a, lookup.shape[2] - 1)]


@njit(inline="always")
def priority_key(w, e):
    """The random-priority key ``w / E`` of a squared error ``w`` and its exponential draw
    ``E``, 0 for ``w = 0`` (as :func:`commsched.policies.shapes.priority_keys`)."""
    if w == 0.0:
        return 0.0
    if e == 0.0:
        return w * np.inf          # w / 0 in IEEE arithmetic (numba would raise)
    return w / e


@njit(inline="always")
def keys_next(plan, rows, r, following):
    """Whether a policy ranks step ``following`` of run ``r`` by random-priority keys."""
    for p in range(rows.shape[0]):
        if plan[rows[p, r], following, PLAN_SCORE] == SCORE_RANDOM:
            return True
    return False


@njit(inline="always")
def next_ranking(plan, row, following):
    """``(score, index)`` that plan row ``row`` ranks by at step ``following``."""
    return plan[row, following, PLAN_SCORE], plan[row, following, PLAN_INDEX]


@njit(inline="always")
def is_cyclic(plan, row, k):
    """Whether plan row ``row`` is a cyclic table at step ``k``."""
    return plan[row, k, PLAN_SHAPE] == CYCLIC


# -- contention and the channel ------------------------------------------------------------

@njit
def access(k, r, i, runs, systems, keys, access_q, channels):
    """Random access for a triggered system: whether it sends, and on which channel."""
    # Every uniform is below 1: with q = 1 the draw need not be made.
    if access_q < 1.0 and not (channel_uniform(keys[0], k, r, i, runs, systems) < access_q):
        return False, 0
    u = channel_uniform(keys[1], k, r, i, runs, systems)
    return True, min(np.int64(u * channels), channels - 1)


@njit(inline="always")
def contend(p, r, lo, hi, k, squared, delta, access_q, channels, keys, counts):
    """Count the messages of systems ``lo .. hi - 1`` per channel (random access) into
    ``counts`` (not cleared here), saturating at 2."""
    runs, systems = squared.shape[1], squared.shape[2]
    for i in range(lo, hi):
        if squared[p, r, i] >= delta:
            sends, where = access(k, r, i, runs, systems, keys, access_q, channels)
            if sends:
                # One message or a collision is all that matters (and fits a byte).
                counts[where] = min(counts[where] + 1, 2)


@njit
def delivered_by(transmit, channel, k, r, i, runs, systems, independent, markov):
    """The channel stage for one message: whether it arrives. ``independent`` and
    ``markov``: whether the configuration has those channels."""
    if not transmit or channel.kind == CHANNEL_IDEAL:
        return transmit
    params = channel.params
    column = i if params.shape[1] > 1 else 0
    u = channel_uniform(channel.keys[0], k, r, i, runs, systems)
    if independent and channel.kind == CHANNEL_INDEPENDENT:
        return not (u < params[0, column])
    if markov:
        if channel.medium[r, i] != 0:
            return not (u < params[3, column])
        return not (u < params[2, column])
    return transmit


@njit
def move_medium(k, r, lo, hi, channel, runs, systems):
    """The Markov medium of systems ``lo .. hi - 1`` of run ``r`` moves on to step k + 1."""
    params, medium, keys = channel.params, channel.medium, channel.keys
    for i in range(lo, hi):
        column = i if params.shape[1] > 1 else 0
        u = channel_uniform(keys[1], k, r, i, runs, systems)
        if medium[r, i] != 0:
            if u < params[1, column]:
                medium[r, i] = 0
        elif u < params[0, column]:
            medium[r, i] = 1


@njit
def add_counts(total, channel_counts, p, r, channels):
    """``total[c]``: the blocks' counts of channel ``c`` of ``(p, r)``, saturating at 2."""
    for c in range(channels):
        total[c] = channel_counts[0, p, r, c]
    for b in range(1, channel_counts.shape[0]):
        for c in range(channels):
            total[c] = min(total[c] + channel_counts[b, p, r, c], np.uint8(2))
