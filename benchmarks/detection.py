"""Where a detecting run's time goes (``python -m benchmarks.detection``).

Workload (b) with one shared A and round-robin (N = 1e5, T = 300, one run), with change
detection at the default ``[detection]`` settings and at ``false_alarm_rate = 1e-5``,
each timed in alternation with the same workload without the detectors (its twin) on the
compiled engine. Of a detecting run's time it gives the part spent in the kernels (one
call per step) and the rest: the handling of alarms, windows and announcements between
steps, in Python.

Then the detectors' pass alone (the compiled stage on quiet sensors, one thread): with
nothing else touching memory, and with one to four times as many bytes of other arrays
streamed beside it each step as the plain step moves (its errors, squared errors and
sums), until the sensors' states no longer stay in the cache between steps; and the bytes
the pass moves
per sensor and step against the bandwidth this machine streams arrays from memory with
(arrays far larger than its cache), the pass's floor when memory traffic limits it.

Prints one line per round and a summary: the median of the rounds (after one untimed
warm-up of each row, which compiles the kernels or loads them from numba's cache).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

from benchmarks.workloads import Workload, fleet, large_fleet
from commsched.detection import DetectionSettings, WindowPool

SYSTEMS, STEPS = 100_000, 300


class _KernelClock:
    """Adds up the time of the compiled engine's kernel calls while it is installed (the
    driver's one call site of a kernel, wrapped)."""

    def __init__(self) -> None:
        from commsched._fast import driver
        self._driver = driver
        self._call = driver._call
        self.seconds = 0.0

    def __enter__(self) -> _KernelClock:
        def timed(*args, **kwargs):
            started = time.perf_counter()
            try:
                return self._call(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - started
        self._driver._call = timed
        return self

    def __exit__(self, *exc) -> None:
        self._driver._call = self._call


def _timed(run: Callable[[], object]) -> tuple[float, float]:
    """Seconds of ``run()`` and of its kernel calls."""
    with _KernelClock() as clock:
        started = time.perf_counter()
        run()
        return time.perf_counter() - started, clock.seconds


def stream_bandwidth(megabytes: float, repeats: int = 5) -> float:
    """Bytes per second this machine reads and writes an array of ``megabytes`` with (one
    thread; best of ``repeats`` passes of at least 2 GB)."""
    from numba import njit

    @njit
    def stream(a, times):
        for _ in range(times):
            for i in range(a.shape[0]):
                a[i] = a[i] * 0.999 + 1e-3

    a = np.ones(int(megabytes * 1e6 / 8))
    stream(a, 1)
    times = max(1, int(2e9 / (16 * a.size)))
    best = np.inf
    for _ in range(repeats):
        started = time.perf_counter()
        stream(a, times)
        best = min(best, time.perf_counter() - started)
    return 16 * a.size * times / best


def open_windows(systems: int, alarms: int, length: int = 50, steps: int = 120,
                 in_order: bool = False) -> tuple[np.ndarray, int]:
    """The windows' slots of one run (``(1, systems)``, -1 where none) after ``steps``
    steps of the window pool with ``alarms`` windows opened at random sensors each step,
    each closed ``length`` steps later (a run at the default ``false_alarm_rate`` keeps
    about ``alarms * length`` open), and the number of slots. ``in_order``: the same
    windows with their slots renumbered in the sensors' order."""
    rng = np.random.default_rng(1)
    pool = WindowPool(1, systems, 4)
    opened: list[np.ndarray] = []
    for _ in range(steps):
        if len(opened) == length:
            cols = opened.pop(0)
            pool.release(pool.slot[0, cols], np.zeros(cols.size, np.int64), cols)
        free = np.flatnonzero(pool.slot[0] < 0)
        cols = np.sort(rng.choice(free, alarms, replace=False))
        pool.open(0, np.zeros(cols.size, np.int64), cols, length, np.full(cols.size, -1))
        opened.append(cols)
    slot = pool.slot.copy()
    if in_order:
        windowed = np.flatnonzero(slot[0] >= 0)
        slot[0, windowed] = np.arange(windowed.size)
    return slot, pool.start.shape[0]


def detectors_pass(systems: int, other_bytes: int, steps: int = 300, blocks: int = 8,
                   repeats: int = 5, window_slot: np.ndarray | None = None,
                   slots: int = 1) -> float:
    """Seconds per sensor and step of the detectors' compiled pass on ``systems`` quiet
    sensors (shared A, isotropic noise, one run, one thread), block by block as the
    large-fleet kernel calls it, with ``other_bytes`` of another array read and written
    beside it at each step (block by block too): the best of ``repeats`` of both, less the
    best of the other array's passes alone. With ``window_slot`` (:func:`open_windows`)
    the sensors that have a slot collect a window's sums there (windows that never
    complete), the others are quiet."""
    from numba import njit

    from commsched._fast.detection import detect_range4
    from commsched._fast.records import Sensors
    rng = np.random.default_rng(0)
    A = 0.9 * np.eye(4)[None]
    edges = np.linspace(0, systems, blocks + 1).astype(np.int64)
    residuals = rng.normal(0.0, 0.1, (blocks, 4, int(np.diff(edges).max())))
    states, alarm = np.zeros((6, 1, systems)), np.zeros((1, systems), np.uint8)
    if window_slot is None:
        window_slot = np.full((1, systems), -1, np.int64)
    status = np.where(window_slot >= 0, 4, 0).astype(np.uint8)
    start, stage = np.zeros(slots, np.int64), np.ones(slots, np.int64)
    length = np.full(slots, np.iinfo(np.int64).max // 2)
    sensors = Sensors(np.zeros((1, systems), np.int64), status, window_slot, start, A,
                      np.array([10.0]), np.zeros((1, 4, 4)), np.zeros((1, 4)),
                      np.zeros((1, 4, 4)), np.zeros((1, 4, 4)), np.zeros((1, 4)),
                      np.array([4.0, 1e300, 4.0, 1e300]), True, False, length, stage,
                      np.zeros(6))
    sums, events, work = np.zeros((slots, 56)), np.zeros((1, systems), np.uint8), np.zeros(
        (8, 4, 4))
    other = np.ones(max(blocks, other_bytes // 16))
    cut = np.linspace(0, other.size, blocks + 1).astype(np.int64)

    # (Arrays a compiled function writes are its arguments: numba freezes globals.)
    @njit
    def run(count, streaming, A, residuals, states, alarm, sums, sensors, events, work,
            other):
        for k in range(count):
            for b in range(edges.shape[0] - 1):
                if streaming:
                    for i in range(cut[b], cut[b + 1]):
                        other[i] = other[i] * 0.999 + 1e-3
                detect_range4(k, 0, edges[b], edges[b + 1], A, residuals[b], states, alarm,
                              sums, sensors, events, work)

    @njit
    def streams(count, other):
        for _ in range(count):
            for b in range(cut.shape[0] - 1):
                for i in range(cut[b], cut[b + 1]):
                    other[i] = other[i] * 0.999 + 1e-3

    arrays = (A, residuals, states, alarm, sums, sensors, events, work, other)
    run(1, other_bytes > 0, *arrays)
    streams(1, other)
    both, alone = np.inf, 0.0 if other_bytes == 0 else np.inf
    for _ in range(repeats):
        started = time.perf_counter()
        run(steps, other_bytes > 0, *arrays)
        both = min(both, time.perf_counter() - started)
        if other_bytes > 0:
            started = time.perf_counter()
            streams(steps, other)
            alone = min(alone, time.perf_counter() - started)
    return (both - alone) / (systems * steps)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.detection",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=5, help="alternated rounds (default 5)")
    parser.add_argument("--systems", type=int, default=SYSTEMS,
                        help=f"systems in the fleet (default {SYSTEMS})")
    args = parser.parse_args(argv)
    plant = fleet(args.systems, shared=True)
    rows: list[tuple[str, Workload]] = []
    for rate in (None, 1e-5):
        label = "default false_alarm_rate" if rate is None else f"false_alarm_rate {rate:g}"
        rows.append((label, large_fleet(args.systems, STEPS, "round-robin", shared=True,
                                        label="(b)", plant=plant, detect=True,
                                        false_alarm_rate=rate)))
    twin = rows[0][1].twin
    for _, workload in rows:
        workload.simulate("numba")
    twin.simulate("numba")
    times: dict[str, list[tuple[float, float]]] = {"plain": []}
    for label, _ in rows:
        times[label] = []
    for k in range(args.rounds):
        order = [("plain", twin), *rows]
        if k % 2:
            order.reverse()
        for label, workload in order:
            times[label].append(_timed(lambda w=workload: w.simulate("numba")))
        print(f"round {k + 1}: " + ", ".join(f"{label} {times[label][-1][0]:.3f} s"
                                            for label, _ in [("plain", twin), *rows]),
              flush=True)
    plain = statistics.median(t for t, _ in times["plain"])
    print(f"\nplain round-robin, N = {args.systems:g}, T = {STEPS}: {plain:.3f} s (median)")
    for label, _ in rows:
        total = statistics.median(t for t, _ in times[label])
        kernel = statistics.median(k for _, k in times[label])
        print(f"detecting, {label}: {total:.3f} s = {total / plain:.2f}x the plain run; "
              f"kernels {kernel:.3f} s ({kernel / plain:.2f}x), between steps "
              f"{total - kernel:.3f} s ({(total - kernel) / STEPS * 1e3:.2f} ms a step)")
    # The detectors' pass: each sensor's state (n = 4) and two CUSUM sums, read and
    # written, and its status and alarm bytes. The plain step beside it reads and writes
    # each system's error (n = 4), squared error and sum of squared errors.
    moved, beside = 2 * 8 * (4 + 2) + 2, 2 * 8 * (4 + 1 + 1)
    print("\nthe detectors' pass on quiet sensors, one thread, ns a sensor and step, with "
          "other arrays read and written beside it at each step (in multiples of the plain "
          f"step's {beside * args.systems / 1e6:.0f} MB):")
    for multiple in (0, 1, 2, 4):
        cost = detectors_pass(args.systems, multiple * beside * args.systems)
        print(f"  {multiple} x: {cost * 1e9:.2f}")
    # At the default rate about false_alarm_rate * N sensors alarm each step and keep a
    # window open for its length: their sums (448 bytes each), slots, first steps and
    # lengths are read at every step, where the pool's slots put them.
    settings = DetectionSettings()
    alarms = max(1, round(settings.false_alarm_rate * args.systems))
    print(f"\nthe same with {alarms} windows opened at random sensors each step and kept "
          f"{settings.window} steps (the default rate's), ns a sensor and step, and the "
          "windows' extra per window and step:")
    for multiple in (0, 1):
        quiet = detectors_pass(args.systems, multiple * beside * args.systems)
        for label, in_order in (("slots as the pool gives them", False),
                                ("slots renumbered in the sensors' order", True)):
            slot, slots = open_windows(args.systems, alarms, settings.window,
                                       in_order=in_order)
            cost = detectors_pass(args.systems, multiple * beside * args.systems,
                                  window_slot=slot, slots=slots)
            share = float(np.mean(slot >= 0))
            print(f"  {multiple} x, {label}: {cost * 1e9:.2f} ns ({share:.1%} of the "
                  f"sensors collecting; {(cost - quiet) / share * 1e9:.0f} ns a window)")
    for label, megabytes in (("in cache (12 MB arrays)", 12.0),
                             ("from memory (512 MB arrays)", 512.0)):
        bandwidth = stream_bandwidth(megabytes, repeats=3)
        floor = moved / bandwidth
        print(f"  its {moved} bytes a sensor and step at {bandwidth / 1e9:.0f} GB/s {label}: "
              f"{floor * 1e9:.2f} ns, {floor * args.systems * STEPS:.3f} s a run on one "
              f"thread ({floor * args.systems * STEPS / plain:.2f}x the plain run on two)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
