"""The fast path's driver: when it applies, the policy table, and the calls into the kernels.

Only this module imports :mod:`commsched._fast.kernels` (and with it numba), and only when a
simulation takes the fast path, so ``import commsched`` and the CLI stay quick.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .. import progress
from ..channels import IndependentLoss, MarkovLoss
from ..pipeline import ChannelPhase, Statistics
from ..policies.base import Policy, PolicyContext, access_keys, reacts_to_models
from ..policies.shapes import SCORES, CyclicTable, RandomAccess, Segment, TopK
from ..systems.base import Plant
from ..systems.linear import LinearFleet
from . import refuse_stale
from .layout import chunk_states, noise_layout

__all__ = ["Plan", "available", "import_error", "last_tally", "lower_policies",
           "not_applicable", "simulate_compiled"]

#: Memory allowed for the per-group copies of the accumulators (small fleets), and the
#: most groups worth having (threads take groups; a few per thread balance them).
_GROUP_BYTES = 256 << 20
_MAX_GROUPS = 64
#: Memory allowed for the radix histograms of one group of runs (large fleets).
_HISTOGRAM_BYTES = 32 << 20
#: Slices of a phase's steps when progress is reported.
_PROGRESS_SLICES = 50

_kernels: Any = None
_linked_checked = [False]
_import_error: BaseException | None = None
#: Whether this process has said that it compiles the kernels.
_announced = False
_last_tally: list[np.ndarray | None] = [None]
#: Seconds this process spent compiling kernels (not loading them from numba's cache).
_compiling = [0.0]


def compile_seconds() -> float:
    """Seconds this process has spent compiling the kernels so far (loads from numba's
    cache not counted): not the engine's speed, so a run that compiled measures no rate."""
    return _compiling[0]


def last_tally() -> np.ndarray | None:
    """Of the last large-fleet simulation in this process, ``(ahead, full, counted)``: the
    top-K selections taken from the previous step's look-ahead counts, those that needed a
    selection pass of their own, and the random-access steps whose messages the previous
    step's pass counted. For tests and benchmarks: the results never depend on them."""
    return _last_tally[0]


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
            from . import kernels  # numba: compiled on the first run that needs it
        except Exception as exc:  # ImportError, or numba failing on this platform
            _import_error = exc
        else:
            _kernels = kernels
    return _kernels is not None


def import_error() -> BaseException | None:
    """Why the kernels could not be imported, if they could not."""
    available()
    return _import_error


def not_applicable(plant: Plant, policies: Sequence[Policy], states: Sequence[Any],
                   context: PolicyContext, channels: Sequence[ChannelPhase],
                   traces: bool) -> str | None:
    """Why the fast path cannot run this simulation, or None when it can.

    It covers a :class:`~commsched.LinearFleet` (not a subclass, which may change its
    dynamics), policies that lower themselves to the kernels' shapes, and channels of the
    known shapes, without full traces.
    """
    if traces:
        return "full traces (traces=True) are kept by the numpy engine only"
    if type(plant) is not LinearFleet:
        return f"the plant is a {type(plant).__name__}, not a LinearFleet"
    for policy in policies:
        if reacts_to_models(policy):
            return (f"policy {policy.name!r} reacts to re-identified models "
                    "(reidentified()), in Python between steps")
    for policy, state in zip(policies, states, strict=True):
        lowered = policy.lower(context, state)
        if isinstance(lowered, str):
            return f"policy {policy.name!r}: {lowered}"
        for segment in lowered:
            if not isinstance(segment.shape, (CyclicTable, TopK, RandomAccess)):
                return (f"policy {policy.name!r} lowers to a "
                        f"{type(segment.shape).__name__}, which the kernels do not know")
    for phase in channels:
        if phase.shape is not None and not isinstance(phase.shape,
                                                      (IndependentLoss, MarkovLoss)):
            return (f"channel {phase.channel.kind!r} lowers to a "
                    f"{type(phase.shape).__name__}, which the kernels do not know")
    return None


class Plan:
    """The policies as the kernels take them (see the step-pipeline section of
    :mod:`commsched._fast.kernels`): a plan over steps and the tables it points into."""

    def __init__(self, policies: Sequence[Policy], states: Sequence[Any],
                 context: PolicyContext, steps: int) -> None:
        P = len(policies)
        self.plan = np.zeros((P, steps, 4), dtype=np.int64)
        self.delta = np.zeros((P, steps))
        self.access = np.ones((P, steps))
        self.keys = np.ascontiguousarray(access_keys(context), dtype=np.uint64)
        self.contention = False
        tables: list[CyclicTable] = []
        lookups: list[np.ndarray] = []
        self.ranks_age = False      # some segment ranks by a score other than the error
        self.tracks_age = False     # ... by one that follows the ages
        for p, (policy, state) in enumerate(zip(policies, states, strict=True)):
            segments: tuple[Segment, ...] = policy.lower(context, state)
            starts = [s.start for s in segments]
            for segment, start, stop in zip(segments, starts, [*starts[1:], steps],
                                            strict=True):
                if start >= steps:
                    continue
                rows = self.plan[p, start:stop]
                shape = segment.shape
                self.delta[p, start:stop] = segment.delta
                if isinstance(shape, CyclicTable):
                    rows[:, 0] = 0
                    rows[:, 1] = shape.slots
                    rows[:, 2] = len(tables)
                    tables.append(shape)
                elif isinstance(shape, RandomAccess):
                    rows[:, 0] = 2
                    rows[:, 1] = shape.channels
                    self.access[p, start:stop] = shape.access_probability
                    self.contention = True
                else:
                    rows[:, 0] = 1
                    rows[:, 1] = shape.slots
                    rows[:, 3] = SCORES.index(shape.score)
                    if shape.score != "squared_error":
                        self.ranks_age = True
                    if shape.score in ("age", "age_lookup"):
                        self.tracks_age = True
                    if shape.score == "age_lookup":
                        rows[:, 2] = len(lookups)
                        lookups.append(shape.lookup)
        table_rows, row_start, low, high = [], [np.zeros(1, np.int64)], [], []
        first_row = first_range = 0
        for table in tables:
            table_rows.append((first_row, table.cycle))
            row_start.append(table.row_start[1:] + first_range)
            low.append(table.low)
            high.append(table.high)
            first_row += table.cycle
            first_range += table.low.shape[0]
        self.tables = np.array(table_rows or [(0, 1)], dtype=np.int64).reshape(-1, 2)
        self.row_start = np.concatenate(row_start) if tables else np.zeros(2, np.int64)
        self.range_low = np.concatenate(low) if tables else np.zeros(1, np.int64)
        self.range_high = np.concatenate(high) if tables else np.zeros(1, np.int64)
        if lookups:
            width = max(t.shape[0] for t in lookups)
            horizon = max(t.shape[1] for t in lookups)
            stack = np.empty((len(lookups), width, horizon))
            for j, table in enumerate(lookups):
                wide = np.broadcast_to(table, (width, table.shape[1]))
                stack[j, :, :table.shape[1]] = wide
                stack[j, :, table.shape[1]:] = wide[:, -1:]     # beyond H: the last column
            self.lookup = stack
        else:
            self.lookup = np.zeros((1, 1, 1))

    def schedule(self) -> tuple[np.ndarray, ...]:
        """The tuple the kernels take."""
        return (self.plan, self.delta, self.tables, self.row_start, self.range_low,
                self.range_high, self.lookup, self.access, self.keys)

    def initial_score(self, runs: int, systems: int) -> np.ndarray:
        """The score ranked at step 0 (ages zero), shape (P, R, N)."""
        P = self.plan.shape[0]
        score = np.zeros((P, runs, systems))
        for p in range(P):
            if self.plan[p, 0, 3] == 2:
                table = self.lookup[self.plan[p, 0, 2]]
                score[p] = table[:, 0] if table.shape[0] > 1 else table[0, 0]
        return score


def lower_policies(policies: Sequence[Policy], states: Sequence[Any], context: PolicyContext,
                   steps: int) -> Plan:
    """The policies' plan for the kernels (every policy must lower itself)."""
    return Plan(policies, states, context, steps)


def _channel_arrays(phase: ChannelPhase, systems: int) -> tuple[int, np.ndarray]:
    """The kernels' channel kind and parameters (5, 1 or N) of one channel phase."""
    shape = phase.shape
    if shape is None:
        return 0, np.zeros((5, 1))
    if isinstance(shape, IndependentLoss):
        params = np.zeros((5, shape.loss.shape[0]))
        params[0] = shape.loss
        return 1, params
    return 2, np.ascontiguousarray(shape.table(systems))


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
    # The kernels read the mean only when there is one: no (N, n) copy of zeros.
    mean = np.ascontiguousarray(mean, dtype=np.float64) if options[1] else np.zeros((1, n))
    # Always read-only views: a plant may hand out its own arrays read-only (shared
    # models), and numba compiles a kernel anew, for over a minute, for every mix of
    # writeable and read-only arguments.
    return (*(_read_only(array) for array in (A, factor, scale, mean)), options)


def _read_only(array: np.ndarray) -> np.ndarray:
    """A read-only view of ``array`` (no copy)."""
    view = array.view()
    view.flags.writeable = False
    return view


def _cached(kernel: Any, signature: tuple) -> bool | None:
    """Whether numba's disk cache holds ``kernel`` for ``signature`` (None: cannot tell).

    Reads the cache index the way numba's own loader does; numba keeps this API private,
    so any failure means "cannot tell".
    """
    try:
        cache = kernel._cache
        key = cache._index_key(signature, kernel.targetctx.codegen())
        return cache._cache_file._load_index().get(key) is not None
    except Exception:  # noqa: BLE001
        return None


def _prepare(kernel: Any, arguments: tuple) -> None:
    """Compile ``kernel`` for ``arguments`` (or load it from numba's cache) before it runs,
    and tell the user, once, when that means compiling and how long it took."""
    if kernel.overloads:      # (not .signatures: a list built, types hashed, each call)
        return
    signature = tuple(kernel.typeof_pyval(a) for a in arguments)
    global _announced
    cached = _cached(kernel, signature)
    if cached is False and not _announced:
        _announced = True
        progress.note("compiling the simulation kernels (first use; once, then cached) ...")
    started = time.perf_counter()
    misses = sum(kernel.stats.cache_misses.values())
    kernel.compile(signature)
    if sum(kernel.stats.cache_misses.values()) > misses:
        _compiling[0] += time.perf_counter() - started
        progress.note(f"compiled the simulation kernels in {time.perf_counter() - started:.1f} s"
                      f" (cached for later runs in {kernel.stats.cache_path})")


def _call(kernel: Any, first: int, stop: int, rest: tuple,
          advance: Callable[[int], None] | None) -> None:
    """``kernel(first, stop, *rest)``; with ``advance``, in slices of steps, reporting each
    (the kernels keep all their state in the arrays, so the slices give the same bits)."""
    _prepare(kernel, (first, stop, *rest))
    if advance is None:
        kernel(first, stop, *rest)
        return
    step = max(1, -(-(stop - first) // _PROGRESS_SLICES))
    for a in range(first, stop, step):
        b = min(a + step, stop)
        kernel(a, b, *rest)
        advance(b - a)


def _check_linked_sources(kernels: Any) -> None:
    """Refuse stale kernels: numba's cache would reuse kernels compiled from an older
    ``detection.py`` (:func:`commsched._fast.source_digest`)."""
    if not _linked_checked[0]:
        refuse_stale("kernels.py", "detection.py", kernels.LINKED_SOURCES_DIGEST)
        _linked_checked[0] = True


def _detection_arrays(detection: Any) -> tuple:
    """The kernels' detection arguments: ``(pending, estimation, sensor, alarm,
    window_sums, detection, events)`` (see :mod:`commsched._fast.detection`), from a
    :class:`~commsched.detection.DetectionRun` or, for a simulation without detection,
    dummies of the same types."""
    if detection is None:
        ints3 = np.zeros((1, 1, 1), dtype=np.int64)
        floats3 = np.zeros((1, 1, 1))
        estimation = (ints3, np.zeros((1, 1, 1), dtype=np.bool_), floats3, floats3, floats3)
        sensors = (np.zeros((1, 1), np.int64), np.zeros((1, 1), np.uint8),
                   np.zeros((1, 1), np.int64), np.zeros(1, np.int64), floats3, np.zeros(1),
                   floats3, np.zeros((1, 1)), floats3, floats3, np.zeros((1, 1)),
                   np.zeros(4), False, False, np.zeros(1, np.int64), np.zeros(1, np.int64),
                   np.zeros(6))
        return ints3, estimation, floats3, np.zeros((1, 1), np.uint8), np.zeros((1, 1)), \
            sensors, np.zeros((1, 1), np.uint8)
    pool = detection.pool
    estimation = (detection.est_id, detection.est_flag, pool.A, detection.A0,
                  detection.sensor)
    sensors = (detection.det_id, detection.det_status, detection.window_slot,
               detection.window_start, detection.A0, detection.inverse_std0,
               detection.whitening0, detection.mean0, pool.A, pool.whitening, pool.mean,
               detection.thresholds, bool(detection.isotropic), detection.has_mean0,
               detection.window_length, detection.window_stage, detection.limits)
    return (detection.pending, estimation, detection.sensor, detection.alarm,
            detection.window_sums, sensors, detection.events)


def simulate_compiled(plant: LinearFleet, policies: Sequence[Policy], states: Sequence[Any],
                      context: PolicyContext, channels: Sequence[ChannelPhase],
                      channel_context: Any, *, runs: int, steps: int,
                      rng: np.random.Generator, per_system: bool,
                      reset: str = "noise",
                      advance: Callable[[int], None] | None = None,
                      detection: Any = None) -> Statistics:
    """Run the kernels; ``rng`` is the generator the numpy engine hands to ``residuals``.

    The chunk streams are drawn from ``rng`` exactly as ``LinearFleet.residuals`` draws
    them, and the channel outcomes from the same keys as the numpy channel shapes, so both
    engines see the same noise and the same losses. ``advance(steps)`` is called as steps
    finish (the kernels then run in slices of steps; the numbers are the same). With
    ``detection`` (a :class:`~commsched.detection.DetectionRun`) the kernels advance one
    step per call and the run's windows, re-identifications and announcements are handled
    between steps.
    """
    if not available():
        raise ImportError("the compiled engine needs numba") from _import_error
    kernels = _kernels
    _check_linked_sources(kernels)
    P, N, n = len(policies), plant.systems, plant.state_dim
    layout = noise_layout(runs, N)
    rng_state = chunk_states(rng, layout)
    plan = lower_policies(policies, states, context, steps)
    schedule = plan.schedule()
    phases = [entry for entry in plant._noise_phases() if entry[0] < steps]
    starts = [entry[0] for entry in phases]
    stops = [*starts[1:], steps]
    channel_at = {phase.start: phase for phase in channels}
    keys = np.ascontiguousarray(channel_context.keys, dtype=np.uint64)
    memory = (np.zeros((P, runs, N) if plan.tracks_age else (1, 1, 1), dtype=np.int64),
              plan.initial_score(runs, N) if plan.ranks_age else np.zeros((1, 1, 1)))

    error = np.zeros((P, runs, N, n))
    squared = np.zeros((P, runs, N))
    phase_run = np.zeros((P, runs, len(phases)))
    if layout.replicate_parallel:
        # Each group of chunks owns copies of the accumulators: enough groups to keep the
        # threads busy, few enough that the copies stay small (per-system ones are N wide).
        per_group = 8 * P * (4 * steps + len(phases) * N + (steps * N if per_system else 0))
        groups = int(np.clip(_GROUP_BYTES // per_group, 1, min(layout.chunks, _MAX_GROUPS)))
        group_edges = (np.arange(groups + 1) * layout.chunks) // groups
    else:
        groups = 1
    step_sum = np.zeros((groups, P, steps))
    step_sum_sq = np.zeros((groups, P, steps))
    transmit_count = np.zeros((groups, P, steps))
    delivered_count = np.zeros((groups, P, steps))
    collision_count = np.zeros((groups, P, steps))
    channels_max = int(max(1, plan.plan[:, :, 1][plan.plan[:, :, 0] == 2].max(initial=1)))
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
            "block_got": np.zeros((blocks, P, runs), dtype=np.int64),
            "block_hit": np.zeros((blocks, P, runs), dtype=np.int64),
            # Messages per channel saturate at 2 (one message, or a collision): bytes.
            "block_counts": np.zeros((blocks, P, runs, channels_max) if plan.contention
                                     else (1, 1, 1, 1), dtype=np.uint8),
            "counts": np.zeros((P, runs, channels_max) if plan.contention else (1, 1, 1),
                               dtype=np.uint8),
        }
        # What each step's pass prepares for the next (kept across the phases' calls).
        window = np.zeros((P, runs, 6))
        window[:, :, 3] = kernels.SPREAD_START
        window[:, :, 4] = np.nan
        look_ahead = (window, np.zeros((P, runs), dtype=np.int64),
                      np.full((P, runs), -1, dtype=np.int64),
                      np.zeros((blocks, P, runs, kernels.FUSED_WIDTH), dtype=np.int64),
                      np.zeros(N), np.zeros(blocks, dtype=np.int64),
                      np.full(P, -1, dtype=np.int64),
                      np.zeros((P, runs, N) if plan.contention else (1, 1, 1), dtype=np.int32),
                      np.zeros(3, dtype=np.int64))

    channel_kind, channel_params = 0, np.zeros((5, 1))
    medium = np.zeros((1, 1), dtype=np.uint8)
    for j, ((_, parameters, factor, scale), start, stop) in enumerate(
            zip(phases, starts, stops, strict=True)):
        A, factor, scale, mean, options = _phase_arrays(parameters.A, factor, scale,
                                                        parameters.mean)
        if start in channel_at:
            phase = channel_at[start]
            previous = channel_kind
            channel_kind, channel_params = _channel_arrays(phase, N)
            # A Markov medium keeps its state across a change of its parameters.
            if channel_kind == 2 and previous != 2:
                medium = phase.shape.init(channel_context).astype(np.uint8)
        options = np.array([*options[:2], per_system, reset == "zero", channel_kind,
                            plan.tracks_age, detection is not None], dtype=np.int64)
        channel = (channel_params, medium, keys)
        # With detection, one step per call: windows and models change between steps.
        spans = [(start, stop)] if detection is None else [(k, k + 1)
                                                           for k in range(start, stop)]
        for first, last in spans:
            if detection is not None:
                detection.start_step(first)
            sensing = _detection_arrays(detection)
            if layout.replicate_parallel:
                _call(kernels.advance_replicates, first, last, (
                    j, A, factor, scale, mean, options, schedule, channel, memory,
                    layout.run_edges, group_edges, rng_state, error, squared, step_sum,
                    step_sum_sq, transmit_count, delivered_count, collision_count,
                    first_nonfinite, phase_run, phase_system, system_sum, channels_max,
                    *sensing), advance)
            else:
                _call(kernels.advance_blocks, first, last, (
                    j, A, factor, scale, mean, options, schedule, channel, memory,
                    layout.system_edges, run_groups.astype(np.int64), rng_state, error,
                    squared, squared.view(np.uint64), work["mode"], work["threshold"],
                    work["quota"], work["hist"], work["candidates"], work["candidate_count"],
                    work["bucket"], work["rank"], work["above"], work["block_sum"],
                    work["block_sent"], work["block_got"], work["block_hit"],
                    work["block_counts"], work["counts"], step_sum, step_sum_sq,
                    transmit_count, delivered_count, collision_count, first_nonfinite,
                    phase_run, phase_system, system_sum, look_ahead, *sensing), advance)
            if detection is not None:
                detection.finish_step(first)
    if not layout.replicate_parallel:
        _last_tally[0] = look_ahead[-1].copy()

    # Groups are summed in a fixed order: the result does not depend on the threads.
    first = first_nonfinite.min(axis=0)
    return Statistics(
        step_sum=step_sum.sum(axis=0),
        step_sum_sq=step_sum_sq.sum(axis=0),
        transmit_count=transmit_count.sum(axis=0),
        delivered_count=delivered_count.sum(axis=0),
        collision_count=collision_count.sum(axis=0),
        phase_run=phase_run,
        phase_system=phase_system.sum(axis=0),
        system_sum=system_sum.sum(axis=0) if per_system else None,
        diverged_step=np.where(first < steps, first, -1),
    )
