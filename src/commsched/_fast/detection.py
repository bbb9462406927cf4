"""Compiled stages of change detection (numba), inlined into the kernels' step pipeline.

The same floating-point operations, in the same order, as the numpy forms in
:mod:`commsched.detection` (:meth:`~commsched.detection.DetectionRun.consume`,
:meth:`~commsched.detection.DetectionRun.correct`,
:meth:`~commsched.detection.DetectionRun.detect`), so that both engines agree bit for bit:

:func:`consume_announcement`
    the channel stage's delivery of a message that carries part of an announced model
    (no state, no reset);
:func:`estimator_correction`, :func:`apply_correction`
    the propagation of an estimator whose model ``A_model`` differs from the plant's
    ``A(k)``: ``(A(k) - A_model) (x(k) - (1 - d) e(k))`` added to the kernel's update;
:func:`detect_range`
    the sensors' detectors on systems ``lo .. hi - 1`` of one run, after every policy's
    step: the model's residual ``w + (A(k) - A_d) x``, its normalised squared norm, the
    two-sided CUSUM and its alarms, the states' step to ``x(k+1)``, the sums of the
    open windows.

Arrays these functions write come as arguments (never unpacked from a tuple inside a
prange body, where numba would lose the writes); what they only read comes in the tuples
``estimation = (est_id, est_flag, pool_A, A0, sensor)`` and ``detection = (det_id,
det_status, window_slot, window_start, A0, inverse_std0, whitening0, mean0, pool_A,
pool_whitening, pool_mean, thresholds, isotropic, has_mean, window_length, window_stage,
limits)``. ``sensor`` (n + 2, R, N)
holds each sensor's state (the first ``n``) and its CUSUM sums (upper, lower), each
component contiguous over the systems (at an alarm, the upper one holds the alarm step's
statistic until Python has read it); the bits of
``det_status`` say which of ``det_id`` and ``window_slot`` need reading (1: the model's
``A`` differs from the plant's, 2: a re-identified model, 4: a window collects), so that
the common case reads neither. A window complete at a step gets an event (``events``,
written): 1 when :func:`decide_window` dismisses its alarm here, 2 when Python decides.
"""

from __future__ import annotations

import math

from numba import njit

from .stages import matrix4


@njit
def consume_announcement(p, r, i, delivered, pending):
    """Whether a delivered message of system ``i`` carries its state: not while model
    parts are pending (``pending > 0``, one consumed); a pending ``-1`` rides along."""
    if not delivered:
        return False
    left = pending[p, r, i]
    if left > 0:
        pending[p, r, i] = left - 1
        return False
    if left < 0:
        pending[p, r, i] = 0
    return True


@njit
def estimator_correction(p, r, i, error, state_delivered, reset_zero, A, a, est_id,
                         est_flag, pool_A, A0, states, corr):
    """Write ``(A(k) - A_model)(x(k) - (1 - d) e(k))`` into ``corr`` for an estimator whose
    model differs from the plant's (with the zero reset: ``x - e``, nothing after a
    delivery); return whether there is one. Call before the kernel's update of ``e``; the
    arrays are those of ``estimation``, unpacked once by the caller (not per system)."""
    if not est_flag[p, r, i]:
        return False
    if reset_zero and state_delivered:
        return False
    n = error.shape[3]
    model = est_id[p, r, i]
    a0 = i if A0.shape[0] > 1 else 0
    for j in range(n):
        if model < 0:
            d = A[a, j, 0] - A0[a0, j, 0]
        else:
            d = A[a, j, 0] - pool_A[model, j, 0]
        v = states[0, r, i] if state_delivered else states[0, r, i] - error[p, r, i, 0]
        acc = d * v
        for m in range(1, n):
            if model < 0:
                d = A[a, j, m] - A0[a0, j, m]
            else:
                d = A[a, j, m] - pool_A[model, j, m]
            v = states[m, r, i] if state_delivered else states[m, r, i] - error[p, r, i, m]
            acc += d * v
        corr[j] = acc
    return True


@njit
def apply_correction(p, r, i, error, corr):
    """``e += corr`` after the kernel's update; returns the new squared norm."""
    n = error.shape[3]
    for j in range(n):
        error[p, r, i, j] = error[p, r, i, j] + corr[j]
    squared = error[p, r, i, 0] * error[p, r, i, 0]
    for j in range(1, n):
        squared += error[p, r, i, j] * error[p, r, i, j]
    return squared


@njit(inline="always")
def cusum(upper, lower, s, k_up, h_up, k_low, h_low):
    """The two-sided CUSUM's step on a normalised squared norm ``s``: the new sums
    ``(upper, lower)`` and whether either crossed its threshold (the one CUSUM of the
    compiled engine; :class:`commsched.detection.Cusum` is the numpy engine's)."""
    up = upper + s - k_up
    up = up if up > 0 else 0.0
    low = lower + k_low - s
    low = low if low > 0 else 0.0
    return up, low, (up > h_up) | (low > h_low)


@njit
def detect_range(k, r, lo, hi, A, buffer, states, alarm, window_sums, detection, scratch,
                 events, work):
    """The sensors' step on systems ``lo .. hi - 1`` of run ``r`` (residuals ``buffer[:, i -
    lo]``): test, alarm, move the states to ``x(k+1)``, add the transition to the sums of
    open windows (:func:`commsched.identification.window_sums`' layout)."""
    (det_id, det_status, window_slot, window_start, A0, inverse_std0, whitening0, mean0,
     pool_A, pool_whitening, pool_mean, thresholds, isotropic, has_mean, window_length,
     window_stage, limits) = detection
    n = states.shape[0] - 2
    k_up, h_up, k_low, h_low = thresholds[0], thresholds[1], thresholds[2], thresholds[3]
    shared = A.shape[0] == 1
    for i in range(lo, hi):
        row = i - lo
        a = 0 if shared else i
        status = det_status[r, i]
        model = det_id[r, i] if status & 2 else -1
        a0 = i if A0.shape[0] > 1 else 0
        # The residual of the sensor's model (scratch[0]).
        if status & 1:
            for j in range(n):
                if model < 0:
                    d = A[a, j, 0] - A0[a0, j, 0]
                else:
                    d = A[a, j, 0] - pool_A[model, j, 0]
                c = d * states[0, r, i]
                for m in range(1, n):
                    if model < 0:
                        d = A[a, j, m] - A0[a0, j, m]
                    else:
                        d = A[a, j, m] - pool_A[model, j, m]
                    c += d * states[m, r, i]
                scratch[0, j] = buffer[j, row] + c
        else:
            for j in range(n):
                scratch[0, j] = buffer[j, row]
        # Its normalised squared norm.
        if model < 0:
            for j in range(n):
                scratch[1, j] = scratch[0, j] - mean0[i, j] if has_mean else scratch[0, j]
            if isotropic:
                inverse = inverse_std0[i if inverse_std0.shape[0] > 1 else 0]
                for j in range(n):
                    scratch[2, j] = scratch[1, j] * inverse
            else:
                for j in range(n):
                    acc = whitening0[i, j, 0] * scratch[1, 0]
                    for m in range(1, j + 1):
                        acc += whitening0[i, j, m] * scratch[1, m]
                    scratch[2, j] = acc
        else:
            for j in range(n):
                scratch[1, j] = scratch[0, j] - pool_mean[model, j]
            for j in range(n):
                acc = pool_whitening[model, j, 0] * scratch[1, 0]
                for m in range(1, j + 1):
                    acc += pool_whitening[model, j, m] * scratch[1, m]
                scratch[2, j] = acc
        s = scratch[2, 0] * scratch[2, 0]
        for j in range(1, n):
            s += scratch[2, j] * scratch[2, j]
        # The CUSUM; a sensor collecting a window waits.
        slot = window_slot[r, i] if status & 4 else -1
        up, low, crossed = cusum(states[n, r, i], states[n + 1, r, i], s, k_up, h_up,
                                 k_low, h_low)
        raised = slot < 0 and crossed
        if raised:
            alarm[r, i] = 1
        if slot < 0 and not raised:
            states[n, r, i] = up
            states[n + 1, r, i] = low
        else:
            # An alarm leaves its step's statistic, the evidence Python reads and clears.
            states[n, r, i] = s if raised else 0.0
            states[n + 1, r, i] = 0.0
        # The state moves on: x(k+1) = A(k) x(k) + w(k) (scratch[0] reused).
        for j in range(n):
            acc = A[a, j, 0] * states[0, r, i]
            for m in range(1, n):
                acc += A[a, j, m] * states[m, r, i]
            scratch[0, j] = acc + buffer[j, row]
        if slot >= 0:
            for p in range(n):
                for q in range(n):
                    column = p * n + q
                    window_sums[slot, column] += states[p, r, i] * states[q, r, i]
                    window_sums[slot, n * n + column] += states[p, r, i] * scratch[0, q]
                    window_sums[slot, 2 * n * n + column] += scratch[0, p] * scratch[0, q]
            for p in range(n):
                window_sums[slot, 3 * n * n + p] += states[p, r, i]
                window_sums[slot, 3 * n * n + n + p] += scratch[0, p]
            if k + 1 - window_start[slot] == window_length[slot]:
                events[r, i] = _verdict(window_sums, slot, model, i, A0, a0, pool_A,
                                        inverse_std0, isotropic, whitening0,
                                        pool_whitening, mean0, has_mean, pool_mean,
                                        window_length, window_stage, limits, work)
        for j in range(n):
            states[j, r, i] = scratch[0, j]


@njit(inline="always")
def _difference_row(A, a, B, b, j, x0, x1, x2, x3):
    """``sum_m (A[a, j, m] - B[b, j, m]) x_m``, left to right."""
    c = (A[a, j, 0] - B[b, j, 0]) * x0
    c += (A[a, j, 1] - B[b, j, 1]) * x1
    c += (A[a, j, 2] - B[b, j, 2]) * x2
    c += (A[a, j, 3] - B[b, j, 3]) * x3
    return c


@njit(inline="always")
def _whiten4(T, t, u0, u1, u2, u3):
    """``T[t] u`` for a lower-triangular ``T[t]`` (4 x 4), summed left to right."""
    z0 = T[t, 0, 0] * u0
    z1 = T[t, 1, 0] * u0
    z1 += T[t, 1, 1] * u1
    z2 = T[t, 2, 0] * u0
    z2 += T[t, 2, 1] * u1
    z2 += T[t, 2, 2] * u2
    z3 = T[t, 3, 0] * u0
    z3 += T[t, 3, 1] * u1
    z3 += T[t, 3, 2] * u2
    z3 += T[t, 3, 3] * u3
    return z0, z1, z2, z3


@njit(inline="always")
def _accumulate4(window_sums, slot, before, after):
    """Add the transition ``(before, after)`` to a window's sums (``n = 4``)."""
    for p in range(4):
        for q in range(4):
            column = p * 4 + q
            window_sums[slot, column] += before[p] * before[q]
            window_sums[slot, 16 + column] += before[p] * after[q]
            window_sums[slot, 32 + column] += after[p] * after[q]
    for p in range(4):
        window_sums[slot, 48 + p] += before[p]
        window_sums[slot, 52 + p] += after[p]


@njit(inline="always")
def _quiet4(j, M, inverse, W0, W1, W2, W3, X0, X1, X2, X3, GU, GL, AL, ST, k_up, h_up,
            k_low, h_low):
    """:func:`detect_range4`'s step of a sensor with status 0 (the model of step 0, whose
    ``A`` is the plant's, no window), isotropic noise of one scale and no mean, without a
    branch: every value is computed, and a sensor with another status keeps its own. The
    arrays are one-dimensional views over the block's systems (each component of the
    states and of the residuals contiguous), so that the compiler vectorises the loop."""
    quiet = ST[j] == 0
    x0, x1, x2, x3 = X0[j], X1[j], X2[j], X3[j]
    g_up, g_low = GU[j], GL[j]
    w0, w1, w2, w3 = W0[j], W1[j], W2[j], W3[j]
    z0, z1, z2, z3 = w0 * inverse, w1 * inverse, w2 * inverse, w3 * inverse
    s = z0 * z0 + z1 * z1 + z2 * z2 + z3 * z3
    up, low, raised = cusum(g_up, g_low, s, k_up, h_up, k_low, h_low)
    y0 = M[0] * x0 + M[1] * x1 + M[2] * x2 + M[3] * x3 + w0
    y1 = M[4] * x0 + M[5] * x1 + M[6] * x2 + M[7] * x3 + w1
    y2 = M[8] * x0 + M[9] * x1 + M[10] * x2 + M[11] * x3 + w2
    y3 = M[12] * x0 + M[13] * x1 + M[14] * x2 + M[15] * x3 + w3
    X0[j] = y0 if quiet else x0
    X1[j] = y1 if quiet else x1
    X2[j] = y2 if quiet else x2
    X3[j] = y3 if quiet else x3
    GU[j] = (s if raised else up) if quiet else g_up
    GL[j] = (0.0 if raised else low) if quiet else g_low
    AL[j] = AL[j] | (quiet & raised)


@njit
def detect_range4(k, r, lo, hi, A, buffer, states, alarm, window_sums, detection, events,
                  work):
    """:func:`detect_range` for ``n = 4`` with the vectors in registers: the same
    operations in the same order. With isotropic noise of one scale and no mean, the
    sensors with status 0 (nearly all) take a pass of their own, without branches (one
    that the compiler vectorises), and the loop that follows handles the others."""
    (det_id, det_status, window_slot, window_start, A0, inverse_std0, whitening0, mean0,
     pool_A, pool_whitening, pool_mean, thresholds, isotropic, has_mean, window_length,
     window_stage, limits) = detection
    k_up, h_up, k_low, h_low = thresholds[0], thresholds[1], thresholds[2], thresholds[3]
    shared = A.shape[0] == 1
    M = matrix4(A, 0)
    quick = isotropic and inverse_std0.shape[0] == 1 and not has_mean
    if quick:
        inverse = inverse_std0[0]
        X0, X1 = states[0, r, lo:hi], states[1, r, lo:hi]
        X2, X3 = states[2, r, lo:hi], states[3, r, lo:hi]
        GU, GL = states[4, r, lo:hi], states[5, r, lo:hi]
        AL, ST = alarm[r, lo:hi], det_status[r, lo:hi]
        W0, W1, W2, W3 = buffer[0], buffer[1], buffer[2], buffer[3]
        if shared:
            for j in range(hi - lo):
                _quiet4(j, M, inverse, W0, W1, W2, W3, X0, X1, X2, X3, GU, GL, AL, ST, k_up,
                        h_up, k_low, h_low)
        else:
            for j in range(hi - lo):
                _quiet4(j, matrix4(A, lo + j), inverse, W0, W1, W2, W3, X0, X1, X2, X3, GU,
                        GL, AL, ST, k_up, h_up, k_low, h_low)
    for i in range(lo, hi):
        if quick and det_status[r, i] == 0:
            continue
        row = i - lo
        a = 0 if shared else i
        if not shared:
            M = matrix4(A, i)
        status = det_status[r, i]
        model = det_id[r, i] if status & 2 else -1
        x0, x1, x2, x3 = states[0, r, i], states[1, r, i], states[2, r, i], states[3, r, i]
        w0, w1, w2, w3 = buffer[0, row], buffer[1, row], buffer[2, row], buffer[3, row]
        if status & 1:
            if model < 0:
                a0 = i if A0.shape[0] > 1 else 0
                e0 = w0 + _difference_row(A, a, A0, a0, 0, x0, x1, x2, x3)
                e1 = w1 + _difference_row(A, a, A0, a0, 1, x0, x1, x2, x3)
                e2 = w2 + _difference_row(A, a, A0, a0, 2, x0, x1, x2, x3)
                e3 = w3 + _difference_row(A, a, A0, a0, 3, x0, x1, x2, x3)
            else:
                e0 = w0 + _difference_row(A, a, pool_A, model, 0, x0, x1, x2, x3)
                e1 = w1 + _difference_row(A, a, pool_A, model, 1, x0, x1, x2, x3)
                e2 = w2 + _difference_row(A, a, pool_A, model, 2, x0, x1, x2, x3)
                e3 = w3 + _difference_row(A, a, pool_A, model, 3, x0, x1, x2, x3)
        else:
            e0, e1, e2, e3 = w0, w1, w2, w3
        if model < 0:
            if has_mean:
                u0, u1 = e0 - mean0[i, 0], e1 - mean0[i, 1]
                u2, u3 = e2 - mean0[i, 2], e3 - mean0[i, 3]
            else:
                u0, u1, u2, u3 = e0, e1, e2, e3
            if isotropic:
                inverse = inverse_std0[i if inverse_std0.shape[0] > 1 else 0]
                z0, z1, z2, z3 = u0 * inverse, u1 * inverse, u2 * inverse, u3 * inverse
            else:
                z0, z1, z2, z3 = _whiten4(whitening0, i, u0, u1, u2, u3)
        else:
            u0, u1 = e0 - pool_mean[model, 0], e1 - pool_mean[model, 1]
            u2, u3 = e2 - pool_mean[model, 2], e3 - pool_mean[model, 3]
            z0, z1, z2, z3 = _whiten4(pool_whitening, model, u0, u1, u2, u3)
        s = z0 * z0 + z1 * z1 + z2 * z2 + z3 * z3
        slot = window_slot[r, i] if status & 4 else -1
        up, low, crossed = cusum(states[4, r, i], states[5, r, i], s, k_up, h_up, k_low,
                                 h_low)
        raised = slot < 0 and crossed
        if raised:
            alarm[r, i] = 1
        if slot < 0 and not raised:
            states[4, r, i] = up
            states[5, r, i] = low
        else:
            states[4, r, i] = s if raised else 0.0
            states[5, r, i] = 0.0
        y0 = M[0] * x0 + M[1] * x1 + M[2] * x2 + M[3] * x3 + w0
        y1 = M[4] * x0 + M[5] * x1 + M[6] * x2 + M[7] * x3 + w1
        y2 = M[8] * x0 + M[9] * x1 + M[10] * x2 + M[11] * x3 + w2
        y3 = M[12] * x0 + M[13] * x1 + M[14] * x2 + M[15] * x3 + w3
        states[0, r, i], states[1, r, i], states[2, r, i], states[3, r, i] = y0, y1, y2, y3
        if slot >= 0:
            _accumulate4(window_sums, slot, (x0, x1, x2, x3), (y0, y1, y2, y3))
            if k + 1 - window_start[slot] == window_length[slot]:
                events[r, i] = _verdict(window_sums, slot, model, i, A0,
                                        i if A0.shape[0] > 1 else 0, pool_A, inverse_std0,
                                        isotropic, whitening0, pool_whitening, mean0,
                                        has_mean, pool_mean, window_length, window_stage,
                                        limits, work)


@njit(inline="always")
def _verdict(window_sums, slot, model, i, A0, a0, pool_A, inverse_std0, isotropic,
             whitening0, pool_whitening, mean0, has_mean, pool_mean, window_length,
             window_stage, limits, work):
    """The event of a window complete at this step: 1 dismissed here (a first window of
    the configured length whose tests all pass), 2 for Python to decide."""
    if window_stage[slot] != 1 or window_length[slot] != limits[4]:
        return 2
    inverse = inverse_std0[i if inverse_std0.shape[0] > 1 else 0]
    return decide_window(window_sums, slot, model, i, A0, a0, pool_A, inverse, isotropic,
                         whitening0, pool_whitening, mean0, has_mean, pool_mean,
                         window_length[slot], limits, work)


@njit(inline="always")
def _whitening_entry(model, i, p, q, inverse, isotropic, whitening0, pool_whitening):
    """Entry (p, q) of the whitening of system ``i``'s model ``model``."""
    if model >= 0:
        return pool_whitening[model, p, q]
    if isotropic:
        return inverse if p == q else 0.0
    return whitening0[i, p, q]


@njit
def decide_window(sums, slot, model, i, A0, a0, pool_A, inverse, isotropic, whitening0,
                  pool_whitening, mean0, has_mean, pool_mean, length, limits, work):
    """Whether a complete window dismisses its alarm: 1 dismissed, 2 left to Python.

    The three tests of :func:`commsched.detection.select_models` against critical values
    (``limits``: the smallest Wilks ratio, the scale's two bounds, the mean's bound),
    from the window's sums and the model it tests, with explicit formulas (Cholesky
    factors, products of ratios instead of logarithms) that the numpy form
    (:func:`commsched.detection.dismissals`) repeats operation for operation. A window
    whose matrices are not clearly positive definite is left to Python. ``work`` is
    scratch of shape (8, n, n).
    """
    n = work.shape[1]
    nn = n * n
    # work[0] = A, work[1] = A sxy, work[2] = A sxx, work[3] = E0, work[4] = L0,
    # work[5] = Lx, work[6] = theta, work[7] = LE.
    for p in range(n):
        for q in range(n):
            work[0, p, q] = pool_A[model, p, q] if model >= 0 else A0[a0, p, q]
    for p in range(n):
        for q in range(n):
            acc = work[0, p, 0] * sums[slot, nn + q]
            acc2 = work[0, p, 0] * sums[slot, q]
            for m in range(1, n):
                acc += work[0, p, m] * sums[slot, nn + m * n + q]
                acc2 += work[0, p, m] * sums[slot, m * n + q]
            work[1, p, q] = acc
            work[2, p, q] = acc2
    for p in range(n):
        for q in range(p + 1):
            acc = work[2, p, 0] * work[0, q, 0]
            for m in range(1, n):
                acc += work[2, p, m] * work[0, q, m]
            work[3, p, q] = ((sums[slot, 2 * nn + p * n + q] - work[1, p, q]) - work[1, q, p]) \
                + acc
    # Cholesky factors of E0 (work[4]) and of sxx (work[5]).
    for which in range(2):
        target = 4 if which == 0 else 5
        for q in range(n):
            d = work[3, q, q] if which == 0 else sums[slot, q * n + q]
            for m in range(q):
                d -= work[target, q, m] * work[target, q, m]
            if not d > 0.0:
                return 2
            work[target, q, q] = math.sqrt(d)
            for p in range(q + 1, n):
                v = work[3, p, q] if which == 0 else sums[slot, p * n + q]
                for m in range(q):
                    v -= work[target, p, m] * work[target, q, m]
                work[target, p, q] = v / work[target, q, q]
    smallest = largest = work[5, 0, 0]
    for q in range(1, n):
        smallest = min(smallest, work[5, q, q])
        largest = max(largest, work[5, q, q])
    if not (smallest / largest) * (smallest / largest) > limits[5]:
        return 2
    # theta = sxx^-1 sxy, column by column (forward, then back substitution).
    for q in range(n):
        for p in range(n):
            v = sums[slot, nn + p * n + q]
            for m in range(p):
                v -= work[5, p, m] * work[6, m, q]
            work[6, p, q] = v / work[5, p, p]
        for p in range(n - 1, -1, -1):
            v = work[6, p, q]
            for m in range(n - 1, p, -1):
                v -= work[5, m, p] * work[6, m, q]
            work[6, p, q] = v / work[5, p, p]
    # E = syy - sxy' theta (lower triangle, into work[7] first), and its Cholesky factor.
    for p in range(n):
        for q in range(p + 1):
            acc = sums[slot, nn + p] * work[6, 0, q]
            for m in range(1, n):
                acc += sums[slot, nn + m * n + p] * work[6, m, q]
            work[7, p, q] = sums[slot, 2 * nn + p * n + q] - acc
    for q in range(n):
        d = work[7, q, q]
        for m in range(q):
            d -= work[7, q, m] * work[7, q, m]
        if not d > 0.0:
            return 2
        work[7, q, q] = math.sqrt(d)
        for p in range(q + 1, n):
            v = work[7, p, q]
            for m in range(q):
                v -= work[7, p, m] * work[7, q, m]
            work[7, p, q] = v / work[7, q, q]
    ratio = 1.0
    for q in range(n):
        f = work[7, q, q] / work[4, q, q]
        ratio *= f * f
    if not ratio >= limits[0]:
        return 2
    # The residuals' sum t (work[1, 0]), their mean (work[1, 1]) and the mean's offset.
    for p in range(n):
        acc = work[0, p, 0] * sums[slot, 3 * nn]
        for m in range(1, n):
            acc += work[0, p, m] * sums[slot, 3 * nn + m]
        work[1, 0, p] = sums[slot, 3 * nn + n + p] - acc
        work[1, 1, p] = work[1, 0, p] / length
        mu = (pool_mean[model, p] if model >= 0 else (mean0[i, p] if has_mean else 0.0))
        work[1, 2, p] = mu
    scale = 0.0
    spread = 0.0
    for p in range(n):
        for j in range(n):
            for q in range(n):
                e0 = work[3, j, q] if q <= j else work[3, q, j]
                c = ((e0 - work[1, 0, j] * work[1, 2, q]) - work[1, 2, j] * work[1, 0, q]) \
                    + (length * work[1, 2, j]) * work[1, 2, q]
                c2 = e0 - work[1, 0, j] * work[1, 1, q]
                tj = _whitening_entry(model, i, p, j, inverse, isotropic, whitening0,
                                      pool_whitening)
                tq = _whitening_entry(model, i, p, q, inverse, isotropic, whitening0,
                                      pool_whitening)
                scale += (tj * c) * tq
                spread += (tj * c2) * tq
    if not (limits[1] <= scale <= limits[2]):
        return 2
    offset = 0.0
    for p in range(n):
        acc = 0.0
        for j in range(n):
            tj = _whitening_entry(model, i, p, j, inverse, isotropic, whitening0,
                                  pool_whitening)
            acc += tj * (work[1, 1, j] - work[1, 2, j])
        offset += acc * acc
    own = spread / (n * (length - 1))
    if not (length * offset) / (n * own) <= limits[3]:
        return 2
    return 1
