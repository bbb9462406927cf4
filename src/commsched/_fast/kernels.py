"""Compiled kernels of the fast path (numba). Imported only when the fast path runs.

Everything a step of a linear fleet needs is fused into one pass over the systems: draw the
residual from the chunk's SFC64 stream (an inlined copy of numpy's ziggurat, so the numbers
equal ``Generator(SFC64).standard_normal`` bit for bit), then, for every policy, run the
step pipeline (:func:`_stages`, :func:`_sweep`): record ``||e_i(k)||^2``, the scheduler's
slot, the trigger, the channel, then reset and propagate

.. math:: e_i(k+1) = A_i\\,(1 - d_i(k))\\,e_i(k) + v_i(k)

with ``d_i(k)`` the delivered messages (or the zero reset).

All policies see the same residual (common random numbers). The arithmetic repeats the
numpy engine's operation for operation (sums left to right, no fused multiply-add, numba's
default without ``fastmath``), so both engines produce identical errors and decisions.

Two kernels, after the two cuts of :mod:`commsched._fast.layout`:

:func:`advance_replicates`
    small fleets: threads take groups of chunks of whole runs and run each chunk through
    all steps of a phase, without any synchronisation;
:func:`advance_blocks`
    large fleets: one run is split into blocks of systems; every step is one parallel pass
    over the blocks. A top-K policy ranks all systems of a run, so each pass also counts
    what the next step's selection needs (its values around the last threshold, in a
    window; random-access messages per channel), and a step only needs a selection pass of
    its own where the window missed the threshold.

A policy reaches the kernels lowered to its shapes (a plan over steps, see the
step-pipeline section below): a cyclic slot table, the top K of a score (squared error,
age, an age-indexed table, or the random key of random priority), or random access. An
adaptive policy, whose decisions are made before the first step, is one such plan. The
kernels know policies and channels only by these shapes.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.extending import intrinsic
from numba.np.random._constants import (
    fi_double,
    ki_double,
    wi_double,
    ziggurat_nor_inv_r,
    ziggurat_nor_r,
)

from ..channels import GOLDEN as _GOLDEN  # the hash of the channels' numpy form
from ..channels import MIX1 as _MIX1
from ..channels import MIX2 as _MIX2
from ..policies.shapes import LG as _LG  # -ln(1 - u) of the numpy form
from ..policies.shapes import LN2 as _LN2
from ..policies.shapes import SQRT_HALF as _SQRT_HALF
from . import source_digest
from .detection import (
    apply_correction,
    consume_announcement,
    detect_range,
    detect_range4,
    estimator_correction,
    matrix4,
)

#: SHA-256 of ``detection.py``, whose compiled stages these kernels inline or link
#: (:func:`commsched._fast.source_digest` says why; the driver checks it).
LINKED_SOURCES_DIGEST = "d09ecccd5cfbeb830a6abd43c61ffe7476dd228409b318ef2a5aa09a73119305"


def linked_sources_digest() -> str:
    """The SHA-256 of ``detection.py`` now (compare :data:`LINKED_SOURCES_DIGEST`)."""
    return source_digest("detection.py")


# numba ships numpy's ziggurat tables to reproduce numpy's streams; so do we. The test
# suite checks the resulting stream against numpy's own generator, bit for bit.
_KI = np.ascontiguousarray(ki_double, dtype=np.uint64)
_WI = np.ascontiguousarray(wi_double, dtype=np.float64)
_FI = np.ascontiguousarray(fi_double, dtype=np.float64)
_R = float(ziggurat_nor_r)
_INV_R = float(ziggurat_nor_inv_r)

# uint64 constants: mixing uint64 with Python ints would make numba compute in float64.
_U1 = np.uint64(1)
_U3 = np.uint64(3)
_U8 = np.uint64(8)
_U11 = np.uint64(11)
_U24 = np.uint64(24)
_U40 = np.uint64(40)
_U52 = np.uint64(52)
_LOW8 = np.uint64(0xFF)
_MANTISSA = np.uint64(0x000FFFFFFFFFFFFF)
_ONE_BITS = np.uint64(0x3FF0000000000000)      # the bits of 1.0
_TO_DOUBLE = 1.0 / 9007199254740992.0

#: Buckets of the first radix level: the biased exponent (0..2047, 2047 = inf), then NaN.
NAN_BUCKET = 2048
BUCKETS = 2049
#: Second radix level, used when the threshold's exponent bucket holds more than
#: ``_REFINE_AT`` values: the 11 mantissa bits below the exponent.
_FINE_SHIFT = np.uint64(41)
_FINE_MASK = np.uint64(2047)
_FINE_BUCKETS = 2048
_REFINE_AT = 256
#: Largest slot count selected by insertion into a sorted buffer (else quickselect).
_INSERTION_SLOTS = 16
#: The look-ahead selection of large fleets: per block, policy and run the counts of NaN,
#: of values above the window and inside it, then ``WINDOW_BUCKETS`` sub-buckets of the
#: window (see :func:`_fused_select`).
FUSED_FIELDS = 3
WINDOW_BUCKETS = 64
#: A dense window (one that holds many values, such as ages tied at the threshold) is
#: counted without branches: the values outside it go to these spare slots, spread out so
#: that consecutive increments do not wait for each other.
_SPARE_SLOTS = 8
FUSED_WIDTH = FUSED_FIELDS + WINDOW_BUCKETS + _SPARE_SLOTS
#: The window's half-width relative to the last threshold is ``_SPREAD_MARGIN`` times the
#: spread of the threshold (see :func:`_set_window`): its first, least and largest value,
#: and its decay per step.
SPREAD_START = 1.0 / 32.0
_SPREAD_MIN = 1.0 / 1024.0
_SPREAD_MAX = 4.0
_SPREAD_DECAY = 0.99
_SPREAD_MARGIN = 1.25

# -ln(1 - u) for the random-priority draws, with the numpy form's constants.
_LG1, _LG2, _LG3, _LG4, _LG5, _LG6, _LG7 = _LG

# Decision modes of one policy in one run at one step.
_WINDOW = 0      # round-robin: systems low .. high - 1 hold the slots
_THRESHOLD = 1   # predictive: above the threshold, ties at it up to a quota
_EVERYONE = 2    # predictive with K >= N
_NOBODY = 3      # predictive when the K-th largest squared error is NaN
_RANGES = 4      # a cyclic table's row of several ranges, walked by a cursor
_CONTEND = 5     # random access: each triggered system draws whether and where to send


# -- random numbers ------------------------------------------------------------------------

@njit(inline="always")
def _sfc64(a, b, c, counter):
    """One step of SFC64; returns the new state and the output word."""
    out = a + b + counter
    counter += _U1
    a = b ^ (b >> _U11)
    b = c + (c << _U3)
    c = ((c << _U24) | (c >> _U40)) + out
    return a, b, c, counter, out


@njit
def _normal_rare(a, b, c, counter, idx, rabs, x):
    """The rare branches of the ziggurat (about 1.2% of draws), kept out of line so that
    the common branch inlines into the kernels' loops."""
    while True:
        if idx == 0:
            # The base strip: sample the tail beyond r (Marsaglia's method).
            while True:
                a, b, c, counter, u = _sfc64(a, b, c, counter)
                xx = -_INV_R * math.log1p(-float(u >> _U11) * _TO_DOUBLE)
                a, b, c, counter, u = _sfc64(a, b, c, counter)
                yy = -math.log1p(-float(u >> _U11) * _TO_DOUBLE)
                if yy + yy > xx * xx:
                    if (rabs >> _U8) & _U1:
                        return a, b, c, counter, -(_R + xx)
                    return a, b, c, counter, _R + xx
        a, b, c, counter, u = _sfc64(a, b, c, counter)
        if ((_FI[idx - 1] - _FI[idx]) * (float(u >> _U11) * _TO_DOUBLE)
                + _FI[idx]) < math.exp(-0.5 * x * x):
            return a, b, c, counter, x
        # Rejected in the wedge: start over with a fresh word.
        a, b, c, counter, r = _sfc64(a, b, c, counter)
        idx = r & _LOW8
        r >>= _U8
        rabs = (r >> _U1) & _MANTISSA
        x = float(rabs) * _WI[idx]
        if r & _U1:
            x = -x
        if rabs < _KI[idx]:
            return a, b, c, counter, x


@njit(inline="always")
def _normal(a, b, c, counter):
    """A standard normal by numpy's ziggurat (``random_standard_normal``), same draws.

    One 64-bit word gives the layer (8 bits), the sign (1 bit) and the abscissa (52 bits);
    it is accepted at once unless it falls outside the layer's rectangle core.
    """
    a, b, c, counter, r = _sfc64(a, b, c, counter)
    idx = r & _LOW8
    r >>= _U8
    rabs = (r >> _U1) & _MANTISSA
    x = float(rabs) * _WI[idx]
    if r & _U1:
        x = -x
    if rabs < _KI[idx]:
        return a, b, c, counter, x
    return _normal_rare(a, b, c, counter, idx, rabs, x)


@njit(cache=True)
def standard_normals(state, out):
    """Fill ``out`` with standard normals from the SFC64 ``state`` (updated in place).

    Equal to ``numpy.random.Generator(SFC64)`` started from the same state; used by the
    tests to check the inlined generator.
    """
    a, b, c, counter = state[0], state[1], state[2], state[3]
    for i in range(out.size):
        a, b, c, counter, out[i] = _normal(a, b, c, counter)
    state[0], state[1], state[2], state[3] = a, b, c, counter


@njit(parallel=True, cache=True)
def normals_only(states, count):
    """Draw ``count`` normals from each SFC64 state, in parallel, and return their sum.

    Nothing but random numbers: the hardware floor of a simulation (the benchmarks report
    every engine's rate against it). The sum keeps the compiler from dropping the draws.
    """
    total = 0.0
    for c in prange(states.shape[0]):
        a, b, s, counter = states[c, 0], states[c, 1], states[c, 2], states[c, 3]
        partial = 0.0
        for _ in range(count):
            a, b, s, counter, x = _normal(a, b, s, counter)
            partial += x
        states[c, 0], states[c, 1], states[c, 2], states[c, 3] = a, b, s, counter
        total += partial
    return total


# -- selection of the K largest ------------------------------------------------------------

@njit
def _select(values, count, position):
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
def _kth_largest(row, slots, top, scratch):
    """Threshold of predictive triggering for one run: ``(mode, threshold, missing)``.

    Matches :func:`commsched.policies.top_k_mask` followed by the trigger: the ``slots``-th
    largest value (NaN counted as largest, like ``numpy.partition``) is the threshold;
    systems above it hold a slot, and ties at it are filled in index order up to ``missing``.
    """
    systems = row.shape[0]
    if slots >= systems:
        return _EVERYONE, 0.0, 0
    nan = 0
    for i in range(systems):
        if row[i] != row[i]:
            nan += 1
    if nan >= slots:
        return _NOBODY, 0.0, 0
    rank = slots - nan                      # the threshold's rank among the finite values
    if rank <= _INSERTION_SLOTS:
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
        return _THRESHOLD, threshold, slots - above
    count = 0
    for i in range(systems):
        s = row[i]
        if s == s:
            scratch[count] = s
            count += 1
    threshold = _select(scratch, count, count - rank)
    above = 0
    for i in range(systems):
        if row[i] > threshold:
            above += 1
    return _THRESHOLD, threshold, slots - above


# -- the fused update ----------------------------------------------------------------------
#
# Hot loops index whole arrays (``error[p, r, i, j]``) and never take views of one element
# (``error[p, r, i]``): each view costs an atomic reference count that numba does not always
# remove, and that alone made the loops several times slower.

@njit
def _residual(i, z, buffer, row, factor, scale, mean, isotropic, has_mean):
    """``buffer[:, row] = L_i z + mu_i`` in the order of
    :func:`commsched._fast.layout.scale_noise`."""
    n = z.shape[0]
    if isotropic:
        s = scale[i if scale.shape[0] > 1 else 0]
        for j in range(n):
            buffer[j, row] = z[j] * s
    else:
        for j in range(n):
            acc = factor[i, j, 0] * z[0]
            for m in range(1, n):
                acc += factor[i, j, m] * z[m]
            buffer[j, row] = acc
    if has_mean:
        for j in range(n):
            buffer[j, row] += mean[i, j]


@njit
def _advance(error, p, r, i, A, a, buffer, row, delivered, reset_zero, x):
    """Advance ``error[p, r, i]`` with ``A[a]`` and residual ``buffer[:, row]``; return the new
    squared norm."""
    n = error.shape[3]
    if delivered:
        # A (0) + w is w exactly: the reset error is the residual; or zero.
        for j in range(n):
            error[p, r, i, j] = 0.0 if reset_zero else buffer[j, row]
    else:
        for j in range(n):
            acc = A[a, j, 0] * error[p, r, i, 0]
            for m in range(1, n):
                acc += A[a, j, m] * error[p, r, i, m]
            x[j] = acc + buffer[j, row]
        for j in range(n):
            error[p, r, i, j] = x[j]
    squared = error[p, r, i, 0] * error[p, r, i, 0]
    for j in range(1, n):
        squared += error[p, r, i, j] * error[p, r, i, j]
    return squared


# The state dimension of the paper's systems (and of a cart-pole) is 4: a path with the
# matrix and the vectors in registers, about twice as fast as the loops above, and the very
# same operations in the same order.

@njit(inline="always")
def _residual4(i, z0, z1, z2, z3, factor, scale, mean, isotropic, has_mean):
    if isotropic:
        s = scale[i if scale.shape[0] > 1 else 0]       # one entry: all systems alike
        w0, w1, w2, w3 = z0 * s, z1 * s, z2 * s, z3 * s
    else:
        w0 = factor[i, 0, 0] * z0 + factor[i, 0, 1] * z1 + factor[i, 0, 2] * z2 \
            + factor[i, 0, 3] * z3
        w1 = factor[i, 1, 0] * z0 + factor[i, 1, 1] * z1 + factor[i, 1, 2] * z2 \
            + factor[i, 1, 3] * z3
        w2 = factor[i, 2, 0] * z0 + factor[i, 2, 1] * z1 + factor[i, 2, 2] * z2 \
            + factor[i, 2, 3] * z3
        w3 = factor[i, 3, 0] * z0 + factor[i, 3, 1] * z1 + factor[i, 3, 2] * z2 \
            + factor[i, 3, 3] * z3
    if has_mean:
        w0 += mean[i, 0]
        w1 += mean[i, 1]
        w2 += mean[i, 2]
        w3 += mean[i, 3]
    return w0, w1, w2, w3


@njit(inline="always")
def _advance4(error, p, r, i, M, buffer, row, delivered, reset_zero, blend):
    if blend:
        # Without a branch, for deliveries scattered at random (a top-K): the prediction
        # is computed for every system and the delivered ones take the reset instead.
        e0, e1, e2, e3 = error[p, r, i, 0], error[p, r, i, 1], error[p, r, i, 2], \
            error[p, r, i, 3]
        b0, b1, b2, b3 = buffer[0, row], buffer[1, row], buffer[2, row], buffer[3, row]
        y0 = M[0] * e0 + M[1] * e1 + M[2] * e2 + M[3] * e3 + b0
        y1 = M[4] * e0 + M[5] * e1 + M[6] * e2 + M[7] * e3 + b1
        y2 = M[8] * e0 + M[9] * e1 + M[10] * e2 + M[11] * e3 + b2
        y3 = M[12] * e0 + M[13] * e1 + M[14] * e2 + M[15] * e3 + b3
        if reset_zero:
            b0 = b1 = b2 = b3 = 0.0
        x0 = b0 if delivered else y0
        x1 = b1 if delivered else y1
        x2 = b2 if delivered else y2
        x3 = b3 if delivered else y3
    elif delivered:
        if reset_zero:
            x0 = x1 = x2 = x3 = 0.0
        else:
            x0, x1, x2, x3 = buffer[0, row], buffer[1, row], buffer[2, row], buffer[3, row]
    else:
        e0, e1, e2, e3 = error[p, r, i, 0], error[p, r, i, 1], error[p, r, i, 2], \
            error[p, r, i, 3]
        x0 = M[0] * e0 + M[1] * e1 + M[2] * e2 + M[3] * e3 + buffer[0, row]
        x1 = M[4] * e0 + M[5] * e1 + M[6] * e2 + M[7] * e3 + buffer[1, row]
        x2 = M[8] * e0 + M[9] * e1 + M[10] * e2 + M[11] * e3 + buffer[2, row]
        x3 = M[12] * e0 + M[13] * e1 + M[14] * e2 + M[15] * e3 + buffer[3, row]
    error[p, r, i, 0] = x0
    error[p, r, i, 1] = x1
    error[p, r, i, 2] = x2
    error[p, r, i, 3] = x3
    return x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3


@njit(inline="always")
def _draw_residuals(lo, hi, buffer, z, factor, scale, mean, isotropic, has_mean, a, b, c,
                    counter):
    """Residuals of systems ``lo .. hi - 1`` of one run into ``buffer[:, : hi - lo]``
    (component-major, (n, systems): each component contiguous over the systems).

    They are drawn once and then applied to every policy (common random numbers);
    returns the stream's new state.
    """
    n = buffer.shape[0]
    if n == 4:
        for i in range(lo, hi):
            a, b, c, counter, z0 = _normal(a, b, c, counter)
            a, b, c, counter, z1 = _normal(a, b, c, counter)
            a, b, c, counter, z2 = _normal(a, b, c, counter)
            a, b, c, counter, z3 = _normal(a, b, c, counter)
            w0, w1, w2, w3 = _residual4(i, z0, z1, z2, z3, factor, scale, mean, isotropic,
                                        has_mean)
            buffer[0, i - lo] = w0
            buffer[1, i - lo] = w1
            buffer[2, i - lo] = w2
            buffer[3, i - lo] = w3
    else:
        for i in range(lo, hi):
            for j in range(n):
                a, b, c, counter, z[j] = _normal(a, b, c, counter)
            _residual(i, z, buffer, i - lo, factor, scale, mean, isotropic, has_mean)
    return a, b, c, counter


# -- the step pipeline ---------------------------------------------------------------------
#
# A policy reaches the kernels as a plan over steps (see commsched._fast.driver):
# ``plan[p, k] = (shape, slots, index, score)`` and ``delta[p, k]``. ``shape`` is
# ``CYCLIC`` (``index`` a cyclic table: ``tables[index] = (first row, cycle)`` into the rows
# ``row_start`` of ranges ``range_low .. range_high``) or ``TOP_K`` (``slots`` largest of
# the score ``score``: the squared error, the age, ``lookup[index]`` by age, or the random
# key of random priority, computed with the squared error it weighs) or ``RANDOM_ACCESS``
# (``slots`` channels, access probability ``access[p, k]``). The channel
# is ``options[4]`` (0 ideal, 1 independent loss, 2 Markov medium) with ``channel_params``
# (5, 1 or N), the medium's state ``medium`` (R, N) and the hash keys ``keys`` (3,).

CYCLIC = 0
TOP_K = 1
RANDOM_ACCESS = 2
SCORE_SQUARED, SCORE_AGE, SCORE_LOOKUP, SCORE_RANDOM = 0, 1, 2, 3
CHANNEL_IDEAL, CHANNEL_INDEPENDENT, CHANNEL_MARKOV = 0, 1, 2

_U27 = np.uint64(27)
_U30 = np.uint64(30)
_U31 = np.uint64(31)


@njit(inline="always")
def _channel_uniform(key, k, r, i, runs, systems):
    """The channel's uniform number of message ``(k, r, i)``: element ``((k + 1) R + r) N
    + i`` of the SplitMix64 stream ``key`` (as :func:`commsched.channels.channel_uniforms`).
    """
    c = (np.uint64(k + 1) * np.uint64(runs) + np.uint64(r)) * np.uint64(systems) \
        + np.uint64(i)
    z = key + c * _GOLDEN
    z = (z ^ (z >> _U30)) * _MIX1
    z = (z ^ (z >> _U27)) * _MIX2
    z = z ^ (z >> _U31)
    return float(z >> _U11) * _TO_DOUBLE


@njit(inline="always")
def _delivered(transmit, kind, params, medium, keys, k, r, i, runs, systems):
    """The channel stage for one message: whether it arrives."""
    if not transmit or kind == CHANNEL_IDEAL:
        return transmit
    column = i if params.shape[1] > 1 else 0
    u = _channel_uniform(keys[0], k, r, i, runs, systems)
    if kind == CHANNEL_INDEPENDENT:
        return not (u < params[0, column])
    if medium[r, i] != 0:
        return not (u < params[3, column])
    return not (u < params[2, column])


@njit(inline="always")
def _move_medium(k, r, lo, hi, params, medium, keys, runs, systems):
    """The Markov medium of systems ``lo .. hi - 1`` of run ``r`` moves on to step k + 1."""
    for i in range(lo, hi):
        column = i if params.shape[1] > 1 else 0
        u = _channel_uniform(keys[1], k, r, i, runs, systems)
        if medium[r, i] != 0:
            if u < params[1, column]:
                medium[r, i] = 0
        elif u < params[0, column]:
            medium[r, i] = 1


@intrinsic
def _float_bits(typingctx, x):
    """The bits of a float64 as a uint64 (numba's ``math.frexp`` is an out-of-line call)."""
    if not isinstance(x, types.Float):
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))
    return types.uint64(types.float64), codegen


@intrinsic
def _bits_float(typingctx, x):
    """The float64 of the bits in a uint64."""
    if not isinstance(x, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())
    return types.float64(types.uint64), codegen


@njit(inline="always")
def _exponential(u):
    """``-ln(1 - u)`` in the arithmetic of :func:`commsched.policies.shapes.exponentials`
    (an exact frexp and fdlibm's polynomial: the same bits as the numpy form)."""
    # 1 - u is a normal number in (0, 1]: its mantissa in [1, 2) from the bits, then into
    # [sqrt(1/2), sqrt(2)) as the numpy form does from frexp's [1/2, 1).
    bits = _float_bits(1.0 - u)
    mantissa = _bits_float((bits & _MANTISSA) | _ONE_BITS)
    # Half the draws take each side: selects, not a branch that mispredicts.
    high = 0.5 * mantissa >= _SQRT_HALF
    exponent = np.int64(bits >> _U52) - 1023 + high
    mantissa = 0.5 * mantissa if high else mantissa
    t = mantissa - 1.0
    s = t / (2.0 + t)
    z = s * s
    w = z * z
    r = z * (_LG1 + w * (_LG3 + w * (_LG5 + w * _LG7))) + w * (_LG2 + w * (_LG4 + w * _LG6))
    half = 0.5 * t * t
    return float(-exponent) * _LN2 - (t - (half - s * (half + r)))


@njit(inline="always")
def _draw_exponentials(out, key, k, r, lo, hi, runs, systems):
    """``out[i - lo]``: the exponential of the uniform of ``(k, r, i)`` in stream ``key``
    for systems ``lo .. hi - 1``, the draws of the random-priority keys of step ``k``.

    A loop of its own, without branches, so that the compiler vectorises the hash and the
    logarithm (in the pass over the systems they were a long chain of latency per system);
    the same operations per element, so the same bits."""
    for i in range(lo, hi):
        out[i - lo] = _exponential(_channel_uniform(key, k, r, i, runs, systems))


@njit(inline="always")
def _keys_next(plan, following):
    """Whether a policy ranks step ``following`` by random-priority keys."""
    for p in range(plan.shape[0]):
        if plan[p, following, 3] == SCORE_RANDOM:
            return True
    return False


@njit(inline="always")
def _priority_key(w, e):
    """The random-priority key ``w / E`` of a squared error ``w`` and its exponential draw
    ``E``, 0 for ``w = 0`` (as :func:`commsched.policies.shapes.priority_keys`)."""
    if w == 0.0:
        return 0.0
    if e == 0.0:
        return w * np.inf          # w / 0 in IEEE arithmetic (numba would raise)
    return w / e


@njit(inline="always")
def _window_bucket(v, low, scale):
    """Sub-bucket of a value ``low <= v <= high`` of the look-ahead window: monotone in
    ``v``, so a higher sub-bucket holds only larger values."""
    return min(np.int64((v - low) * scale), WINDOW_BUCKETS - 1)


@njit(inline="always")
def _look_ahead(p, r, i, k, s, ahead, keys, squared, score, fused, candidates, next_counts,
                choice, lo, nan, above, inside):
    """What step ``k + 1`` needs of system ``i``, done while its new squared error ``s`` is
    in hand: its random-priority key; its place relative to the look-ahead window of the
    top-K selection (NaN, above the window, or inside it: counted in its sub-bucket and
    kept as a candidate); its random-access message, counted on its channel (saturating at
    2: one message or a collision), and its channel (-1: none) in ``choice``."""
    (next_score, _, fuse, window_low, window_high, window_scale, b, next_delta, next_q,
     next_channels, count_access, dense, exponential) = ahead
    runs, systems = squared.shape[1], squared.shape[2]
    if next_score == SCORE_RANDOM:
        score[p, r, i] = _priority_key(s, exponential[i - lo])
    if fuse:
        v = s if next_score == SCORE_SQUARED else score[p, r, i]
        nan += v != v
        above += v > window_high
        if dense:
            within = (v >= window_low) & (v <= window_high)
            place = min(np.int64((v - window_low) * window_scale if within else 0.0),
                        WINDOW_BUCKETS - 1)
            fused[b, p, r, FUSED_FIELDS + (place if within
                                           else WINDOW_BUCKETS + (i & (_SPARE_SLOTS - 1)))] += 1
            candidates[p, r, lo + inside] = v       # kept only if inside moves on
            inside += within
        elif v >= window_low and v <= window_high:
            fused[b, p, r, FUSED_FIELDS + _window_bucket(v, window_low, window_scale)] += 1
            candidates[p, r, lo + inside] = v
            inside += 1
    if count_access:
        where = -1
        if s >= next_delta:
            sends, picked = _access(k + 1, r, i, runs, systems, keys, next_q, next_channels)
            if sends:
                where = picked
                next_counts[picked] = min(next_counts[picked] + 1, 2)
        choice[p, r, i] = where
    return nan, above, inside


@njit(inline="always")
def _remember(p, r, i, delivered, age, score, next_score, next_index, lookup):
    """Age after the step's delivery, and the score the next step ranks by."""
    a = 1 if delivered else age[p, r, i] + 1
    age[p, r, i] = a
    if next_score == SCORE_AGE:
        score[p, r, i] = float(a)
    elif next_score == SCORE_LOOKUP:
        score[p, r, i] = lookup[next_index, i if lookup.shape[1] > 1 else 0,
                                min(a, lookup.shape[2] - 1)]


@njit(inline="always")
def _holds_slot(mode, i, low, high, v, threshold, quota, cursor, range_low, range_high):
    """Whether system ``i`` holds a slot; returns ``(slot, cursor)``. ``cursor`` counts the
    ties taken so far (threshold) or walks the row's ranges (cyclic table)."""
    if mode == _WINDOW:
        return low <= i < high, cursor
    if mode == _RANGES:
        while cursor < high and i >= range_high[cursor]:
            cursor += 1
        return cursor < high and i >= range_low[cursor], cursor
    if mode == _THRESHOLD:
        # Without branches: with many ties at the threshold (ages) they mispredict.
        tie = (v == threshold) & (cursor < quota)
        return (v > threshold) | tie, cursor + tie
    return mode == _EVERYONE, cursor


@njit(inline="always")
def _access(k, r, i, runs, systems, keys, access_q, channels):
    """Random access for a triggered system: whether it sends, and on which channel."""
    # Every uniform is below 1: with q = 1 the draw need not be made.
    if access_q < 1.0 and not (_channel_uniform(keys[0], k, r, i, runs, systems) < access_q):
        return False, 0
    u = _channel_uniform(keys[1], k, r, i, runs, systems)
    return True, min(np.int64(u * channels), channels - 1)


@njit(inline="always")
def _contend(p, r, lo, hi, k, squared, delta, access_q, channels, keys, counts):
    """Count the messages of systems ``lo .. hi - 1`` per channel (random access) into
    ``counts`` (not cleared here), saturating at 2."""
    runs, systems = squared.shape[1], squared.shape[2]
    for i in range(lo, hi):
        if squared[p, r, i] >= delta:
            sends, where = _access(k, r, i, runs, systems, keys, access_q, channels)
            if sends:
                # One message or a collision is all that matters (and fits a byte).
                counts[where] = min(counts[where] + 1, 2)


@njit(inline="always")
def _stages(p, r, i, k, squared, mode, low, high, cursor, threshold, quota, delta, ranking,
            schedule, channel, flags, age, score, ahead, phase_system, g, system_sum, access,
            counts, choice, pending):
    """Stages 1-4 of the pipeline for system ``i``: record the cost, the scheduler's slot,
    the trigger, the channel (contention, then loss); then the age and next score.
    Returns ``(cost, transmitted, delivered, state_delivered, cursor, collided)``:
    ``state_delivered`` is False for a delivered message that carries part of an announced
    model (``detecting``, :func:`commsched._fast.detection.consume_announcement`). Loop
    invariants come in as ``flags`` (:func:`_sweep`; hoisted by the caller, and in one
    tuple: an inlined function takes fewer than 30 arguments); ``ahead`` is what step
    ``k + 1`` ranks by (:func:`_sweep`); ``access`` is ``(probability, stored)``: with
    ``stored``, the previous step's pass has drawn the random access into ``choice`` (the
    channel, or -1 for no message)."""
    per_system, _zero, channel_kind, track_age, detecting, phase = flags
    range_low, range_high, lookup, keys = schedule[4], schedule[5], schedule[6], schedule[8]
    s = squared[p, r, i]
    phase_system[g, p, phase, i] += s
    if per_system:
        system_sum[g, p, k, i] += s
    collided = False
    if mode == _CONTEND:
        access_q, stored = access
        transmit = False
        if stored:
            where = choice[p, r, i]
            transmit = where >= 0
            collided = transmit and counts[where] != 1
        elif s >= delta:
            transmit, where = _access(k, r, i, squared.shape[1], squared.shape[2], keys,
                                      access_q, high)
            collided = transmit and counts[where] != 1
    else:
        slot, cursor = _holds_slot(mode, i, low, high, score[p, r, i] if ranking else s,
                                   threshold, quota, cursor, range_low, range_high)
        transmit = slot & (s >= delta)
    delivered = transmit and not collided
    if channel_kind != CHANNEL_IDEAL:
        channel_params, medium, channel_keys = channel
        delivered = _delivered(delivered, channel_kind, channel_params, medium, channel_keys,
                               k, r, i, squared.shape[1], squared.shape[2])
    state = delivered
    if detecting:
        state = consume_announcement(p, r, i, delivered, pending)
    if track_age:
        _remember(p, r, i, state, age, score, ahead[0], ahead[1], lookup)
    return s, transmit, delivered, state, cursor, collided


@njit(inline="always")
def _sweep(p, r, lo, hi, k, A, buffer, error, squared, decision, ahead, schedule, channel,
           age, score, flags, phase_system, g, system_sum, x, access, counts, fused,
           candidates, next_counts, choice, pending, estimation, correction):
    """The pipeline of one policy on systems ``lo .. hi - 1`` of run ``r`` at step ``k``.

    Record the cost ``||e_i(k)||^2``, decide the slot (scheduler), apply the threshold
    (trigger), ask the channel (:func:`_stages`), then reset and propagate, and with the
    new squared error in hand prepare step ``k + 1`` (:func:`_look_ahead`). Returns the
    sum of the recorded costs (left to right), the transmissions, the deliveries, the
    collisions, and the look-ahead counts (NaN, above the window, inside it).
    ``decision`` is ``(mode, low, high, cursor, threshold, quota, delta, ranking)`` (the
    threshold and whether the scheduler ranks by a score, in the tuple: an inlined
    function takes fewer than 30 arguments); ``access`` the
    random access's ``(probability, stored)`` (:func:`_stages`); ``ahead`` what step
    ``k + 1`` ranks and counts: ``(score, score index, fuse, window low, window high,
    window scale, block, delta, access probability, channels, count access, dense
    window, exponential draws of the random-priority keys from ``lo`` on)``; ``flags``
    the kernel call's invariants: keep per-system sums, zero reset, channel kind, track
    ages, detecting policies present (their announcements, ``pending``, and estimators
    with models of their own, ``estimation``: :mod:`commsched._fast.detection`;
    ``correction`` is scratch), the phase.
    """
    # (Names inside inlined stages differ from the kernels' own: see advance_replicates.
    # The arrays they write come as arguments, not unpacked from a tuple inside a prange
    # body: numba loses writes of an inlined function to arrays unpacked there. Calls to
    # inlined functions keep fewer than 30 arguments: CPython passes 30 or more as *args,
    # which numba cannot inline.)
    mode, low, high, cursor, threshold, quota, delta, ranking = decision
    reset_zero, detecting = flags[1], flags[4]
    keys = schedule[8]
    est_ids, est_flags, est_pool_A, est_A0, est_states = estimation
    shared = A.shape[0] == 1
    total = 0.0
    sent = 0
    got = 0
    hit = 0
    nan = 0
    above = 0
    inside = 0
    if error.shape[3] == 4:
        M = matrix4(A, 0)
        blend = mode == _THRESHOLD
        for i in range(lo, hi):
            s, transmit, delivered, state, cursor, collided = _stages(
                p, r, i, k, squared, mode, low, high, cursor, threshold, quota, delta,
                ranking, schedule, channel, flags, age, score, ahead, phase_system, g,
                system_sum, access, counts, choice, pending)
            total += s
            sent += transmit
            got += delivered
            hit += collided
            corrected = detecting and estimator_correction(
                p, r, i, error, state, reset_zero, A, 0 if shared else i, est_ids,
                est_flags, est_pool_A, est_A0, est_states, correction)
            if not shared:
                M = matrix4(A, i)
            s = _advance4(error, p, r, i, M, buffer, i - lo, state, reset_zero, blend)
            if corrected:
                s = apply_correction(p, r, i, error, correction)
            squared[p, r, i] = s
            nan, above, inside = _look_ahead(p, r, i, k, s, ahead, keys, squared, score,
                                             fused, candidates, next_counts, choice, lo, nan,
                                             above, inside)
    else:
        for i in range(lo, hi):
            s, transmit, delivered, state, cursor, collided = _stages(
                p, r, i, k, squared, mode, low, high, cursor, threshold, quota, delta,
                ranking, schedule, channel, flags, age, score, ahead, phase_system, g,
                system_sum, access, counts, choice, pending)
            total += s
            sent += transmit
            got += delivered
            hit += collided
            corrected = detecting and estimator_correction(
                p, r, i, error, state, reset_zero, A, 0 if shared else i, est_ids,
                est_flags, est_pool_A, est_A0, est_states, correction)
            s = _advance(error, p, r, i, A, 0 if shared else i, buffer, i - lo, state,
                         reset_zero, x)
            if corrected:
                s = apply_correction(p, r, i, error, correction)
            squared[p, r, i] = s
            nan, above, inside = _look_ahead(p, r, i, k, s, ahead, keys, squared, score,
                                             fused, candidates, next_counts, choice, lo, nan,
                                             above, inside)
    return total, sent, got, hit, nan, above, inside


@njit(inline="always")
def _cyclic_row(k, index, schedule):
    """The ranges ``first .. stop - 1`` of a cyclic table's row at step ``k``."""
    tables, row_start = schedule[2], schedule[3]
    table_row = tables[index, 0] + k % tables[index, 1]
    return row_start[table_row], row_start[table_row + 1]


@njit(inline="always")
def _cyclic_decision(k, index, lo, schedule):
    """``(mode, low, high, cursor)`` of a cyclic table at step ``k`` for systems from
    ``lo`` on: one range is a window, several are walked from the first that reaches lo."""
    range_low, range_high = schedule[4], schedule[5]
    row_first, row_stop = _cyclic_row(k, index, schedule)
    if row_stop - row_first == 1:
        return _WINDOW, range_low[row_first], range_high[row_first], 0
    if row_stop == row_first:
        return _WINDOW, 0, 0, 0
    walk = row_first
    while walk < row_stop and range_high[walk] <= lo:
        walk += 1
    return _RANGES, 0, row_stop, walk


# -- small fleets: replicate-parallel ------------------------------------------------------

@njit(parallel=True, cache=True)
def advance_replicates(first, stop, phase, A, factor, scale, mean, options, schedule, channel,
                       memory, run_edges, group_edges, rng_state, error, squared, step_sum,
                       step_sum_sq, transmit_count, delivered_count, collision_count,
                       first_nonfinite, phase_run, phase_system, system_sum, channels_max,
                       pending, estimation, states, alarm, window_sums, detection, events):
    """Advance steps ``first .. stop - 1`` of one phase; chunks hold whole runs.

    Parameters
    ----------
    first, stop, phase : int
        Steps of the phase and its index.
    A : ndarray, shape (1, n, n) or (N, n, n)
        Transition matrices of the phase (one shared, or one per system).
    factor : ndarray, shape (N, n, n)
        Noise factors; ``scale`` replaces them when ``options[0]`` (isotropic): one
        standard deviation per system, shape (N,), or one for all, shape (1,).
    mean : ndarray, shape (N, n)
        Noise mean, added when ``options[1]``.
    options : ndarray of int64
        isotropic, has a mean, keep ``system_sum``, zero reset, channel kind, track ages.
    schedule : tuple
        ``(plan, delta, tables, row_start, range_low, range_high, lookup)``: the policies'
        plan over steps (see the section comment above).
    channel : tuple
        ``(channel_params, medium, keys)``.
    memory : tuple
        ``(age, score)``, shape (P, R, N): the ages when ``options[5]``, the scores when
        a policy ranks by one other than the squared error (else dummies).
    run_edges : ndarray, shape (chunks + 1,)
        Runs of each chunk; ``rng_state`` (chunks, 4) holds their SFC64 states.
    group_edges : ndarray, shape (groups + 1,)
        Chunks of each group; a thread takes a group and owns its accumulators.
    error, squared : ndarray, shape (P, R, N, n) and (P, R, N)
        State, updated in place.
    step_sum, step_sum_sq, transmit_count, delivered_count, collision_count : ndarray
        Shape (groups, P, T).
    first_nonfinite : ndarray, shape (groups, P)
    phase_run : ndarray, shape (P, R, phases)
    phase_system : ndarray, shape (groups, P, phases, N)
    system_sum : ndarray, shape (groups, P, T, N), or a dummy when not kept
    channels_max : int
        The most channels of a random-access policy (1 when there is none).
    pending, estimation, states, alarm, window_sums, detection
        Change detection, when ``options[6]`` (see :mod:`commsched._fast.detection`):
        announcements still pending (P, R, N), the estimators' own models, the sensors'
        states and CUSUM sums (n + 2, R, N), alarms (R, N), the windows' sums, the
        detectors' models, and the events of complete windows (R, N); dummies otherwise.
    """
    policies, runs, systems, n = error.shape
    # Names distinct from those of the inlined stages: a prange body must not rebind a
    # variable of the enclosing scope (numba would take it for a reduction).
    policy_plan, policy_delta = schedule[0], schedule[1]
    access_probability, access_keys = schedule[7], schedule[8]
    medium_params, medium_state, medium_keys = channel
    ranked_age, ranked_score = memory
    isotropic = options[0] != 0
    has_mean = options[1] != 0
    markov = options[4] == CHANNEL_MARKOV
    sensing = options[6] != 0
    invariants = (options[2] != 0, options[3] != 0, options[4], options[5] != 0, sensing,
                  phase)
    steps = policy_plan.shape[1]
    for g in prange(group_edges.shape[0] - 1):
        buffer = np.empty((n, systems))
        z = np.empty(n)
        x = np.empty(n)
        correction = np.empty(n)
        sensor_scratch = np.empty((3, n))
        decision_work = np.empty((8, n, n))
        top = np.empty(_INSERTION_SLOTS)
        scratch = np.empty(systems)
        # What a cyclic table decides at step k is the same for every run: once per step.
        table_mode = np.zeros(policies, np.int64)
        table_low = np.zeros(policies, np.int64)
        table_high = np.zeros(policies, np.int64)
        table_cursor = np.zeros(policies, np.int64)
        channel_count = np.zeros(channels_max, np.int64)
        # The look-ahead counts serve the large-fleet kernel only: dummies here.
        no_fused = np.zeros((1, 1, 1, 1), np.int64)
        no_candidates = np.zeros((1, 1, 1))
        no_counts = np.zeros(1, np.uint8)
        no_choice = np.zeros((1, 1, 1), np.int32)
        exponential = np.empty(systems)
        for c in range(group_edges[g], group_edges[g + 1]):
            sa, sb, sc, sw = rng_state[c, 0], rng_state[c, 1], rng_state[c, 2], rng_state[c, 3]
            for k in range(first, stop):
                for p in range(policies):
                    if policy_plan[p, k, 0] == CYCLIC:
                        (table_mode[p], table_low[p], table_high[p],
                         table_cursor[p]) = _cyclic_decision(k, policy_plan[p, k, 2], 0,
                                                             schedule)
                following = min(k + 1, steps - 1)
                keyed = _keys_next(policy_plan, following)
                for r in range(run_edges[c], run_edges[c + 1]):
                    sa, sb, sc, sw = _draw_residuals(0, systems, buffer, z, factor, scale, mean,
                                                     isotropic, has_mean, sa, sb, sc, sw)
                    if keyed:
                        _draw_exponentials(exponential, access_keys[2], k + 1, r, 0, systems,
                                           runs, systems)
                    for p in range(policies):
                        quota = 0
                        threshold = 0.0
                        ranking = False
                        shape = policy_plan[p, k, 0]
                        if shape == CYCLIC:
                            mode, low, high, cursor = (table_mode[p], table_low[p],
                                                       table_high[p], table_cursor[p])
                        elif shape == RANDOM_ACCESS:
                            mode, low, high, cursor = _CONTEND, 0, policy_plan[p, k, 1], 0
                            channel_count[:high] = 0
                            _contend(p, r, 0, systems, k, squared, policy_delta[p, k],
                                     access_probability[p, k], high, access_keys,
                                     channel_count)
                        else:
                            low = high = cursor = 0
                            ranking = policy_plan[p, k, 3] != SCORE_SQUARED
                            values = ranked_score[p, r] if ranking else squared[p, r]
                            mode, threshold, quota = _kth_largest(values, policy_plan[p, k, 1],
                                                                  top, scratch)
                        ahead = (policy_plan[p, following, 3], policy_plan[p, following, 2],
                                 False, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 1, False, False,
                                 exponential)
                        total, sent, got, hit, _nan, _above, _inside = _sweep(
                            p, r, 0, systems, k, A, buffer, error, squared,
                            (mode, low, high, cursor, threshold, quota, policy_delta[p, k],
                             ranking), ahead, schedule, channel, ranked_age, ranked_score,
                            invariants, phase_system, g, system_sum, x,
                            (access_probability[p, k], False), channel_count, no_fused,
                            no_candidates, no_counts, no_choice, pending, estimation,
                            correction)
                        run_mean = total / systems
                        step_sum[g, p, k] += run_mean
                        step_sum_sq[g, p, k] += run_mean * run_mean
                        transmit_count[g, p, k] += sent
                        delivered_count[g, p, k] += got
                        collision_count[g, p, k] += hit
                        phase_run[p, r, phase] += run_mean
                        if not np.isfinite(run_mean) and k < first_nonfinite[g, p]:
                            first_nonfinite[g, p] = k
                    if markov:
                        _move_medium(k, r, 0, systems, medium_params, medium_state,
                                     medium_keys, runs, systems)
                    # (np.int64(0), not 0: a literal 0 would make numba compile these
                    # stages a second time, for Literal[int](0).)
                    if sensing and n == 4:
                        detect_range4(k, r, np.int64(0), systems, A, buffer, states, alarm,
                                      window_sums, detection, events, decision_work)
                    elif sensing:
                        detect_range(k, r, np.int64(0), systems, A, buffer, states, alarm,
                                     window_sums, detection, sensor_scratch, events,
                                     decision_work)
            rng_state[c, 0], rng_state[c, 1], rng_state[c, 2], rng_state[c, 3] = sa, sb, sc, sw


# -- large fleets: system-parallel ---------------------------------------------------------

@njit(inline="always")
def _bucket(bits, s):
    """First radix level of a squared error ``s >= 0``: its biased exponent, NaN last."""
    if s != s:
        return NAN_BUCKET
    return np.int64(bits >> _U52)


@njit(parallel=True, cache=True)
def _thresholds(k, runs, system_edges, plan, squared, squared_bits, score, score_bits, mode,
                threshold, quota, hist, candidates, candidate_bits, candidate_count, bucket,
                rank, above):
    """Predictive thresholds of step ``k`` for runs ``runs[0] .. runs[1] - 1``.

    Radix selection, branch-free where it touches the whole fleet: a histogram of the
    exponents per block (parallel), the bucket that holds the K-th largest (per run), the
    values in that bucket collected per block (parallel), then per run a second histogram
    on the next 11 mantissa bits and an exact quickselect among the few values left. Ties
    at the threshold go to the lowest indices: when they outnumber the free slots, each
    block gets its quota in block order. The values ranked are the squared errors or, for
    a policy that ranks by another score, ``score``. The selection of a step whose
    look-ahead window missed (:func:`_fused_select` finds the same threshold and quotas
    where it did not).
    """
    policies, _, systems = squared.shape
    blocks = system_edges.shape[0] - 1
    r0, r1 = runs[0], runs[1]
    span = r1 - r0
    pairs = policies * span
    for b in prange(blocks):
        s0, s1 = system_edges[b], system_edges[b + 1]
        for pr in range(pairs):
            p, r = pr // span, r0 + pr % span
            if plan[p, k, 0] != TOP_K or plan[p, k, 1] >= systems:
                continue
            h = hist[b, pr]
            h[:] = 0
            if plan[p, k, 3] != SCORE_SQUARED:
                for i in range(s0, s1):
                    h[_bucket(score_bits[p, r, i], score[p, r, i])] += 1
            else:
                for i in range(s0, s1):
                    h[_bucket(squared_bits[p, r, i], squared[p, r, i])] += 1
    for pr in prange(pairs):
        p, r = pr // span, r0 + pr % span
        K = plan[p, k, 1]
        if plan[p, k, 0] != TOP_K:
            continue
        if K >= systems:
            mode[p, r] = _EVERYONE
            continue
        total = np.zeros(BUCKETS, np.int64)
        for b in range(blocks):
            total += hist[b, pr]
        if total[NAN_BUCKET] >= K:
            mode[p, r] = _NOBODY
            continue
        wanted = K - total[NAN_BUCKET]        # rank of the threshold among finite values
        higher = 0
        j = NAN_BUCKET - 1
        while higher + total[j] < wanted:
            higher += total[j]
            j -= 1
        mode[p, r] = _THRESHOLD
        bucket[p, r] = j
        rank[p, r] = wanted - higher          # its rank inside the bucket, from the top
        above[p, r] = higher
    for b in prange(blocks):
        s0, s1 = system_edges[b], system_edges[b + 1]
        for pr in range(pairs):
            p, r = pr // span, r0 + pr % span
            if plan[p, k, 0] != TOP_K or mode[p, r] != _THRESHOLD:
                continue
            target = bucket[p, r]
            out = candidates[p, r]
            count = 0
            if plan[p, k, 3] != SCORE_SQUARED:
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
    for pr in prange(pairs):
        p, r = pr // span, r0 + pr % span
        if plan[p, k, 0] != TOP_K or mode[p, r] != _THRESHOLD:
            continue
        K = plan[p, k, 1]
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
        t = _select(values, count, count - wanted)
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
                ranked = score if plan[p, k, 3] != SCORE_SQUARED else squared
                for i in range(system_edges[b], system_edges[b + 1]):
                    if ranked[p, r, i] == t:
                        inside += 1
                quota[b, p, r] = min(inside, free)
                free -= quota[b, p, r]


@njit(parallel=True, cache=True)
def _contention_blocks(k, system_edges, schedule, squared, block_counts):
    """Random access at step ``k``: messages per channel of every random-access policy and
    run, counted per block in parallel (:func:`_sum_counts` adds the blocks up). Used
    where the previous step's pass has not counted them (:func:`_look_ahead`)."""
    policy_plan, policy_delta = schedule[0], schedule[1]    # names: see advance_replicates
    access_probability, access_keys = schedule[7], schedule[8]
    policies, runs, _ = squared.shape
    blocks = system_edges.shape[0] - 1
    for b in prange(blocks):
        for p in range(policies):
            if policy_plan[p, k, 0] != RANDOM_ACCESS:
                continue
            channels = policy_plan[p, k, 1]
            for r in range(runs):
                block_counts[b, p, r, :channels] = 0
                _contend(p, r, system_edges[b], system_edges[b + 1], k, squared,
                         policy_delta[p, k], access_probability[p, k], channels, access_keys,
                         block_counts[b, p, r])


@njit(cache=True)
def _add_counts(total, block_counts, p, r, channels):
    """``total[c]``: the blocks' counts of channel ``c`` of ``(p, r)``, saturating at 2."""
    for c in range(channels):
        total[c] = block_counts[0, p, r, c]
    for b in range(1, block_counts.shape[0]):
        for c in range(channels):
            total[c] = min(total[c] + block_counts[b, p, r, c], np.uint8(2))


@njit(cache=True)
def _sum_counts(which, channels, block_counts, counts):
    """``counts[p, r]``: the blocks' counts added up (saturating at 2) for the policies
    ``p`` with ``which[p]`` and their ``channels[p]`` channels. Serial: a byte per channel
    and block, vectorised; a parallel region of its own cost more on the shared machine
    (it waits for a thread that another process holds)."""
    policies, runs = counts.shape[0], counts.shape[1]
    for p in range(policies):
        if which[p] == 0:
            continue
        for r in range(runs):
            _add_counts(counts[p, r], block_counts, p, r, channels[p])


@njit(parallel=True, cache=True)
def _update_blocks(k, phase, A, factor, scale, mean, options, schedule, channel, memory,
                   system_edges, rng_state, error, squared, mode, threshold, quota,
                   block_sum, block_sent, block_got, block_hit, counts, phase_system,
                   system_sum, window, fuse, fused, candidates, count_next, block_counts,
                   stale, choice, pending, estimation, states, alarm, window_sums, detection,
                   events):
    """The fused pass of step ``k`` over every block of every run (parallel over blocks).

    Besides the step itself it prepares step ``k + 1`` (:func:`_look_ahead`): for the
    pairs ``(p, r)`` with ``fuse[p, r]`` the look-ahead counts ``fused[b, p, r]`` of the
    window ``window[p, r] = (low, high, scale, rho)`` and the candidates inside it (each
    block from its first system's index on); for the policies with ``count_next[p]`` the
    random-access messages per channel, ``block_counts[b, p, r]``, and each system's
    channel, ``choice`` (P, R, N); a random-access policy whose step was counted by
    :func:`_contention_blocks` instead (``stale[p]``) draws its access again.
    """
    policies, runs, systems, n = error.shape
    policy_plan, policy_delta = schedule[0], schedule[1]     # names: see advance_replicates
    access_probability = schedule[7]
    medium_params, medium_state, medium_keys = channel
    ranked_age, ranked_score = memory
    blocks = system_edges.shape[0] - 1
    isotropic = options[0] != 0
    has_mean = options[1] != 0
    markov = options[4] == CHANNEL_MARKOV
    sensing = options[6] != 0
    invariants = (options[2] != 0, options[3] != 0, options[4], options[5] != 0, sensing,
                  phase)
    following = min(k + 1, policy_plan.shape[1] - 1)
    keyed = _keys_next(policy_plan, following)
    key = schedule[8][2]
    for b in prange(blocks):
        s0, s1 = system_edges[b], system_edges[b + 1]
        buffer = np.empty((n, s1 - s0))
        z = np.empty(n)
        x = np.empty(n)
        correction = np.empty(n)
        sensor_scratch = np.empty((3, n))
        decision_work = np.empty((8, n, n))
        exponential = np.empty(s1 - s0)
        for r in range(runs):
            c = r * blocks + b
            state = _draw_residuals(s0, s1, buffer, z, factor, scale, mean, isotropic,
                                    has_mean, rng_state[c, 0], rng_state[c, 1],
                                    rng_state[c, 2], rng_state[c, 3])
            rng_state[c, 0], rng_state[c, 1], rng_state[c, 2], rng_state[c, 3] = state
            if keyed:
                _draw_exponentials(exponential, key, k + 1, r, s0, s1, runs, systems)
            for p in range(policies):
                low = high = cursor = 0
                ranking = False
                shape = policy_plan[p, k, 0]
                if shape == CYCLIC:
                    decision, low, high, cursor = _cyclic_decision(k, policy_plan[p, k, 2], s0,
                                                                   schedule)
                elif shape == RANDOM_ACCESS:
                    decision, high = _CONTEND, policy_plan[p, k, 1]
                else:
                    decision = mode[p, r]
                    ranking = policy_plan[p, k, 3] != SCORE_SQUARED
                fusing = fuse[p, r] != 0
                if fusing:
                    for j in range(FUSED_WIDTH):
                        fused[b, p, r, j] = 0
                counting = count_next[p] != 0
                next_channels = policy_plan[p, following, 1]
                if counting:
                    block_counts[b, p, r, :next_channels] = 0
                ahead = (policy_plan[p, following, 3], policy_plan[p, following, 2], fusing,
                         window[p, r, 0], window[p, r, 1], window[p, r, 2], b,
                         policy_delta[p, following], access_probability[p, following],
                         next_channels, counting, window[p, r, 5] != 0.0, exponential)
                total, sent, got, hit, nan, above, inside = _sweep(
                    p, r, s0, s1, k, A, buffer, error, squared,
                    (decision, low, high, cursor, threshold[p, r], quota[b, p, r],
                     policy_delta[p, k], ranking), ahead, schedule, channel, ranked_age,
                    ranked_score, invariants, phase_system, 0, system_sum, x,
                    (access_probability[p, k], stale[p] == 0), counts[p, r], fused,
                    candidates, block_counts[b, p, r], choice, pending, estimation, correction)
                block_sum[b, p, r] = total
                block_sent[b, p, r] = sent
                block_got[b, p, r] = got
                block_hit[b, p, r] = hit
                if fusing:
                    fused[b, p, r, 0] = nan
                    fused[b, p, r, 1] = above
                    fused[b, p, r, 2] = inside
            if markov:
                _move_medium(k, r, s0, s1, medium_params, medium_state, medium_keys, runs,
                             systems)
            if sensing and n == 4:
                detect_range4(k, r, s0, s1, A, buffer, states, alarm, window_sums,
                              detection, events, decision_work)
            elif sensing:
                detect_range(k, r, s0, s1, A, buffer, states, alarm, window_sums,
                             detection, sensor_scratch, events, decision_work)


@njit(cache=True)
def _fused_select(p, r, slots, system_edges, fused, candidates, window, scratch, ends, mode,
                  threshold, quota):
    """The top-K threshold of ``(p, r)`` from the look-ahead counts, if the window held it.

    The pass before this step counted, per block, the values that are NaN, above the
    window and inside it, by sub-bucket, and kept those inside as candidates (in index
    order within each block). When the threshold (the ``slots - NaN``-th largest finite
    value, as in :func:`_thresholds`) lies inside the window, it is found among the
    candidates of its sub-bucket alone, and the ties at it are counted per block for the
    quotas: the very result of :func:`_thresholds`. Returns whether it found it (if not,
    nothing is written), the candidates and those in the threshold's sub-bucket.
    """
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
        mode[p, r] = _NOBODY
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
            kept += _window_bucket(v, low, scale) == j
        ends[b] = kept
    for m in range(kept):
        scratch[m] = candidates[p, r, m]
    t = _select(scratch, kept, kept - (wanted - higher))
    ties = 0
    for m in range(kept):
        v = candidates[p, r, m]
        higher += v > t
        ties += v == t
    mode[p, r] = _THRESHOLD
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


@njit(cache=True)
def _set_window(p, r, k, plan, mode, threshold, window, fuse, outcome, count, bucket_count,
                systems):
    """The look-ahead window of ``(p, r)`` for step ``k + 1``, around the threshold of step
    ``k``, and whether the pass of step ``k`` fills it (``fuse``).

    ``window[p, r] = (low, high, scale, spread, last threshold, dense)``: the half-width is
    ``_SPREAD_MARGIN`` times the spread, the largest recent step-to-step change of the
    threshold relative to it (decaying by ``_SPREAD_DECAY`` a step; at least the last
    half-width after a miss, ``outcome`` 2; halved when the window held more than a
    sixteenth of the fleet, ``count``, of which the threshold's sub-bucket less than a
    quarter, ``bucket_count``); ``dense`` when it held more than a sixteenth. The
    decisions never depend on the window, only the speed does.
    """
    steps = plan.shape[1]
    fuse[p, r] = 0
    if plan[p, k, 0] != TOP_K or mode[p, r] != _THRESHOLD:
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
    if k + 1 >= steps or plan[p, k + 1, 0] != TOP_K or plan[p, k + 1, 1] >= systems \
            or plan[p, k, 3] != plan[p, k + 1, 3] or plan[p, k, 2] != plan[p, k + 1, 2]:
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


@njit(cache=True)
def _reduce_blocks(k, phase, block_sum, block_sent, block_got, block_hit, step_sum,
                   step_sum_sq, transmit_count, delivered_count, collision_count,
                   first_nonfinite, phase_run, systems):
    """Per-run statistics of step ``k`` from the blocks' partial sums, in block order."""
    blocks, policies, runs = block_sum.shape
    for p in range(policies):
        sent = 0
        got = 0
        hit = 0
        for r in range(runs):
            total = 0.0
            for b in range(blocks):
                total += block_sum[b, p, r]
                sent += block_sent[b, p, r]
                got += block_got[b, p, r]
                hit += block_hit[b, p, r]
            run_mean = total / systems
            step_sum[0, p, k] += run_mean
            step_sum_sq[0, p, k] += run_mean * run_mean
            phase_run[p, r, phase] += run_mean
            if not np.isfinite(run_mean) and k < first_nonfinite[0, p]:
                first_nonfinite[0, p] = k
        transmit_count[0, p, k] += sent
        delivered_count[0, p, k] += got
        collision_count[0, p, k] += hit


@njit(cache=True)
def advance_blocks(first, stop, phase, A, factor, scale, mean, options, schedule, channel,
                   memory, system_edges, run_groups, rng_state, error, squared, squared_bits,
                   mode, threshold, quota, hist, candidates, candidate_count, bucket, rank,
                   above, block_sum, block_sent, block_got, block_hit, block_counts, counts,
                   step_sum, step_sum_sq, transmit_count, delivered_count, collision_count,
                   first_nonfinite, phase_run, phase_system, system_sum, look_ahead, pending,
                   estimation, states, alarm, window_sums, detection, events):
    """Advance steps ``first .. stop - 1`` of one phase; chunks are blocks of one run.

    Arguments as for :func:`advance_replicates`, with ``system_edges`` the blocks, every
    accumulator with a leading axis of length 1, and the selection work arrays: ``hist``
    (blocks, P * runs per group, BUCKETS), ``candidates`` like ``squared``, and per run
    ``mode``, ``threshold``, ``bucket``, ``rank``, ``above`` (P, R), ``quota`` (blocks, P, R).
    ``run_groups`` (groups + 1,) cuts the runs so that ``hist`` stays small.
    ``block_counts`` (blocks, P, R, channels) and ``counts`` (P, R, channels) are uint8.

    ``look_ahead`` is ``(window, fuse, ready, fused, scratch, ends, access_ready, choice,
    tally)``, kept by the caller across phases: each step's pass counts what the next step
    needs (:func:`_look_ahead`), so that a top-K step usually costs no pass of its own
    (:func:`_fused_select`; :func:`_thresholds` where the window missed) and a
    random-access step no counting pass (:func:`_contention_blocks` where it was not
    counted). ``window`` (P, R, 4) float, ``fuse`` and ``ready`` (P, R) int64 (the step
    whose counts ``fused`` (blocks, P, R, FUSED_WIDTH) holds), ``scratch`` (N,),
    ``ends`` (blocks,), ``access_ready`` (P,) int64 (the step ``counts`` is for, per
    policy), ``choice`` (P, R, N) int32 (each system's channel then), ``tally`` (3,)
    int64: top-K selections from the look-ahead, by :func:`_thresholds`, and
    random-access counts from the look-ahead.
    """
    policies, runs, systems, n = error.shape
    plan = schedule[0]
    steps = plan.shape[1]
    score = memory[1]
    score_bits = score.view(np.uint64)
    window, fuse, ready, fused, scratch, ends, access_ready, choice, tally = look_ahead
    outcome = np.zeros((policies, runs), np.int64)
    inside = np.zeros((policies, runs), np.int64)
    in_bucket = np.zeros((policies, runs), np.int64)
    count_next = np.zeros(policies, np.int64)
    stale = np.zeros(policies, np.int64)
    channels = np.zeros(policies, np.int64)
    bounds = np.empty(2, np.int64)
    for k in range(first, stop):
        contention = False
        for p in range(policies):
            stale[p] = 0
            if plan[p, k, 0] == RANDOM_ACCESS:
                channels[p] = plan[p, k, 1]
                if access_ready[p] == k:
                    tally[2] += 1
                else:
                    stale[p] = 1
                    contention = True
        if contention:
            _contention_blocks(k, system_edges, schedule, squared, block_counts)
            _sum_counts(stale, channels, block_counts, counts)
        missed = False
        for p in range(policies):
            for r in range(runs):
                outcome[p, r] = 0
                inside[p, r] = 0
                in_bucket[p, r] = 0
                if plan[p, k, 0] != TOP_K:
                    continue
                if plan[p, k, 1] >= systems:
                    mode[p, r] = _EVERYONE
                    continue
                if ready[p, r] == k:
                    found, inside[p, r], in_bucket[p, r] = _fused_select(
                        p, r, plan[p, k, 1], system_edges, fused, candidates, window, scratch,
                        ends, mode, threshold, quota)
                    if found:
                        outcome[p, r] = 1
                        tally[0] += 1
                        continue
                    outcome[p, r] = 2
                missed = True
        if missed:
            # Every pair again (the found ones come out the same): one pass per group.
            for g in range(run_groups.shape[0] - 1):
                bounds[0], bounds[1] = run_groups[g], run_groups[g + 1]
                _thresholds(k, bounds, system_edges, plan, squared, squared_bits, score,
                            score_bits, mode, threshold, quota, hist, candidates,
                            candidates.view(np.uint64), candidate_count, bucket, rank, above)
            for p in range(policies):
                for r in range(runs):
                    if plan[p, k, 0] == TOP_K and plan[p, k, 1] < systems \
                            and outcome[p, r] != 1:
                        tally[1] += 1
        for p in range(policies):
            for r in range(runs):
                _set_window(p, r, k, plan, mode, threshold, window, fuse, outcome[p, r],
                            inside[p, r], in_bucket[p, r], systems)
            count_next[p] = k + 1 < steps and plan[p, k + 1, 0] == RANDOM_ACCESS
        _update_blocks(k, phase, A, factor, scale, mean, options, schedule, channel, memory,
                       system_edges, rng_state, error, squared, mode, threshold, quota,
                       block_sum, block_sent, block_got, block_hit, counts, phase_system,
                       system_sum, window, fuse, fused, candidates, count_next, block_counts,
                       stale, choice, pending, estimation, states, alarm, window_sums,
                       detection, events)
        _reduce_blocks(k, phase, block_sum, block_sent, block_got, block_hit, step_sum,
                       step_sum_sq, transmit_count, delivered_count, collision_count,
                       first_nonfinite, phase_run, systems)
        for p in range(policies):
            for r in range(runs):
                ready[p, r] = k + 1 if fuse[p, r] != 0 else -1
            if count_next[p] != 0:
                channels[p] = plan[p, k + 1, 1]
                access_ready[p] = k + 1
            else:
                access_ready[p] = -1
        if count_next.any():
            _sum_counts(count_next, channels, block_counts, counts)
