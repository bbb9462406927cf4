"""The fast path's driver: when it applies, the policies' plan, and the calls into the kernels.

Only this module reaches the kernels (and with them numba), and only when a simulation
takes the fast path, so ``import commsched`` and the CLI stay quick. A run's kernels are
specialised to it (:mod:`commsched._fast.specialise`): :func:`configuration` reads off the
stages it needs.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from .. import progress
from ..channels import IndependentLoss, MarkovLoss
from ..errors import is_uniform
from ..pipeline import ChannelPhase, Statistics
from ..policies.base import Policy, PolicyContext, access_keys, reacts_to_models
from ..policies.shapes import CyclicTable, PerRun, RandomAccess, Segment, TopK
from ..systems.base import Plant
from ..systems.gusts import GustSchedule
from ..systems.linear import LinearFleet
from . import specialise
from .codes import (
    CHANNEL_IDEAL,
    CHANNEL_INDEPENDENT,
    CHANNEL_MARKOV,
    CYCLIC,
    PLAN_COLUMNS,
    PLAN_INDEX,
    PLAN_SCORE,
    PLAN_SHAPE,
    PLAN_SLOTS,
    RANDOM_ACCESS,
    SCORE_AGE,
    SCORE_CODES,
    SCORE_LOOKUP,
    SCORE_RANDOM,
    SCORE_SQUARED,
    TOP_K,
)
from .layout import chunk_states, noise_layout
from .records import (
    Accumulators,
    Blocks,
    BlockSums,
    BlockWork,
    ChannelStage,
    Detection,
    Estimation,
    Gusts,
    LookAhead,
    Memory,
    Options,
    Phase,
    Replicates,
    Schedule,
    Selection,
    Sensors,
    State,
)
from .specialise import Configuration

__all__ = ["Plan", "available", "compile_seconds", "configuration", "import_error",
           "last_tally", "lower_policies", "not_applicable", "simulate_compiled",
           "simulate_models"]

#: Memory allowed for the per-group copies of the accumulators (small fleets), and the
#: most groups worth having (threads take groups; a few per thread balance them).
_GROUP_BYTES = 256 << 20
_MAX_GROUPS = 64
#: Memory allowed for the radix histograms of one group of runs (large fleets).
_HISTOGRAM_BYTES = 32 << 20
#: Slices of a phase's steps when progress is reported.
_PROGRESS_SLICES = 50

_import_error: BaseException | None = None
_imported = [False]
#: Whether this process has said that it compiles kernels.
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
    selection pass of their own, and the random-access steps (per policy and run) whose
    messages the previous step's pass counted. For tests and benchmarks: the results never
    depend on them."""
    return _last_tally[0]


def available() -> bool:
    """Whether the compiled kernels can be used (numba present and working)."""
    global _import_error
    if not _imported[0] and _import_error is None:
        # The large-fleet kernel opens a few short parallel regions per step. Threads that
        # spin between them (OpenMP's default) take the CPU from the threads that work
        # whenever the machine is busy or its cores are shared: measured on the 2-core
        # machine, 1.4e7 system-steps/s with spinning against 6.5e7 with passive waiting.
        # Read by the OpenMP runtime when numba first starts it; a user's setting wins.
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        try:
            # numba: the kernels' building blocks; the kernels themselves compile on the
            # first run that needs their configuration.
            from . import detection, rng, selection, stages  # noqa: F401
        except Exception as exc:  # ImportError, or numba failing on this platform
            _import_error = exc
        else:
            _imported[0] = True
    return _imported[0]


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
    for policy, state in zip(policies, states, strict=True):
        lowered = policy.lower(context, state)
        if isinstance(lowered, str):
            return f"policy {policy.name!r}: {lowered}"
        if reacts_to_models(policy) and not isinstance(lowered, PerRun):
            # Its state changes between steps; only a choice per run reaches the kernels.
            return (f"policy {policy.name!r} reacts to re-identified models "
                    "(reidentified()), in Python between steps")
        for segments in (lowered.candidates if isinstance(lowered, PerRun) else (lowered,)):
            for segment in segments:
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
    """The policies as the kernels take them: one plan row per policy over the steps (one
    per candidate of a policy that chooses per run, :class:`~commsched.policies.shapes.
    PerRun`), and the tables its rows point into (:class:`commsched._fast.records.Schedule`).
    """

    def __init__(self, lowered: Sequence[Sequence[Segment] | PerRun], keys: np.ndarray,
                 steps: int) -> None:
        #: Each policy's first plan row, and the candidate of each run (None: one row).
        self.first_row: list[int] = []
        self.choice: list[np.ndarray | None] = []
        flat: list[Sequence[Segment]] = []
        for entry in lowered:
            self.first_row.append(len(flat))
            if isinstance(entry, PerRun):
                flat.extend(entry.candidates)
                self.choice.append(np.asarray(entry.choice, dtype=np.int64))
            else:
                flat.append(entry)
                self.choice.append(None)
        lowered = flat
        rows = len(lowered)
        self.plan = np.zeros((rows, steps, PLAN_COLUMNS), dtype=np.int64)
        self.delta = np.zeros((rows, steps))
        self.access = np.ones((rows, steps))
        self.keys = np.ascontiguousarray(keys, dtype=np.uint64)
        tables: list[CyclicTable] = []
        lookups: list[np.ndarray] = []
        for p, segments in enumerate(lowered):
            starts = [s.start for s in segments]
            for segment, start, stop in zip(segments, starts, [*starts[1:], steps],
                                            strict=True):
                if start >= steps:
                    continue
                cells = self.plan[p, start:stop]
                shape = segment.shape
                self.delta[p, start:stop] = segment.delta
                if isinstance(shape, CyclicTable):
                    cells[:, PLAN_SHAPE] = CYCLIC
                    cells[:, PLAN_SLOTS] = shape.slots
                    cells[:, PLAN_INDEX] = len(tables)
                    tables.append(shape)
                elif isinstance(shape, RandomAccess):
                    cells[:, PLAN_SHAPE] = RANDOM_ACCESS
                    cells[:, PLAN_SLOTS] = shape.channels
                    self.access[p, start:stop] = shape.access_probability
                else:
                    cells[:, PLAN_SHAPE] = TOP_K
                    cells[:, PLAN_SLOTS] = shape.slots
                    cells[:, PLAN_SCORE] = SCORE_CODES[shape.score]
                    if shape.score == "age_lookup":
                        cells[:, PLAN_INDEX] = len(lookups)
                        lookups.append(shape.lookup)
        self.cycle_ranges = max((int(np.diff(t.row_start).max(initial=0)) for t in tables),
                                default=0)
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

    def _uses(self, column: int, value: int, shape: int = TOP_K) -> bool:
        return bool(np.any((self.plan[:, :, PLAN_SHAPE] == shape)
                           & (self.plan[:, :, column] == value)))

    @property
    def contention(self) -> bool:
        """Whether some row is random access."""
        return bool(np.any(self.plan[:, :, PLAN_SHAPE] == RANDOM_ACCESS))

    @property
    def ranks_age(self) -> bool:
        """Whether some row ranks by a score other than the squared error."""
        return bool(np.any((self.plan[:, :, PLAN_SHAPE] == TOP_K)
                           & (self.plan[:, :, PLAN_SCORE] != SCORE_SQUARED)))

    @property
    def tracks_age(self) -> bool:
        """Whether some row ranks by a score that follows the ages."""
        return self._uses(PLAN_SCORE, SCORE_AGE) or self._uses(PLAN_SCORE, SCORE_LOOKUP)

    @property
    def channels_max(self) -> int:
        """The most channels of a random-access row (1 when there is none)."""
        access = self.plan[:, :, PLAN_SHAPE] == RANDOM_ACCESS
        return int(max(1, self.plan[:, :, PLAN_SLOTS][access].max(initial=1)))

    def rows(self, p: int, choice: np.ndarray | None = None) -> np.ndarray | int:
        """The plan rows policy ``p`` follows: its one row, or per run the row of the
        candidate in ``choice`` (R,) (its choice at step 0 when not given)."""
        if self.choice[p] is None:
            return self.first_row[p]
        return self.first_row[p] + (self.choice[p] if choice is None else choice)

    def schedule(self, policies: int, runs: int) -> Schedule:
        """The record the kernels take: policy ``p`` follows its row in every run, or, one
        that chooses per run, its candidate's row in each run."""
        rows = np.empty((policies, runs), dtype=np.int64)
        for p in range(policies):
            rows[p] = self.rows(p)
        return Schedule(self.plan, self.delta, self.access, rows, self.tables,
                        self.row_start, self.range_low, self.range_high, self.lookup,
                        self.keys)

    def stages(self) -> dict[str, bool]:
        """The configuration's flags this plan needs."""
        shapes = self.plan[:, :, PLAN_SHAPE]
        return {"cyclic": bool(np.any(shapes == CYCLIC)),
                "top_k": bool(np.any(shapes == TOP_K)), "ages": self.tracks_age,
                "random_priority": self._uses(PLAN_SCORE, SCORE_RANDOM),
                "random_access": self.contention}

    def initial_score(self, runs: int, systems: int) -> np.ndarray:
        """The score ranked at step 0 (ages zero), shape (P, R, N)."""
        P = len(self.first_row)
        score = np.zeros((P, runs, systems))
        for p in range(P):
            row = self.first_row[p]       # (a policy choosing per run ranks no age)
            if self.plan[row, 0, PLAN_SHAPE] == TOP_K \
                    and self.plan[row, 0, PLAN_SCORE] == SCORE_LOOKUP:
                table = self.lookup[self.plan[row, 0, PLAN_INDEX]]
                score[p] = table[:, 0] if table.shape[0] > 1 else table[0, 0]
        return score


def lower_policies(policies: Sequence[Policy], states: Sequence[Any], context: PolicyContext,
                   steps: int) -> Plan:
    """The policies' plan for the kernels (every policy must lower itself)."""
    lowered = [policy.lower(context, state) for policy, state in
               zip(policies, states, strict=True)]
    return Plan(lowered, access_keys(context), steps)


def configuration(plan: Plan, phases: Sequence[Phase], channels: Sequence[int],
                  state_dim: int, detecting: bool, gusts: bool = False) -> Configuration:
    """The stages a run needs: its plan, the noise of its phases, the kinds of its
    channels (:mod:`commsched._fast.codes`), whether it detects changes, whether it has
    gusts."""
    return Configuration(
        state_dim_4=state_dim == 4,
        noise_general=any(not phase.isotropic or bool(phase.has_mean.any())
                          or bool((phase.given_index >= 0).any()) for phase in phases),
        lossy=CHANNEL_INDEPENDENT in channels or CHANNEL_MARKOV in channels,
        detecting=detecting, gusts=gusts, **plan.stages())


def _channel_arrays(phase: ChannelPhase, systems: int) -> tuple[int, np.ndarray]:
    """The kernels' channel kind and parameters (5, 1 or N) of one channel phase."""
    shape = phase.shape
    if shape is None:
        return CHANNEL_IDEAL, np.zeros((5, 1))
    if isinstance(shape, IndependentLoss):
        params = np.zeros((5, shape.loss.shape[0]))
        params[0] = shape.loss
        return CHANNEL_INDEPENDENT, params
    return CHANNEL_MARKOV, np.ascontiguousarray(shape.table(systems))


#: The given residuals of a phase that draws its own (every phase of a simulation).
_NO_GIVEN = np.zeros((1, 1, 1, 1, 1))


def _phase(A: np.ndarray, factor: np.ndarray, scale: np.ndarray | None,
           mean: np.ndarray) -> Phase:
    """One phase's model of a simulation as the kernels take it (one model)."""
    A = np.ascontiguousarray(A[None] if A.ndim == 2 else A, dtype=np.float64)
    n = factor.shape[-1]
    has_mean = bool(np.any(mean))
    isotropic = scale is not None
    if not isotropic:
        # One factor for all (a shared covariance, alike sensors' filters): one copy, not
        # an (N, n, n) stream that every system-step would read.
        factor = np.ascontiguousarray(factor[:1] if is_uniform(factor) else factor,
                                      dtype=np.float64)
        scale = np.zeros((1, 1))
    else:
        # Isotropic noise needs only the standard deviations: skip the (N, n, n) factor,
        # which a LinearFleet may store in a non-contiguous layout (a copy of 128 MB at
        # N = 1e6).
        factor = np.zeros((1, n, n))
        scale = np.ascontiguousarray(scale, dtype=np.float64)
        if np.all(scale == scale[0]):
            scale = scale[:1].copy()      # one variance for all: one stream less to read
        scale = scale[None]
    # The kernels read the mean only when there is one: no (N, n) copy of zeros.
    mean = (np.ascontiguousarray(mean, dtype=np.float64) if has_mean
            else np.zeros((1, n)))[None]
    return _model_phase(A[None], factor, scale, mean, np.array([has_mean]), isotropic,
                        _NO_GIVEN, np.full(1, -1, np.int64))


def _model_phase(A: np.ndarray, factor: np.ndarray, scale: np.ndarray, mean: np.ndarray,
                 has_mean: np.ndarray, isotropic: bool, given: np.ndarray,
                 given_index: np.ndarray) -> Phase:
    # Always read-only views: a plant may hand out its own arrays read-only (shared
    # models), and numba compiles a kernel anew for every mix of writeable and read-only
    # arguments.
    return Phase(*(_read_only(array) for array in (A, factor, scale, mean, has_mean)),
                 bool(isotropic), _read_only(given), _read_only(given_index))


def _read_only(array: np.ndarray) -> np.ndarray:
    """A read-only view of ``array`` (no copy)."""
    view = array.view()
    view.flags.writeable = False
    return view


def _prepare(kernel: Any, arguments: tuple, configuration: Configuration,
             ahead: Sequence[tuple[str, str, tuple]] = ()) -> None:
    """Compile ``kernel`` for ``arguments`` (or load it from numba's cache) before it runs,
    and tell the user, once, when that means compiling and how long it took.

    When it must be compiled, ``ahead`` (the kernels the simulation will need next, as
    calls that compile them) is started in another process first
    (:func:`.specialise.compile_elsewhere`), so that both compile at once. A process that
    compiles the same kernel is waited for (:func:`.specialise.compiling`), and its
    kernel then loaded."""
    if kernel.overloads:      # (not .signatures: a list built, types hashed, each call)
        return
    signature = tuple(kernel.typeof_pyval(a) for a in arguments)
    if specialise.cached(kernel, signature) is True:
        kernel.compile(signature)                  # loads it
        return
    specialise.compile_elsewhere(ahead)
    with specialise.compiling(configuration, kernel.__name__):
        _compile(kernel, signature, configuration)


def _compile(kernel: Any, signature: tuple, configuration: Configuration) -> None:
    """Compile ``kernel`` for ``signature``, or load it where another process has just
    compiled it; the user is told when it compiles, and how long it took."""
    global _announced
    if specialise.cached(kernel, signature) is False and not _announced:
        _announced = True
        progress.note("compiling the simulation kernels of this configuration (first use; "
                      "once, then cached) ...")
    started = time.perf_counter()
    misses = sum(kernel.stats.cache_misses.values())
    kernel.compile(signature)
    if sum(kernel.stats.cache_misses.values()) > misses:
        _compiling[0] += time.perf_counter() - started
        progress.note(f"compiled the simulation kernels ({configuration.describe()}) in "
                      f"{time.perf_counter() - started:.1f} s (cached for later runs in "
                      f"{kernel.stats.cache_path})")


def _call(kernel: Any, first: int, stop: int, rest: tuple, configuration: Configuration,
          advance: Callable[[int], None] | None,
          ahead: Sequence[tuple[str, str, tuple]] = (), groups: int | None = None) -> None:
    """``kernel(first, stop, *rest)``; with ``advance``, in slices of steps, reporting each
    (the kernels keep all their state in the arrays, so the slices give the same bits).
    ``ahead`` as for :func:`_prepare`. With ``groups`` (the small-fleet kernel) the kernel
    takes a range of groups first, and :func:`_run_groups` shares the groups out among
    the threads."""
    leading = () if groups is None else (0, groups)
    _prepare(kernel, (*leading, first, stop, *rest), configuration, ahead)
    step = max(1, stop - first if advance is None else -(-(stop - first) // _PROGRESS_SLICES))
    for a in range(first, stop, step):
        b = min(a + step, stop)
        if groups is None:
            kernel(a, b, *rest)
        else:
            _run_groups(kernel, groups, (a, b, *rest))
        if advance is not None:
            advance(b - a)


#: The threads that run shares of the small-fleet kernel's groups beside this one
#: (:func:`_run_groups`): the pool, its threads and the process that started them (a
#: forked child has none of its parent's threads).
_helpers: list[Any] = [None, 0, 0]


def _run_groups(kernel: Any, groups: int, arguments: tuple) -> None:
    """``kernel(g0, g1, *arguments)`` for contiguous shares ``g0 .. g1 - 1`` of the
    ``groups`` groups, one share per thread (numba's thread count, ``NUMBA_NUM_THREADS``
    or ``numba.set_num_threads``), this thread taking the first. The kernel releases the
    GIL, and each group writes only its own chunks and accumulators: the numbers do not
    depend on the threads. (Threads of Python's own, not a numba parallel loop: the
    kernel then compiles without the parallel loop's layers, in about two thirds of the
    time.)"""
    # numba is loaded with the kernels (this function runs only after them).
    from numba import get_num_threads
    threads = min(groups, get_num_threads())
    if threads <= 1:
        kernel(0, groups, *arguments)
        return
    edges = [(t * groups) // threads for t in range(threads + 1)]
    pool = _helpers[0]
    if pool is None or _helpers[1] != threads - 1 or _helpers[2] != os.getpid():
        if pool is not None and _helpers[2] == os.getpid():
            pool.shutdown(wait=True)
        pool = ThreadPoolExecutor(threads - 1, thread_name_prefix="commsched-kernel")
        _helpers[:] = [pool, threads - 1, os.getpid()]
    shares = [pool.submit(kernel, edges[t], edges[t + 1], *arguments)
              for t in range(1, threads)]
    try:
        kernel(edges[0], edges[1], *arguments)
    finally:
        # Every share finishes before the arrays are read (or an error is raised).
        for share in shares:
            share.result()


def _no_detection() -> tuple[Detection, Estimation, Sensors]:
    """Dummies of change detection's records, for a run without it."""
    ints3 = np.zeros((1, 1, 1), dtype=np.int64)
    floats3 = np.zeros((1, 1, 1))
    estimation = Estimation(ints3, np.zeros((1, 1, 1), dtype=np.bool_), floats3, floats3,
                            floats3)
    sensors = Sensors(np.zeros((1, 1), np.int64), np.zeros((1, 1), np.uint8),
                      np.zeros((1, 1), np.int64), np.zeros(1, np.int64), floats3,
                      np.zeros(1), floats3, np.zeros((1, 1)), floats3, floats3,
                      np.zeros((1, 1)), np.zeros(4), False, False, np.zeros(1, np.int64),
                      np.zeros(1, np.int64), np.zeros(6))
    return (Detection(ints3, floats3, np.zeros((1, 1), np.uint8), np.zeros((1, 1)),
                      np.zeros((1, 1), np.uint8)), estimation, sensors)


def _detection_arrays(detection: Any) -> tuple[Detection, Estimation, Sensors]:
    """The kernels' detection records from a :class:`~commsched.detection.DetectionRun`
    (read each step: its windows and models change between steps)."""
    pool = detection.pool
    estimation = Estimation(detection.est_id, detection.est_flag, pool.A, detection.A0,
                            detection.sensor)
    sensors = Sensors(detection.det_id, detection.det_status, detection.window_slot,
                      detection.window_start, detection.A0, detection.inverse_std0,
                      detection.whitening0, detection.mean0, pool.A, pool.whitening,
                      pool.mean, detection.thresholds, bool(detection.isotropic),
                      bool(detection.has_mean0), detection.window_length,
                      detection.window_stage, detection.limits)
    return (Detection(detection.pending, detection.sensor, detection.alarm,
                      detection.window_sums, detection.events), estimation, sensors)


def _no_gusts() -> Gusts:
    """A dummy of the gusts' record, for a run without them."""
    return Gusts(False, _read_only(np.zeros((1, 1), dtype=np.bool_)), 1.0,
                 _read_only(np.zeros((1, 1))), False, np.zeros((1, 1, 1), dtype=np.int64),
                 np.zeros((1, 1, 1)))


class _GustCalls:
    """The gusts of a simulation as the kernels take them: the phases' steps cut at the
    gusts' edges, a :class:`~commsched._fast.records.Gusts` record per call, and what the
    kernels recorded, as the numpy engine records it."""

    def __init__(self, schedule: GustSchedule | None, slots: int, policies: int, runs: int,
                 steps: int) -> None:
        self.schedule = schedule if schedule is not None and len(schedule) else None
        self.idle = _no_gusts()
        self.edges: list[int] = []
        if self.schedule is None:
            return
        self.edges = sorted({edge for gust in self.schedule.gusts
                             for edge in (gust.step, gust.stop)})
        # Ages before a step's message are at most its index: T + 1 columns hold them all.
        self.ages = np.zeros((len(self.schedule), slots, policies, steps + 1),
                             dtype=np.int64)
        # Each run's mean is kept at every step, inside the gusts or not.
        self.idle = self.idle._replace(ages=self.ages[0],
                                       run_step=np.zeros((policies, runs, steps)))

    def spans(self, start: int, stop: int) -> list[tuple[int, int]]:
        """Steps ``start .. stop - 1`` cut where a gust starts or ends."""
        cuts = [start, *(edge for edge in self.edges if start < edge < stop), stop]
        return list(zip(cuts[:-1], cuts[1:]))

    def record(self, step: int, mean: np.ndarray) -> Gusts:
        """The record of a call whose steps start at ``step``, given the phase's noise
        mean (N, n)."""
        index = -1 if self.schedule is None else self.schedule.active(step)
        if index < 0:
            return self.idle
        gain, offset = self.schedule.terms(index, mean)
        shifted = offset is not None
        if not shifted:
            offset = np.zeros((1, 1))
        elif is_uniform(offset):
            offset = offset[:1]
        return self.idle._replace(active=True, hit=_read_only(self.schedule.disturbed[index]),
                                  gain=gain, offset=_read_only(np.ascontiguousarray(offset)),
                                  shifted=shifted, ages=self.ages[index])

    def results(self) -> tuple[np.ndarray | None, tuple[np.ndarray, ...] | None]:
        """Each run's mean at every step and, per gust, its histogram of ages (slots
        summed, trailing empty ages dropped: the numpy engine's widths)."""
        if self.schedule is None:
            return None, None
        histograms = []
        for counts in self.ages.sum(axis=1):
            used = np.flatnonzero(counts.any(axis=0))
            histograms.append(counts[:, :int(used[-1]) + 1 if used.size else 1])
        return self.idle.run_step, tuple(histograms)


def _accumulators(groups: int, P: int, runs: int, steps: int, phases: int, N: int,
                  per_system: bool) -> Accumulators:
    return Accumulators(
        np.zeros((groups, P, steps)), np.zeros((groups, P, steps)),
        np.zeros((groups, P, steps)), np.zeros((groups, P, steps)),
        np.zeros((groups, P, steps)), np.full((groups, P), steps, dtype=np.int64),
        np.zeros((P, runs, phases)), np.zeros((groups, P, phases, N)),
        np.zeros((groups, P, steps, N) if per_system else (1, 1, 1, 1)))


def _groups(chunks: int, P: int, steps: int, phases: int, N: int, per_system: bool
            ) -> np.ndarray:
    """Group edges of the chunks of a small fleet: enough groups to keep the threads
    busy, few enough that the accumulators' copies stay small (per-system ones are N
    wide)."""
    per_group = 8 * P * (4 * steps + phases * N + (steps * N if per_system else 0))
    groups = int(np.clip(_GROUP_BYTES // per_group, 1, min(chunks, _MAX_GROUPS)))
    return (np.arange(groups + 1) * chunks) // groups


def _statistics(accumulators: Accumulators, steps: int, per_system: bool) -> Statistics:
    # Groups are summed in a fixed order: the result does not depend on the threads.
    first = accumulators.first_nonfinite.min(axis=0)
    return Statistics(
        step_sum=accumulators.step_sum.sum(axis=0),
        step_sum_sq=accumulators.step_sum_sq.sum(axis=0),
        transmit_count=accumulators.transmit_count.sum(axis=0),
        delivered_count=accumulators.delivered_count.sum(axis=0),
        collision_count=accumulators.collision_count.sum(axis=0),
        phase_run=accumulators.phase_run,
        phase_system=accumulators.phase_system.sum(axis=0),
        system_sum=accumulators.system_sum.sum(axis=0) if per_system else None,
        diverged_step=np.where(first < steps, first, -1),
    )


def simulate_compiled(plant: LinearFleet, policies: Sequence[Policy], states: list,
                      context: PolicyContext, channels: Sequence[ChannelPhase],
                      channel_context: Any, *, runs: int, steps: int,
                      rng: np.random.Generator, per_system: bool,
                      reset: str = "noise",
                      advance: Callable[[int], None] | None = None,
                      detection: Any = None, gusts: GustSchedule | None = None
                      ) -> Statistics:
    """Run the kernels; ``rng`` is the generator the numpy engine hands to ``residuals``.

    The chunk streams are drawn from ``rng`` exactly as ``LinearFleet.residuals`` draws
    them, and the channel outcomes from the same keys as the numpy channel shapes, so both
    engines see the same noise and the same losses. ``advance(steps)`` is called as steps
    finish (the kernels then run in slices of steps; the numbers are the same). With
    ``detection`` (a :class:`~commsched.detection.DetectionRun`) the kernels advance one
    step per call and the run's windows, re-identifications and announcements are handled
    between steps; the policies that react to re-identified models are told then, and
    ``states`` (a list) holds their new states. ``gusts`` (resolved) enter the residuals
    as in the numpy engine, and the statistics then carry each run's mean at every step
    and the gusts' ages.
    """
    if not available():
        raise ImportError("the compiled engine needs numba") from _import_error
    P, N, n = len(policies), plant.systems, plant.state_dim
    layout = noise_layout(runs, N)
    rng_state = chunk_states(rng, layout)
    plan = lower_policies(policies, states, context, steps)
    schedule = plan.schedule(P, runs)
    entries = [entry for entry in plant._noise_phases() if entry[0] < steps]
    starts = [entry[0] for entry in entries]
    stops = [*starts[1:], steps]
    phases = [_phase(parameters.A, factor, scale, parameters.mean)
              for _, parameters, factor, scale in entries]
    channel_at = {phase.start: phase for phase in channels}
    channel_kinds = [_channel_arrays(phase, N)[0] for phase in channels]
    gusted = gusts is not None and len(gusts) > 0
    config = configuration(plan, phases, channel_kinds, n, detection is not None, gusted)
    package = specialise.kernels(config)
    keys = np.ascontiguousarray(channel_context.keys, dtype=np.uint64)
    # The ages are tracked for the policies that rank by them, and for the gusts' records.
    tracked = plan.tracks_age or gusted
    memory = Memory(np.zeros((P, runs, N) if tracked else (1, 1, 1), dtype=np.int64),
                    plan.initial_score(runs, N) if plan.ranks_age else np.zeros((1, 1, 1)))
    state = State(np.zeros((P, runs, N, n)), np.zeros((P, runs, N)), rng_state)
    if layout.replicate_parallel:
        group_edges = _groups(layout.chunks, P, steps, len(phases), N, per_system)
        cut: Any = Replicates(layout.run_edges, group_edges.astype(np.int64))
        groups = len(group_edges) - 1
    else:
        groups = 1
    accumulators = _accumulators(groups, P, runs, steps, len(phases), N, per_system)
    channels_max = plan.channels_max

    if not layout.replicate_parallel:
        blocks = layout.system_blocks
        # numba: the selection's constants live beside its kernels.
        from .selection import BUCKETS, FUSED_WIDTH, SPREAD_START
        per_group = max(1, _HISTOGRAM_BYTES // (8 * blocks * P * BUCKETS))
        run_groups = np.unique(np.minimum(np.arange(0, runs + per_group, per_group), runs))
        cut = Blocks(layout.system_edges, run_groups.astype(np.int64))
        pairs = P * min(per_group, runs)
        selection = Selection(
            np.zeros((P, runs), dtype=np.int64), np.zeros((P, runs)),
            np.zeros((blocks, P, runs), dtype=np.int64),
            np.zeros((blocks, pairs, BUCKETS), dtype=np.int64), np.zeros((P, runs, N)),
            np.zeros((blocks, pairs), dtype=np.int64), np.zeros((P, runs), dtype=np.int64),
            np.zeros((P, runs), dtype=np.int64), np.zeros((P, runs), dtype=np.int64))
        contention = plan.contention
        # Messages per channel saturate at 2 (one message, or a collision): bytes.
        sums = BlockSums(
            np.zeros((blocks, P, runs)), np.zeros((blocks, P, runs), dtype=np.int64),
            np.zeros((blocks, P, runs), dtype=np.int64),
            np.zeros((blocks, P, runs), dtype=np.int64),
            np.zeros((blocks, P, runs, channels_max) if contention else (1, 1, 1, 1),
                     dtype=np.uint8),
            np.zeros((P, runs, channels_max) if contention else (1, 1, 1), dtype=np.uint8))
        # What each step's pass prepares for the next (kept across the phases' calls).
        window = np.zeros((P, runs, 6))
        window[:, :, 3] = SPREAD_START
        window[:, :, 4] = np.nan
        look_ahead = LookAhead(
            window, np.zeros((P, runs), dtype=np.int64),
            np.full((P, runs), -1, dtype=np.int64),
            np.zeros((blocks, P, runs, FUSED_WIDTH), dtype=np.int64), np.zeros(N),
            np.zeros(blocks, dtype=np.int64), np.full((P, runs), -1, dtype=np.int64),
            np.zeros((P, runs, N) if contention else (1, 1, 1), dtype=np.int32),
            np.zeros(3, dtype=np.int64))
        width = int(np.diff(layout.system_edges).max())
        detecting = detection is not None
        work = BlockWork(
            np.empty((blocks, n, width)), np.empty((blocks, 3, n)),
            np.empty((blocks, 3, n) if detecting else (1, 3, n)),
            np.empty((blocks, 8, n, n) if detecting else (1, 8, n, n)),
            np.empty((blocks, width) if plan.stages()["random_priority"] else (1, width)))

    calls = _GustCalls(gusts, groups if layout.replicate_parallel else layout.system_blocks,
                       P, runs, steps)
    channel_kind, channel_params = CHANNEL_IDEAL, np.zeros((5, 1))
    medium = np.zeros((1, 1), dtype=np.uint8)
    no_detection = _no_detection() if detection is None else None
    # Kernels the policies will need between steps, compiled elsewhere while these are.
    ahead = [job for policy in policies
             for job in getattr(policy, "kernels_ahead", lambda context: ())(context)]
    noise_means = [parameters.mean for _, parameters, _, _ in entries]
    for j, (phase, start, stop, noise_mean) in enumerate(zip(phases, starts, stops,
                                                               noise_means, strict=True)):
        if start in channel_at:
            entry = channel_at[start]
            previous = channel_kind
            channel_kind, channel_params = _channel_arrays(entry, N)
            # A Markov medium keeps its state across a change of its parameters.
            if channel_kind == CHANNEL_MARKOV and previous != CHANNEL_MARKOV:
                medium = entry.shape.init(channel_context).astype(np.uint8)
        channel = ChannelStage(channel_kind, channel_params, medium, keys)
        options = Options(j, per_system, reset == "zero", channels_max)
        # With detection, one step per call: windows and models change between steps.
        # Without, one call per stretch of steps inside a gust or outside every gust.
        spans = calls.spans(start, stop) if detection is None else [
            (k, k + 1) for k in range(start, stop)]
        for first, last in spans:
            if detection is not None:
                detection.start_step(first)
            sensing = no_detection if detection is None else _detection_arrays(detection)
            gust = calls.record(first, noise_mean)
            if layout.replicate_parallel:
                _call(package.replicates.advance_replicates, first, last,
                      (phase, schedule, channel, memory, cut, state, accumulators, options,
                       *sensing, gust), config, advance, ahead, groups)
            else:
                _call(package.blocks.advance_blocks, first, last,
                      (phase, schedule, channel, memory, cut, state, accumulators, options,
                       *sensing, gust, selection, sums, look_ahead, work), config, advance,
                      ahead)
            ahead = ()
            if detection is not None:
                told = detection.tell(first + 1, detection.finish_step(first), policies,
                                      states)
                if told:
                    _follow_choices(told, policies, states, plan, schedule,
                                    None if layout.replicate_parallel else look_ahead)
    if not layout.replicate_parallel:
        _last_tally[0] = look_ahead.tally.copy()
    statistics = _statistics(accumulators, steps, per_system)
    statistics.run_step_mean, statistics.gust_ages = calls.results()
    return statistics


def _follow_choices(told: Sequence[int], policies: Sequence[Policy], states: list,
                    plan: Plan, schedule: Schedule, look_ahead: LookAhead | None) -> None:
    """Move the runs of each policy in ``told`` (just told of re-identified models) that
    chooses per run to its candidates' rows. A moved run's selection prepared for the old
    row is dropped (``look_ahead``: the large-fleet kernel's), so that the next step
    selects afresh."""
    for p in told:
        if plan.choice[p] is None:
            continue
        rows = plan.rows(p, np.asarray(policies[p].runs_follow(states[p]), dtype=np.int64))
        moved = rows != schedule.rows[p]
        if moved.any():
            schedule.rows[p] = rows
            if look_ahead is not None:
                look_ahead.ready[p][moved] = -1


def simulate_models(A: np.ndarray, scale: np.ndarray, mean: np.ndarray,
                    has_mean: np.ndarray, rng_state: np.ndarray, given: np.ndarray,
                    given_index: np.ndarray, replicates: int, lowered: Sequence[
                        Sequence[Segment]], keys: np.ndarray, steps: int,
                    phase_starts: Sequence[int], reset: str) -> Statistics:
    """Several models of one fleet side by side, each in its own chunk of ``replicates``
    runs, on the compiled engine's small-fleet kernel: the simulation criterion's batch.

    Chunk ``m`` holds runs ``m R .. (m + 1) R - 1`` and simulates model ``m``: its
    transition matrices ``A[m]`` (1 or N, n, n), its isotropic noise (standard deviations
    ``scale[m]``, means ``mean[m]`` where ``has_mean[m]``) drawn from its SFC64 state
    ``rng_state[m]`` in (step, run, system, component) order, or the residuals
    ``given[given_index[m]]`` (steps, R, N, n) drawn by numpy. The model is the same in
    every phase; ``phase_starts`` only cut the statistics. The policies are given lowered
    (``lowered``, with their hash ``keys``); the channel is ideal.
    """
    if not available():
        raise ImportError("the compiled engine needs numba") from _import_error
    M, N, n = A.shape[0], mean.shape[1], A.shape[3]
    P, runs = len(lowered), M * replicates
    plan = Plan(lowered, keys, steps)
    schedule = plan.schedule(P, runs)
    phase = _model_phase(np.ascontiguousarray(A, dtype=np.float64), np.zeros((1, n, n)),
                         np.ascontiguousarray(scale, dtype=np.float64),
                         np.ascontiguousarray(mean, dtype=np.float64),
                         np.ascontiguousarray(has_mean, dtype=np.bool_), True,
                         np.ascontiguousarray(given, dtype=np.float64),
                         np.ascontiguousarray(given_index, dtype=np.int64))
    config = configuration(plan, [phase], [CHANNEL_IDEAL], n, False)
    package = specialise.kernels(config)
    state = State(np.zeros((P, runs, N, n)), np.zeros((P, runs, N)),
                  np.ascontiguousarray(rng_state, dtype=np.uint64))
    phases = len(phase_starts)
    group_edges = _groups(M, P, steps, phases, N, False)
    cut = Replicates(np.arange(M + 1, dtype=np.int64) * replicates,
                     group_edges.astype(np.int64))
    accumulators = _accumulators(len(group_edges) - 1, P, runs, steps, phases, N, False)
    memory = Memory(np.zeros((P, runs, N) if plan.tracks_age else (1, 1, 1), dtype=np.int64),
                    plan.initial_score(runs, N) if plan.ranks_age else np.zeros((1, 1, 1)))
    channel = ChannelStage(CHANNEL_IDEAL, np.zeros((5, 1)), np.zeros((1, 1), np.uint8),
                           np.zeros(3, np.uint64))
    bounds = [*phase_starts, steps]
    sensing = (*_no_detection(), _no_gusts())
    for j, (start, stop) in enumerate(zip(bounds[:-1], bounds[1:])):
        options = Options(j, False, reset == "zero", plan.channels_max)
        _call(package.replicates.advance_replicates, start, stop,
              (phase, schedule, channel, memory, cut, state, accumulators, options,
               *sensing), config, None, groups=len(group_edges) - 1)
    return _statistics(accumulators, steps, False)
