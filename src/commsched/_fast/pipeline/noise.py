"""The residuals of one step: drawn once per run, disturbed by a gust, and applied to
every policy.

A stage of the template of its own, not of :mod:`commsched._fast.stages`: it reads the
configuration's flags as constants, so numba drops the noise cases a configuration does
not have before it compiles (flags passed as arguments to an inlined function are not
dropped until LLVM, after they have been typed and lowered).
"""

from __future__ import annotations

from numba import njit

from commsched._fast.rng import normal, normal4
from commsched._fast.stages import matrix4

from .flags import GUSTS, NOISE_FULL, NOISE_MEAN, STATE_DIM_4


@njit(inline="always")
def draw_residuals(lo, hi, buffer, z, phase, m, a, b, c, counter):
    """Residuals ``L_i z + mu_i`` of systems ``lo .. hi - 1`` of one run of model ``m``
    into ``buffer[:, : hi - lo]`` (component-major, (n, systems): each component contiguous
    over the systems), in the order of :func:`commsched._fast.layout.scale_noise`.

    They are drawn once and then applied to every policy (common random numbers); returns
    the stream's new state.

    Each case has a loop of its own, the record's fields are read before it and the mean
    is added in a pass after the draws. Read inside the loop over systems, a field costs a
    reference count per system, and a branch on the phase there keeps the compiler from
    optimising the loop: the draws of the general configuration took 13x, then 2.8x those
    of the isotropic one, measured alone; now the same. The sums are the same, term by
    term, as before and as numpy's.
    """
    n = buffer.shape[0]
    if NOISE_FULL and not phase.isotropic:
        factor = phase.factor
        uniform = factor.shape[0] == 1                      # one entry: all systems alike
        if STATE_DIM_4:
            shared = matrix4(factor, 0)
            for i in range(lo, hi):
                a, b, c, counter, z0, z1, z2, z3 = normal4(a, b, c, counter)
                L = shared if uniform else matrix4(factor, i)
                buffer[0, i - lo] = L[0] * z0 + L[1] * z1 + L[2] * z2 + L[3] * z3
                buffer[1, i - lo] = L[4] * z0 + L[5] * z1 + L[6] * z2 + L[7] * z3
                buffer[2, i - lo] = L[8] * z0 + L[9] * z1 + L[10] * z2 + L[11] * z3
                buffer[3, i - lo] = L[12] * z0 + L[13] * z1 + L[14] * z2 + L[15] * z3
        else:
            for i in range(lo, hi):
                f = 0 if uniform else i
                for j in range(n):
                    a, b, c, counter, z[j] = normal(a, b, c, counter)
                for j in range(n):
                    acc = factor[f, j, 0] * z[0]
                    for q in range(1, n):
                        acc += factor[f, j, q] * z[q]
                    buffer[j, i - lo] = acc
    else:
        scale = phase.scale[m]
        alike = scale.shape[0] == 1                         # one entry: all systems alike
        if STATE_DIM_4:
            for i in range(lo, hi):
                s = scale[0 if alike else i]
                a, b, c, counter, z0, z1, z2, z3 = normal4(a, b, c, counter)
                buffer[0, i - lo] = z0 * s
                buffer[1, i - lo] = z1 * s
                buffer[2, i - lo] = z2 * s
                buffer[3, i - lo] = z3 * s
        else:
            for i in range(lo, hi):
                s = scale[0 if alike else i]
                for j in range(n):
                    a, b, c, counter, z[j] = normal(a, b, c, counter)
                    buffer[j, i - lo] = z[j] * s
    if NOISE_MEAN and phase.has_mean[m]:
        mean = phase.mean[m]
        for i in range(lo, hi):
            for j in range(n):
                buffer[j, i - lo] += mean[i, j]
    return a, b, c, counter


@njit(inline="always")
def apply_gust(lo, hi, r, buffer, gusts):
    """The gust in force on the residuals of systems ``lo .. hi - 1`` of run ``r`` in
    ``buffer`` (as :func:`draw_residuals` left them): ``w' = g w + c`` on the hit systems,
    the multiply and the add rounded apart, as numpy's :meth:`GustSchedule.apply
    <commsched.systems.gusts.GustSchedule.apply>` does."""
    if not (GUSTS and gusts.active):
        return
    n = buffer.shape[0]
    hit = gusts.hit[r]
    gain, offset, shifted = gusts.gain, gusts.offset, gusts.shifted
    alike = offset.shape[0] == 1
    for i in range(lo, hi):
        if hit[i]:
            for j in range(n):
                buffer[j, i - lo] *= gain
            if shifted:
                o = 0 if alike else i
                for j in range(n):
                    buffer[j, i - lo] += offset[o, j]
