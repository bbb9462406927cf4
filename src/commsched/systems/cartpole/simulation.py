"""A cart-pole fleet's simulation and the identification of its phases: :class:`Rollout`
(one simulation of the fleet's timeline of configurations) and :func:`identify_phase` (the
least-squares closed loop of one phase from simulated logs, :class:`PhaseIdentification`).
Both take the :class:`~commsched.systems.cartpole.CartPoleFleet` whose settings they use.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from ...errors import ConfigError
from ...identification import LinearFit, fit_transition, one_step_residuals, residual_statistics
from ...seeding import child_seed, make_rng
from ..base import SystemParameters
from .model import CART_POSITION, MAX_CARTS_PER_MODEL, POLE_ANGLE, STATE_DIM, CartPolePhysics
from .report import BalanceReport

__all__ = ["Configuration", "PhaseIdentification", "Rollout", "identify_phase", "phase_report",
           "read_only"]

#: Steps of input noise drawn in one call; the stream does not depend on it.
_NOISE_BLOCK = 32


def read_only(array: np.ndarray) -> np.ndarray:
    """``array`` itself, made read-only (for arrays this module created and now hands out)."""
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class Configuration:
    """The physical configuration of a fleet from one step on (one phase)."""

    start: int
    cart_mass: tuple[float, ...]
    hold_position: tuple[float, ...]       # NaN: not held

    @property
    def held(self) -> np.ndarray:
        return ~np.isnan(np.asarray(self.hold_position))

    def without_holds(self) -> Configuration:
        return Configuration(self.start, self.cart_mass, (math.nan,) * len(self.cart_mass))


# -- simulation ------------------------------------------------------------------------

class Rollout:
    """One simulation of a fleet's timeline, as an iterator over the logged states.

    Iterating yields ``x(0) .. x(steps)``, each of shape (runs, N, 4), after
    ``fleet.settle_steps`` unlogged settling steps. ``timeline[0]`` (start 0) is in force
    while settling; steps are numbered from ``-settle_steps``, and the sine's time origin
    is the start of settling. The MuJoCo models are built when the first state is asked
    for; runs are split into models of at most :data:`MAX_CARTS_PER_MODEL` carts.

    Draws from ``rng``, in this order: initial states (runs, N, 4), sine phase offsets
    (runs, N) if ``fleet.random_sine_phase``, then input noise in blocks of steps
    (block, runs, N).

    A simulation in progress, hence mutable and single-use:

    ``balance``
        None until the last state has been computed, then the :class:`BalanceReport` of
        the whole simulation. It is set before the last state is yielded, so a consumer
        that takes exactly the states it needs (the engine) has it without resuming the
        iterator.
    ``sine``
        With ``log_sine``, the list of the sine forces applied from ``k`` to ``k + 1`` for
        ``k >= 0`` (each (runs, N)), appended as the simulation goes; else None.

    Parameters
    ----------
    fleet : CartPoleFleet
        Settings, gain and the physics of the simulated carts.
    timeline : sequence of configurations
        The fleet's phases (start step, cart masses, hold positions), ascending starts,
        the first starting at 0.
    runs, steps : int
    rng : numpy.random.Generator
    log_sine : bool
    gusts : GustSchedule, optional
        Gusts as forces on the hit carts: during a gust their input noise is scaled by
        ``sqrt(scale)`` and the gust's mean force added
        (:meth:`~commsched.systems.gusts.GustSchedule.apply_force`).
    """

    def __init__(self, fleet: Any, timeline: Sequence[Configuration], runs: int,
                 steps: int, rng: np.random.Generator, *, log_sine: bool = False,
                 gusts: Any = None) -> None:
        self.balance: BalanceReport | None = None
        self.sine: list[np.ndarray] | None = [] if log_sine else None
        self._gusts = gusts
        self._states = self._simulate(fleet, tuple(timeline), runs, steps, rng)

    def __iter__(self) -> Rollout:
        return self

    def __next__(self) -> np.ndarray:
        return next(self._states)

    def _simulate(self, fleet: Any, timeline: tuple[Configuration, ...],
                  runs: int, steps: int, rng: np.random.Generator) -> Iterator[np.ndarray]:
        N = fleet.systems
        std = np.asarray(fleet.initial_state_std)
        first = timeline[0]
        x = rng.standard_normal((runs, N, STATE_DIM)) * std
        # A cart held from the start starts at its hold position (the closed-loop rest).
        x[:, :, CART_POSITION] += np.nan_to_num(np.asarray(first.hold_position), nan=0.0)
        phase = np.broadcast_to(np.asarray(fleet.sine_phase), (runs, N)).copy()
        if fleet.random_sine_phase:
            phase += rng.uniform(0.0, 2 * np.pi, size=(runs, N))
        amplitude = np.asarray(fleet.sine_amplitude)
        omega = 2 * np.pi * np.asarray(fleet.sine_frequency) * fleet.controller_period
        K = fleet.gain
        angle_bound = fleet.angle_bound
        force_limit = fleet.force_limit
        noise_std = fleet.input_noise_std
        substeps = fleet.substeps
        sine_log = self.sine

        # Whole runs per model, so each model's carts are (its runs) x N in run-major order.
        per_model = max(1, MAX_CARTS_PER_MODEL // N)
        chunks = [(r, min(r + per_model, runs)) for r in range(0, runs, per_model)]
        physics = [CartPolePhysics((b - a) * N, fleet.constants, fleet.physics_timestep,
                                   np.tile(first.cart_mass, b - a)) for a, b in chunks]
        for (a, b), p in zip(chunks, physics, strict=True):
            p.set_state(x[a:b].reshape(-1, STATE_DIM))

        max_angle = np.abs(x[:, :, POLE_ANGLE])
        held_sum = np.zeros((runs, N))
        saturated = 0
        held_steps = np.zeros(N)
        exceeded = max_angle > angle_bound
        first_exceeded = np.where(exceeded, -fleet.settle_steps, 0)
        settle = fleet.settle_steps
        starts = {c.start: c for c in timeline[1:]}
        configuration = None

        def balance() -> BalanceReport:
            with np.errstate(invalid="ignore", divide="ignore"):
                held_mean = np.where(held_steps > 0, held_sum / held_steps, np.nan)
            return BalanceReport(angle_bound, max_angle, exceeded, first_exceeded,
                                 sum(p.instability_warnings() for p in physics), held_mean,
                                 saturated)

        if steps == 0 and settle == 0:
            self.balance = balance()
        if settle == 0:
            yield x.copy()
        for j in range(settle + steps):
            k = j - settle
            if configuration is None or k in starts:
                previous, configuration = configuration, starts.get(k, first)
                if previous is not None:
                    changed = np.flatnonzero(np.asarray(configuration.cart_mass)
                                             != np.asarray(previous.cart_mass))
                    if changed.size:
                        new_mass = np.asarray(configuration.cart_mass)[changed]
                        for (a, b), p in zip(chunks, physics, strict=True):
                            carts = (np.arange(b - a)[:, None] * N + changed).ravel()
                            p.set_cart_mass(carts, np.tile(new_mass, b - a))
                hold_force = K[CART_POSITION] * np.nan_to_num(
                    np.asarray(configuration.hold_position), nan=0.0)
                for (a, b), p in zip(chunks, physics, strict=True):
                    p.set_external_force(np.tile(hold_force, b - a))
            if j % _NOISE_BLOCK == 0:
                noise = rng.standard_normal((min(_NOISE_BLOCK, settle + steps - j), runs, N))
                noise *= noise_std
            sine = amplitude * np.sin(omega * j + phase)
            if sine_log is not None and k >= 0:
                sine_log.append(sine)
            disturbance = noise[j % _NOISE_BLOCK]
            if self._gusts is not None and k >= 0:
                disturbance = self._gusts.apply_force(k, disturbance)
            force = -(x @ K) + sine + disturbance
            clipped = np.abs(force) > force_limit
            if clipped.any():
                saturated += int(clipped.sum())
                np.clip(force, -force_limit, force_limit, out=force)
            x = np.empty_like(x)
            for (a, b), p in zip(chunks, physics, strict=True):
                p.set_motor_force(force[a:b].reshape(-1))
                p.step(substeps)
                x[a:b] = p.state().reshape(b - a, N, STATE_DIM)
            angle = np.abs(x[:, :, POLE_ANGLE])
            np.maximum(max_angle, angle, out=max_angle)
            # "not <=" also catches NaN.
            newly = ~exceeded & ~(angle <= angle_bound)
            first_exceeded[newly] = k + 1
            exceeded |= newly
            if k >= 0:
                held = configuration.held
                held_sum[:, held] += x[:, held, CART_POSITION]
                held_steps[held] += 1
            if k == steps - 1:
                self.balance = balance()
            if k >= -1:
                yield x.copy()


# -- identification ----------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PhaseIdentification:
    """The identified model of one phase and what went into it (immutable; read-only arrays).

    Attributes
    ----------
    phase : int
        Index of the phase (0: from step 0; ``j``: from ``change_steps[j - 1]``).
    configuration : Configuration
        The phase's start step, cart masses and hold positions.
    with_sine : bool
        Whether the logged sine force was a regressor of the fit.
    fit : LinearFit
        The least-squares fit on the logs without holds.
    parameters : SystemParameters
        What the estimators and criteria use: ``fit.A`` and the mean and covariance of the
        estimator's residual (on the logs with the holds, when the phase has any).
    residual_rms : ndarray, shape (N,)
        Root mean squared norm of the estimator's residual, per cart.
    balance : BalanceReport
        Balance check of the logs without holds.
    linearised_closed_loop : tuple of (float, ndarray) pairs
        ``A - B K`` of the linearised cart-pole for each cart mass of the phase.
    """

    phase: int
    configuration: Configuration
    with_sine: bool
    fit: LinearFit
    parameters: SystemParameters
    residual_rms: np.ndarray
    balance: BalanceReport
    linearised_closed_loop: tuple[tuple[float, np.ndarray], ...]


def _identification_log(fleet: Any, configuration: Configuration,
                        key: tuple[int, ...]
                        ) -> tuple[np.ndarray, np.ndarray, BalanceReport]:
    """Identification log of one fixed configuration, after settling: states
    (R, T + 1, N, 4), sine forces (R, T, N) and the balance check. ``key`` extends the
    identification seed's spawn key, so that every log has its own stream."""
    rng = make_rng(child_seed(fleet.identification_seed, *key))
    fixed = (Configuration(0, configuration.cart_mass, configuration.hold_position),)
    rollout = Rollout(fleet, fixed, fleet.identification_runs, fleet.identification_steps,
                      rng, log_sine=True)
    states = np.stack(list(rollout), axis=1)
    balance = rollout.balance
    if not balance.all_balanced:
        raise ConfigError(
            f"{balance.message()} during the identification runs of the "
            f"configuration from step {configuration.start} (cart masses "
            f"{sorted(set(configuration.cart_mass))} kg); the controller cannot keep "
            "the poles up: lower sine_amplitude or input_noise_std, or raise state_cost")
    return states, np.stack(rollout.sine, axis=1), balance


def identify_phase(fleet: Any, phase: int) -> PhaseIdentification:
    """Identify the closed loop of one phase of ``fleet`` from simulated logs.

    Logs ``fleet.identification_runs`` runs of ``fleet.identification_steps`` steps with
    the phase's cart masses and no holds, fits ``x(k+1) ~ A_i x(k)`` per cart (with the
    logged sine as a regressor when ``fleet.identify_with_sine``), and takes the residual
    statistics of ``A`` on logs of the phase as it really is (a second set of logs, with
    the holds, when the phase holds a cart). Deterministic: the logs draw from streams
    spawned from ``fleet.identification_seed`` and the phase index.

    Raises
    ------
    ConfigError
        When a pole falls during the identification logs.
    """
    configuration = fleet.configurations[phase]
    undisturbed, sine, balance = _identification_log(fleet, configuration.without_holds(),
                                                     (phase, 0))
    fit = fit_transition(undisturbed, sine[..., None] if fleet.identify_with_sine else None)
    held = configuration.held
    # The estimator predicts with A alone: its residual keeps the sine's share.
    estimator_log = (_identification_log(fleet, configuration, (phase, 1))[0] if held.any()
                     else undisturbed)
    residual = one_step_residuals(estimator_log, fit.A)
    mean, covariance = residual_statistics(residual)
    rms = np.sqrt(np.einsum("rtni,rtni->n", residual, residual)
                  / (residual.shape[0] * residual.shape[1]))
    for item in fields(fit):
        value = getattr(fit, item.name)
        if isinstance(value, np.ndarray):
            read_only(value)
    linear = {m: read_only(fleet.closed_loop_matrix(m)) for m in set(configuration.cart_mass)}
    return PhaseIdentification(
        phase=phase, configuration=configuration, with_sine=fleet.identify_with_sine,
        fit=fit,
        parameters=SystemParameters(fit.A, read_only(covariance), read_only(mean)),
        residual_rms=read_only(rms), balance=balance,
        linearised_closed_loop=tuple(linear.items()))


def phase_report(identification: PhaseIdentification) -> dict[str, Any]:
    """The identification of one phase, JSON-ready.

    Its start step and cart masses, the regression, the fit quality
    (:meth:`commsched.identification.LinearFit.report`), the estimator's residual (per-cart
    RMS, covariance trace and mean norm), the held carts, the largest pole angle of the
    logs and the relative spectral-norm distance of each identified ``A_i`` to the
    linearised closed loop ``A - B K`` of its cart mass.
    """
    configuration = identification.configuration
    fit = identification.fit
    parameters = identification.parameters
    held = configuration.held
    report: dict[str, Any] = {
        "start": configuration.start,
        "cart_mass_kg": list(configuration.cart_mass),
        "regression": "x(k+1) ~ A x(k) + b s(k), s the logged sine force"
                      if identification.with_sine else "x(k+1) ~ A x(k)",
        "fit": fit.report(),
        "estimator_residual": {
            "from": "logs with the holds, A from logs without" if held.any()
                    else "the identification logs",
            "rms": identification.residual_rms.tolist(),
            "covariance_trace": np.trace(parameters.covariance, axis1=-2, axis2=-1).tolist(),
            "mean_norm": np.linalg.norm(parameters.mean, axis=-1).tolist()},
        "held_systems": np.flatnonzero(held).tolist(),
        "identification_max_abs_angle_rad": float(identification.balance.max_abs_angle.max()),
    }
    # How far the identified matrices are from the linearised closed loop, per cart.
    linear = dict(identification.linearised_closed_loop)
    reference = np.stack([linear[m] for m in configuration.cart_mass])
    report["distance_to_linearised_closed_loop"] = (
        np.linalg.norm(fit.A - reference, ord=2, axis=(-2, -1))
        / np.linalg.norm(reference, ord=2, axis=(-2, -1))).tolist()
    report["linearised_closed_loop_spectral_radius"] = {
        f"{m:g} kg": float(np.abs(np.linalg.eigvals(a)).max()) for m, a in linear.items()}
    return report
