"""The simulation engine: one plant, several policies, many replicates, streaming statistics.

The step pipeline, the same in both engines, for every policy ``p`` side by side at step
``k`` (the project's statement of it: ``docs/semantics.md``):

1. **record the cost** ``||e_i(k)||^2`` (before the step's message has any effect);
2. **scheduler**: who holds a slot (a cyclic table, the top ``K`` of a score, ...);
3. **trigger**: a slot holder transmits iff ``||e_i(k)||^2 >= delta`` (paper eq. 3);
4. **channel**: which transmitted messages are delivered (acknowledged, so sensor and
   estimator agree on the outcome; :mod:`commsched.channels`);
5. **reset and propagate**: ``e(k+1) = A_model(k) (1 - d(k)) e(k) + w(k)`` with ``d`` the
   deliveries and ``w(k)`` the plant's residual, the same for every policy (common random
   numbers); with ``reset="zero"``, ``e(k+1) = (1 - d(k)) (A_model(k) e(k) + w(k))``.

Stages 2 and 3 are the policy's :meth:`~commsched.Policy.transmit`, stage 4 the channel's
shape; a policy learns the deliveries through :meth:`~commsched.Policy.feedback`. A policy
whose estimators learn changes by detection (``changes = "detected"``,
:mod:`commsched.detection`) adds a stage after the channel: a delivered message that
carries part of a new model resets nothing, and its errors propagate with its own model,
whose residual is ``w(k) + (A(k) - A_model) x(k)``; after the step the sensors' detectors
test the residuals of their models.

Two engines compute this. The numpy engine holds the errors as one array of shape
(n, P, R, N) (state component first, so that every operation runs over contiguous
(policies, runs, systems) slabs) and works for every plant and every policy. The compiled
engine (:mod:`commsched._fast`, numba) fuses a whole step into one pass per system with the
random numbers drawn inline; it covers a :class:`~commsched.LinearFleet` under policies and
channels that lower themselves to the shapes its kernels know
(:mod:`commsched.policies.shapes`, :mod:`commsched.channels`), which is where the large
workloads are. Both draw the same noise and the same channel outcomes and do the same
floating-point operations in the same order, so they agree bit for bit in the errors and
the transmissions, and in the statistics up to the order of the final sums.

Statistics are accumulated on the fly; memory grows with the horizon only by the per-step
means (P x T) unless ``per_system`` or ``traces`` is asked for.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from . import progress
from ._fast import driver
from ._fast.driver import simulate_compiled
from .channels import Channel, ChannelContext, MarkovLoss, channel_timeline
from .detection import DetectionRun, DetectionSettings, state_trajectory
from .errors import ConfigError, DivergenceWarning, check_choice, check_int
from .pipeline import (
    AUTO_COMPILED_MIN,
    BACKEND_VARIABLE,
    BACKENDS,
    RESETS,
    ChannelPhase,
    Statistics,
    compiled_pays_off,
    lower_channels,
    numpy_forced,
)
from .policies.base import Policy, PolicyContext, detects_changes
from .policies.shapes import RandomAccess
from .results import SimulationResult
from .seeding import as_seed_sequence, child_seed, child_seeds, make_rng
from .systems.base import Plant
from .systems.gusts import (
    Gust,
    GustSchedule,
    check_gusts,
    draw_gusts,
    gusted_plant,
    takes_gusts,
)

__all__ = ["BACKENDS", "RESETS", "as_seed_sequence", "child_seeds", "make_rng", "simulate"]

def _propagate(A: np.ndarray, error: np.ndarray, out: np.ndarray, term: np.ndarray) -> None:
    """``out = A e`` for errors of shape (n, P, R, N) and A of shape (n, n) or (N, n, n).

    Written as multiply-adds over contiguous slabs, summed left to right: faster than
    matmul on stacks of tiny matrices (about 4.5x on 4 x 4), and the very operations of the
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
                    phase_starts: tuple[int, ...], channels: tuple[ChannelPhase, ...],
                    channel_context: ChannelContext, reset: str,
                    advance: Callable[[int], None] | None = None, detection=None,
                    gusts: GustSchedule | None = None,
                    measurement_seed: np.random.SeedSequence | None = None):
    """The step pipeline in numpy: any plant, any policy. Returns the statistics' sums
    (with the gusts' records) and the traces (or None). ``advance(1)`` is called after
    each step. ``detection`` is the :class:`~commsched.detection.DetectionRun` of the
    detecting policies (None: there are none); ``gusts`` the resolved gusts (None: none),
    which enter the plant's residuals and add the records :class:`GustRecords` keeps.
    ``measurement_seed`` seeds the measurement noise of a fleet whose estimators filter
    raw measurements."""
    P, N, n = len(policies), plant.systems, plant.state_dim
    phase_of_step = np.searchsorted(phase_starts, np.arange(steps), side="right") - 1
    channel_starts = {phase.start: phase for phase in channels}

    error = np.zeros((n, P, runs, N))
    advanced = np.empty_like(error)
    term = np.empty((P, runs, N))
    mask = np.zeros((P, runs, N), dtype=bool)
    step_sum = np.zeros((P, steps))
    step_sum_sq = np.zeros((P, steps))
    transmit_count = np.zeros((P, steps))
    delivered_count = np.zeros((P, steps))
    collision_count = np.zeros((P, steps))
    phase_run = np.zeros((P, runs, len(phase_starts)))
    phase_system = np.zeros((P, len(phase_starts), N))
    system_sum = np.zeros((P, steps, N)) if per_system else None
    trace_error = np.zeros((P, runs, steps, N)) if traces else None
    trace_transmit = np.zeros((P, runs, steps, N), dtype=bool) if traces else None
    trace_delivered = np.zeros((P, runs, steps, N), dtype=bool) if traces else None
    diverged_step = np.full(P, -1)
    records = None if gusts is None else GustRecords(P, runs, steps, N, len(gusts))
    source = gusted_plant(plant, gusts)

    if detection is None:
        residuals = source.residuals(runs, steps, rng)
    else:
        trajectory = state_trajectory(source, runs, steps, rng)
    A = plant.parameters(0).A
    remote = _RemoteFilter.of(plant, P, runs, measurement_seed)
    channel, medium = None, None
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(steps):
            phase = phase_of_step[k]
            if k == phase_starts[phase]:
                A = plant.parameters(k).A
                if remote is not None:
                    remote.model(plant.parameters(k))
            if detection is not None:
                detection.start_step(k)
            if k in channel_starts:
                previous, channel = channel, channel_starts[k].shape
                # A Markov medium keeps its state across a change of its parameters.
                if channel is not None and not (isinstance(channel, MarkovLoss)
                                                and isinstance(previous, MarkovLoss)):
                    medium = channel.init(channel_context)
            # 1. The cost of step k. A fresh array each step: policies may keep it.
            squared = error[0] * error[0]
            for j in range(1, n):
                np.multiply(error[j], error[j], out=term)
                squared += term
            run_mean = squared.mean(axis=2)                     # (P, R)
            finite = np.isfinite(run_mean).all(axis=1)
            newly = (~finite) & (diverged_step < 0)
            if newly.any():
                diverged_step[newly] = k
            step_sum[:, k] = run_mean.sum(axis=1)
            if records is not None:
                records.record(k, run_mean, gusts.active(k))
            step_sum_sq[:, k] = np.einsum("pr,pr->p", run_mean, run_mean)
            phase_run[:, :, phase] += run_mean
            per_system_sum = squared.sum(axis=1)
            phase_system[:, phase] += per_system_sum
            if per_system:
                system_sum[:, k] = per_system_sum
            # 2-3. Scheduler and trigger (on what the sensor knows: with raw measurements
            # sent, the innovation y - C x_remote).
            known = squared if remote is None else remote.innovations(error)
            for p, policy in enumerate(policies):
                mask[p], states[p] = policy.transmit(k, known[p], states[p])
            # 4. Channel: contention for the medium (random access), then the channel.
            survived = np.stack([policy.contend(k, mask[p], states[p])
                                 for p, policy in enumerate(policies)])
            collision_count[:, k] = (mask & ~survived).sum(axis=(1, 2))
            if channel is None:
                delivered = survived
            else:
                delivered, medium = channel.deliver(k, survived, medium, channel_context)
            # Messages that carry part of an announced model deliver no state.
            state = delivered if detection is None else detection.consume(delivered)
            for p, policy in enumerate(policies):
                states[p] = policy.feedback(k, state[p], states[p])
            if records is not None:
                records.deliver(state)
            transmit_count[:, k] = mask.sum(axis=(1, 2))
            delivered_count[:, k] = delivered.sum(axis=(1, 2))
            if traces:
                trace_error[:, :, k] = squared
                trace_transmit[:, :, k] = mask
                trace_delivered[:, :, k] = delivered
            # 5. Reset and propagate. A delivery resets the error before the prediction
            # (A 0 + w = w), or, with the zero reset, after it.
            if detection is not None:
                saved = detection.save_errors(error)
            if remote is not None:
                remote.update(error, state)
            elif reset == "noise":
                np.copyto(error, 0.0, where=state)
            _propagate(A, error, advanced, term)
            if detection is None:
                residual = next(residuals)
            else:
                detection.x[...], residual, following = next(trajectory)
            advanced += np.moveaxis(residual, -1, 0)[:, None]
            if reset == "zero":
                np.copyto(advanced, 0.0, where=state)
            if detection is not None:
                detection.correct(advanced, saved, state, reset)
                detection.detect(k, residual, following)
                detection.tell(k + 1, detection.finish_step(k), policies, states)
            error, advanced = advanced, error
            if advance is not None:
                advance(1)

    statistics = Statistics(step_sum=step_sum, step_sum_sq=step_sum_sq,
                            transmit_count=transmit_count, delivered_count=delivered_count,
                            collision_count=collision_count, phase_run=phase_run,
                            phase_system=phase_system, system_sum=system_sum,
                            diverged_step=diverged_step,
                            run_step_mean=None if records is None else records.run_step_mean,
                            gust_ages=None if records is None else tuple(
                                records.age_histogram))
    return statistics, trace_error, trace_transmit, trace_delivered


class GustRecords:
    """What the numpy engine keeps for runs with gusts: each run's mean over systems at
    every step (for windows of any length around the gusts) and, per gust, the histogram
    of the systems' ages during it (staleness).

    The age of a system's information (``docs/semantics.md``): ``a(0) = 0``, ``a(k+1) = 1``
    after a delivery at ``k``, else ``a(k) + 1``; the histogram counts the system-steps of
    the gust, over all runs, by the age at the step (before its message).

    Attributes
    ----------
    run_step_mean : ndarray, shape (P, R, T)
    age_histogram : list of ndarray
        Per gust, shape (P, A): system-steps of age ``a`` (``a < A``).
    """

    def __init__(self, policies: int, runs: int, steps: int, systems: int,
                 gusts: int) -> None:
        self.run_step_mean = np.zeros((policies, runs, steps))
        self.age = np.zeros((policies, runs, systems), dtype=np.int64)
        self.age_histogram = [np.zeros((policies, 1), dtype=np.int64) for _ in range(gusts)]

    def record(self, step: int, run_mean: np.ndarray, gust: int) -> None:
        """The step's run means (P, R), and the ages if gust ``gust`` (>= 0) is in force."""
        self.run_step_mean[:, :, step] = run_mean
        if gust < 0:
            return
        largest = int(self.age.max()) + 1
        histogram = self.age_histogram[gust]
        if histogram.shape[1] < largest:
            grown = np.zeros((histogram.shape[0], largest), dtype=np.int64)
            grown[:, :histogram.shape[1]] = histogram
            histogram = self.age_histogram[gust] = grown
        for p in range(histogram.shape[0]):
            counts = np.bincount(self.age[p].reshape(-1), minlength=largest)
            histogram[p, :counts.size] += counts

    def deliver(self, delivered: np.ndarray) -> None:
        """Advance the ages by the step's deliveries (P, R, N)."""
        self.age += 1
        self.age[delivered] = 1


def filter_errors(plant: Plant, phase_starts: Sequence[int]) -> np.ndarray | None:
    """``tr Pbar_i`` of each phase, shape (phases, N), for sensors that measure (None when
    every sensor sees its state): what the true cost adds to the error the sensor knows."""
    values = [getattr(plant.parameters(start), "filter_error", None) for start in phase_starts]
    if all(value is None for value in values):
        return None
    return np.stack([np.zeros(plant.systems) if value is None else
                     np.asarray(value, dtype=float) for value in values])


def _add_filter_errors(offsets: np.ndarray, phase_of_step: np.ndarray, mean: np.ndarray,
                       phase_run_mean: np.ndarray, phase_system_mean: np.ndarray,
                       system_mean: np.ndarray | None,
                       squared_error: np.ndarray | None) -> None:
    """The recorded cost of measuring sensors, in place: ``||eps_i(k)||^2 + tr Pbar_i``, the
    expected true squared error given the measurements (its mean over runs is the true
    ``E||x_i - x_remote_i||^2``); the spread over runs is unchanged."""
    fleet = offsets.mean(axis=1)                                   # (phases,)
    mean += fleet[phase_of_step]
    phase_run_mean += fleet
    phase_system_mean += offsets
    if system_mean is not None:
        system_mean += offsets[phase_of_step]
    if squared_error is not None:
        squared_error += offsets[phase_of_step][None, None]


class _RemoteFilter:
    """The remote estimators' Kalman filters with intermittent observations (numpy engine):
    per policy, run and system the error covariance ``P(k)`` of the prediction, updated
    with the delivered measurement ``y(k) = C x(k) + r(k)`` and propagated,
    ``P(k+1) = A P^+ A^T + Sigma``; the error ``e = x - x_remote`` is updated alike,
    ``e^+ = e - K (C e + r)``. The measurement noise has its own stream, common to all
    policies."""

    def __init__(self, C: np.ndarray, R: np.ndarray, policies: int, runs: int, systems: int,
                 seed: np.random.SeedSequence) -> None:
        n = C.shape[-1]
        self.C = np.ascontiguousarray(np.broadcast_to(C, (systems, *C.shape[-2:])))
        self.R = R
        self.noise_factor = np.linalg.cholesky(R)
        self.covariance = np.zeros((policies, runs, systems, n, n))
        self.rng = make_rng(seed)
        self.A = self.Sigma = None
        self.innovation: np.ndarray | None = None

    @classmethod
    def of(cls, plant: Plant, policies: int, runs: int,
           seed: np.random.SeedSequence | None) -> _RemoteFilter | None:
        measurement = getattr(plant.parameters(0), "measurement", None)
        if measurement is None:
            return None
        return cls(*measurement, policies, runs, plant.systems, seed)

    def model(self, parameters: Any) -> None:
        """The model from a change step on."""
        self.A = np.broadcast_to(parameters.A, parameters.covariance.shape)
        self.Sigma = parameters.covariance

    def innovations(self, error: np.ndarray) -> np.ndarray:
        """Draw the step's measurement noise and return ``||y - C x_remote||^2`` per
        policy, run and system (what the sensor knows); keeps the innovations."""
        runs, systems = error.shape[2], error.shape[3]
        z = self.rng.standard_normal((runs, systems, self.C.shape[1]))
        noise = np.einsum("spq,rsq->rsp", self.noise_factor, z)
        self.innovation = np.einsum("spi,iPrs->Prsp", self.C, error) + noise
        return (self.innovation ** 2).sum(axis=-1)

    def update(self, error: np.ndarray, delivered: np.ndarray) -> None:
        """The measurement update of the delivered, then the covariance's prediction."""
        P = self.covariance
        if delivered.any():
            PC = np.einsum("Prsij,skj->Prsik", P, self.C)                  # P C^T
            S = np.einsum("spi,Prsik->Prspk", self.C, PC) + self.R[None, None]
            gain = np.swapaxes(np.linalg.solve(S, np.swapaxes(PC, -1, -2)), -1, -2)
            correction = np.einsum("Prsip,Prsp->Prsi", gain, self.innovation)
            error -= np.moveaxis(np.where(delivered[..., None], correction, 0.0), -1, 0)
            updated = P - np.einsum("Prsip,Prsjp->Prsij", gain, PC)
            P = np.where(delivered[..., None, None], 0.5 * (updated + np.swapaxes(
                updated, -1, -2)), P)
        self.covariance = np.einsum("sij,Prsjk,slk->Prsil", self.A, P, self.A) + self.Sigma


def warn_divergence(names: Sequence[str], diverged_step: np.ndarray,
                    stacklevel: int = 3) -> None:
    """Warn (:class:`~commsched.errors.DivergenceWarning`) for each policy whose errors
    overflowed or became NaN; ``diverged_step`` (P,) holds the first step of a non-finite
    run mean, or -1. ``stacklevel`` counts as in :func:`warnings.warn` from inside this
    function: 3 names the line that called its caller."""
    for p in np.flatnonzero(diverged_step >= 0):
        warnings.warn(f"policy {names[p]!r} diverged (overflow or NaN in its errors) at step "
                      f"{diverged_step[p]}", DivergenceWarning, stacklevel=stacklevel)


def _choose_backend(backend: str, plant: Plant, policies: Sequence[Policy], states: list,
                    context: PolicyContext, channels: tuple[ChannelPhase, ...],
                    traces: bool) -> tuple[str, str | None]:
    """``("numpy" | "numba", reason)`` for this simulation (see :func:`simulate`); the
    reason says why the compiled engine does not run it (None when it does)."""
    check_choice("backend", backend, BACKENDS)
    if backend == "numpy":
        return "numpy", "backend='numpy' was asked for"
    reason = driver.not_applicable(plant, policies, states, context, channels, traces)
    if reason is None and getattr(plant.parameters(0), "measurement", None) is not None:
        reason = ("the estimators filter raw measurements (filtering='estimator'), which "
                  "only the numpy engine runs")
    if backend == "numba":
        if reason is not None:
            raise ConfigError(f"backend: the compiled engine cannot run this simulation: "
                              f"{reason}; use backend='auto' or 'numpy'")
        if not driver.available():
            raise ConfigError(f"backend: the compiled engine needs numba, which failed to "
                              f"import ({driver.import_error()!r})")
        return "numba", None
    if numpy_forced():
        return "numpy", f"the environment variable {BACKEND_VARIABLE} is 'numpy'"
    if reason is None and not driver.available():
        reason = f"numba failed to import ({driver.import_error()!r})"
    work = len(policies) * context.runs * context.steps * plant.systems
    if reason is None and not compiled_pays_off(work):
        # By the size alone, so that the same call always takes the same engine (the
        # statistics of the two agree only to the rounding of their sums).
        reason = (f"a small simulation ({work} system-steps, below {AUTO_COMPILED_MIN}): "
                  f"the numpy engine runs it in less time than a compiled kernel takes to "
                  f"load")
    if reason is not None:
        logging.getLogger("commsched").info("numpy engine: %s", reason)
        return "numpy", reason
    return "numba", None


def simulate(plant: Plant, policies: Sequence[Policy], *, runs: int, steps: int,
             seed: int | np.random.SeedSequence = 0, per_system: bool = False,
             traces: bool = False, backend: str = "auto",
             channel: Channel | Sequence[tuple[int, Channel]] | None = None,
             reset: str = "noise", detection: Any = None,
             gusts: Sequence[Gust] | None = None) -> SimulationResult:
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
        Also keep every squared error, transmission and delivery, shape (P, R, T, N).
    backend : {"auto", "numpy", "numba"}
        Which engine runs the step loop. ``"numba"`` is the compiled engine: a
        :class:`~commsched.LinearFleet` under policies and channels that lower themselves to
        the kernels' shapes (every built-in one does), without ``traces``; it is compiled
        once and cached on disk. ``"numpy"`` runs anything. ``"auto"`` (default) takes the
        compiled engine where it applies and numba imports, for simulations of at least
        :data:`~commsched.pipeline.AUTO_COMPILED_MIN` system-steps (policies x runs x
        systems x steps: a smaller one runs faster on the numpy engine than a compiled
        kernel loads), unless the environment variable ``COMMSCHED_BACKEND`` is ``numpy``;
        the result's ``engine`` and ``engine_note`` say which ran and why. Both engines
        draw the same noise and channel outcomes and give the same errors and transmissions
        bit for bit (the statistics agree to rounding of their sums), so the choice changes
        the speed only.
    channel : Channel or sequence of (int, Channel), optional
        The channel stage: one channel for the whole run, or the channel in force from each
        step on (the first at step 0; every later step must be a change step of the
        plant). Default: the ideal channel, which draws no random numbers.
    reset : {"noise", "zero"}
        What a delivered message does: ``"noise"`` (paper eq. 2) resets the error to the
        step's noise, ``e(k+1) = w(k)``; ``"zero"`` makes it zero, ``e(k+1) = 0`` (the
        message carries the state at reception, the convention of other codes).
    detection : DetectionSettings, optional
        How the sensors of policies with ``changes = "detected"`` detect changes and
        re-identify (:mod:`commsched.detection`); default settings when omitted. Ignored
        when no policy detects.
    gusts : sequence of Gust, optional
        Transient disturbances (:class:`~commsched.systems.gusts.Gust`): from its step, for
        its duration, the noise covariance of the hit systems is multiplied by its scale
        (and its mean force added); a gust with ``count`` hits systems drawn per run from
        the seed, the same for every policy. They follow each other in time; both engines
        apply them alike (the same errors bit for bit). A linear fleet's noise is scaled;
        the cart-poles take a gust as a force on the hit carts (their input noise scaled,
        the mean force in newtons added). The result then has ``gusts`` (per gust
        and policy: errors, staleness, recovery).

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
    reset = check_choice("reset", reset, RESETS)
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
    timeline = channel_timeline(channel)
    for start, _ in timeline[1:]:
        if start not in change_steps:
            raise ConfigError(f"channel: a channel change at step {start} must be a change "
                              f"step of the plant (phase boundaries: {list(change_steps)})")
    channels = lower_channels(tuple((s, c) for s, c in timeline if s < steps), plant.systems)
    root = as_seed_sequence(seed)
    noise_seed, policy_seed, channel_seed = child_seeds(root, 3)
    gusts = check_gusts(gusts, systems=plant.systems, state_dim=plant.state_dim, steps=steps)
    if gusts and getattr(plant, "measuring", False):
        raise ConfigError("gusts: gusts need sensors that see their state; this fleet's "
                          "sensors measure (C, R)")
    if gusts and not takes_gusts(plant):
        raise ConfigError(f"gusts: a {type(plant).__name__} takes no gusts (its residuals "
                          f"come from its own simulation, not from noise the engine can "
                          f"scale, and it does not take them itself)")
    if gusts and getattr(plant, "takes_gusts", False):
        for index, gust in enumerate(gusts):
            if gust.mean is not None and np.ptp(gust.mean) != 0:
                raise ConfigError(f"gusts[{index}].mean: a {type(plant).__name__} takes a "
                                  f"gust's mean as one force on each hit system; expected a "
                                  f"number, got {gust.mean.tolist()}")
    schedule = draw_gusts(gusts, runs=runs, systems=plant.systems,
                          seed=child_seed(root, 3)) if gusts else None
    channel_context = ChannelContext(runs, plant.systems,
                                     channel_seed.generate_state(3, np.uint64))
    rng = make_rng(noise_seed)
    context = PolicyContext(plant=plant, runs=runs, steps=steps, seed=policy_seed,
                            channel=timeline, reset=reset)
    # A policy that detects changes schedules with what its network knows: the model of
    # step 0, not the plant's model after a change (an optimised table, an index).
    detecting = [detects_changes(policy) for policy in policies]
    known = context.knowing(plant.parameters(0)) if any(detecting) else None
    states = [policy.init(known if detects else context)
              for policy, detects in zip(policies, detecting, strict=True)]
    run_detection = None
    if reset == "zero" and getattr(plant.parameters(0), "measurement", None) is not None:
        raise ConfigError("reset: the estimators that filter raw measurements take the "
                          "reset 'noise' (the update is the filter's), got 'zero'")
    if any(detecting) and getattr(plant.parameters(0), "measurement", None) is not None:
        raise ConfigError("policy.changes: change detection with measuring sensors tests "
                          "the sensors' filters' innovations and needs filtering = "
                          "'sensor'; with filtering = 'estimator' use changes = 'known'")
    if any(detecting):
        if detection is None:
            detection = DetectionSettings()
        elif not isinstance(detection, DetectionSettings):
            raise ConfigError(f"detection: expected a DetectionSettings, got "
                              f"{type(detection).__name__}")
        run_detection = DetectionRun(plant, detection, policies, runs=runs, steps=steps)
    engine, engine_note = _choose_backend(backend, plant, policies, states, context,
                                          channels, traces)
    phase_starts = (0, *change_steps)
    phase_lengths = np.diff([*phase_starts, steps])

    trace_error = trace_transmit = trace_delivered = None
    with progress.task("simulation", steps) as advance:
        reported = advance if progress.active() else None
        if engine == "numba":
            statistics = simulate_compiled(plant, policies, states, context, channels,
                                           channel_context, runs=runs, steps=steps, rng=rng,
                                           per_system=per_system, reset=reset,
                                           advance=reported, detection=run_detection,
                                           gusts=schedule)
        else:
            statistics, trace_error, trace_transmit, trace_delivered = _simulate_numpy(
                plant, policies, states, runs=runs, steps=steps, rng=rng,
                per_system=per_system, traces=traces, phase_starts=phase_starts,
                channels=channels, channel_context=channel_context, reset=reset,
                advance=reported, detection=run_detection, gusts=schedule,
                measurement_seed=child_seed(root, 4))
    if run_detection is not None:
        run_detection.finish()

    diverged_step = statistics.diverged_step
    warn_divergence(names, diverged_step)
    mean = statistics.step_sum / runs
    with np.errstate(invalid="ignore", over="ignore"):
        variance = (statistics.step_sum_sq - runs * mean ** 2) / max(runs - 1, 1)
    std = np.sqrt(np.clip(variance, 0.0, None))
    phase_run_mean = statistics.phase_run / phase_lengths
    phase_system_mean = statistics.phase_system / (runs * phase_lengths[:, None])
    system_mean = None if statistics.system_sum is None else statistics.system_sum / runs
    offsets = filter_errors(plant, phase_starts)
    if offsets is not None:
        phase_of_step = np.repeat(np.arange(len(phase_starts)), phase_lengths)
        _add_filter_errors(offsets, phase_of_step, mean, phase_run_mean, phase_system_mean,
                           system_mean, trace_error)
    details = [policy.describe(state) if hasattr(policy, "describe") else {}
               for policy, state in zip(policies, states, strict=True)]
    # Delivery counts are kept only where a channel can lose messages, so results of
    # ideal channels stay exactly what they were (and their files do too).
    contention = any(type(policy).contend is not Policy.contend and any(
        isinstance(segment.shape, RandomAccess) for segment in getattr(state, "segments", ()))
        for policy, state in zip(policies, states, strict=True))
    lossy = contention or any(phase.shape is not None for phase in channels)
    return SimulationResult(
        policies=tuple(names),
        runs=runs,
        steps=steps,
        phase_starts=phase_starts,
        mean=mean,
        std=std,
        transmissions=statistics.transmit_count / runs,
        delivered=statistics.delivered_count / runs if lossy else None,
        collisions=statistics.collision_count / runs if contention else None,
        phase_run_mean=phase_run_mean,
        phase_system_mean=phase_system_mean,
        system_mean=system_mean,
        squared_error=trace_error,
        transmit=trace_transmit,
        delivered_traces=trace_delivered if lossy else None,
        diverged_step=diverged_step,
        policy_details=tuple(details),
        engine=engine,
        engine_note=engine_note,
        detection=None if run_detection is None else run_detection.report(names),
        detection_per_run=None if run_detection is None else run_detection.per_run(),
        gusts=None if schedule is None else schedule.describe(),
        run_step_mean=statistics.run_step_mean,
        gust_ages=statistics.gust_ages,
        stale_age=None if schedule is None else _cycle(plant.systems, policies),
    )


def _cycle(systems: int, policies: Sequence[Policy]) -> int:
    """The round-robin cycle ``ceil(N / K_per)`` of the network the policies share:
    ``K_per`` is an adaptive policy's periodic slot count, else the largest slot count of
    the policies that draw on it (of all policies, when none does)."""
    slots = [p.network_slots[0] for p in policies if hasattr(p, "network_slots")]
    if not slots:
        slots = [p.slots for p in policies
                 if tuple(getattr(p, "budget", ())) == ("slots_periodic",)
                 and getattr(p, "slots", None)]
    if not slots:
        slots = [p.slots for p in policies if getattr(p, "slots", None)] or [systems]
    return -(-systems // max(slots))
