"""The records the driver hands to the kernels (numpy only; no numba).

Every bundle of kernel arguments is a :class:`~typing.NamedTuple` of arrays, so the kernels
read ``schedule.plan`` rather than ``schedule[0]``. numba types a NamedTuple by its fields,
so a record's layout is part of a kernel's signature. Shapes use ``P`` policies, ``R`` runs,
``N`` systems, ``n`` the state dimension, ``T`` steps; "dummy" is an array of the right
type and rank, of length 1 in every axis, for a stage the run does not use.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Phase(NamedTuple):
    """One phase's model of the plant (or, for the simulation criterion, of each model).

    The leading axis is the model: one (``M = 1``) in a simulation, one per chunk of runs
    in the criterion's batch (:func:`commsched._fast.driver.simulate_models`).
    """

    #: (M, 1 or N, n, n): the transition matrices, one shared or one per system.
    A: np.ndarray
    #: (1 or N, n, n): the noise factors ``L`` (``Sigma = L L'``) where not isotropic.
    factor: np.ndarray
    #: (M, 1 or N): the noise's standard deviations where isotropic (one for all: 1).
    scale: np.ndarray
    #: (M, 1 or N, n): the noise means, added where ``has_mean``.
    mean: np.ndarray
    #: (M,) bool: whether model ``m``'s noise has a mean.
    has_mean: np.ndarray
    #: Whether the noise is isotropic (``scale``) rather than ``factor``.
    isotropic: bool
    #: (G, T, R_m, N, n): residuals drawn by numpy for models that do not draw their own.
    given: np.ndarray
    #: (M,) int64: model ``m``'s entry of ``given``, or -1 when it draws its own noise.
    given_index: np.ndarray


class Schedule(NamedTuple):
    """The policies' plan over steps (:class:`commsched._fast.driver.Plan`).

    Policy ``p`` follows row ``rows[p, r]`` of the plan in run ``r``: one row per policy,
    or one per candidate of a policy that chooses per run.
    """

    #: (rows, T, 4) int64: ``(shape, slots, index, score)`` (:mod:`commsched._fast.codes`).
    plan: np.ndarray
    #: (rows, T): the trigger threshold ``delta``.
    delta: np.ndarray
    #: (rows, T): the access probability of random access.
    access: np.ndarray
    #: (P, R) int64: the row each policy follows in each run.
    rows: np.ndarray
    #: (tables, 2) int64: a cyclic table's first row and cycle ``L``.
    tables: np.ndarray
    #: (table rows + 1,) int64: row ``j`` is the ranges ``row_start[j] .. row_start[j+1]-1``.
    row_start: np.ndarray
    #: (ranges,) int64: range ``m`` is the systems ``range_low[m] .. range_high[m] - 1``.
    range_low: np.ndarray
    range_high: np.ndarray
    #: (lookups, 1 or N, H): the age-indexed scores (the last column beyond ``H``).
    lookup: np.ndarray
    #: (3,) uint64: the hash keys of random access (2) and of random priority (1).
    keys: np.ndarray


class ChannelStage(NamedTuple):
    """The channel stage of a phase (:mod:`commsched.channels`' lowered shapes)."""

    #: 0 ideal, 1 independent loss, 2 Markov medium (:mod:`commsched._fast.codes`).
    kind: int
    #: (5, 1 or N): loss, or the Markov medium's four probabilities and its stationary one.
    params: np.ndarray
    #: (R, N) uint8: the Markov medium's state, bad (1) or good (dummy otherwise).
    medium: np.ndarray
    #: (3,) uint64: the hash keys of loss, of the medium's moves and of its start.
    keys: np.ndarray


class Memory(NamedTuple):
    """What policies that rank by another score than the squared error remember."""

    #: (P, R, N) int64: the ages ``a_i(k)`` (dummy unless a policy ranks by age).
    age: np.ndarray
    #: (P, R, N): the score ranked at the step (dummy unless a policy ranks by one).
    score: np.ndarray


class State(NamedTuple):
    """The simulation's state, updated in place."""

    #: (P, R, N, n): the errors ``e_i(k)``.
    error: np.ndarray
    #: (P, R, N): their squared norms.
    squared: np.ndarray
    #: (chunks, 4) uint64: the SFC64 states of the chunks' noise streams.
    rng_state: np.ndarray


class Accumulators(NamedTuple):
    """The statistics' sums (:class:`commsched.engine.Statistics`); a leading axis of
    groups (threads write their own; summed in a fixed order by the driver)."""

    #: (groups, P, T): sums over runs of the run's mean over systems, and of its square.
    step_sum: np.ndarray
    step_sum_sq: np.ndarray
    #: (groups, P, T): transmissions, deliveries and collisions summed over runs, systems.
    transmit_count: np.ndarray
    delivered_count: np.ndarray
    collision_count: np.ndarray
    #: (groups, P) int64: the first step with a non-finite run mean, else T.
    first_nonfinite: np.ndarray
    #: (P, R, phases): sums over each phase's steps of the run means.
    phase_run: np.ndarray
    #: (groups, P, phases, N): sums over runs and each phase's steps.
    phase_system: np.ndarray
    #: (groups, P, T, N): sums over runs per step and system (dummy unless kept).
    system_sum: np.ndarray


class Options(NamedTuple):
    """A kernel call's settings that are not part of its compiled configuration."""

    #: The phase's index.
    phase: int
    #: Keep :attr:`Accumulators.system_sum`.
    per_system: bool
    #: The zero reset (a delivered error becomes 0) instead of the noise reset.
    zero_reset: bool
    #: The most channels of a random-access row (1 when there is none).
    channels_max: int


class Replicates(NamedTuple):
    """The cut of a small fleet (:mod:`commsched._fast.layout`): chunks of whole runs."""

    #: (chunks + 1,) int64: chunk ``c`` holds runs ``run_edges[c] .. run_edges[c+1] - 1``.
    run_edges: np.ndarray
    #: (groups + 1,) int64: a thread takes a group of chunks and owns its accumulators.
    group_edges: np.ndarray


class Blocks(NamedTuple):
    """The cut of a large fleet: blocks of systems of one run, and the work of a step."""

    #: (blocks + 1,) int64: block ``b`` holds systems ``system_edges[b] .. [b+1] - 1``.
    system_edges: np.ndarray
    #: (groups + 1,) int64: runs selected together (bounds the histograms' memory).
    run_groups: np.ndarray


class Selection(NamedTuple):
    """The top-K selection of a large fleet's step (:func:`.selection.thresholds`)."""

    #: (P, R) int64: the decision mode (:mod:`commsched._fast.codes`).
    mode: np.ndarray
    #: (P, R): the threshold.
    threshold: np.ndarray
    #: (blocks, P, R) int64: the ties at the threshold each block may take.
    quota: np.ndarray
    #: (blocks, P * runs per group, BUCKETS) int64: the radix histograms.
    hist: np.ndarray
    #: (P, R, N): values collected for the exact selection.
    candidates: np.ndarray
    #: (blocks, P * runs per group) int64: how many each block collected.
    candidate_count: np.ndarray
    #: (P, R) int64: the threshold's bucket, its rank in it and the values above it.
    bucket: np.ndarray
    rank: np.ndarray
    above: np.ndarray


class BlockSums(NamedTuple):
    """Each block's partial results of a step, reduced in block order."""

    #: (blocks, P, R): the sum of the recorded costs.
    cost: np.ndarray
    #: (blocks, P, R) int64: transmissions, deliveries, collisions.
    sent: np.ndarray
    got: np.ndarray
    hit: np.ndarray
    #: (blocks, P, R, channels) uint8: random-access messages per channel (saturating at 2).
    channel_counts: np.ndarray
    #: (P, R, channels) uint8: the blocks' counts added up.
    counts: np.ndarray


class LookAhead(NamedTuple):
    """What each step's pass of a large fleet prepares for the next (kept across calls)."""

    #: (P, R, 6): the window around the last threshold ``(low, high, scale, spread, last
    #: threshold, dense)`` (:func:`.selection.set_window`).
    window: np.ndarray
    #: (P, R) int64: whether the pass fills the window's counts.
    fuse: np.ndarray
    #: (P, R) int64: the step whose counts ``fused`` holds, else -1.
    ready: np.ndarray
    #: (blocks, P, R, FUSED_WIDTH) int64: per block the counts of NaN, above, inside, and
    #: the window's sub-buckets.
    fused: np.ndarray
    #: (N,): scratch of the exact selection.
    scratch: np.ndarray
    #: (blocks,) int64: where each block's candidates end.
    ends: np.ndarray
    #: (P, R) int64: the step ``counts`` holds the random-access messages of, else -1.
    access_ready: np.ndarray
    #: (P, R, N) int32: each system's channel then (-1: no message; dummy without random
    #: access).
    choice: np.ndarray
    #: (3,) int64: top-K selections from the look-ahead, by a pass of their own, and
    #: random-access steps counted ahead.
    tally: np.ndarray


class BlockWork(NamedTuple):
    """Each block's work arrays of a large fleet's pass, allocated once per simulation
    (not once per block and step: the pass of a step is short)."""

    #: (blocks, n, width): the residuals of the block's systems (``width``: the most
    #: systems of a block).
    buffer: np.ndarray
    #: (blocks, 3, n): vectors of the update (generic ``n``) and of the estimators'
    #: corrections.
    vectors: np.ndarray
    #: (blocks, 3, n) and (blocks, 8, n, n): the detectors' scratch.
    sensor: np.ndarray
    decision: np.ndarray
    #: (blocks, width): the exponential draws of the random-priority keys (dummy without
    #: random priority).
    exponential: np.ndarray


class Estimation(NamedTuple):
    """The estimators of detecting policies whose models differ from the plant's."""

    #: (P, R, N) int64: the model of each estimator (-1: the model of step 0).
    model: np.ndarray
    #: (P, R, N) bool: whether its model differs from the plant's.
    flag: np.ndarray
    #: (models, n, n): the pool of re-identified models.
    pool_A: np.ndarray
    #: (1 or N, n, n): the model of step 0.
    A0: np.ndarray
    #: (n + 2, R, N): the sensors' states (the first ``n``) and CUSUM sums.
    sensor: np.ndarray


class Sensors(NamedTuple):
    """The sensors' detectors (:mod:`commsched.detection`' sensor bank), read-only."""

    #: (R, N) int64: each detector's model in the pool (when its status says so).
    model: np.ndarray
    #: (R, N) uint8: 1 model's A differs from the plant's, 2 re-identified, 4 windowed.
    status: np.ndarray
    #: (R, N) int64: the window slot of a collecting sensor.
    window_slot: np.ndarray
    #: (slots,) int64: each window's first step.
    window_start: np.ndarray
    #: (1 or N, n, n): the model of step 0.
    A0: np.ndarray
    #: (1 or N,): its noise's inverse standard deviations (isotropic).
    inverse_std0: np.ndarray
    #: (1 or N, n, n): its whitening (lower triangular).
    whitening0: np.ndarray
    #: (1 or N, n): its noise mean.
    mean0: np.ndarray
    #: (models, n, n), (models, n, n), (models, n): the pool's A, whitening and mean.
    pool_A: np.ndarray
    pool_whitening: np.ndarray
    pool_mean: np.ndarray
    #: (4,): the two-sided CUSUM's drifts and thresholds ``(k_up, h_up, k_low, h_low)``.
    thresholds: np.ndarray
    #: Whether the model of step 0 has isotropic noise, and a mean.
    isotropic: bool
    has_mean: bool
    #: (slots,) int64: each window's length and stage.
    window_length: np.ndarray
    window_stage: np.ndarray
    #: (6,): the window tests' critical values (:func:`.detection.decide_window`).
    limits: np.ndarray


class Detection(NamedTuple):
    """Change detection's arrays that the kernels write (:mod:`commsched._fast.detection`;
    with :class:`Estimation` and :class:`Sensors`, which they read: records are not nested,
    because numba's parallel loops take flat ones only)."""

    #: (P, R, N) int64: announcement parts still pending (-1: one rides along).
    pending: np.ndarray
    #: (n + 2, R, N): the sensors' states and CUSUM sums.
    states: np.ndarray
    #: (R, N) uint8: the step's alarms.
    alarm: np.ndarray
    #: (slots, 3 n^2 + 2 n): the open windows' sums.
    window_sums: np.ndarray
    #: (R, N) uint8: the events of windows complete at the step.
    events: np.ndarray


class Gusts(NamedTuple):
    """The gusts' stage of a kernel call (dummies unless the configuration has gusts;
    :mod:`commsched.systems.gusts`). A call's steps lie all in one gust or outside every
    gust: the driver cuts the phases at the gusts' edges."""

    #: Whether a gust is in force over the call's steps.
    active: bool
    #: (R, N) bool, read-only: the systems the gust hits in each run.
    hit: np.ndarray
    #: The factor ``g = sqrt(scale)`` on a hit system's residual.
    gain: float
    #: (1 or N, n), read-only: what is added to a hit system's residual, where ``shifted``.
    offset: np.ndarray
    shifted: bool
    #: (slots, P, T + 1) int64: the gust's system-steps by age before the step's message,
    #: one histogram per group of runs (small fleets) or block of systems (large ones).
    ages: np.ndarray
    #: (P, R, T): each run's mean over systems at every step.
    run_step: np.ndarray


class Decision(NamedTuple):
    """What a policy's shape decided for one run at one step (made inside the kernels)."""

    #: The mode (:mod:`commsched._fast.codes`), and by mode: a window's systems ``low ..
    #: high - 1``; the ranges ``cursor .. high - 1`` of a cyclic row; random access's
    #: ``high`` channels.
    mode: int
    low: int
    high: int
    cursor: int
    #: A top-K's threshold and the ties at it that may take a slot.
    threshold: float
    quota: int
    #: The trigger threshold.
    delta: float
    #: Whether the top-K ranks by ``Memory.score`` rather than the squared error.
    ranking: bool
    #: Random access: the access probability, and whether the previous step's pass drew
    #: the accesses (``LookAhead.choice``).
    access_probability: float
    stored: bool


class Ahead(NamedTuple):
    """What step ``k + 1`` of a policy ranks and counts (made inside the kernels)."""

    #: The score it ranks by and its lookup table.
    score: int
    index: int
    #: A large fleet: whether the pass counts the look-ahead window ``low .. high`` (with
    #: ``scale`` sub-buckets per unit; ``dense``: without branches) for block ``block``.
    fuse: bool
    low: float
    high: float
    scale: float
    block: int
    dense: bool
    #: A large fleet: whether the pass draws the next step's random access, with its
    #: threshold, access probability and channels.
    count_access: bool
    delta: float
    access_probability: float
    channels: int
    #: (systems of the pass,): the exponential draws of the next random-priority keys.
    exponential: np.ndarray
