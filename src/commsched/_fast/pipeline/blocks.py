"""Large fleets, system-parallel: a run is split into blocks of systems.

Every step is one parallel pass over the blocks (:func:`_block`). A top-K policy ranks all
systems of a run, so each pass also counts what the next step's selection needs (its
values around the last threshold, in a window; random-access messages per channel), and a
step only needs a selection pass of its own (:func:`commsched._fast.selection.thresholds`)
where the window missed the threshold.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from commsched._fast.codes import (
    CONTEND,
    EVERYONE,
    PLAN_INDEX,
    PLAN_SCORE,
    PLAN_SHAPE,
    PLAN_SLOTS,
    SCORE_RANDOM,
    SCORE_SQUARED,
)
from commsched._fast.codes import CYCLIC as SHAPE_CYCLIC
from commsched._fast.codes import RANDOM_ACCESS as SHAPE_RANDOM_ACCESS
from commsched._fast.codes import TOP_K as SHAPE_TOP_K
from commsched._fast.records import Ahead, Decision
from commsched._fast.rng import draw_exponentials
from commsched._fast.selection import FUSED_WIDTH, fused_select, set_window, thresholds
from commsched._fast.stages import add_counts, contend, cyclic_decision

from .flags import (
    CYCLIC,
    DETECTING,
    GUSTS,
    LOOK_AHEAD,
    RANDOM_ACCESS,
    RANDOM_PRIORITY,
    SCORED,
    TOP_K,
)
from .noise import apply_gust, draw_residuals
from .sweep import after_policies, sweep


@njit(cache=True)
def advance_blocks(first, stop, phase, schedule, channel, memory, cut, state, accumulators,
                   options, detection, estimation, sensors, gusts, selection, sums,
                   look_ahead, work):
    """Advance steps ``first .. stop - 1`` of one phase; chunks are blocks of one run.

    Arguments as for :func:`.replicates.advance_replicates`, with ``cut`` the blocks
    (:class:`commsched._fast.records.Blocks`), every accumulator with a leading axis of
    length 1, ``selection`` the top-K selection's work (:class:`.records.Selection`),
    ``sums`` the blocks' partial results (:class:`.records.BlockSums`) and ``look_ahead``
    (:class:`.records.LookAhead`), kept by the caller across calls: each step's pass counts
    what the next step needs (:func:`.sweep.sweep`'s look-ahead), so that a top-K step usually
    costs no pass of its own (:func:`commsched._fast.selection.fused_select`;
    :func:`commsched._fast.selection.thresholds` where the window missed) and a
    random-access step no counting pass (:func:`_contention_blocks` where it was not
    counted). ``work`` holds each block's work arrays (:class:`.records.BlockWork`); the
    gust's histogram of ages has a slot per block.
    """
    error, squared = state.error, state.squared
    policies, runs, systems, n = error.shape
    plan, rows = schedule.plan, schedule.rows
    system_edges, run_groups = cut.system_edges, cut.run_groups
    steps = plan.shape[1]
    score = memory.score
    mode, threshold = selection.mode, selection.threshold
    ready, access_ready, tally = look_ahead.ready, look_ahead.access_ready, look_ahead.tally
    outcome = np.zeros((policies, runs), np.int64)
    inside = np.zeros((policies, runs), np.int64)
    in_bucket = np.zeros((policies, runs), np.int64)
    count_next = np.zeros((policies, runs), np.int64)
    stale = np.zeros((policies, runs), np.int64)
    channels = np.zeros((policies, runs), np.int64)
    bounds = np.empty(2, np.int64)
    for k in range(first, stop):
        if RANDOM_ACCESS:
            contention = False
            for p in range(policies):
                for r in range(runs):
                    row = rows[p, r]
                    stale[p, r] = 0
                    if plan[row, k, PLAN_SHAPE] == SHAPE_RANDOM_ACCESS:
                        channels[p, r] = plan[row, k, PLAN_SLOTS]
                        if access_ready[p, r] == k:
                            tally[2] += 1
                        else:
                            stale[p, r] = 1
                            contention = True
            if contention:
                _contention_blocks(k, system_edges, schedule, squared, stale,
                                   sums.channel_counts)
                _sum_counts(stale, channels, sums.channel_counts, sums.counts)
        if TOP_K:
            missed = False
            for p in range(policies):
                for r in range(runs):
                    row = rows[p, r]
                    outcome[p, r] = 0
                    inside[p, r] = 0
                    in_bucket[p, r] = 0
                    if plan[row, k, PLAN_SHAPE] != SHAPE_TOP_K:
                        continue
                    if plan[row, k, PLAN_SLOTS] >= systems:
                        mode[p, r] = EVERYONE
                        continue
                    if ready[p, r] == k:
                        found, inside[p, r], in_bucket[p, r] = fused_select(
                            p, r, plan[row, k, PLAN_SLOTS], system_edges, look_ahead,
                            selection.candidates, selection)
                        if found:
                            outcome[p, r] = 1
                            tally[0] += 1
                            continue
                        outcome[p, r] = 2
                    missed = True
            if missed:
                # Every pair again (the found ones come out the same): one pass per group.
                for group in range(run_groups.shape[0] - 1):
                    bounds[0], bounds[1] = run_groups[group], run_groups[group + 1]
                    thresholds(k, bounds, system_edges, plan, rows, squared,
                               squared.view(np.uint64), score, score.view(np.uint64),
                               selection, selection.candidates.view(np.uint64))
                for p in range(policies):
                    for r in range(runs):
                        row = rows[p, r]
                        if plan[row, k, PLAN_SHAPE] == SHAPE_TOP_K \
                                and plan[row, k, PLAN_SLOTS] < systems \
                                and outcome[p, r] != 1:
                            tally[1] += 1
            for p in range(policies):
                for r in range(runs):
                    set_window(p, r, k, plan, rows[p, r], mode, threshold, look_ahead,
                               outcome[p, r], inside[p, r], in_bucket[p, r], systems)
        if RANDOM_ACCESS:
            for p in range(policies):
                for r in range(runs):
                    count_next[p, r] = k + 1 < steps and \
                        plan[rows[p, r], k + 1, PLAN_SHAPE] == SHAPE_RANDOM_ACCESS
        _update_blocks(k, phase, schedule, channel, memory, cut, state, accumulators,
                       options, detection, estimation, sensors, gusts, selection, sums,
                       look_ahead, count_next, stale, work)
        _reduce_blocks(k, options.phase, sums, accumulators, systems, gusts)
        if TOP_K:
            for p in range(policies):
                for r in range(runs):
                    ready[p, r] = k + 1 if look_ahead.fuse[p, r] != 0 else -1
        if RANDOM_ACCESS:
            counted = False
            for p in range(policies):
                for r in range(runs):
                    if count_next[p, r] != 0:
                        channels[p, r] = plan[rows[p, r], k + 1, PLAN_SLOTS]
                        access_ready[p, r] = k + 1
                        counted = True
                    else:
                        access_ready[p, r] = -1
            if counted:
                _sum_counts(count_next, channels, sums.channel_counts, sums.counts)


@njit(parallel=True)
def _update_blocks(k, phase, schedule, channel, memory, cut, state, accumulators, options,
                   detection, estimation, sensors, gusts, selection, sums, look_ahead,
                   count_next, stale, work):
    """The fused pass of step ``k`` over every block of every run (parallel over blocks)."""
    for b in prange(cut.system_edges.shape[0] - 1):
        # numba types a prange index as uint64 in the parallel region and as int64
        # outside it: one type, or the function called is compiled twice.
        _block(np.int64(b), k, phase, schedule, channel, memory, cut, state, accumulators,
               options, detection, estimation, sensors, gusts, selection, sums, look_ahead,
               count_next, stale, work)


@njit
def _block(b, k, phase, schedule, channel, memory, cut, state, accumulators, options,
           detection, estimation, sensors, gusts, selection, sums, look_ahead, count_next,
           stale, work):
    """Step ``k`` of block ``b`` in every run and policy.

    Besides the step itself it prepares step ``k + 1`` (:func:`.sweep.look_ahead`): for
    the pairs ``(p, r)`` with ``look_ahead.fuse[p, r]`` the look-ahead counts
    ``fused[b, p, r]`` of the window and the candidates inside it (each block from its
    first system's index on); for the pairs with ``count_next[p, r]`` the random-access
    messages per channel, ``channel_counts[b, p, r]``, and each system's channel,
    ``choice``; a random-access pair whose step was counted by :func:`_contention_blocks`
    instead (``stale[p, r]``) draws its access again.
    """
    error, rng_state = state.error, state.rng_state
    policies, runs, systems, n = error.shape
    plan, delta, access_probability = schedule.plan, schedule.delta, schedule.access
    rows = schedule.rows
    system_edges = cut.system_edges
    blocks = system_edges.shape[0] - 1
    window, fuse, fused = look_ahead.window, look_ahead.fuse, look_ahead.fused
    mode, threshold, quota = selection.mode, selection.threshold, selection.quota
    following = min(k + 1, plan.shape[1] - 1)
    s0, s1 = system_edges[b], system_edges[b + 1]
    A = phase.A[0]
    buffer = work.buffer[b]
    vectors = work.vectors[b]
    z, x, correction = vectors[0], vectors[1], vectors[2]
    sensor_scratch = work.sensor[b if DETECTING else 0]
    decision_work = work.decision[b if DETECTING else 0]
    exponential = work.exponential[b if RANDOM_PRIORITY else 0]
    for r in range(runs):
        c = r * blocks + b
        state_words = draw_residuals(s0, s1, buffer, z, phase, 0, rng_state[c, 0],
                                     rng_state[c, 1], rng_state[c, 2], rng_state[c, 3])
        rng_state[c, 0], rng_state[c, 1], rng_state[c, 2], rng_state[c, 3] = state_words
        if GUSTS:
            apply_gust(s0, s1, r, buffer, gusts)
        if RANDOM_PRIORITY:
            keyed = False
            for p in range(policies):
                keyed |= plan[rows[p, r], following, PLAN_SCORE] == SCORE_RANDOM
            if keyed:
                draw_exponentials(exponential, schedule.keys[2], k + 1, r, s0, s1, runs,
                                  systems)
        for p in range(policies):
            row = rows[p, r]
            shape = plan[row, k, PLAN_SHAPE]
            mode_pr, low, high, cursor, quota_pr = 0, 0, 0, 0, 0
            threshold_pr = 0.0
            ranking = False
            if CYCLIC and shape == SHAPE_CYCLIC:
                mode_pr, low, high, cursor = cyclic_decision(k, plan[row, k, PLAN_INDEX], s0,
                                                             schedule)
            elif RANDOM_ACCESS and shape == SHAPE_RANDOM_ACCESS:
                mode_pr, high = CONTEND, plan[row, k, PLAN_SLOTS]
            elif TOP_K:
                mode_pr = mode[p, r]
                threshold_pr = threshold[p, r]
                quota_pr = quota[b, p, r]
                if SCORED:
                    ranking = plan[row, k, PLAN_SCORE] != SCORE_SQUARED
            fusing = False
            if TOP_K:
                fusing = fuse[p, r] != 0
                if fusing:
                    for j in range(FUSED_WIDTH):
                        fused[b, p, r, j] = 0
            counting = False
            next_channels = plan[row, following, PLAN_SLOTS]
            if RANDOM_ACCESS:
                counting = count_next[p, r] != 0
                if counting:
                    sums.channel_counts[b, p, r, :next_channels] = 0
            decision = Decision(mode_pr, low, high, cursor, threshold_pr, quota_pr,
                                delta[row, k], ranking, access_probability[row, k],
                                stale[p, r] == 0)
            ahead = Ahead(plan[row, following, PLAN_SCORE], plan[row, following, PLAN_INDEX],
                          fusing, window[p, r, 0], window[p, r, 1], window[p, r, 2], b,
                          window[p, r, 5] != 0.0, counting, delta[row, following],
                          access_probability[row, following], next_channels, exponential)
            # Two forms of the pipeline: with the stages of announcements and estimator
            # corrections where the block has a system that needs them, else without.
            if DETECTING and _marked(p, r, s0, s1, detection.pending, estimation.flag):
                total, sent, got, hit, nan, above, inside = sweep(
                    p, r, s0, s1, k, A, buffer, state, decision, ahead, schedule, channel,
                    memory, accumulators, 0, options, x, sums.counts[p, r], fused,
                    selection.candidates, sums.channel_counts[b, p, r], look_ahead.choice,
                    detection, estimation, correction, LOOK_AHEAD, gusts, b, True)
            else:
                total, sent, got, hit, nan, above, inside = sweep(
                    p, r, s0, s1, k, A, buffer, state, decision, ahead, schedule, channel,
                    memory, accumulators, 0, options, x, sums.counts[p, r], fused,
                    selection.candidates, sums.channel_counts[b, p, r], look_ahead.choice,
                    detection, estimation, correction, LOOK_AHEAD, gusts, b, False)
            sums.cost[b, p, r] = total
            sums.sent[b, p, r] = sent
            sums.got[b, p, r] = got
            sums.hit[b, p, r] = hit
            if TOP_K and fusing:
                fused[b, p, r, 0] = nan
                fused[b, p, r, 1] = above
                fused[b, p, r, 2] = inside
        after_policies(k, r, s0, s1, A, buffer, channel, detection, sensors, runs,
                       systems, sensor_scratch, decision_work)


@njit(inline="always")
def _marked(p, r, lo, hi, pending, flagged):
    """Whether some system ``lo .. hi - 1`` of run ``r`` has, for policy ``p``, an
    announcement pending or an estimator whose model differs from the plant's."""
    # A count over contiguous views, without an early exit: the compiler vectorises it.
    waiting, differing = pending[p, r, lo:hi], flagged[p, r, lo:hi]
    count = 0
    for j in range(hi - lo):
        count += (waiting[j] != 0) | differing[j]
    return count > 0


@njit(parallel=True)
def _contention_blocks(k, system_edges, schedule, squared, stale, channel_counts):
    """Random access at step ``k``: messages per channel of the pairs ``stale[p, r]``,
    counted per block in parallel (:func:`_sum_counts` adds the blocks up). Used where the
    previous step's pass has not counted them (:func:`.sweep.look_ahead`)."""
    for b in prange(system_edges.shape[0] - 1):
        _contention_block(np.int64(b), k, system_edges, schedule, squared, stale, channel_counts)


@njit
def _contention_block(b, k, system_edges, schedule, squared, stale, channel_counts):
    policies, runs, _ = squared.shape
    plan, delta, access_probability = schedule.plan, schedule.delta, schedule.access
    for p in range(policies):
        for r in range(runs):
            if stale[p, r] == 0:
                continue
            row = schedule.rows[p, r]
            channels = plan[row, k, PLAN_SLOTS]
            channel_counts[b, p, r, :channels] = 0
            contend(p, r, system_edges[b], system_edges[b + 1], k, squared, delta[row, k],
                    access_probability[row, k], channels, schedule.keys,
                    channel_counts[b, p, r])


@njit
def _sum_counts(which, channels, channel_counts, counts):
    """``counts[p, r]``: the blocks' counts added up (saturating at 2) for the pairs with
    ``which[p, r]`` and their ``channels[p, r]`` channels. Serial: a byte per channel and
    block, vectorised; a parallel region of its own cost more on the shared machine (it
    waits for a thread that another process holds)."""
    policies, runs = counts.shape[0], counts.shape[1]
    for p in range(policies):
        for r in range(runs):
            if which[p, r] != 0:
                add_counts(counts[p, r], channel_counts, p, r, channels[p, r])


@njit
def _reduce_blocks(k, phase, sums, accumulators, systems, gusts):
    """Per-run statistics of step ``k`` from the blocks' partial sums, in block order."""
    blocks, policies, runs = sums.cost.shape
    for p in range(policies):
        sent = 0
        got = 0
        hit = 0
        for r in range(runs):
            total = 0.0
            for b in range(blocks):
                total += sums.cost[b, p, r]
                sent += sums.sent[b, p, r]
                got += sums.got[b, p, r]
                hit += sums.hit[b, p, r]
            run_mean = total / systems
            if GUSTS:
                gusts.run_step[p, r, k] = run_mean
            accumulators.step_sum[0, p, k] += run_mean
            accumulators.step_sum_sq[0, p, k] += run_mean * run_mean
            accumulators.phase_run[p, r, phase] += run_mean
            if not np.isfinite(run_mean) and k < accumulators.first_nonfinite[0, p]:
                accumulators.first_nonfinite[0, p] = k
        accumulators.transmit_count[0, p, k] += sent
        accumulators.delivered_count[0, p, k] += got
        accumulators.collision_count[0, p, k] += hit
