"""Selection of the K largest, the top-K shape's decision in the kernels (numba).

Both give :func:`commsched.policies.shapes.top_k_mask` followed by the trigger: the
``K``-th largest value (NaN counted as largest, as ``numpy.partition``) is the threshold;
systems above it hold a slot, and ties at it are filled in index order up to a quota.

:func:`kth_largest`
    one run of a small fleet: insertion into a sorted buffer for few slots, else a
    quickselect;
:func:`thresholds`
    the runs of a large fleet, split into blocks of systems: radix selection, branch-free
    where it touches the whole fleet;
:func:`fused_select`, :func:`set_window`
    the look-ahead of a large fleet: each step's pass counts the values around the last
    threshold (:func:`commsched._fast.stages.look_ahead`), so that the next step usually
    needs no selection pass of its own.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .codes import (
    EVERYONE,
    NOBODY,
    PLAN_SCORE,
    PLAN_SHAPE,
    PLAN_SLOTS,
    SCORE_SQUARED,
    THRESHOLD,
    TOP_K,
)

#: Buckets of the first radix level: the biased exponent (0..2047, 2047 = inf), then NaN.
NAN_BUCKET = 2048
BUCKETS = 2049
#: Second radix level, used when the threshold's exponent bucket holds more than
#: ``_REFINE_AT`` values: the 11 mantissa bits below the exponent.
_FINE_SHIFT = np.uint64(41)
_FINE_MASK = np.uint64(2047)
_FINE_BUCKETS = 2048
_REFINE_AT = 256
_U52 = np.uint64(52)
#: Largest slot count selected by insertion into a sorted buffer (else quickselect).
INSERTION_SLOTS = 16
#: The look-ahead selection of large fleets: per block, policy and run the counts of NaN,
#: of values above the window and inside it, then ``WINDOW_BUCKETS`` sub-buckets of the
#: window (see :func:`fused_select`).
FUSED_FIELDS = 3
WINDOW_BUCKETS = 64
#: A dense window (one that holds many values, such as ages tied at the threshold) is
#: counted without branches: the values outside it go to these spare slots, spread out so
#: that consecutive increments do not wait for each other.
SPARE_SLOTS = 8
FUSED_WIDTH = FUSED_FIELDS + WINDOW_BUCKETS + SPARE_SLOTS
#: The window's half-width relative to the last threshold is ``_SPREAD_MARGIN`` times the
#: spread of the threshold (see :func:`set_window`): its first, least and largest value,
#: and its decay per step.
SPREAD_START = 1.0 / 32.0
_SPREAD_MIN = 1.0 / 1024.0
_SPREAD_MAX = 4.0
_SPREAD_DECAY = 0.99
_SPREAD_MARGIN = 1.25


@njit
def select(values, count, position):
    """The value at ascending ``position`` of ``values[:count]`` (no NaN); reorders them.

    Quickselect with a median-of-three pivot and a three-way partition, so that runs of
    equal values (all errors zero at step 0) cost one pass, not a quadratic number.
    """
    lo, hi = 0, count - 1
    while lo < hi:
        first, middle, last = values[lo], values[(lo + hi) // 2], values[hi]
        if first > middle:
            first, middle = middle, first
        if middle > last:
            middle = last
        pivot = max(first, middle)
        lt, i, gt = lo, lo, hi
        while i <= gt:
            v = values[i]
            if v < pivot:
                values[i], values[lt] = values[lt], v
                lt += 1
                i += 1
            elif v > pivot:
                values[i], values[gt] = values[gt], v
                gt -= 1
            else:
                i += 1
        if position < lt:
            hi = lt - 1
        elif position > gt:
            lo = gt + 1
        else:
            return pivot
    return values[lo]


@njit
def kth_largest(row, slots, top, scratch):
    """Threshold of the top ``slots`` of one run: ``(mode, threshold, quota)``.

    The ``slots``-th largest value (NaN counted as largest) is the threshold; systems above
    it hold a slot, and ties at it are filled in index order up to ``quota``.
    """
    systems = row.shape[0]
    if slots >= systems:
        return EVERYONE, 0.0, 0
    nan = 0
    for i in range(systems):
        if row[i] != row[i]:
            nan += 1
    if nan >= slots:
        return NOBODY, 0.0, 0
    rank = slots - nan                      # the threshold's rank among the finite values
    if rank <= INSERTION_SLOTS:
        # Keep the `rank` largest in a sorted buffer; almost every value fails the first test.
        filled = 0
        for i in range(systems):
            s = row[i]
            if s != s or (filled == rank and s <= top[rank - 1]):
                continue
            j = filled if filled < rank else rank - 1
            while j > 0 and top[j - 1] < s:
                top[j] = top[j - 1]
                j -= 1
            top[j] = s
            if filled < rank:
                filled += 1
        threshold = top[rank - 1]
        above = 0
        for j in range(rank - 1):
            if top[j] > threshold:
                above += 1
        return THRESHOLD, threshold, slots - above
    count = 0
    for i in range(systems):
        s = row[i]
        if s == s:
            scratch[count] = s
            count += 1
    threshold = select(scratch, count, count - rank)
    above = 0
    for i in range(systems):
        if row[i] > threshold:
            above += 1
    return THRESHOLD, threshold, slots - above


@njit(inline="always")
def _bucket(bits, s):
    """First radix level of a value ``s >= 0``: its biased exponent, NaN last."""
    if s != s:
        return NAN_BUCKET
    return np.int64(bits >> _U52)


@njit(parallel=True)
def thresholds(k, runs, system_edges, plan, rows, squared, squared_bits, score, score_bits,
               selection, candidate_bits):
    """Top-K thresholds of step ``k`` for runs ``runs[0] .. runs[1] - 1`` of a large fleet.

    Radix selection, branch-free where it touches the whole fleet: a histogram of the
    exponents per block (parallel), the bucket that holds the K-th largest (per run), the
    values in that bucket collected per block (parallel), then per run a second histogram
    on the next 11 mantissa bits and an exact quickselect among the few values left. Ties
    at the threshold go to the lowest indices: when they outnumber the free slots, each
    block gets its quota in block order. The values ranked are the squared errors or, for
    a row that ranks by another score, ``score``. Writes ``selection``
    (:class:`commsched._fast.records.Selection`) where a row is a top-K at step ``k``:
    the selection of a step whose look-ahead window missed (:func:`fused_select` finds the
    same threshold and quotas where it did not).
    """
    mode, threshold, quota = selection.mode, selection.threshold, selection.quota
    hist, candidates = selection.hist, selection.candidates
    candidate_count, bucket = selection.candidate_count, selection.bucket
    rank, above = selection.rank, selection.above
    policies, _, systems = squared.shape
    blocks = system_edges.shape[0] - 1
    r0, r1 = runs[0], runs[1]
    span = r1 - r0
    pairs = policies * span
    for b in prange(blocks):
        # A prange index is uint64 inside the parallel region: as int64, each function
        # called with it is compiled once.
        _histograms(np.int64(b), k, r0, span, pairs, system_edges, plan, rows, squared,
                    squared_bits, score, score_bits, hist)
    for index in prange(pairs):
        pr = np.int64(index)
        p, r = pr // span, r0 + pr % span
        row = rows[p, r]
        K = plan[row, k, PLAN_SLOTS]
        if plan[row, k, PLAN_SHAPE] != TOP_K:
            continue
        if K >= systems:
            mode[p, r] = EVERYONE
            continue
        total = np.zeros(BUCKETS, np.int64)
        for b in range(blocks):
            total += hist[b, pr]
        if total[NAN_BUCKET] >= K:
            mode[p, r] = NOBODY
            continue
        wanted = K - total[NAN_BUCKET]        # rank of the threshold among finite values
        higher = 0
        j = NAN_BUCKET - 1
        while higher + total[j] < wanted:
            higher += total[j]
            j -= 1
        mode[p, r] = THRESHOLD
        bucket[p, r] = j
        rank[p, r] = wanted - higher          # its rank inside the bucket, from the top
        above[p, r] = higher
    for b in prange(blocks):
        _collect(np.int64(b), k, r0, span, pairs, system_edges, plan, rows, squared, squared_bits,
                 score, score_bits, mode, bucket, candidates, candidate_count)
    for index in prange(pairs):
        pr = np.int64(index)
        p, r = pr // span, r0 + pr % span
        row = rows[p, r]
        if plan[row, k, PLAN_SHAPE] != TOP_K or mode[p, r] != THRESHOLD:
            continue
        _exact(p, r, pr, plan[row, k, PLAN_SLOTS], plan[row, k, PLAN_SCORE] != SCORE_SQUARED,
               system_edges, squared, score, candidates, candidate_bits, candidate_count,
               rank, above, threshold, quota)


@njit
def _histograms(b, k, r0, span, pairs, system_edges, plan, rows, squared, squared_bits,
                score, score_bits, hist):
    """Block ``b``'s exponent histogram of every top-K pair of the group."""
    systems = squared.shape[2]
    s0, s1 = system_edges[b], system_edges[b + 1]
    for pr in range(pairs):
        p, r = pr // span, r0 + pr % span
        row = rows[p, r]
        if plan[row, k, PLAN_SHAPE] != TOP_K or plan[row, k, PLAN_SLOTS] >= systems:
            continue
        h = hist[b, pr]
        h[:] = 0
        if plan[row, k, PLAN_SCORE] != SCORE_SQUARED:
            for i in range(s0, s1):
                h[_bucket(score_bits[p, r, i], score[p, r, i])] += 1
        else:
            for i in range(s0, s1):
                h[_bucket(squared_bits[p, r, i], squared[p, r, i])] += 1


@njit
def _collect(b, k, r0, span, pairs, system_edges, plan, rows, squared, squared_bits, score,
             score_bits, mode, bucket, candidates, candidate_count):
    """Block ``b``'s values in the threshold's bucket, appended from its first system on."""
    s0, s1 = system_edges[b], system_edges[b + 1]
    for pr in range(pairs):
        p, r = pr // span, r0 + pr % span
        row = rows[p, r]
        if plan[row, k, PLAN_SHAPE] != TOP_K or mode[p, r] != THRESHOLD:
            continue
        target = bucket[p, r]
        out = candidates[p, r]
        count = 0
        if plan[row, k, PLAN_SCORE] != SCORE_SQUARED:
            for i in range(s0, s1):
                s = score[p, r, i]
                out[s0 + count] = s
                count += _bucket(score_bits[p, r, i], s) == target
        else:
            for i in range(s0, s1):
                s = squared[p, r, i]
                out[s0 + count] = s
                # Branch-free append: the write is always done, the count moves on a hit.
                count += _bucket(squared_bits[p, r, i], s) == target
        candidate_count[b, pr] = count


@njit
def _exact(p, r, pr, K, scored, system_edges, squared, score, candidates, candidate_bits,
           candidate_count, rank, above, threshold, quota):
    """The exact threshold of ``(p, r)`` among the values of its bucket, and the quotas."""
    blocks = system_edges.shape[0] - 1
    systems = squared.shape[2]
    values = candidates[p, r]
    count = 0
    for b in range(blocks):
        s0 = system_edges[b]
        for j in range(candidate_count[b, pr]):
            values[count] = values[s0 + j]
            count += 1
    wanted = rank[p, r]
    higher = above[p, r]
    if count > _REFINE_AT:
        # Second radix level on the next mantissa bits (the exponent is the bucket's),
        # so that quickselect sees a few dozen values instead of a share of the fleet.
        bits = candidate_bits[p, r]
        level = np.zeros(_FINE_BUCKETS, np.int64)
        for j in range(count):
            level[(bits[j] >> _FINE_SHIFT) & _FINE_MASK] += 1
        fine = _FINE_BUCKETS - 1
        while level[fine] < wanted:
            wanted -= level[fine]
            higher += level[fine]
            fine -= 1
        kept = 0
        for j in range(count):      # in place: reads at j, writes at kept <= j
            v = values[j]
            hit = ((bits[j] >> _FINE_SHIFT) & _FINE_MASK) == fine
            values[kept] = v
            kept += hit
        count = kept
    t = select(values, count, count - wanted)
    ties = 0
    for j in range(count):
        if values[j] > t:
            higher += 1
        elif values[j] == t:
            ties += 1
    threshold[p, r] = t
    free = K - higher
    if ties <= free:
        for b in range(blocks):
            quota[b, p, r] = systems
    else:
        for b in range(blocks):
            inside = 0
            for i in range(system_edges[b], system_edges[b + 1]):
                v = score[p, r, i] if scored else squared[p, r, i]
                if v == t:
                    inside += 1
            quota[b, p, r] = min(inside, free)
            free -= quota[b, p, r]


@njit(inline="always")
def window_bucket(v, low, scale):
    """Sub-bucket of a value ``low <= v <= high`` of the look-ahead window: monotone in
    ``v``, so a higher sub-bucket holds only larger values."""
    return min(np.int64((v - low) * scale), WINDOW_BUCKETS - 1)


@njit
def fused_select(p, r, slots, system_edges, look_ahead, candidates, selection):
    """The top-K threshold of ``(p, r)`` from the look-ahead counts, if the window held it.

    The pass before this step counted, per block, the values that are NaN, above the
    window and inside it, by sub-bucket, and kept those inside as candidates (in index
    order within each block). When the threshold (the ``slots - NaN``-th largest finite
    value, as in :func:`thresholds`) lies inside the window, it is found among the
    candidates of its sub-bucket alone, and the ties at it are counted per block for the
    quotas: the very result of :func:`thresholds`. Returns whether it found it (if not,
    nothing is written), the candidates and those in the threshold's sub-bucket.
    """
    fused, window, scratch, ends = (look_ahead.fused, look_ahead.window, look_ahead.scratch,
                                    look_ahead.ends)
    mode, threshold, quota = selection.mode, selection.threshold, selection.quota
    blocks = system_edges.shape[0] - 1
    systems = system_edges[blocks]
    nan = 0
    higher = 0
    count = 0
    for b in range(blocks):
        nan += fused[b, p, r, 0]
        higher += fused[b, p, r, 1]
        count += fused[b, p, r, 2]
    if nan >= slots:
        mode[p, r] = NOBODY
        return True, count, count
    wanted = slots - nan                  # the threshold's rank among the finite values
    if higher >= wanted or higher + count < wanted:
        return False, count, count
    j = WINDOW_BUCKETS - 1
    while True:
        inside = 0
        for b in range(blocks):
            inside += fused[b, p, r, FUSED_FIELDS + j]
        if higher + inside >= wanted:
            break
        higher += inside
        j -= 1
    low, scale = window[p, r, 0], window[p, r, 2]
    kept = 0
    for b in range(blocks):
        # In place: block b's candidates start at its first system, and the values kept
        # so far are fewer than the systems before it.
        s0 = system_edges[b]
        for m in range(fused[b, p, r, 2]):
            v = candidates[p, r, s0 + m]
            candidates[p, r, kept] = v
            kept += window_bucket(v, low, scale) == j
        ends[b] = kept
    for m in range(kept):
        scratch[m] = candidates[p, r, m]
    t = select(scratch, kept, kept - (wanted - higher))
    ties = 0
    for m in range(kept):
        v = candidates[p, r, m]
        higher += v > t
        ties += v == t
    mode[p, r] = THRESHOLD
    threshold[p, r] = t
    free = slots - higher
    if ties <= free:
        for b in range(blocks):
            quota[b, p, r] = systems
    else:
        start = 0
        for b in range(blocks):
            inside = 0
            for m in range(start, ends[b]):
                inside += candidates[p, r, m] == t
            start = ends[b]
            quota[b, p, r] = min(inside, free)
            free -= quota[b, p, r]
    return True, count, kept


@njit
def set_window(p, r, k, plan, row, mode, threshold, look_ahead, outcome, count,
               bucket_count, systems):
    """The look-ahead window of ``(p, r)`` (which follows plan row ``row``) for step
    ``k + 1``, around the threshold of step ``k``, and whether the pass of step ``k``
    fills it (``look_ahead.fuse``).

    ``window[p, r] = (low, high, scale, spread, last threshold, dense)``: the half-width is
    ``_SPREAD_MARGIN`` times the spread, the largest recent step-to-step change of the
    threshold relative to it (decaying by ``_SPREAD_DECAY`` a step; at least the last
    half-width after a miss, ``outcome`` 2; halved when the window held more than a
    sixteenth of the fleet, ``count``, of which the threshold's sub-bucket less than a
    quarter, ``bucket_count``); ``dense`` when it held more than a sixteenth. The
    decisions never depend on the window, only the speed does.
    """
    window, fuse = look_ahead.window, look_ahead.fuse
    steps = plan.shape[1]
    fuse[p, r] = 0
    if plan[row, k, PLAN_SHAPE] != TOP_K or mode[p, r] != THRESHOLD:
        window[p, r, 4] = np.nan
        return
    t = threshold[p, r]
    last = window[p, r, 4]
    spread = window[p, r, 3] * _SPREAD_DECAY
    if t > 0.0 and np.isfinite(t) and np.isfinite(last):
        spread = max(spread, abs(t - last) / t)
    if outcome == 2:
        spread = max(spread, window[p, r, 3] * 2.0)
    elif outcome == 1 and 16 * count > systems and 4 * bucket_count < count:
        # A wide window of finely spread values (the start of a run): narrow it at once.
        spread = 0.5 * window[p, r, 3]
    spread = min(max(spread, _SPREAD_MIN), _SPREAD_MAX)
    window[p, r, 3] = spread
    window[p, r, 4] = t
    if k + 1 >= steps or plan[row, k + 1, PLAN_SHAPE] != TOP_K \
            or plan[row, k + 1, PLAN_SLOTS] >= systems \
            or plan[row, k, PLAN_SCORE] != plan[row, k + 1, PLAN_SCORE] \
            or plan[row, k, 2] != plan[row, k + 1, 2]:
        return
    if not np.isfinite(t):
        return
    rho = _SPREAD_MARGIN * spread
    low = max(t - rho * t, 0.0)
    high = t + rho * t
    width = high - low
    scale = WINDOW_BUCKETS / width if width > 0.0 else 0.0
    if not np.isfinite(scale) or not np.isfinite(high):
        return
    window[p, r, 0] = low
    window[p, r, 1] = high
    window[p, r, 2] = scale
    # Many values inside (a sixteenth of the fleet): counted without branches.
    window[p, r, 5] = 1.0 if 16 * count > systems else 0.0
    fuse[p, r] = 1
