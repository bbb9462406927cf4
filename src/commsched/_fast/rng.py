"""Random numbers of the compiled kernels: numpy's streams, inlined (numba).

:func:`normal` is numpy's ziggurat (``random_standard_normal``) on an inlined SFC64, so a
kernel's draws equal ``numpy.random.Generator(SFC64).standard_normal`` bit for bit; the
test suite checks the stream (:func:`standard_normals`). :func:`channel_uniform` is the
SplitMix64 hash of :func:`commsched.channels.channel_uniforms`, and :func:`exponential` the
``-ln(1 - u)`` of :func:`commsched.policies.shapes.exponentials`: the same bits as their
numpy forms, so both engines see the same channel outcomes and random-priority keys.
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
_U27 = np.uint64(27)
_U30 = np.uint64(30)
_U31 = np.uint64(31)
_U40 = np.uint64(40)
_U52 = np.uint64(52)
_LOW8 = np.uint64(0xFF)
MANTISSA = np.uint64(0x000FFFFFFFFFFFFF)
_ONE_BITS = np.uint64(0x3FF0000000000000)      # the bits of 1.0
TO_DOUBLE = 1.0 / 9007199254740992.0

# -ln(1 - u) for the random-priority draws, with the numpy form's constants.
_LG1, _LG2, _LG3, _LG4, _LG5, _LG6, _LG7 = _LG


@njit(inline="always")
def sfc64(a, b, c, counter):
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
                a, b, c, counter, u = sfc64(a, b, c, counter)
                xx = -_INV_R * math.log1p(-float(u >> _U11) * TO_DOUBLE)
                a, b, c, counter, u = sfc64(a, b, c, counter)
                yy = -math.log1p(-float(u >> _U11) * TO_DOUBLE)
                if yy + yy > xx * xx:
                    if (rabs >> _U8) & _U1:
                        return a, b, c, counter, -(_R + xx)
                    return a, b, c, counter, _R + xx
        a, b, c, counter, u = sfc64(a, b, c, counter)
        if ((_FI[idx - 1] - _FI[idx]) * (float(u >> _U11) * TO_DOUBLE)
                + _FI[idx]) < math.exp(-0.5 * x * x):
            return a, b, c, counter, x
        # Rejected in the wedge: start over with a fresh word.
        a, b, c, counter, r = sfc64(a, b, c, counter)
        idx = r & _LOW8
        r >>= _U8
        rabs = (r >> _U1) & MANTISSA
        x = float(rabs) * _WI[idx]
        if r & _U1:
            x = -x
        if rabs < _KI[idx]:
            return a, b, c, counter, x


@njit(inline="always")
def normal(a, b, c, counter):
    """A standard normal by numpy's ziggurat (``random_standard_normal``), same draws.

    One 64-bit word gives the layer (8 bits), the sign (1 bit) and the abscissa (52 bits);
    it is accepted at once unless it falls outside the layer's rectangle core.
    """
    a, b, c, counter, r = sfc64(a, b, c, counter)
    idx = r & _LOW8
    r >>= _U8
    rabs = (r >> _U1) & MANTISSA
    x = float(rabs) * _WI[idx]
    if r & _U1:
        x = -x
    if rabs < _KI[idx]:
        return a, b, c, counter, x
    return _normal_rare(a, b, c, counter, idx, rabs, x)


@njit(inline="always")
def normal4(a, b, c, counter):
    """Four standard normals from the stream (a system's draws when ``n = 4``)."""
    a, b, c, counter, z0 = normal(a, b, c, counter)
    a, b, c, counter, z1 = normal(a, b, c, counter)
    a, b, c, counter, z2 = normal(a, b, c, counter)
    a, b, c, counter, z3 = normal(a, b, c, counter)
    return a, b, c, counter, z0, z1, z2, z3


@njit
def standard_normals(state, out):
    """Fill ``out`` with standard normals from the SFC64 ``state`` (updated in place).

    Equal to ``numpy.random.Generator(SFC64)`` started from the same state; used by the
    tests to check the inlined generator (compiled on first use, not cached: a second).
    """
    a, b, c, counter = state[0], state[1], state[2], state[3]
    for i in range(out.size):
        a, b, c, counter, out[i] = normal(a, b, c, counter)
    state[0], state[1], state[2], state[3] = a, b, c, counter


@njit(parallel=True)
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
            a, b, s, counter, x = normal(a, b, s, counter)
            partial += x
        states[c, 0], states[c, 1], states[c, 2], states[c, 3] = a, b, s, counter
        total += partial
    return total


@njit(inline="always")
def channel_uniform(key, k, r, i, runs, systems):
    """The uniform number of message ``(k, r, i)``: element ``((k + 1) R + r) N + i`` of
    the SplitMix64 stream ``key`` (as :func:`commsched.channels.channel_uniforms`)."""
    c = (np.uint64(k + 1) * np.uint64(runs) + np.uint64(r)) * np.uint64(systems) \
        + np.uint64(i)
    z = key + c * _GOLDEN
    z = (z ^ (z >> _U30)) * _MIX1
    z = (z ^ (z >> _U27)) * _MIX2
    z = z ^ (z >> _U31)
    return float(z >> _U11) * TO_DOUBLE


@intrinsic
def float_bits(typingctx, x):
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
def exponential(u):
    """``-ln(1 - u)`` in the arithmetic of :func:`commsched.policies.shapes.exponentials`
    (an exact frexp and fdlibm's polynomial: the same bits as the numpy form)."""
    # 1 - u is a normal number in (0, 1]: its mantissa in [1, 2) from the bits, then into
    # [sqrt(1/2), sqrt(2)) as the numpy form does from frexp's [1/2, 1).
    bits = float_bits(1.0 - u)
    mantissa = _bits_float((bits & MANTISSA) | _ONE_BITS)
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
def draw_exponentials(out, key, k, r, lo, hi, runs, systems):
    """``out[i - lo]``: the exponential of the uniform of ``(k, r, i)`` in stream ``key``
    for systems ``lo .. hi - 1``, the draws of the random-priority keys of step ``k``.

    A loop of its own, without branches, so that the compiler vectorises the hash and the
    logarithm (in the pass over the systems they were a long chain of latency per system);
    the same operations per element, so the same bits."""
    for i in range(lo, hi):
        out[i - lo] = exponential(channel_uniform(key, k, r, i, runs, systems))
