"""Peak memory of one large-fleet simulation, measured in a fresh process.

``python benchmarks/memory.py --systems 1000000 --steps 1000 --policy predictive`` prints
one JSON object: the peak of the memory the simulation allocates (``tracemalloc``, which
sees numpy's buffers), the process's peak resident set, and the size of the plant's own
arrays. The fleet is built and the engine loaded before measuring, so the first number is
the engine's alone; with streaming statistics it does not grow with ``--steps``.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
import tracemalloc
from pathlib import Path

if not __package__:                       # run as a script: make the package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from benchmarks.workloads import large_fleet  # noqa: E402


def _stored(array) -> int:
    """Bytes an array holds: a broadcast view (stride 0, one copy shared by all systems)
    holds one copy, whatever its shape."""
    if array is None:
        return 0
    held = [size for size, stride in zip(array.shape, array.strides) if stride != 0]
    return int(np.prod(held, dtype=np.int64)) * array.itemsize


def measure(systems: int, steps: int, policy: str, backend: str = "auto") -> dict:
    """Peak memory of ``simulate`` on workload (c)'s fleet with ``systems`` and ``steps``."""
    workload = large_fleet(systems, steps, policy, shared=True, label="(c)")
    large_fleet(8192, 2, policy, shared=True, label="warm-up").simulate(backend)
    plant = workload.plant
    plant_bytes = sum(_stored(a) for a in (plant.A, plant.covariance, plant.mean))
    plant_bytes += sum(_stored(f) + _stored(s) for f, s in plant._factors)
    tracemalloc.start()
    start = time.perf_counter()
    workload.simulate(backend)
    seconds = time.perf_counter() - start
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024   # kB on Linux
    return {"systems": systems, "steps": steps, "policy": policy, "backend": backend,
            "engine_peak_bytes": peak, "process_peak_rss_bytes": rss,
            "plant_bytes": plant_bytes, "seconds": seconds}


def main(argv: list[str] | None = None) -> int:
    """Command line: print the measurement as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", type=int, required=True)
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--policy", choices=["round-robin", "predictive"], default="predictive")
    parser.add_argument("--backend", choices=["auto", "numpy", "numba"], default="auto")
    args = parser.parse_args(argv)
    print(json.dumps(measure(args.systems, args.steps, args.policy, args.backend)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
