"""The fast path's driver: when it applies, the policy table, and the calls into the kernels.

Only this module imports :mod:`commsched._fast.kernels` (and with it numba), and only when a
simulation takes the fast path, so ``import commsched`` and the CLI stay quick.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..engine import Statistics
from ..policies.adaptive import Adaptive
from ..policies.base import Policy
from ..policies.schedulers import Predictive, RoundRobin
from ..systems.base import Plant
from ..systems.linear import LinearFleet
from .layout import chunk_states, noise_layout

__all__ = ["available", "import_error", "not_applicable", "policy_table",
           "simulate_compiled"]

#: Memory allowed for the per-group copies of the accumulators (small fleets), and the
#: most groups worth having (threads take groups; a few per thread balance them).
_GROUP_BYTES = 256 << 20
_MAX_GROUPS = 64
#: Memory allowed for the radix histograms of one group of runs (large fleets).
_HISTOGRAM_BYTES = 32 << 20

_kernels: Any = None
_import_error: BaseException | None = None


def available() -> bool:
    """Whether the compiled kernels can be imported (numba present and working)."""
    global _kernels, _import_error
    if _kernels is None and _import_error is None:
        # The large-fleet kernel opens a few short parallel regions per step. Threads that
        # spin between them (OpenMP's default) take the CPU from the threads that work
        # whenever the machine is busy or its cores are shared: measured on the 2-core
        # machine, 1.4e7 system-steps/s with spinning against 6.5e7 with passive waiting.
        # Read by the OpenMP runtime when numba first starts it; a user's setting wins.
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        try:
            from . import kernels
        except Exception as exc:  # ImportError, or numba failing on this platform
            _import_error = exc
        else:
            _kernels = kernels
    return _kernels is not None


def import_error() -> BaseException | None:
    """Why the kernels could not be imported, if they could not."""
    available()
    return _import_error


def not_applicable(plant: Plant, policies: Sequence[Policy], traces: bool) -> str | None:
    """Why the fast path cannot run this simulation, or None when it can.

    It covers what the kernels implement exactly: a :class:`~commsched.LinearFleet` (not a
    subclass, which may change its dynamics) and the built-in round-robin, predictive and
    adaptive policies (not subclasses, which may change the rules), without full traces.
    """
    if traces:
        return "full traces (traces=True) are kept by the numpy engine only"
    if type(plant) is not LinearFleet:
        return f"the plant is a {type(plant).__name__}, not a LinearFleet"
    for policy in policies:
        if type(policy) in (RoundRobin, Predictive):
            continue
        if (type(policy) is Adaptive and type(policy.round_robin) is RoundRobin
                and type(policy.predictive) is Predictive):
            continue
        return (f"policy {policy.name!r} is a {type(policy).__name__}; the compiled engine "
                "knows RoundRobin, Predictive and Adaptive")
    return None


def policy_table(policies: Sequence[Policy], states: Sequence[Any],
                 steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The policies as tables over steps: ``kind`` (0 round-robin, 1 predictive), ``slots``
    and ``delta``, each of shape (P, T). An adaptive policy is the schedule of the schemes
    it chose (its decisions are all taken in ``init``)."""
    P = len(policies)
    kind = np.zeros((P, steps), dtype=np.int64)
    slots = np.zeros((P, steps), dtype=np.int64)
    delta = np.zeros((P, steps))
    for p, (policy, state) in enumerate(zip(policies, states, strict=True)):
        if isinstance(policy, Adaptive):
            starts = [int(s) for s in state.steps]
            pieces = [(start, stop, policy.scheme_at(start, state)) for start, stop
                      in zip(starts, [*starts[1:], steps], strict=True) if start < steps]
        else:
            pieces = [(0, steps, policy)]
        for start, stop, scheme in pieces:
            kind[p, start:stop] = 0 if isinstance(scheme, RoundRobin) else 1
            slots[p, start:stop] = scheme.slots
            delta[p, start:stop] = scheme.delta
    return kind, slots, delta


def _phase_arrays(A: np.ndarray, factor: np.ndarray, scale: np.ndarray | None,
                  mean: np.ndarray) -> tuple[np.ndarray, ...]:
    """One phase's model as the kernels take it: ``A`` (1 or N, n, n), ``factor``,
    ``scale``, ``mean`` (C-contiguous float64) and ``options`` (isotropic, has a mean,
    keep per-system sums)."""
    A = np.ascontiguousarray(A[None] if A.ndim == 2 else A, dtype=np.float64)
    options = np.array([scale is not None, bool(np.any(mean)), False], dtype=np.int64)
    n = factor.shape[-1]
    if scale is None:
        factor = np.ascontiguousarray(factor, dtype=np.float64)
        scale = np.zeros(1)
    else:
        # Isotropic noise needs only the standard deviations: skip the (N, n, n) factor,
        # which a LinearFleet may store in a non-contiguous layout (a copy of 128 MB at
        # N = 1e6).
        factor = np.zeros((1, n, n))
        scale = np.ascontiguousarray(scale, dtype=np.float64)
        if np.all(scale == scale[0]):
            scale = scale[:1].copy()      # one variance for all: one stream less to read
    return A, factor, scale, np.ascontiguousarray(mean, dtype=np.float64), options


def simulate_compiled(plant: LinearFleet, policies: Sequence[Policy], states: Sequence[Any],
                      *, runs: int, steps: int, rng: np.random.Generator,
                      per_system: bool) -> Statistics:
    """Run the kernels; ``rng`` is the generator the numpy engine hands to ``residuals``.

    The chunk streams are drawn from ``rng`` exactly as ``LinearFleet.residuals`` draws
    them, so both engines see the same noise.
    """
    if not available():
        raise ImportError("the compiled engine needs numba") from _import_error
    kernels = _kernels
    P, N, n = len(policies), plant.systems, plant.state_dim
    layout = noise_layout(runs, N)
    rng_state = chunk_states(rng, layout)
    kind, slots, delta = policy_table(policies, states, steps)
    phases = [entry for entry in plant._noise_phases() if entry[0] < steps]
    starts = [entry[0] for entry in phases]
    stops = [*starts[1:], steps]

    error = np.zeros((P, runs, N, n))
    squared = np.zeros((P, runs, N))
    phase_run = np.zeros((P, runs, len(phases)))
    if layout.replicate_parallel:
        # Each group of chunks owns copies of the accumulators: enough groups to keep the
        # threads busy, few enough that the copies stay small (per-system ones are N wide).
        per_group = 8 * P * (3 * steps + len(phases) * N + (steps * N if per_system else 0))
        groups = int(np.clip(_GROUP_BYTES // per_group, 1, min(layout.chunks, _MAX_GROUPS)))
        group_edges = (np.arange(groups + 1) * layout.chunks) // groups
    else:
        groups = 1
    step_sum = np.zeros((groups, P, steps))
    step_sum_sq = np.zeros((groups, P, steps))
    transmit_count = np.zeros((groups, P, steps))
    first_nonfinite = np.full((groups, P), steps, dtype=np.int64)
    phase_system = np.zeros((groups, P, len(phases), N))
    system_sum = np.zeros((groups, P, steps, N) if per_system else (1, 1, 1, 1))

    if not layout.replicate_parallel:
        blocks = layout.system_blocks
        per_group = max(1, _HISTOGRAM_BYTES // (8 * blocks * P * kernels.BUCKETS))
        run_groups = np.unique(np.minimum(np.arange(0, runs + per_group, per_group), runs))
        work = {
            "mode": np.zeros((P, runs), dtype=np.int64),
            "threshold": np.zeros((P, runs)),
            "quota": np.zeros((blocks, P, runs), dtype=np.int64),
            "hist": np.zeros((blocks, P * min(per_group, runs), kernels.BUCKETS),
                             dtype=np.int64),
            "candidates": np.zeros((P, runs, N)),
            "candidate_count": np.zeros((blocks, P * min(per_group, runs)), dtype=np.int64),
            "bucket": np.zeros((P, runs), dtype=np.int64),
            "rank": np.zeros((P, runs), dtype=np.int64),
            "above": np.zeros((P, runs), dtype=np.int64),
            "block_sum": np.zeros((blocks, P, runs)),
            "block_sent": np.zeros((blocks, P, runs), dtype=np.int64),
        }

    for j, ((_, parameters, factor, scale), start, stop) in enumerate(
            zip(phases, starts, stops, strict=True)):
        A, factor, scale, mean, options = _phase_arrays(parameters.A, factor, scale,
                                                        parameters.mean)
        options[2] = per_system
        if layout.replicate_parallel:
            kernels.advance_replicates(
                start, stop, j, A, factor, scale, mean, options, kind, slots, delta,
                layout.run_edges, group_edges, rng_state, error, squared, step_sum,
                step_sum_sq, transmit_count, first_nonfinite, phase_run, phase_system,
                system_sum)
        else:
            kernels.advance_blocks(
                start, stop, j, A, factor, scale, mean, options, kind, slots, delta,
                layout.system_edges, run_groups.astype(np.int64), rng_state, error, squared,
                squared.view(np.uint64), work["mode"], work["threshold"], work["quota"],
                work["hist"], work["candidates"], work["candidate_count"], work["bucket"],
                work["rank"], work["above"], work["block_sum"], work["block_sent"],
                step_sum, step_sum_sq, transmit_count, first_nonfinite, phase_run,
                phase_system, system_sum)

    # Groups are summed in a fixed order: the result does not depend on the threads.
    first = first_nonfinite.min(axis=0)
    return Statistics(
        step_sum=step_sum.sum(axis=0),
        step_sum_sq=step_sum_sq.sum(axis=0),
        transmit_count=transmit_count.sum(axis=0),
        phase_run=phase_run,
        phase_system=phase_system.sum(axis=0),
        system_sum=system_sum.sum(axis=0) if per_system else None,
        diverged_step=np.where(first < steps, first, -1),
    )
