"""The step pipeline of one policy over a range of systems: the pass both drivers run.

For every system: record the cost ``||e_i(k)||^2``, the scheduler's slot, the trigger, the
channel (contention, then loss), then reset and propagate

.. math:: e_i(k+1) = A_i\\,(1 - d_i(k))\\,e_i(k) + v_i(k)

with ``d_i(k)`` the delivered messages (or the zero reset), and with the new squared error
in hand what step ``k + 1`` needs (the look-ahead). Each stage is present only where the
configuration (:mod:`.flags`) has it.

Inside the loop over systems, inlined stages take and return numbers only; a stage that
reads arrays is either written out in the loop or a call of its own
(:func:`commsched._fast.stages.propagate4` says why).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from commsched._fast.codes import (
    CHANNEL_MARKOV,
    CONTEND,
    SCORE_AGE,
    SCORE_LOOKUP,
    SCORE_RANDOM,
    SCORE_SQUARED,
    THRESHOLD,
)
from commsched._fast.codes import RANGES as RANGES_MODE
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
    delivered_by,
    holds_slot,
    matrix4,
    move_medium,
    priority_key,
    propagate4,
    remember_score,
)

from .flags import (
    AGES,
    DETECTING,
    GUSTS,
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
def sweep(p, r, lo, hi, k, A, buffer, state, decision, ahead, schedule, channel, memory,
          accumulators, g, options, x, counts, fused, candidates, next_counts, choice,
          detection, estimation, correction, blocks, gusts, histogram, marked):
    """The pipeline of policy ``p`` on systems ``lo .. hi - 1`` of run ``r`` at step ``k``.

    ``decision`` (:class:`commsched._fast.records.Decision`) is what the policy's shape
    decided for the step, ``ahead`` (:class:`commsched._fast.records.Ahead`) what step
    ``k + 1`` ranks and counts; ``A`` (1 or N, n, n) is the phase's model, ``buffer``
    (n, hi - lo) the residuals, ``g`` the group whose accumulators it adds to. ``counts``
    are the random-access messages per channel of the step; ``fused``, ``candidates``,
    ``next_counts`` and ``choice`` what a large fleet's pass (``blocks``) counts for the
    next step (the look-ahead: a random-priority key; on a large fleet the place of each
    new value relative to the top-K's look-ahead window and the next step's random-access
    messages per channel, saturating at 2). Returns the sum of the recorded costs (left to right),
    the transmissions, the deliveries, the collisions, and the look-ahead counts (NaN,
    above the window, inside it). ``gusts`` (:class:`commsched._fast.records.Gusts`)
    counts the ages during a gust into its histogram ``histogram`` (the group's or the
    block's). ``marked`` says whether some system of the range has an announcement
    pending or an estimator whose model differs from the plant's (change detection);
    where none has, the pipeline has no stage of theirs (a driver that knows calls the
    pipeline without them, which then runs at the speed of a run without detection).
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
    next_score, exponential = ahead.score, ahead.exponential
    fusing, dense, block = ahead.fuse, ahead.dense, ahead.block
    window_low, window_high, window_scale = ahead.low, ahead.high, ahead.scale
    count_access, next_delta = ahead.count_access, ahead.delta
    next_access, next_channels = ahead.access_probability, ahead.channels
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
            if RANGES and mode == RANGES_MODE:
                # Whether system i is in one of the row's ranges, walking the cursor on
                # from the range it stood at.
                while cursor < high and i >= range_high[cursor]:
                    cursor += 1
                slot = cursor < high and i >= range_low[cursor]
            else:
                slot, cursor = holds_slot(mode, i, low, high, v, threshold, quota, cursor,
                                          TOP_K)
            transmit = slot & (s >= delta)
        delivered = transmit and not collided
        # The calls below happen only where they can change something: a call per
        # system, with its arrays, costs more than the stage's own work.
        if LOSSY and delivered:
            delivered = delivered_by(delivered, channel, k, r, i, runs, systems,
                                     INDEPENDENT_LOSS, MARKOV_LOSS)
        # A delivered message that carries part of an announced model resets nothing.
        carries_state = delivered
        if DETECTING and marked and delivered and pending[p, r, i] != 0:
            carries_state = consume_announcement(p, r, i, delivered, pending)
        if GUSTS and gusts.active:
            # The gust's staleness: its system-steps by age before the step's message.
            gusts.ages[histogram, p, age[p, r, i]] += 1
        if AGES or GUSTS:
            # The age after the step's delivery, and the score that follows it.
            a = 1 if carries_state else age[p, r, i] + 1
            age[p, r, i] = a
            if AGES and (next_score == SCORE_AGE or next_score == SCORE_LOOKUP):
                remember_score(p, r, i, a, score, next_score, ahead.index, lookup)
        total += s
        sent += transmit
        got += delivered
        hit += collided
        # 5. Reset and propagate.
        corrected = False
        if DETECTING and marked and est_flag[p, r, i]:
            corrected = estimator_correction(p, r, i, error, carries_state, reset_zero, A,
                                             0 if shared else i, est_model, est_flag,
                                             est_pool, est_A0, est_states, correction)
        if STATE_DIM_4:
            if not shared:
                M = matrix4(A, i)
            x0, x1, x2, x3 = propagate4(
                M, error[p, r, i, 0], error[p, r, i, 1], error[p, r, i, 2],
                error[p, r, i, 3], buffer[0, i - lo], buffer[1, i - lo], buffer[2, i - lo],
                buffer[3, i - lo], carries_state, reset_zero, blend)
            error[p, r, i, 0] = x0
            error[p, r, i, 1] = x1
            error[p, r, i, 2] = x2
            error[p, r, i, 3] = x3
            s = x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3
        else:
            # Any n, written out here (a call per system costs more than the update).
            n = error.shape[3]
            if carries_state:
                # A (0) + w is w exactly: the reset error is the residual; or zero.
                for j in range(n):
                    error[p, r, i, j] = 0.0 if reset_zero else buffer[j, i - lo]
            else:
                a = 0 if shared else i
                for j in range(n):
                    acc = A[a, j, 0] * error[p, r, i, 0]
                    for q in range(1, n):
                        acc += A[a, j, q] * error[p, r, i, q]
                    x[j] = acc + buffer[j, i - lo]
                for j in range(n):
                    error[p, r, i, j] = x[j]
            s = error[p, r, i, 0] * error[p, r, i, 0]
            for j in range(1, n):
                s += error[p, r, i, j] * error[p, r, i, j]
        if DETECTING and marked and corrected:
            s = apply_correction(p, r, i, error, correction)
        squared[p, r, i] = s
        # What step k + 1 needs of system i, done while its new squared error is in hand
        # (written out here, not in a function of its own: see stages.propagate4).
        if RANDOM_PRIORITY and next_score == SCORE_RANDOM:
            score[p, r, i] = priority_key(s, exponential[i - lo])
        if blocks and TOP_K and fusing:
            # Its place relative to the look-ahead window of the top-K selection: NaN,
            # above the window, or inside it (counted in its sub-bucket, kept as a
            # candidate).
            v = s if next_score == SCORE_SQUARED else score[p, r, i]
            nan += v != v
            above += v > window_high
            if dense:
                within = (v >= window_low) & (v <= window_high)
                place = min(np.int64((v - window_low) * window_scale if within else 0.0),
                            WINDOW_BUCKETS - 1)
                fused[block, p, r,
                      FUSED_FIELDS + (place if within
                                      else WINDOW_BUCKETS + (i & (SPARE_SLOTS - 1)))] += 1
                candidates[p, r, lo + inside] = v       # kept only if inside moves on
                inside += within
            elif v >= window_low and v <= window_high:
                fused[block, p, r,
                      FUSED_FIELDS + window_bucket(v, window_low, window_scale)] += 1
                candidates[p, r, lo + inside] = v
                inside += 1
        if blocks and RANDOM_ACCESS and count_access:
            # Its random-access message of step k + 1, counted on its channel (saturating
            # at 2: one message or a collision), and its channel (-1: none).
            where = -1
            if s >= next_delta:
                sends, picked = access(k + 1, r, i, runs, systems, keys, next_access,
                                       next_channels)
                if sends:
                    where = picked
                    next_counts[picked] = min(next_counts[picked] + 1, 2)
            choice[p, r, i] = where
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
