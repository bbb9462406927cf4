"""The simulation criterion's compiled path (numba; imported only when it runs).

:func:`commsched.criteria.simulation_criterion_batch` compares round-robin and predictive
triggering on many models of one fleet at once. :func:`phase_means` simulates both schemes
for every replicate of every model and returns what the criterion compares: each run's mean
squared error over the steps after the burn-in, the values that the numpy engine gives as
``result.phase_run_mean[:, :, 1]``.

It is the step pipeline of :mod:`commsched.engine` for this one case (an ideal channel, a
cyclic table of one range per row and the top ``K`` of the squared error), built from the
compiled engine's own stages (:mod:`commsched._fast.kernels`): the slot of each system and
the ties of the top ``K`` are decided as there, and the errors are advanced with the same
operations in the same order, so every error and every transmission equals the numpy
engine's bit for bit. Only the sum over the systems of a step's cost is taken in another
order (left to right here, pairwise in numpy), which moves the means by a few units in the
last place.

The noise is the numpy path's: a model with isotropic noise draws its standard normals
inside the kernel from the SFC64 stream of its seed, in the order of
``standard_normal((steps, replicates, N, n))`` (the kernels' inlined copy of numpy's
ziggurat gives the same numbers), and scales them as numpy does; a model with a full
covariance brings its residuals drawn and multiplied by numpy (``numpy.einsum`` sums the
product in an order of its own, which depends on numpy's vector loops and which a kernel
does not reproduce).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from . import driver, kernels, refuse_stale, source_digest
from .detection import matrix4
from .kernels import (
    _INSERTION_SLOTS,
    _THRESHOLD,
    _WINDOW,
    _advance,
    _advance4,
    _draw_residuals,
    _holds_slot,
    _kth_largest,
)

__all__ = ["LINKED_SOURCES_DIGEST", "check_linked_sources", "linked_sources_digest",
           "phase_means"]

#: SHA-256 of ``kernels.py``, whose stages :func:`phase_means` inlines (``kernels.py``
#: records in turn the digest of ``detection.py``; :func:`commsched._fast.source_digest`
#: says why).
LINKED_SOURCES_DIGEST = "fa35483469c88a37e692355bdc503628b79d303a4bcf5c9bbdb2c51dbe7bbeab"
_linked_checked = [False]


def linked_sources_digest() -> str:
    """The SHA-256 of ``kernels.py`` now (compare :data:`LINKED_SOURCES_DIGEST`)."""
    return source_digest("kernels.py")


def check_linked_sources() -> None:
    """Refuse a stale kernel: one that numba's cache may hold from an older ``kernels.py``
    or ``detection.py``."""
    driver._check_linked_sources(kernels)        # detection.py against kernels.py's record
    if not _linked_checked[0]:
        refuse_stale("criterion.py", "kernels.py", LINKED_SOURCES_DIGEST)
        _linked_checked[0] = True


@njit(parallel=True, cache=True)
def phase_means(A, noise_scale, noise_mean, with_mean, rng_state, given, noise_index, table,
                slots, delta, steps, burn_in, zero_reset, means, first_nonfinite):
    """Simulate round-robin and predictive triggering from zero error for every model.

    Run ``r`` of model ``m`` is replicate ``r`` of its noise; scheme 0 is round-robin
    (row ``k mod L`` of ``table`` holds the slots of step ``k``), scheme 1 predictive
    triggering with ``slots`` slots (ties to the lowest index). A slot holder transmits iff
    ``||e_i(k)||^2 >= delta``; every message is delivered. Threads take models.

    Parameters
    ----------
    A : ndarray, shape (M, N, n, n)
        Each model's transition matrices.
    noise_scale : ndarray, shape (M, N)
        Standard deviations of the models with isotropic noise (rows of the others unused).
    noise_mean : ndarray, shape (M, N, n)
        Noise means of the isotropic models, added where ``with_mean`` (M,) is True.
    rng_state : ndarray of uint64, shape (M, 4)
        SFC64 states ``(a, b, c, counter)`` of the isotropic models' noise streams.
    given : ndarray, shape (G, T, R, N, n)
        The residuals of the models with a full covariance, drawn by numpy.
    noise_index : ndarray of int64, shape (M,)
        Model ``m``'s entry of ``given``, or -1 when it draws its own noise.
    table : ndarray of int64, shape (L, 2)
        Round-robin's slot table: at step ``k`` systems ``table[k mod L, 0] ..
        table[k mod L, 1] - 1`` hold the slots.
    slots : int
        ``K_pred``.
    delta : float
        Trigger threshold.
    steps, burn_in : int
        Horizon ``T`` and the first step of the measured phase (``0 < burn_in < T``).
    zero_reset : bool
        The zero reset (a delivered error becomes 0) instead of the noise reset (it
        becomes the step's residual).
    means : ndarray, shape (2, M, R)
        Out: per scheme and run, the mean over the steps ``burn_in .. T - 1`` of the mean
        over systems of ``||e_i(k)||^2``.
    first_nonfinite : ndarray of int64, shape (M, 2)
        Out: per model and scheme, the first step with a non-finite run mean, else ``T``.
    """
    # (No name of this scope is bound again inside the prange body, the inlined stages'
    # included: numba would take it for a reduction.)
    models, systems, dim = A.shape[0], A.shape[1], A.shape[2]
    replicates = means.shape[2]
    no_factor = np.zeros((1, 1, 1))
    no_ranges = np.zeros(1, np.int64)
    for m in prange(models):
        error = np.zeros((2, replicates, systems, dim))
        squared = np.zeros((2, replicates, systems))
        totals = np.zeros((2, replicates))
        buffer = np.empty((dim, systems))
        z = np.empty(dim)
        x = np.empty(dim)
        top = np.empty(_INSERTION_SLOTS)
        scratch = np.empty(systems)
        model_A = A[m]
        model_scale = noise_scale[m]
        model_mean = noise_mean[m]
        model_has_mean = with_mean[m]
        source = noise_index[m]
        sa, sb, sc, sw = rng_state[m, 0], rng_state[m, 1], rng_state[m, 2], rng_state[m, 3]
        first_nonfinite[m, 0] = first_nonfinite[m, 1] = steps
        for k in range(steps):
            row = k % table.shape[0]
            for r in range(replicates):
                if source >= 0:
                    for i in range(systems):
                        for j in range(dim):
                            buffer[j, i] = given[source, k, r, i, j]
                else:
                    sa, sb, sc, sw = _draw_residuals(0, systems, buffer, z, no_factor,
                                                     model_scale, model_mean, True,
                                                     model_has_mean, sa, sb, sc, sw)
                for p in range(2):
                    if p == 0:
                        mode, low, high, threshold, quota = (_WINDOW, table[row, 0],
                                                             table[row, 1], 0.0, 0)
                    else:
                        mode, threshold, quota = _kth_largest(squared[1, r], slots, top,
                                                              scratch)
                        low = high = 0
                    blend = mode == _THRESHOLD
                    cursor = 0
                    total = 0.0
                    for i in range(systems):
                        s = squared[p, r, i]
                        total += s
                        slot, cursor = _holds_slot(mode, i, low, high, s, threshold, quota,
                                                   cursor, no_ranges, no_ranges)
                        delivered = slot & (s >= delta)
                        if dim == 4:
                            squared[p, r, i] = _advance4(error, p, r, i, matrix4(model_A, i),
                                                         buffer, i, delivered, zero_reset,
                                                         blend)
                        else:
                            squared[p, r, i] = _advance(error, p, r, i, model_A, i, buffer,
                                                        i, delivered, zero_reset, x)
                    run_mean = total / systems
                    if k >= burn_in:
                        totals[p, r] += run_mean
                    if not np.isfinite(run_mean) and k < first_nonfinite[m, p]:
                        first_nonfinite[m, p] = k
        for p in range(2):
            for r in range(replicates):
                means[p, m, r] = totals[p, r] / (steps - burn_in)
