"""The two reference rates of every row: a plain Python loop and the normals floor.

``plain_loop_rate``
    the step recursion of ``docs/semantics.md`` (Sec. 2) written the way research code
    usually is: loops over runs, steps, policies and systems, a small numpy product per
    system, ``sorted`` for the top-K. Measured on a reduced size of the same workload (same
    fleet, policies and schedule) and reported as system-steps per second.
``normals_floor``
    the rate of drawing the workload's standard normals and nothing else, with the
    fastest generator this machine has (the compiled engine's inlined SFC64 + ziggurat on
    every thread, else numpy's ``Generator(SFC64)``). A system-step needs ``n`` normals,
    shared by the ``P`` policies of a simulation (common random numbers), so the floor in
    system-steps per second is ``normals per second * P / n``. No engine can beat it.
"""

from __future__ import annotations

import time

import numpy as np

from commsched import PolicyContext
from commsched._fast import driver
from commsched.engine import as_seed_sequence

from .workloads import Workload


def _schedule(workload: Workload, steps: int, runs: int):
    """Per policy and step: (shape, slots, delta), from the policies' own decisions (shape 0
    is round-robin's cyclic table in blocks, 1 top-K of the squared error)."""
    context = PolicyContext(plant=workload.plant, runs=runs, steps=steps,
                            seed=as_seed_sequence(workload.seed))
    states = [policy.init(context) for policy in workload.policies]
    plan = driver.lower_policies(workload.policies, states, context, steps)
    return plan.plan[:, :, 0], plan.plan[:, :, 1], plan.delta


def plain_loop(workload: Workload, schedule, *, runs: int, steps: int,
               seed: int = 0) -> float:
    """Run the plain loop; return the mean over runs, steps, policies and systems of the
    squared error (so that it computes what the engines compute; only its time is used).

    ``schedule`` is ``(kind, slots, delta)`` of shape (P, steps), from :func:`_schedule`.
    """
    plant = workload.plant
    systems = plant.systems
    kind, slots, delta = schedule
    rng = np.random.default_rng(seed)
    n = plant.state_dim
    total = 0.0
    for _ in range(runs):
        errors = [[np.zeros(n) for _ in range(systems)] for _ in workload.policies]
        for k in range(steps):
            params = plant.parameters(k)
            A = params.A_per_system
            std = np.sqrt(np.diagonal(params.covariance, axis1=1, axis2=2))
            noise = [std[i] * rng.standard_normal(n) + params.mean[i] for i in range(systems)]
            for p, policy_errors in enumerate(errors):
                squared = [float(e @ e) for e in policy_errors]
                total += sum(squared) / systems
                K = int(slots[p, k])
                if kind[p, k] == 0:
                    period = -(-systems // K)
                    start = (k % period) * K
                    holders = set(range(start, min(start + K, systems)))
                else:
                    order = sorted(range(systems), key=lambda i: (-squared[i], i))
                    holders = set(order[:K])
                for i in range(systems):
                    if i in holders and squared[i] >= delta[p, k]:
                        policy_errors[i] = noise[i].copy()
                    else:
                        policy_errors[i] = A[i] @ policy_errors[i] + noise[i]
    return total / (runs * steps * len(errors))


def plain_loop_rate(workload: Workload, *, systems: int, runs: int, steps: int) -> float:
    """System-steps per second of :func:`plain_loop` on a reduced size.

    The policies' own decisions (an adaptive policy's criterion) are taken before the
    clock starts, so the loop is timed alone.
    """
    systems = min(systems, workload.plant.systems)
    # Slot counts as a fraction of the fleet, so the reduced loop does the same work per
    # system (round-robin windows, top-K sort) as the full-size workload would.
    reduced = _reduced(workload, systems)
    schedule = _schedule(reduced, steps, runs)
    start = time.perf_counter()
    plain_loop(reduced, schedule, runs=runs, steps=steps)
    elapsed = time.perf_counter() - start
    return len(workload.policies) * runs * systems * steps / elapsed


def _reduced(workload: Workload, systems: int) -> Workload:
    if systems == workload.plant.systems:
        return workload
    from commsched import LinearFleet, Predictive, RoundRobin
    plant = workload.plant
    A = plant.A if plant.A.ndim == 2 else plant.A[:systems]
    fleet = LinearFleet(A, covariance=plant.covariance[:systems], mean=plant.mean[:systems],
                        systems=systems)
    scale = systems / plant.systems
    policies = []
    for policy in workload.policies:
        K = max(1, round(policy.slots * scale))
        kind = RoundRobin if isinstance(policy, RoundRobin) else Predictive
        policies.append(kind(K, policy.delta, name=policy.name))
    return Workload(workload.label, fleet, policies, workload.runs, workload.steps,
                    workload.seed)


def normals_per_second(count: int = 1 << 25, repeats: int = 5) -> tuple[float, str]:
    """Standard normals per second (median of ``repeats``) with the fastest generator on
    this machine, and a description of it."""
    if driver.available():
        import numba

        from commsched._fast import rng as compiled_rng
        threads = numba.get_num_threads()
        chunks = 4 * threads
        states = np.random.SFC64(7).random_raw(4 * chunks).reshape(chunks, 4)
        states = states.astype(np.uint64)
        compiled_rng.normals_only(states, 1000)                # compile or load the cache
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            compiled_rng.normals_only(states, count // chunks)
            times.append(time.perf_counter() - start)
        return ((count // chunks) * chunks / float(np.median(times)),
                f"inlined SFC64 + ziggurat (the compiled engine's), {threads} threads")
    rng = np.random.Generator(np.random.SFC64(7))
    out = np.empty(1 << 20)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(count // out.size):
            rng.standard_normal(out=out)
        times.append(time.perf_counter() - start)
    return ((count // out.size) * out.size / float(np.median(times)),
            "numpy Generator(SFC64), 1 thread (numba unavailable)")
