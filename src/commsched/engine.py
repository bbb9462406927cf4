"""The simulation engine: one plant, several policies, many replicates, streaming statistics.

Semantics of one step ``k`` (DESIGN Sec. 2), for every policy ``p`` side by side:

1. the squared error ``||e_i(k)||^2`` is recorded (the cost of step ``k``);
2. the policy returns the transmit mask ``gamma(k)`` from it;
3. ``e(k+1) = A_model(k) (1 - gamma(k)) e(k) + w(k)`` with the plant's residual ``w(k)``,
   the same for every policy (common random numbers).

Two engines compute this. The numpy engine holds the errors as one array of shape
(n, P, R, N) (state component first, so that every operation runs over contiguous
(policies, runs, systems) slabs) and works for every plant and every policy. The compiled
engine (:mod:`commsched._fast`, numba) fuses a whole step into one pass per system with the
random numbers drawn inline; it covers a :class:`~commsched.LinearFleet` under the built-in
policies, which is where the large workloads are. Both draw the same noise and do the same
floating-point operations in the same order, so they agree bit for bit in the errors and
the transmissions, and in the statistics up to the order of the final sums.

Statistics are accumulated on the fly; memory grows with the horizon only by the per-step
means (P x T) unless ``per_system`` or ``traces`` is asked for.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError, DivergenceWarning, check_choice, check_int
from .policies.base import Policy, PolicyContext
from .results import SimulationResult
from .systems.base import Plant

__all__ = ["BACKENDS", "as_seed_sequence", "child_seeds", "make_rng", "simulate"]

#: Values of ``simulate(..., backend=...)``.
BACKENDS = ("auto", "numpy", "numba")
#: Environment variable that turns the compiled engine off for ``backend="auto"``.
BACKEND_VARIABLE = "COMMSCHED_BACKEND"


def as_seed_sequence(seed: int | np.random.SeedSequence) -> np.random.SeedSequence:
    """Return ``seed`` as a :class:`numpy.random.SeedSequence`."""
    if isinstance(seed, np.random.SeedSequence):
        return seed
    return np.random.SeedSequence(check_int("seed", seed, minimum=0))


def child_seeds(seed: np.random.SeedSequence, count: int) -> list[np.random.SeedSequence]:
    """The first ``count`` children of ``seed``, derived without advancing it.

    Equal to ``seed.spawn(count)`` on a fresh sequence, but calling it twice on the same
    object gives the same children, so passing one SeedSequence to two simulations gives
    bit-identical results (``spawn`` would hand out new children each time).

    Parameters
    ----------
    seed : numpy.random.SeedSequence
    count : int
    """
    return [np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, i),
                                   pool_size=seed.pool_size) for i in range(count)]


def make_rng(seed: np.random.SeedSequence) -> np.random.Generator:
    """The engine's generator: SFC64, the fastest of numpy's bit generators here."""
    return np.random.Generator(np.random.SFC64(seed))


@dataclass
class Statistics:
    """The sums a step loop accumulates; :func:`simulate` turns them into a
    :class:`~commsched.SimulationResult` (shapes as there; sums, not means). Both the
    numpy loop and the compiled one (:mod:`commsched._fast`) return one."""

    step_sum: np.ndarray          # (P, T) sum over runs of the run's mean over systems
    step_sum_sq: np.ndarray       # (P, T) sum over runs of its square
    transmit_count: np.ndarray    # (P, T) transmissions summed over runs and systems
    phase_run: np.ndarray         # (P, R, phases) sum over the phase's steps of run means
    phase_system: np.ndarray      # (P, phases, N) sum over runs and the phase's steps
    system_sum: np.ndarray | None  # (P, T, N) sum over runs
    diverged_step: np.ndarray     # (P,) first step with a non-finite run mean, else -1


def _propagate(A: np.ndarray, error: np.ndarray, out: np.ndarray, term: np.ndarray) -> None:
    """``out = A e`` for errors of shape (n, P, R, N) and A of shape (n, n) or (N, n, n).

    Written as multiply-adds over contiguous slabs, summed left to right: faster than
    matmul on stacks of tiny matrices (DESIGN Sec. 8), and the very operations of the
    compiled engine, so that both give the same bits.
    """
    n = error.shape[0]
    for i in range(n):
        np.multiply(A[..., i, 0], error[0], out=out[i])
        for j in range(1, n):
            np.multiply(A[..., i, j], error[j], out=term)
            out[i] += term


def _simulate_numpy(plant: Plant, policies: Sequence[Policy], states: list, *, runs: int,
                    steps: int, rng: np.random.Generator, per_system: bool, traces: bool,
                    phase_starts: tuple[int, ...]):
    """The step loop in numpy: any plant, any policy. Returns the statistics' sums and the
    traces (or None)."""
    P, N, n = len(policies), plant.systems, plant.state_dim
    phase_of_step = np.searchsorted(phase_starts, np.arange(steps), side="right") - 1

    error = np.zeros((n, P, runs, N))
    advanced = np.empty_like(error)
    term = np.empty((P, runs, N))
    mask = np.zeros((P, runs, N), dtype=bool)
    step_sum = np.zeros((P, steps))
    step_sum_sq = np.zeros((P, steps))
    transmit_count = np.zeros((P, steps))
    phase_run = np.zeros((P, runs, len(phase_starts)))
    phase_system = np.zeros((P, len(phase_starts), N))
    system_sum = np.zeros((P, steps, N)) if per_system else None
    trace_error = np.zeros((P, runs, steps, N)) if traces else None
    trace_transmit = np.zeros((P, runs, steps, N), dtype=bool) if traces else None
    diverged_step = np.full(P, -1)

    residuals = plant.residuals(runs, steps, rng)
    A = plant.parameters(0).A
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(steps):
            phase = phase_of_step[k]
            if k == phase_starts[phase]:
                A = plant.parameters(k).A
            # A fresh array each step: policies may keep what they are given.
            squared = error[0] * error[0]
            for j in range(1, n):
                np.multiply(error[j], error[j], out=term)
                squared += term
            for p, policy in enumerate(policies):
                mask[p], states[p] = policy.transmit(k, squared[p], states[p])
            run_mean = squared.mean(axis=2)                     # (P, R)
            finite = np.isfinite(run_mean).all(axis=1)
            newly = (~finite) & (diverged_step < 0)
            if newly.any():
                diverged_step[newly] = k
            step_sum[:, k] = run_mean.sum(axis=1)
            step_sum_sq[:, k] = np.einsum("pr,pr->p", run_mean, run_mean)
            transmit_count[:, k] = mask.sum(axis=(1, 2))
            phase_run[:, :, phase] += run_mean
            per_system_sum = squared.sum(axis=1)
            phase_system[:, phase] += per_system_sum
            if per_system:
                system_sum[:, k] = per_system_sum
            if traces:
                trace_error[:, :, k] = squared
                trace_transmit[:, :, k] = mask
            # A transmission resets the error before the prediction: A 0 + w = w.
            np.copyto(error, 0.0, where=mask)
            _propagate(A, error, advanced, term)
            advanced += np.moveaxis(next(residuals), -1, 0)[:, None]
            error, advanced = advanced, error

    statistics = Statistics(step_sum=step_sum, step_sum_sq=step_sum_sq,
                            transmit_count=transmit_count, phase_run=phase_run,
                            phase_system=phase_system, system_sum=system_sum,
                            diverged_step=diverged_step)
    return statistics, trace_error, trace_transmit


def _choose_backend(backend: str, plant: Plant, policies: Sequence[Policy],
                    traces: bool) -> str:
    """``"numpy"`` or ``"numba"`` for this simulation (see :func:`simulate`)."""
    check_choice("backend", backend, BACKENDS)
    if backend == "numpy":
        return "numpy"
    from ._fast import driver
    reason = driver.not_applicable(plant, policies, traces)
    if backend == "numba":
        if reason is not None:
            raise ConfigError(f"backend: the compiled engine cannot run this simulation: "
                              f"{reason}; use backend='auto' or 'numpy'")
        if not driver.available():
            raise ConfigError(f"backend: the compiled engine needs numba, which failed to "
                              f"import ({driver.import_error()!r})")
        return "numba"
    if os.environ.get(BACKEND_VARIABLE, "").strip().lower() == "numpy":
        return "numpy"
    return "numba" if reason is None and driver.available() else "numpy"


def simulate(plant: Plant, policies: Sequence[Policy], *, runs: int, steps: int,
             seed: int | np.random.SeedSequence = 0, per_system: bool = False,
             traces: bool = False, backend: str = "auto") -> SimulationResult:
    """Simulate ``policies`` on ``plant`` with common random numbers.

    Parameters
    ----------
    plant : Plant
        The fleet (e.g. :class:`commsched.LinearFleet`).
    policies : sequence of Policy
        Schedulers to compare; names must be unique.
    runs : int
        Monte-Carlo replicates ``R``, simulated together in the arrays.
    steps : int
        Horizon ``T``; every change step of the plant must lie in ``1 .. T - 1``.
    seed : int or numpy.random.SeedSequence
        Everything random derives from it: same seed, bit-identical results.
    per_system : bool
        Also keep the mean over runs per step and system, shape (P, T, N).
    traces : bool
        Also keep every squared error and transmission, shape (P, R, T, N).
    backend : {"auto", "numpy", "numba"}
        Which engine runs the step loop. ``"numba"`` is the compiled engine: a
        :class:`~commsched.LinearFleet` under :class:`~commsched.RoundRobin`,
        :class:`~commsched.Predictive` and :class:`~commsched.Adaptive` policies, without
        ``traces``; it is compiled once and cached on disk. ``"numpy"`` runs anything.
        ``"auto"`` (default) takes the compiled engine where it applies and numba imports,
        unless the environment variable ``COMMSCHED_BACKEND`` is ``numpy``. Both engines
        draw the same noise and give the same errors and transmissions bit for bit (the
        statistics agree to rounding of their sums), so the choice changes the speed only.

    Returns
    -------
    SimulationResult
        Statistics with axis order ``[policy, run, step, system]``.

    Raises
    ------
    ConfigError
        On invalid arguments, or ``backend="numba"`` where the compiled engine does not
        apply or numba is missing.
    """
    runs = check_int("runs", runs, minimum=1)
    steps = check_int("steps", steps, minimum=1)
    if not policies:
        raise ConfigError("policy: expected at least one policy, got none")
    names = [p.name for p in policies]
    if len(set(names)) != len(names):
        raise ConfigError(f"policy.name: expected unique policy names, got {names}")
    change_steps = tuple(plant.change_steps)
    for step in change_steps:
        if not 0 < step < steps:
            raise ConfigError(f"change.step: expected a step in 1..{steps - 1} (inside the "
                              f"horizon of {steps} steps), got {step}")
    engine = _choose_backend(backend, plant, policies, traces)
    noise_seed, policy_seed = child_seeds(as_seed_sequence(seed), 2)
    rng = make_rng(noise_seed)
    context = PolicyContext(plant=plant, runs=runs, steps=steps, seed=policy_seed)
    states = [policy.init(context) for policy in policies]
    phase_starts = (0, *change_steps)
    phase_lengths = np.diff([*phase_starts, steps])

    if engine == "numba":
        from ._fast.driver import simulate_compiled
        statistics = simulate_compiled(plant, policies, states, runs=runs, steps=steps,
                                       rng=rng, per_system=per_system)
        trace_error = trace_transmit = None
    else:
        statistics, trace_error, trace_transmit = _simulate_numpy(
            plant, policies, states, runs=runs, steps=steps, rng=rng, per_system=per_system,
            traces=traces, phase_starts=phase_starts)

    diverged_step = statistics.diverged_step
    for p in np.flatnonzero(diverged_step >= 0):
        warnings.warn(f"policy {names[p]!r} diverged (overflow or NaN in its errors) at step "
                      f"{diverged_step[p]}", DivergenceWarning, stacklevel=2)
    mean = statistics.step_sum / runs
    with np.errstate(invalid="ignore", over="ignore"):
        variance = (statistics.step_sum_sq - runs * mean ** 2) / max(runs - 1, 1)
    std = np.sqrt(np.clip(variance, 0.0, None))
    details = [policy.describe(state) if hasattr(policy, "describe") else {}
               for policy, state in zip(policies, states, strict=True)]
    system_sum = statistics.system_sum
    return SimulationResult(
        policies=tuple(names),
        runs=runs,
        steps=steps,
        phase_starts=phase_starts,
        mean=mean,
        std=std,
        transmissions=statistics.transmit_count / runs,
        phase_run_mean=statistics.phase_run / phase_lengths,
        phase_system_mean=statistics.phase_system / (runs * phase_lengths[:, None]),
        system_mean=None if system_sum is None else system_sum / runs,
        squared_error=trace_error,
        transmit=trace_transmit,
        diverged_step=diverged_step,
        policy_details=tuple(details),
    )
