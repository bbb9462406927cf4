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
    two-sided CUSUM and its alarms, the states' step to ``x(k+1)``, the windows' data.

Arrays these functions write come as arguments (never unpacked from a tuple inside a
prange body, where numba would lose the writes); what they only read comes in the tuples
``estimation = (est_id, est_flag, pool_A, A0, states)`` and ``detection = (det_id,
det_flag, window_slot, window_start, A0, inverse_std0, whitening0, mean0, pool_A,
pool_whitening, pool_mean, thresholds, isotropic)``.
"""

from __future__ import annotations

from numba import njit


@njit(inline="always")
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


@njit(inline="always")
def estimator_correction(p, r, i, error, state_delivered, reset_zero, A, a, estimation,
                         corr):
    """Write ``(A(k) - A_model)(x(k) - (1 - d) e(k))`` into ``corr`` for an estimator whose
    model differs from the plant's (with the zero reset: ``x - e``, nothing after a
    delivery); return whether there is one. Call before the kernel's update of ``e``."""
    est_id, est_flag, pool_A, A0, states = estimation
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
        v = states[r, i, 0] if state_delivered else states[r, i, 0] - error[p, r, i, 0]
        acc = d * v
        for m in range(1, n):
            if model < 0:
                d = A[a, j, m] - A0[a0, j, m]
            else:
                d = A[a, j, m] - pool_A[model, j, m]
            v = states[r, i, m] if state_delivered else states[r, i, m] - error[p, r, i, m]
            acc += d * v
        corr[j] = acc
    return True


@njit(inline="always")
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
def detect_range(k, r, lo, hi, A, buffer, states, cusum, alarm, window_data, detection,
                 scratch):
    """The sensors' step on systems ``lo .. hi - 1`` of run ``r`` (residuals ``buffer[i -
    lo]``): test, alarm, move the states to ``x(k+1)``, record open windows."""
    (det_id, det_flag, window_slot, window_start, A0, inverse_std0, whitening0, mean0,
     pool_A, pool_whitening, pool_mean, thresholds, isotropic) = detection
    n = states.shape[2]
    k_up, h_up, k_low, h_low = thresholds[0], thresholds[1], thresholds[2], thresholds[3]
    shared = A.shape[0] == 1
    capacity = window_data.shape[1]
    for i in range(lo, hi):
        row = i - lo
        a = 0 if shared else i
        model = det_id[r, i]
        a0 = i if A0.shape[0] > 1 else 0
        # The residual of the sensor's model (scratch[0]).
        if det_flag[r, i]:
            for j in range(n):
                if model < 0:
                    d = A[a, j, 0] - A0[a0, j, 0]
                else:
                    d = A[a, j, 0] - pool_A[model, j, 0]
                c = d * states[r, i, 0]
                for m in range(1, n):
                    if model < 0:
                        d = A[a, j, m] - A0[a0, j, m]
                    else:
                        d = A[a, j, m] - pool_A[model, j, m]
                    c += d * states[r, i, m]
                scratch[0, j] = buffer[row, j] + c
        else:
            for j in range(n):
                scratch[0, j] = buffer[row, j]
        # Its normalised squared norm.
        if model < 0:
            for j in range(n):
                scratch[1, j] = scratch[0, j] - mean0[i, j]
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
        slot = window_slot[r, i]
        up = cusum[r, i, 0] + s - k_up
        up = up if up > 0 else 0.0
        low = cusum[r, i, 1] + k_low - s
        low = low if low > 0 else 0.0
        raised = slot < 0 and (up > h_up or low > h_low)
        if raised:
            alarm[r, i] = 1
        if slot < 0 and not raised:
            cusum[r, i, 0] = up
            cusum[r, i, 1] = low
        else:
            cusum[r, i, 0] = 0.0
            cusum[r, i, 1] = 0.0
        # The state moves on: x(k+1) = A(k) x(k) + w(k) (scratch[0] reused).
        for j in range(n):
            acc = A[a, j, 0] * states[r, i, 0]
            for m in range(1, n):
                acc += A[a, j, m] * states[r, i, m]
            scratch[0, j] = acc + buffer[row, j]
        for j in range(n):
            states[r, i, j] = scratch[0, j]
        if slot >= 0:
            position = k + 1 - window_start[slot]
            if position < capacity:
                for j in range(n):
                    window_data[slot, position, j] = scratch[0, j]
