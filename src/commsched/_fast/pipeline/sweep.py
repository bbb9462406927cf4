"""The step pipeline of one policy over a range of systems: the pass both drivers run.

For every system: record the cost ``||e_i(k)||^2``, the scheduler's slot, the trigger, the
channel (contention, then loss), then reset and propagate

.. math:: e_i(k+1) = A_i\\,(1 - d_i(k))\\,e_i(k) + v_i(k)

with ``d_i(k)`` the delivered messages (or the zero reset), and with the new squared error
in hand what step ``k + 1`` needs (:func:`look_ahead`). Each stage is present only where
the configuration (:mod:`.flags`) has it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from commsched._fast.codes import CHANNEL_MARKOV, CONTEND, SCORE_RANDOM, SCORE_SQUARED, THRESHOLD
from commsched._fast.detection import (
    apply_correction,
    consume_announcement,
    detect_range,
    detect_range4,
    estimator_correction,
)
from commsched._fast.selection import FUSED_FIELDS, SPARE_SLOTS, WINDOW_BUCKETS, window_bucket
from commsched._fast.stages import (
    access,
    advance,
    advance4,
    delivered_by,
    holds_slot,
    matrix4,
    move_medium,
    priority_key,
    remember,
)

from .flags import (
    AGES,
    DETECTING,
    INDEPENDENT_LOSS,
    LOSSY,
    MARKOV_LOSS,
    RANDOM_ACCESS,
    RANDOM_PRIORITY,
    RANGES,
    SCORED,
    STATE_DIM_4,
    TOP_K,
)


@njit(inline="always")
def look_ahead(p, r, i, k, s, ahead, keys, squared, score, fused, candidates, next_counts,
               choice, lo, nan, above, inside, blocks):
    """What step ``k + 1`` needs of system ``i``, done while its new squared error ``s`` is
    in hand: its random-priority key; on a large fleet (``blocks``) its place relative to
    the look-ahead window of the top-K selection (NaN, above the window, or inside it:
    counted in its sub-bucket and kept as a candidate), and its random-access message,
    counted on its channel (saturating at 2: one message or a collision), with its channel
    (-1: none) in ``choice``."""
    if RANDOM_PRIORITY and ahead.score == SCORE_RANDOM:
        score[p, r, i] = priority_key(s, ahead.exponential[i - lo])
    if blocks and TOP_K and ahead.fuse:
        v = s if ahead.score == SCORE_SQUARED else score[p, r, i]
        nan += v != v
        above += v > ahead.high
        if ahead.dense:
            within = (v >= ahead.low) & (v <= ahead.high)
            place = min(np.int64((v - ahead.low) * ahead.scale if within else 0.0),
                        WINDOW_BUCKETS - 1)
            fused[ahead.block, p, r,
                  FUSED_FIELDS + (place if within
                                  else WINDOW_BUCKETS + (i & (SPARE_SLOTS - 1)))] += 1
            candidates[p, r, lo + inside] = v       # kept only if inside moves on
            inside += within
        elif v >= ahead.low and v <= ahead.high:
            fused[ahead.block, p, r,
                  FUSED_FIELDS + window_bucket(v, ahead.low, ahead.scale)] += 1
            candidates[p, r, lo + inside] = v
            inside += 1
    if blocks and RANDOM_ACCESS and ahead.count_access:
        where = -1
        if s >= ahead.delta:
            sends, picked = access(k + 1, r, i, squared.shape[1], squared.shape[2], keys,
                                   ahead.access_probability, ahead.channels)
            if sends:
                where = picked
                next_counts[picked] = min(next_counts[picked] + 1, 2)
        choice[p, r, i] = where
    return nan, above, inside


@njit(inline="always")
def sweep(p, r, lo, hi, k, A, buffer, state, decision, ahead, schedule, channel, memory,
          accumulators, g, options, x, counts, fused, candidates, next_counts, choice,
          detection, estimation, correction, blocks):
    """The pipeline of policy ``p`` on systems ``lo .. hi - 1`` of run ``r`` at step ``k``.

    ``decision`` (:class:`commsched._fast.records.Decision`) is what the policy's shape
    decided for the step, ``ahead`` (:class:`commsched._fast.records.Ahead`) what step
    ``k + 1`` ranks and counts; ``A`` (1 or N, n, n) is the phase's model, ``buffer``
    (n, hi - lo) the residuals, ``g`` the group whose accumulators it adds to. ``counts``
    are the random-access messages per channel of the step; ``fused``, ``candidates``,
    ``next_counts`` and ``choice`` what a large fleet's pass (``blocks``) counts for the
    next step (:func:`look_ahead`). Returns the sum of the recorded costs (left to right),
    the transmissions, the deliveries, the collisions, and the look-ahead counts (NaN,
    above the window, inside it).
    """
    error, squared = state.error, state.squared
    runs, systems = squared.shape[1], squared.shape[2]
    phase_system, system_sum = accumulators.phase_system, accumulators.system_sum
    phase, per_system, reset_zero = options.phase, options.per_system, options.zero_reset
    age, score = memory.age, memory.score
    keys, lookup = schedule.keys, schedule.lookup
    range_low, range_high = schedule.range_low, schedule.range_high
    mode, low, high, cursor = decision.mode, decision.low, decision.high, decision.cursor
    threshold, quota, delta = decision.threshold, decision.quota, decision.delta
    ranking = decision.ranking
    if DETECTING:
        pending = detection.pending
        est_model, est_flag = estimation.model, estimation.flag
        est_pool, est_A0, est_states = estimation.pool_A, estimation.A0, estimation.sensor
    shared = A.shape[0] == 1
    total = 0.0
    sent = 0
    got = 0
    hit = 0
    nan = 0
    above = 0
    inside = 0
    if STATE_DIM_4:
        M = matrix4(A, 0)
        blend = mode == THRESHOLD
    for i in range(lo, hi):
        # 1. The cost of step k.
        s = squared[p, r, i]
        phase_system[g, p, phase, i] += s
        if per_system:
            system_sum[g, p, k, i] += s
        # 2-4. Scheduler, trigger, channel.
        collided = False
        if RANDOM_ACCESS and mode == CONTEND:
            transmit = False
            if decision.stored:
                where = choice[p, r, i]
                transmit = where >= 0
                collided = transmit and counts[where] != 1
            elif s >= delta:
                transmit, where = access(k, r, i, runs, systems, keys,
                                         decision.access_probability, high)
                collided = transmit and counts[where] != 1
        else:
            v = s
            if SCORED and ranking:
                v = score[p, r, i]
            slot, cursor = holds_slot(mode, i, low, high, v, threshold, quota, cursor,
                                      range_low, range_high, RANGES, TOP_K)
            transmit = slot & (s >= delta)
        delivered = transmit and not collided
        if LOSSY:
            delivered = delivered_by(delivered, channel, k, r, i, runs, systems,
                                     INDEPENDENT_LOSS, MARKOV_LOSS)
        # A delivered message that carries part of an announced model resets nothing.
        carries_state = delivered
        if DETECTING:
            carries_state = consume_announcement(p, r, i, delivered, pending)
        if AGES:
            remember(p, r, i, carries_state, age, score, ahead.score, ahead.index, lookup)
        total += s
        sent += transmit
        got += delivered
        hit += collided
        # 5. Reset and propagate.
        corrected = False
        if DETECTING:
            corrected = estimator_correction(p, r, i, error, carries_state, reset_zero, A,
                                             0 if shared else i, est_model, est_flag,
                                             est_pool, est_A0, est_states, correction)
        if STATE_DIM_4:
            if not shared:
                M = matrix4(A, i)
            s = advance4(error, p, r, i, M, buffer, i - lo, carries_state, reset_zero, blend)
        else:
            s = advance(error, p, r, i, A, 0 if shared else i, buffer, i - lo, carries_state,
                        reset_zero, x)
        if DETECTING and corrected:
            s = apply_correction(p, r, i, error, correction)
        squared[p, r, i] = s
        nan, above, inside = look_ahead(p, r, i, k, s, ahead, keys, squared, score, fused,
                                        candidates, next_counts, choice, lo, nan, above,
                                        inside, blocks)
    return total, sent, got, hit, nan, above, inside


@njit(inline="always")
def after_policies(k, r, lo, hi, A, buffer, channel, detection, sensors, runs, systems,
                   scratch, work):
    """What follows every policy's step on systems ``lo .. hi - 1`` of run ``r``: the
    Markov medium moves on, and the sensors' detectors test the residuals."""
    if MARKOV_LOSS and channel.kind == CHANNEL_MARKOV:
        move_medium(k, r, lo, hi, channel, runs, systems)
    if DETECTING:
        if STATE_DIM_4:
            detect_range4(k, r, lo, hi, A, buffer, detection.states, detection.alarm,
                          detection.window_sums, sensors, detection.events, work)
        else:
            detect_range(k, r, lo, hi, A, buffer, detection.states, detection.alarm,
                         detection.window_sums, sensors, scratch,
                         detection.events, work)
