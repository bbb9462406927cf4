"""The simulation engine: one plant, several policies, many replicates, streaming statistics.

Semantics of one step ``k`` (DESIGN Sec. 2), for every policy ``p`` side by side:

1. the squared error ``||e_i(k)||^2`` is recorded (the cost of step ``k``);
2. the policy returns the transmit mask ``gamma(k)`` from it;
3. ``e(k+1) = A_model(k) (1 - gamma(k)) e(k) + w(k)`` with the plant's residual ``w(k)``,
   the same for every policy (common random numbers).

Errors are held as one array of shape (P, R, N, n) (policies, runs, systems, state), so a
step costs a handful of array operations whatever the number of policies and replicates.
Statistics are accumulated on the fly; memory grows with the horizon only by the per-step
means (P x T) unless ``per_system`` or ``traces`` is asked for.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from .errors import ConfigError, DivergenceWarning, check_int
from .policies.base import Policy, PolicyContext
from .results import SimulationResult
from .systems.base import Plant

__all__ = ["make_rng", "simulate", "as_seed_sequence"]


def as_seed_sequence(seed: int | np.random.SeedSequence) -> np.random.SeedSequence:
    """Return ``seed`` as a :class:`numpy.random.SeedSequence`."""
    if isinstance(seed, np.random.SeedSequence):
        return seed
    return np.random.SeedSequence(check_int("seed", seed, minimum=0))


def make_rng(seed: np.random.SeedSequence) -> np.random.Generator:
    """The engine's generator: SFC64, the fastest of numpy's bit generators here."""
    return np.random.Generator(np.random.SFC64(seed))


def _propagate(A: np.ndarray, error: np.ndarray) -> np.ndarray:
    """``A e`` for errors of shape (P, R, N, n) and A of shape (n, n) or (N, n, n)."""
    if A.ndim == 2:
        return error @ A.T
    # Unrolled multiply-adds beat matmul on stacks of tiny matrices (DESIGN Sec. 8).
    n = A.shape[-1]
    out = np.empty_like(error)
    for i in range(n):
        row = A[:, i, 0] * error[..., 0]
        for j in range(1, n):
            row += A[:, i, j] * error[..., j]
        out[..., i] = row
    return out


def simulate(plant: Plant, policies: Sequence[Policy], *, runs: int, steps: int,
             seed: int | np.random.SeedSequence = 0, per_system: bool = False,
             traces: bool = False) -> SimulationResult:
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

    Returns
    -------
    SimulationResult
        Statistics with axis order ``[policy, run, step, system]``.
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
    noise_seed, policy_seed = as_seed_sequence(seed).spawn(2)
    rng = make_rng(noise_seed)
    context = PolicyContext(plant=plant, runs=runs, steps=steps, seed=policy_seed)
    states = [policy.init(context) for policy in policies]

    P, N, n = len(policies), plant.systems, plant.state_dim
    phase_starts = (0, *change_steps)
    phase_of_step = np.searchsorted(phase_starts, np.arange(steps), side="right") - 1
    phase_lengths = np.diff([*phase_starts, steps])

    error = np.zeros((P, runs, N, n))
    mask = np.zeros((P, runs, N), dtype=bool)
    step_sum = np.zeros((P, steps))
    step_sum_sq = np.zeros((P, steps))
    transmissions = np.zeros((P, steps))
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
            squared = np.einsum("prni,prni->prn", error, error)
            for p, policy in enumerate(policies):
                mask[p], states[p] = policy.transmit(k, squared[p], states[p])
            run_mean = squared.mean(axis=2)                     # (P, R)
            finite = np.isfinite(run_mean).all(axis=1)
            newly = (~finite) & (diverged_step < 0)
            if newly.any():
                diverged_step[newly] = k
            step_sum[:, k] = run_mean.sum(axis=1)
            step_sum_sq[:, k] = np.einsum("pr,pr->p", run_mean, run_mean)
            transmissions[:, k] = mask.sum(axis=(1, 2)) / runs
            phase_run[:, :, phase] += run_mean
            phase_system[:, phase] += squared.sum(axis=1)
            if per_system:
                system_sum[:, k] = squared.sum(axis=1)
            if traces:
                trace_error[:, :, k] = squared
                trace_transmit[:, :, k] = mask
            error[mask] = 0.0
            error = _propagate(A, error)
            error += next(residuals)

    for p in np.flatnonzero(diverged_step >= 0):
        warnings.warn(f"policy {names[p]!r} diverged (overflow or NaN in its errors) at step "
                      f"{diverged_step[p]}", DivergenceWarning, stacklevel=2)
    mean = step_sum / runs
    with np.errstate(invalid="ignore", over="ignore"):
        variance = (step_sum_sq - runs * mean ** 2) / max(runs - 1, 1)
    std = np.sqrt(np.clip(variance, 0.0, None))
    details = [policy.describe(state) if hasattr(policy, "describe") else {}
               for policy, state in zip(policies, states)]
    return SimulationResult(
        policies=tuple(names),
        runs=runs,
        steps=steps,
        phase_starts=phase_starts,
        mean=mean,
        std=std,
        transmissions=transmissions,
        phase_run_mean=phase_run / phase_lengths,
        phase_system_mean=phase_system / (runs * phase_lengths[:, None]),
        system_mean=None if system_sum is None else system_sum / runs,
        squared_error=trace_error,
        transmit=trace_transmit,
        diverged_step=diverged_step,
        policy_details=tuple(details),
    )
