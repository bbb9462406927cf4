"""Small fleets, replicate-parallel: threads take groups of chunks of whole runs.

Each chunk (:mod:`commsched._fast.layout`, or one model of the simulation criterion's
batch) runs through all steps of a phase without any synchronisation: per step and run
the residuals are drawn once from the chunk's stream, then every policy's shape decides
and :func:`.sweep.sweep` runs its pipeline over all systems (common random numbers).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from commsched._fast.codes import (
    CONTEND,
    PLAN_INDEX,
    PLAN_SCORE,
    PLAN_SHAPE,
    PLAN_SLOTS,
    SCORE_RANDOM,
    SCORE_SQUARED,
)
from commsched._fast.codes import CYCLIC as SHAPE_CYCLIC
from commsched._fast.codes import RANDOM_ACCESS as SHAPE_RANDOM_ACCESS
from commsched._fast.records import Ahead, Decision
from commsched._fast.rng import draw_exponentials
from commsched._fast.selection import INSERTION_SLOTS, kth_largest
from commsched._fast.stages import contend, copy_residuals, cyclic_decision

from .flags import (
    CYCLIC,
    GIVEN_NOISE,
    GUSTS,
    RANDOM_ACCESS,
    RANDOM_PRIORITY,
    SCORED,
    TOP_K,
)
from .noise import apply_gust, draw_residuals
from .sweep import after_policies, sweep


@njit(nogil=True, cache=True)
def advance_replicates(group_first, group_stop, first, stop, phase, schedule, channel, memory,
                       cut, state, accumulators, options, detection, estimation, sensors,
                       gusts):
    """Advance groups ``group_first .. group_stop - 1`` of chunks over steps
    ``first .. stop - 1`` of one phase (one thread's share: the caller runs a share of the
    groups on each thread, :func:`commsched._fast.driver._run_groups`; the GIL is released).

    Parameters
    ----------
    group_first, group_stop : int
        The groups (``cut.group_edges``).
    first, stop : int
        The steps.
    phase : Phase
        The phase's model, one per chunk or one for all (:mod:`commsched._fast.records`).
    schedule : Schedule
        The policies' plan over steps.
    channel : ChannelStage
    memory : Memory
    cut : Replicates
        The chunks' runs and the groups of chunks; ``state.rng_state`` holds each chunk's
        SFC64 state.
    state : State
        Updated in place.
    accumulators : Accumulators
        A group adds to its own (``groups`` leading axis).
    options : Options
    detection, estimation, sensors : Detection, Estimation, Sensors
        Change detection's arrays (dummies unless the configuration detects).
    gusts : Gusts
        The gust in force over the steps (dummies unless the configuration has gusts).
    """
    error, squared, rng_state = state.error, state.squared, state.rng_state
    policies, runs, systems, n = error.shape
    plan, delta, access_probability = schedule.plan, schedule.delta, schedule.access
    rows, keys = schedule.rows, schedule.keys
    step_sum, step_sum_sq = accumulators.step_sum, accumulators.step_sum_sq
    transmit_count = accumulators.transmit_count
    delivered_count = accumulators.delivered_count
    collision_count = accumulators.collision_count
    first_nonfinite, phase_run = accumulators.first_nonfinite, accumulators.phase_run
    run_edges = cut.run_edges
    steps = plan.shape[1]
    plan_rows = plan.shape[0]
    buffer = np.empty((n, systems))
    z = np.empty(n)
    x = np.empty(n)
    correction = np.empty(n)
    sensor_scratch = np.empty((3, n))
    decision_work = np.empty((8, n, n))
    top = np.empty(INSERTION_SLOTS)
    scratch = np.empty(systems)
    # What a cyclic table decides at step k is the same for every run: once per step.
    table_mode = np.zeros(plan_rows, np.int64)
    table_low = np.zeros(plan_rows, np.int64)
    table_high = np.zeros(plan_rows, np.int64)
    table_cursor = np.zeros(plan_rows, np.int64)
    channel_count = np.zeros(options.channels_max, np.int64)
    # The look-ahead counts serve the large-fleet kernel only: dummies here.
    no_fused = np.zeros((1, 1, 1, 1), np.int64)
    no_candidates = np.zeros((1, 1, 1))
    no_counts = np.zeros(1, np.uint8)
    no_choice = np.zeros((1, 1, 1), np.int32)
    exponential = np.empty(systems)
    zero = np.int64(0)
    for g in range(group_first, group_stop):
        for c in range(cut.group_edges[g], cut.group_edges[g + 1]):
            m = c if phase.A.shape[0] > 1 else 0
            A = phase.A[m]
            source = phase.given_index[m] if GIVEN_NOISE else -1
            sa, sb, sc, sw = rng_state[c, 0], rng_state[c, 1], rng_state[c, 2], rng_state[c, 3]
            for k in range(first, stop):
                if CYCLIC:
                    for j in range(plan_rows):
                        if plan[j, k, PLAN_SHAPE] == SHAPE_CYCLIC:
                            (table_mode[j], table_low[j], table_high[j],
                             table_cursor[j]) = cyclic_decision(k, plan[j, k, PLAN_INDEX], 0,
                                                                schedule)
                following = min(k + 1, steps - 1)
                for r in range(run_edges[c], run_edges[c + 1]):
                    if GIVEN_NOISE and source >= 0:
                        copy_residuals(phase.given, source, k, r - run_edges[c], 0, systems,
                                       buffer)
                    else:
                        sa, sb, sc, sw = draw_residuals(0, systems, buffer, z, phase, m, sa, sb,
                                                        sc, sw)
                    if GUSTS:
                        apply_gust(0, systems, r, buffer, gusts)
                    if RANDOM_PRIORITY:
                        keyed = False
                        for p in range(policies):
                            keyed |= plan[rows[p, r], following, PLAN_SCORE] == SCORE_RANDOM
                        if keyed:
                            draw_exponentials(exponential, keys[2], k + 1, r, 0, systems, runs,
                                              systems)
                    for p in range(policies):
                        row = rows[p, r]
                        shape = plan[row, k, PLAN_SHAPE]
                        mode, low, high, cursor, quota = 0, 0, 0, 0, 0
                        threshold = 0.0
                        ranking = False
                        if CYCLIC and shape == SHAPE_CYCLIC:
                            mode, low, high, cursor = (table_mode[row], table_low[row],
                                                       table_high[row], table_cursor[row])
                        elif RANDOM_ACCESS and shape == SHAPE_RANDOM_ACCESS:
                            mode, high = CONTEND, plan[row, k, PLAN_SLOTS]
                            channel_count[:high] = 0
                            contend(p, r, 0, systems, k, squared, delta[row, k],
                                    access_probability[row, k], high, keys, channel_count)
                        elif TOP_K:
                            if SCORED:
                                ranking = plan[row, k, PLAN_SCORE] != SCORE_SQUARED
                            values = memory.score[p, r] if ranking else squared[p, r]
                            mode, threshold, quota = kth_largest(values, plan[row, k, PLAN_SLOTS],
                                                                 top, scratch)
                        decision = Decision(mode, low, high, cursor, threshold, quota,
                                            delta[row, k], ranking, access_probability[row, k],
                                            False)
                        ahead = Ahead(plan[row, following, PLAN_SCORE],
                                      plan[row, following, PLAN_INDEX], False, 0.0, 0.0, 0.0, 0,
                                      False, False, 0.0, 0.0, 1, exponential)
                        total, sent, got, hit, _nan, _above, _inside = sweep(
                            p, r, 0, systems, k, A, buffer, state, decision, ahead, schedule,
                            channel, memory, accumulators, g, options, x, channel_count,
                            no_fused, no_candidates, no_counts, no_choice, detection, estimation,
                            correction, False, gusts, g, True)
                        run_mean = total / systems
                        if GUSTS:
                            gusts.run_step[p, r, k] = run_mean
                        step_sum[g, p, k] += run_mean
                        step_sum_sq[g, p, k] += run_mean * run_mean
                        transmit_count[g, p, k] += sent
                        delivered_count[g, p, k] += got
                        collision_count[g, p, k] += hit
                        phase_run[p, r, options.phase] += run_mean
                        if not np.isfinite(run_mean) and k < first_nonfinite[g, p]:
                            first_nonfinite[g, p] = k
                    after_policies(k, r, zero, systems, A, buffer, channel, detection, sensors,
                                   runs, systems, sensor_scratch, decision_work)
            rng_state[c, 0], rng_state[c, 1], rng_state[c, 2], rng_state[c, 3] = sa, sb, sc, sw
