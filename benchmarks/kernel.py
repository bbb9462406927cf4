"""The kernel workloads, timed in one process (``python -m benchmarks.kernel ROW``).

Only commsched's public API of every version since the compiled engine (``LinearFleet``,
``RoundRobin``, ``Predictive``, ``simulate``), so that :mod:`benchmarks.against` can time
the same workload on another revision's package: it runs this module with that revision's
``src`` first on ``PYTHONPATH``. Prints one JSON line: the workload, its system-steps, the
engine that ran it, and the seconds of each timed call (after one untimed warm-up call,
which compiles the kernels or loads them from numba's cache).

Rows (shared or per-system stable 4 x 4 A with U[-1, 1] entries, noise variance 0.01):

``shared-rr``, ``shared-pred``
    N = 1e5, one shared A, T = 300, one run: round-robin with K = N / 5, or predictive
    triggering with K = N / 10, delta = 0.01;
``own-rr``, ``own-pred``
    the same with one A per system;
``paper``
    the paper's size: N = 20, R = 1000, T = 300, round-robin (K = 5) and predictive
    triggering (K = 2) together, delta = 0.1, one shared A;
``sensing-rr``, ``sensing-pred``
    ``shared-rr`` and ``shared-pred`` with measuring sensors: each sees the first two
    states with noise variance 0.01 through a steady-state Kalman filter (``C=`` and ``R=``
    of ``LinearFleet``: versions that have them; not in the default rows).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

ROWS = {
    "shared-rr": "N = 1e5, shared A, round-robin (K = N/5, delta 0.01, T = 300)",
    "shared-pred": "N = 1e5, shared A, predictive (K = N/10, delta 0.01, T = 300)",
    "own-rr": "N = 1e5, one A per system, round-robin (K = N/5, delta 0.01, T = 300)",
    "own-pred": "N = 1e5, one A per system, predictive (K = N/10, delta 0.01, T = 300)",
    "paper": "N = 20, R = 1000, T = 300, round-robin + predictive (K = 5, 2; delta 0.1)",
    "sensing-rr": "shared-rr with sensors measuring 2 of the 4 states (Kalman filter)",
    "sensing-pred": "shared-pred with sensors measuring 2 of the 4 states (Kalman filter)",
}
#: The rows every version since the compiled engine can run (``--against``'s default).
DEFAULT_ROWS = ("shared-rr", "shared-pred", "own-rr", "own-pred", "paper")


def _stable(rng: np.random.Generator, count: int | None) -> np.ndarray:
    """U[-1, 1] entries: one matrix redrawn until its spectral radius is below 1, or
    ``count`` matrices each scaled to spectral radius at most 0.95."""
    if count is None:
        while True:
            A = rng.uniform(-1.0, 1.0, (4, 4))
            if np.abs(np.linalg.eigvals(A)).max() < 1.0:
                return A
    A = rng.uniform(-1.0, 1.0, (count, 4, 4))
    radius = np.abs(np.linalg.eigvals(A)).max(axis=-1)
    return A * np.minimum(1.0, 0.95 / radius)[:, None, None]


def workload(row: str):
    """``(plant, policies, runs, steps)`` of a row of :data:`ROWS`."""
    import commsched
    rng = np.random.default_rng(2023)
    if row == "paper":
        plant = commsched.LinearFleet(_stable(rng, None), covariance=0.01, systems=20)
        return plant, [commsched.RoundRobin(5, 0.1), commsched.Predictive(2, 0.1)], 1000, 300
    systems = 100_000
    shared = not row.startswith("own")
    sensing = {"C": np.eye(4)[:2], "R": 0.01} if row.startswith("sensing") else {}
    plant = commsched.LinearFleet(_stable(rng, None if shared else systems), covariance=0.01,
                                  systems=systems, **sensing)
    policy = (commsched.RoundRobin(systems // 5, 0.01) if row.endswith("rr")
              else commsched.Predictive(systems // 10, 0.01))
    return plant, [policy], 1, 300


def time_row(row: str, repeats: int) -> dict:
    """One warm-up call, then ``repeats`` timed calls of ``simulate``."""
    import commsched
    plant, policies, runs, steps = workload(row)

    def call():
        return commsched.simulate(plant, policies, runs=runs, steps=steps, seed=1,
                                  backend="numba")

    started = time.perf_counter()
    result = call()
    warm_up = time.perf_counter() - started
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        call()
        seconds.append(time.perf_counter() - started)
    return {"row": row, "system_steps": len(policies) * runs * plant.systems * steps,
            "engine": getattr(result, "engine", "numba"), "warm_up": warm_up,
            "seconds": seconds}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.kernel",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("row", choices=sorted(ROWS))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    print(json.dumps(time_row(args.row, args.repeats)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
