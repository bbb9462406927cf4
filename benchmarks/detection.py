"""Where a detecting run's time goes (``python -m benchmarks.detection``).

Workload (b) with one shared A and round-robin (N = 1e5, T = 300, one run), with change
detection at the default ``[detection]`` settings and at ``false_alarm_rate = 1e-5``,
each timed in alternation with the same workload without the detectors (its twin) on the
compiled engine. Of a detecting run's time it gives the part spent in the kernels (one
call per step) and the rest: the handling of alarms, windows and announcements between
steps, in Python. Besides, the bytes the detectors' pass moves per sensor and step against
the bandwidth this machine streams arrays of that size with, which is the floor of the
pass where memory traffic were what limits it.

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


def stream_bandwidth(megabytes: float = 12.0, repeats: int = 5) -> float:
    """Bytes per second this machine reads and writes an array of ``megabytes`` with (a
    compiled pass, ``a = 0.999 a + 1e-3``, on one thread; best of ``repeats``)."""
    from numba import njit

    @njit
    def scale(a, times):
        for _ in range(times):
            for i in range(a.shape[0]):
                a[i] = a[i] * 0.999 + 1e-3

    a = np.ones(int(megabytes * 1e6 / 8))
    scale(a, 1)
    times = max(1, int(2e9 / (16 * a.size)))
    best = np.inf
    for _ in range(repeats):
        started = time.perf_counter()
        scale(a, times)
        best = min(best, time.perf_counter() - started)
    return 16 * a.size * times / best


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
    # written, and its status and alarm bytes.
    moved = 2 * 8 * (4 + 2) + 2
    bandwidth = stream_bandwidth()
    floor = moved * args.systems * STEPS / bandwidth
    print(f"the detectors' pass moves {moved} bytes per sensor and step; at "
          f"{bandwidth / 1e9:.0f} GB/s (one thread, 12 MB arrays) that is {floor:.3f} s "
          f"a run on one thread, {floor / plain:.2f}x the plain run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
