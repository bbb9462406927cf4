"""The criteria that choose a scheme for a model: the paper's bound criterion and the
simulation criterion. One module gives both verdicts to the runner, the sweeps, ``advise``
and the adaptive policy.

``"bound"``
    the paper's (Sec. 3.3): predictive iff Lemma 1's bound is below the worst Prop. 1
    bound (ties: round-robin);
``"simulation"``
    beyond the paper: simulate both schemes on the model in force for a short horizon
    (common random numbers) and take the one with the lower mean (or worst-system) squared
    error; this is the "average performance measure" the paper's discussion asks for;
``"robust"``
    the lowest worst case over a family of gusts (:func:`robust_criterion`): the
    robustness the paper's discussion names next.

Cost of the simulation criterion. It simulates about ``_CRITERION_BUDGET`` = 2e5
system-replicates per step (``runs = min(100, max(4, 2e5 // N))``) for ``horizon`` steps
and both schemes. A large fleet of *alike* systems (one shared ``A``, one covariance, one
noise mean, a channel with one set of parameters) is simulated as a smaller fleet of the
same make-up: ``N / s`` systems with ``K_per / s`` and ``K_pred / s`` slots, for the
largest integer ``s`` that divides ``N``, ``K_per`` and ``K_pred`` and leaves at least
``_REDUCED_SYSTEMS`` systems. The bandwidth fractions ``K / N``, the periods ``T_per`` and
``T_pred`` and (for round-robin) every system's slot pattern are those of the full fleet:
system ``i`` of the full fleet has exactly the schedule of system ``i // s`` of the reduced
one, so round-robin's expected fleet mean is the full fleet's exactly. Predictive
triggering couples the systems only through the ranking of their errors; with exchangeable
systems its per-system mean depends on the fleet size only through fluctuations of the
ranking threshold, which are of relative order ``1 / sqrt(K_pred / s)`` and average out
(the tests compare reduced and full fleets within their confidence intervals). The
reduced fleet keeps the criterion's sample size (system-replicates per step) and so the
width of its confidence interval at the budget, while the cost stops growing with ``N``;
``details`` report ``systems`` and the slots simulated. With ``objective="worst"`` the
largest per-system mean is taken over the reduced fleet's systems, each of which stands for
``s`` alike systems of the full fleet.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cached_property
from typing import Any

import numpy as np

from . import bounds
from ._fast import driver
from ._fast.driver import simulate_models
from .channels import IndependentLoss, MarkovLoss, channel_timeline
from .engine import RESETS, numpy_forced, simulate, warn_divergence
from .errors import check_choice, check_int, is_uniform
from .policies.base import PolicyContext
from .policies.schedulers import Predictive, RoundRobin
from .results import confidence_interval
from .seeding import make_rng
from .systems.base import SystemParameters, noise_factor
from .systems.gusts import Gust, disturbance_order, schedule_expectation_under_gusts
from .systems.linear import Change, LinearFleet

__all__ = ["CRITERIA", "OBJECTIVES", "bound_verdict", "criterion_fleet", "criterion_runs",
           "gust_counts", "gust_window_means", "periodic_gust_exact", "phase_bounds",
           "reduced_fleet", "robust_criterion", "simulation_criterion",
           "simulation_criterion_batch"]

CRITERIA = ("bound", "simulation", "robust")
OBJECTIVES = ("mean", "worst")
#: Largest N * T_per for which Prop. 1 is evaluated per system (powers cost N T_per n^3).
_BOUND_BUDGET = 5_000_000
#: System-replicates simulated per step by the simulation criterion when runs are automatic.
_CRITERION_BUDGET = 200_000
#: Fewest systems of the smaller fleet that stands in for a large fleet of alike systems.
_REDUCED_SYSTEMS = 20_000


def phase_bounds(parameters: SystemParameters, delta: float, slots_periodic: int,
                 slots_predictive: int) -> dict[str, Any]:
    """Prop. 1 (worst system) and Lemma 1 (each variant) for one model, JSON-ready.

    Prop. 1 is skipped, with a note, when ``N T_per`` is too large to form the powers of
    per-system matrices. For measuring sensors (``parameters.filter_error``) the bounds are
    those of the error the sensor knows plus ``tr Pbar_i`` (Prop. 1, per system) and plus
    the largest ``tr Pbar_i`` (Lemma 1, which bounds every system).

    Parameters
    ----------
    parameters : SystemParameters
        The model in force.
    delta : float
        Trigger threshold.
    slots_periodic, slots_predictive : int
        ``K_per`` and ``K_pred``.
    """
    N = parameters.systems
    out: dict[str, Any] = {}
    offset = parameters.filter_error
    if parameters.shared or N * bounds.periodic_period(N, slots_periodic) <= _BOUND_BUDGET:
        periodic = bounds.periodic_bound(parameters.A, parameters.covariance, delta,
                                         slots_periodic)
        if offset is not None:
            periodic = periodic + offset
        out["periodic_worst"] = float(np.max(periodic))
        out["periodic_worst_system"] = int(np.argmax(periodic))
    else:
        out["periodic_worst"] = None
        out["note"] = "Prop. 1 not evaluated: N * T_per too large for per-system powers"
    for variant in bounds.LEMMA_VARIANTS:
        key = "predictive" if variant == "precise" else f"predictive_{variant.replace('-', '_')}"
        out[key] = bounds.predictive_bound(parameters.A, parameters.covariance, delta,
                                           slots_predictive, variant)
        if offset is not None:
            out[key] = float(out[key] + np.max(offset))
    out["assumption1_violations"] = int(np.sum(~bounds.assumption1_holds(
        parameters.A, parameters.covariance)))
    return out


def bound_verdict(values: dict[str, Any], variant: str = "precise") -> str:
    """The bound criterion's choice from :func:`phase_bounds` values.

    Predictive iff the Lemma 1 bound of ``variant`` is below the worst Prop. 1 bound; ties,
    and a Prop. 1 bound that was not evaluated, go to round-robin.

    Parameters
    ----------
    values : dict
        The output of :func:`phase_bounds`.
    variant : {"precise", "printed", "group-max"}
        The Lemma 1 variant compared.
    """
    check_choice("variant", variant, bounds.LEMMA_VARIANTS)
    key = "predictive" if variant == "precise" else f"predictive_{variant.replace('-', '_')}"
    worst = values.get("periodic_worst")
    return "predictive" if worst is not None and values[key] < worst else "round-robin"


def _alike(parameters: SystemParameters, channel: Any) -> bool:
    """Whether all systems are alike: one A, one covariance, one mean, and a channel with
    one set of parameters (the ideal channel, or one whose shape has width 1)."""
    if not (parameters.shared and is_uniform(parameters.covariance)
            and is_uniform(parameters.mean)) or parameters.measurement is not None:
        return False
    if channel is None:
        return True
    try:
        shape = channel.lower(1)
    except Exception:  # noqa: BLE001 -- per-system parameters: a width check refuses 1
        return False
    if shape is None:
        return True
    if isinstance(shape, IndependentLoss):
        return shape.loss.shape == (1,)
    if isinstance(shape, MarkovLoss):
        return all(getattr(shape, name).shape == (1,) for name in (
            "good_to_bad", "bad_to_good", "loss_good", "loss_bad"))
    return False


def criterion_fleet(parameters: SystemParameters, slots_periodic: int, slots_predictive: int,
                    channel: Any = None) -> tuple[int, int, int]:
    """``(systems, K_per, K_pred)`` the simulation criterion simulates for a model.

    The fleet itself, or for a large fleet of alike systems the smaller fleet of the same
    make-up described in the module docstring (``N / s`` systems, ``K / s`` slots).

    Parameters
    ----------
    parameters : SystemParameters
        The model in force.
    slots_periodic, slots_predictive : int
        ``K_per`` and ``K_pred`` of the full fleet.
    channel : Channel, optional
        The channel in force (default: ideal).
    """
    if not _alike(parameters, channel):
        return parameters.systems, slots_periodic, slots_predictive
    return reduced_fleet(parameters.systems, slots_periodic, slots_predictive)


def reduced_fleet(systems: int, slots_periodic: int, slots_predictive: int
                  ) -> tuple[int, int, int]:
    """``(N / s, K_per / s, K_pred / s)`` for the largest integer ``s`` that divides all
    three and leaves at least ``_REDUCED_SYSTEMS`` systems, where the fewest runs (4) of
    the whole fleet exceed the criterion's budget; else ``(N, K_per, K_pred)``. For alike
    systems only (:func:`criterion_fleet`).

    Parameters
    ----------
    systems, slots_periodic, slots_predictive : int
        ``N``, ``K_per`` and ``K_pred`` of the full fleet.
    """
    if systems * 4 <= _CRITERION_BUDGET:
        return systems, slots_periodic, slots_predictive
    common = math.gcd(systems, slots_periodic, slots_predictive)
    best = 1
    for divisor in range(1, math.isqrt(common) + 1):
        if common % divisor:
            continue
        for s in (divisor, common // divisor):
            if systems // s >= _REDUCED_SYSTEMS and s > best:
                best = s
    return systems // best, slots_periodic // best, slots_predictive // best


def criterion_runs(systems: int, runs: int | None = None) -> int:
    """Replicates of the simulation criterion for a fleet of ``systems`` (simulated):
    ``runs`` when given, else ``min(100, max(4, 2e5 // systems))``."""
    if runs is not None:
        return runs
    return int(min(100, max(4, _CRITERION_BUDGET // systems)))


def simulation_criterion(parameters: SystemParameters, delta: float, slots_periodic: int,
                         slots_predictive: int, *, horizon: int = 200,
                         runs: int | None = None, objective: str = "mean",
                         seed: int | np.random.SeedSequence = 0, channel: Any = None,
                         reset: str = "noise", schemes: Sequence[Any] | None = None
                         ) -> tuple[str, dict[str, Any]]:
    """Choose the scheme with the lower simulated error on a fixed model.

    The schemes (round-robin and predictive triggering unless ``schemes`` are given) are
    simulated (common random numbers) on ``parameters`` from zero error for ``horizon``
    steps; the first ``min(horizon // 2, 2 T_pred)`` steps are a burn-in.
    ``objective="mean"`` compares the mean over steps, systems and runs; ``"worst"`` the
    largest per-system mean. Ties go to the scheme listed first (round-robin). A large
    fleet of alike systems compared under the default pair is simulated as a smaller fleet of
    the same make-up (:func:`criterion_fleet`; the module docstring says why that is sound);
    given ``schemes`` are simulated on the whole fleet.

    Parameters
    ----------
    parameters : SystemParameters
        The model (A, noise covariance and mean) in force.
    delta : float
    slots_periodic, slots_predictive : int
    horizon : int
    runs : int, optional
        Replicates; by default ``min(100, max(4, 200000 // N))`` (``N`` of the fleet
        simulated) so large fleets stay cheap.
    objective : {"mean", "worst"}
    seed : int or SeedSequence
    channel : Channel, optional
        The channel both schemes are simulated over (default: ideal).
    reset : {"noise", "zero"}
        The reset convention.
    schemes : sequence of Policy, optional
        The policies compared, with distinct names (default: ``RoundRobin(slots_periodic,
        delta)`` and ``Predictive(slots_predictive, delta)``).

    Returns
    -------
    choice : str
        The name of the chosen scheme (``"round-robin"`` or ``"predictive"`` by default).
    details : dict
        The compared values with 95% confidence intervals, the horizon and the runs (and,
        for a reduced fleet, the ``systems`` and slots simulated).
    """

    check_choice("objective", objective, OBJECTIVES)
    systems, periodic, predictive = criterion_fleet(parameters, slots_periodic,
                                                    slots_predictive, channel)
    runs_given = runs
    runs = criterion_runs(systems, runs)
    burn_in = max(1, min(horizon // 2, 2 * bounds.predictive_period(systems, predictive)))
    # A change that changes nothing marks the start of the measuring window.
    if schemes is not None:     # candidates keep their own slots: the whole fleet
        systems, periodic, predictive = (parameters.systems, slots_periodic,
                                         slots_predictive)
        runs = criterion_runs(systems, runs_given)
        burn_in = max(1, min(horizon // 2,
                             2 * bounds.predictive_period(systems, predictive)))
    if parameters.measurement is not None:     # raw measurements, filtered remotely
        C, R = parameters.measurement
        fleet = LinearFleet(parameters.A, covariance=parameters.covariance,
                            systems=systems, changes=[Change(step=burn_in)], C=C, R=R,
                            filtering="estimator")
    elif systems == parameters.systems:
        fleet = LinearFleet(parameters.A, covariance=parameters.covariance,
                            mean=parameters.mean, systems=systems,
                            changes=[Change(step=burn_in)])
    else:
        fleet = LinearFleet(parameters.A, covariance=parameters.covariance[0],
                            mean=parameters.mean[0], systems=systems,
                            changes=[Change(step=burn_in)])
    if schemes is None:
        schemes = [RoundRobin(periodic, delta), Predictive(predictive, delta)]
    result = simulate(fleet, list(schemes), runs=runs, steps=horizon, seed=seed,
                      channel=channel, reset=reset)
    window = result.phase_statistics()[1]
    values: dict[str, Any] = {}
    # Measuring sensors: the fleet simulated is that of the error the sensor knows; the
    # true cost adds each system's tr Pbar (alike systems of a reduced fleet share one).
    offset = parameters.filter_error
    shift, shifts = (0.0, 0.0) if offset is None else (
        float(np.mean(offset)), offset if systems == parameters.systems else offset[:systems])
    for p, name in enumerate(result.policies):
        entry = window["mean_squared_error"][name]
        values[name] = {"mean": float(entry["mean"]) + shift,
                        "ci95": [float(v) + shift for v in entry["ci95"]],
                        "worst_system_mean": float(
                            (result.phase_system_mean[p, 1] + shifts).max())}
    key = "mean" if objective == "mean" else "worst_system_mean"
    choice = result.policies[0]
    for name in result.policies[1:]:          # strictly lower wins: ties to the first
        if values[name][key] < values[choice][key]:
            choice = name
    reduced = {} if systems == parameters.systems else {
        "systems": systems, "slots_periodic": periodic, "slots_predictive": predictive}
    return choice, {**values, "objective": objective, "horizon": horizon, "runs": runs,
                    "burn_in": burn_in, **reduced}


class _ModelBatch:
    """Several models of one fleet simulated side by side: run ``r`` of the simulation is
    replicate ``r % replicates`` of model ``r // replicates``. ``A`` is (runs, N, n, n),
    which the numpy engine broadcasts per run; each model draws its noise from its own
    seed (:meth:`noise`, for both paths of :func:`simulation_criterion_batch`), so its
    numbers do not depend on the other models of the batch."""

    def __init__(self, models: list[SystemParameters], replicates: int, burn_in: int,
                 seeds: list[np.random.SeedSequence]) -> None:
        self.models, self.replicates, self.seeds = models, replicates, seeds
        self.systems, self.state_dim = models[0].systems, models[0].state_dim
        self.change_steps = (burn_in,)
        #: Per model, ``(factor, scale)`` of :func:`~commsched.systems.base.noise_factor`.
        self.factors = [noise_factor(m.covariance) for m in models]

    @cached_property
    def _A(self) -> np.ndarray:
        first = np.asarray(self.models[0].A)
        if all(np.array_equal(np.asarray(m.A), first) for m in self.models[1:]):
            return first                  # one A for every model: the engine's fast path
        A = np.repeat(np.stack([np.array(m.A_per_system) for m in self.models]),
                      self.replicates, axis=0)
        # Stored (n, n, runs, N) so that every entry A[..., i, j] the engine reads is one
        # contiguous (runs, N) slab.
        return np.ascontiguousarray(A.transpose(2, 3, 0, 1)).transpose(2, 3, 0, 1)

    def parameters(self, step: int) -> SystemParameters:
        return SystemParameters(self._A, self.models[0].covariance, self.models[0].mean)

    def noise(self, model: int, steps: int) -> np.ndarray:
        """The residuals of model ``model``, shape (steps, replicates, N, n): standard
        normals from its seed, times its noise factor, plus its mean."""
        factor, scale = self.factors[model]
        shape = (steps, self.replicates, self.systems, self.state_dim)
        z = make_rng(self.seeds[model]).standard_normal(shape)
        if scale is not None:                     # Sigma = v I: no product needed
            z *= scale[:, None]
        else:
            z = np.einsum("nij,trnj->trni", factor, z)
        mean = self.models[model].mean
        if np.any(mean):
            z += mean
        return z

    def residuals(self, runs: int, steps: int, rng: np.random.Generator):
        noise = np.empty((steps, runs, self.systems, self.state_dim))
        for m in range(len(self.models)):
            noise[:, m * self.replicates:(m + 1) * self.replicates] = self.noise(m, steps)
        yield from noise


def compiled_criterion(objective: str, channel: Any, systems: int) -> bool:
    """Whether :func:`simulation_criterion_batch` runs compiled: for the mean objective over
    the ideal channel, where numba works and ``COMMSCHED_BACKEND`` is not ``numpy``.

    Unlike ``simulate(backend="auto")`` it takes the kernels however small the batch: an
    adaptive policy evaluates its criterion again and again (per run and change, with
    detected changes), so the kernels, compiled or loaded once, soon pay off."""
    if objective != "mean":
        return False
    timeline = channel_timeline(channel)
    if len(timeline) != 1 or timeline[0][1].lower(systems) is not None:
        return False
    if numpy_forced():
        return False
    return driver.available()


def _run_means_numpy(batch: _ModelBatch, schemes: list[Any], horizon: int, channel: Any,
                     reset: str, traces: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """The batch on the numpy engine: each run's mean over the measured phase, shape
    (2, models, replicates), and with ``traces`` the squared errors (2, runs, T, N)."""
    result = simulate(batch, schemes, runs=batch.replicates * len(batch.models),
                      steps=horizon, backend="numpy", channel=channel, reset=reset,
                      traces=traces)
    per_run = result.phase_run_mean[:, :, 1].reshape(2, len(batch.models), batch.replicates)
    return per_run, result.squared_error


#: Models per call of the compiled engine in a criterion's batch: the state of every run of
#: a call is held at once, so a large batch goes in slices (the models are independent).
_MODELS_PER_CALL = 256


def _run_means_compiled(batch: _ModelBatch, schemes: list[Any], horizon: int,
                        reset: str) -> np.ndarray:
    """The batch on the compiled engine's own kernels (:func:`commsched._fast.driver.
    simulate_models`: one chunk of runs per model): each run's mean over the measured
    phase, shape (2, models, replicates), as :func:`_run_means_numpy` gives it (to the
    order of the sums over systems)."""
    reset = check_choice("reset", reset, RESETS)
    M, N, n, R = len(batch.models), batch.systems, batch.state_dim, batch.replicates
    context = PolicyContext(plant=batch, runs=R, steps=horizon,
                            seed=np.random.SeedSequence(0))
    lowered = [scheme.lower(context, scheme.init(context)) for scheme in schemes]
    keys = np.zeros(3, dtype=np.uint64)         # no random draws of the shapes
    burn_in = batch.change_steps[0]
    means = np.empty((2, M, R))
    diverged = np.full(2, -1, dtype=np.int64)
    for first in range(0, M, _MODELS_PER_CALL):
        models = range(first, min(first + _MODELS_PER_CALL, M))
        count = len(models)
        A = np.empty((count, N, n, n))
        scale = np.zeros((count, N))
        mean = np.zeros((count, N, n))
        has_mean = np.zeros(count, dtype=np.bool_)
        rng_state = np.zeros((count, 4), dtype=np.uint64)
        noise_index = np.full(count, -1, dtype=np.int64)
        full = [m for m in models if batch.factors[m][1] is None]
        given = np.empty((len(full), horizon, R, N, n)) if full else np.zeros((1,) * 5)
        for index, m in enumerate(full):
            noise_index[m - first] = index
            given[index] = batch.noise(m, horizon)
        for j, m in enumerate(models):
            model, (_, s) = batch.models[m], batch.factors[m]
            A[j] = model.A
            if s is not None:
                scale[j] = s
                mean[j] = model.mean
                has_mean[j] = bool(np.any(model.mean))
                rng_state[j] = make_rng(batch.seeds[m]).bit_generator.state["state"]["state"]
        statistics = simulate_models(A, scale, mean, has_mean, rng_state, given, noise_index,
                                     R, lowered, keys, horizon, (0, burn_in), reset)
        means[:, first:first + count] = (statistics.phase_run[:, :, 1]
                                         / (horizon - burn_in)).reshape(2, count, R)
        step = statistics.diverged_step
        diverged = np.where((diverged < 0) | ((step >= 0) & (step < diverged)), step,
                            diverged)
    warn_divergence([s.name for s in schemes], diverged)
    return means


def compile_batch_kernels(systems: int, state_dim: int, slots_periodic: int,
                          slots_predictive: int, delta: float, reset: str = "noise") -> None:
    """Compile (or load from the cache) the kernels :func:`simulation_criterion_batch`
    runs for a fleet of ``systems`` systems of dimension ``state_dim`` and these schemes:
    those of a batch of isotropic models, and of one with a full covariance. A tiny batch
    of each (two steps, one replicate) is simulated and thrown away; the adaptive policy
    with detected changes has another process run this while the engine compiles its own
    kernels (:func:`commsched._fast.specialise.compile_elsewhere`)."""
    eye = np.eye(state_dim)
    spread = np.diag(np.linspace(1.0, 2.0, state_dim))
    for covariance in (0.01 * eye, 0.01 * spread):
        model = SystemParameters(0.5 * eye, np.broadcast_to(covariance, (systems, state_dim,
                                                                         state_dim)),
                                 np.zeros((systems, state_dim)))
        simulation_criterion_batch([model], delta, slots_periodic, slots_predictive,
                                   seeds=[np.random.SeedSequence(0)], horizon=2, runs=1,
                                   reset=reset)


def simulation_criterion_batch(models: list[SystemParameters], delta: float,
                               slots_periodic: int, slots_predictive: int, *,
                               seeds: list[np.random.SeedSequence], horizon: int = 200,
                               runs: int | None = None, objective: str = "mean",
                               channel: Any = None, reset: str = "noise"
                               ) -> list[tuple[str, dict[str, Any]]]:
    """:func:`simulation_criterion` for several models of one fleet in one simulation.

    The models are simulated side by side (one model per run), each with its own noise from
    its seed: a model's verdict does not depend on the others in the batch. Used by the
    adaptive policy with detected changes, which re-evaluates the criterion for many runs
    at once. For the mean objective over the ideal channel the compiled engine's own
    small-fleet kernel simulates the batch (one chunk of runs per model: threads take
    models) where numba works and ``COMMSCHED_BACKEND`` is not ``numpy``; it repeats the
    numpy engine's errors and transmissions bit for bit, with the same noise, and differs
    from it only in the order of the sums over systems. Otherwise the numpy engine
    simulates it.

    Parameters
    ----------
    models : list of SystemParameters
        Models of ``N`` systems each.
    seeds : list of SeedSequence
        One per model.
    delta, slots_periodic, slots_predictive, horizon, runs, objective, channel, reset
        As for :func:`simulation_criterion`.

    Returns
    -------
    list of (choice, details)
    """

    check_choice("objective", objective, OBJECTIVES)
    if not models:
        return []
    horizon = check_int("horizon", horizon, minimum=2)
    systems = models[0].systems
    runs = check_int("runs", criterion_runs(systems, runs), minimum=1)
    burn_in = max(1, min(horizon // 2, 2 * bounds.predictive_period(systems,
                                                                    slots_predictive)))
    batch = _ModelBatch(models, runs, burn_in, seeds)
    schemes = [RoundRobin(slots_periodic, delta), Predictive(slots_predictive, delta)]
    if compiled_criterion(objective, channel, systems):
        per_run, traces = _run_means_compiled(batch, schemes, horizon, reset), None
    else:
        per_run, traces = _run_means_numpy(batch, schemes, horizon, channel, reset,
                                           traces=objective == "worst")
    # Each model's mean and interval per scheme, over its runs (the reductions along the
    # contiguous last axis give the bits of one model's sample.mean() and .std()).
    means = per_run.mean(axis=2)
    stds = per_run.std(axis=2, ddof=1) if runs > 1 else np.full(means.shape, np.nan)
    lows, highs = confidence_interval(means, stds, runs)
    out = []
    for m in range(len(models)):
        values: dict[str, Any] = {}
        for p, scheme in enumerate(schemes):
            entry = {"mean": float(means[p, m]),
                     "ci95": [float(lows[p, m]), float(highs[p, m])]}
            if objective == "worst":
                rows = traces[p, m * runs:(m + 1) * runs, burn_in:]
                entry["worst_system_mean"] = float(rows.mean(axis=(0, 1)).max())
            values[scheme.name] = entry
        key = "mean" if objective == "mean" else "worst_system_mean"
        choice = ("predictive" if values["predictive"][key] < values["round-robin"][key]
                  else "round-robin")
        out.append((choice, {**values, "objective": objective, "horizon": horizon,
                             "runs": runs, "burn_in": burn_in}))
    return out


# -- gusts: windows, the exact periodic side, the robust criterion -----------------------------

def gust_window_means(plant: Any, schemes: Sequence[Any], gust: Gust, *, recovery: int,
                      runs: int, seed: int | np.random.SeedSequence = 0, channel: Any = None,
                      reset: str = "noise") -> np.ndarray:
    """Each run's mean squared error (over systems) over a gust and the ``recovery`` steps
    after it, shape (P, R): the schemes simulated with common random numbers from zero
    error up to ``gust.stop + recovery``.

    Parameters
    ----------
    plant : Plant
        A linear fleet (its changes, if any, inside the horizon).
    schemes : sequence of Policy
    gust : Gust
        The one gust (``systems`` or ``count``).
    recovery : int
        Steps after the gust in the window.
    runs : int
    seed : int or SeedSequence
        The same seed for every gust gives common random numbers across them too.
    channel : Channel, optional
    reset : {"noise", "zero"}
    """
    horizon = gust.stop + recovery
    result = simulate(plant, list(schemes), runs=runs, steps=horizon, seed=seed,
                      channel=channel, reset=reset, gusts=[gust])
    return result.run_step_mean[:, :, gust.step:horizon].mean(axis=2)


def periodic_gust_exact(plant: Any, table: Any, gust: Gust, *, recovery: int,
                        reset: str = "noise") -> tuple[float, np.ndarray]:
    """The exact expected error of a periodic schedule at ``delta = 0`` over a gust window
    (the gust and ``recovery`` steps after it, mean over steps and systems), as an affine
    function of the disturbed set: ``(base, excess)`` with the value for a set ``S``
    equal to ``base + excess[S].sum()``.

    Each system's error evolves on its own at ``delta = 0`` (its slots are fixed), so a
    gust on ``S`` adds to the fleet's mean the sum of the hit systems' own excess costs
    (:func:`commsched.systems.gusts.schedule_expectation_under_gusts`, ideal channel).

    Parameters
    ----------
    plant : Plant
    table : CyclicTable
    gust : Gust
        Its step, duration, scale and mean (its systems are ignored).
    recovery : int
    reset : {"noise", "zero"}
    """
    horizon = gust.stop + recovery
    every = Gust(gust.step, gust.duration, gust.scale, systems=tuple(range(plant.systems)),
                 mean=gust.mean)
    quiet = schedule_expectation_under_gusts(plant, table, horizon, (), reset)
    hit = schedule_expectation_under_gusts(plant, table, horizon, (every,), reset)
    window = slice(gust.step, horizon)
    base = float(quiet[window].mean())
    excess = (hit[window] - quiet[window]).mean(axis=0) / plant.systems
    return base, excess


def gust_counts(count_max: int, points: int = 4) -> list[int]:
    """The gust sizes the robust criterion tries: about ``points`` sizes from 1 to
    ``count_max``, evenly on a log scale (``count_max`` always among them)."""
    return sorted({int(round(v)) for v in np.geomspace(1, count_max, points)} | {count_max})


def robust_criterion(parameters: SystemParameters, delta: float, slots_periodic: int,
                     slots_predictive: int, *, scale: float, duration: int,
                     count_max: int | None = None, runs: int | None = None,
                     seed: int | np.random.SeedSequence = 0, channel: Any = None,
                     reset: str = "noise", schemes: Sequence[Any] | None = None
                     ) -> tuple[str, dict[str, Any]]:
    """Choose the scheme with the lowest worst case over a family of gusts.

    The family: gusts of ``m`` systems (``m`` from :func:`gust_counts` up to
    ``count_max``, default ``N``) whose noise covariance is multiplied by ``scale`` for
    ``duration`` steps, the ``m`` taken worst first (largest periodic cost,
    :func:`commsched.systems.gusts.disturbance_order`; nested sets). Each scheme is
    simulated (common random numbers, the same noise for every ``m``) from zero error; the
    gust starts after a burn-in of ``max(10, 2 T_pred)`` steps, and its error is the mean
    over the gust and as many steps after it. A scheme's worst case is its largest such
    error over the family; the lowest worst case wins (ties: the scheme listed first).

    Parameters
    ----------
    parameters : SystemParameters
    delta : float
    slots_periodic, slots_predictive : int
    scale : float
    duration : int
    count_max : int, optional
    runs : int, optional
        Replicates (default as the simulation criterion's, :func:`criterion_runs`).
    seed : int or SeedSequence
    channel : Channel, optional
    reset : {"noise", "zero"}
    schemes : sequence of Policy, optional
        Default: round-robin and predictive triggering.

    Returns
    -------
    choice : str
    details : dict
        Per scheme the worst case (mean, 95% CI, the gust size where it is reached) and
        the error at each gust size, with the family.
    """
    systems = parameters.systems
    count_max = systems if count_max is None else check_int("count_max", count_max,
                                                            minimum=1, maximum=systems)
    runs = criterion_runs(systems, runs)
    burn_in = max(10, 2 * bounds.predictive_period(systems, slots_predictive))
    fleet = LinearFleet(parameters.A, covariance=parameters.covariance,
                        mean=parameters.mean, systems=systems)
    if schemes is None:
        schemes = [RoundRobin(slots_periodic, delta), Predictive(slots_predictive, delta)]
    order = disturbance_order(parameters.A, parameters.covariance,
                              RoundRobin(slots_periodic, 0.0).table(systems))
    names = [scheme.name for scheme in schemes]
    per_count: dict[int, dict[str, Any]] = {}
    worst: dict[str, dict[str, Any]] = {}
    for m in gust_counts(count_max):
        gust = Gust(burn_in, duration, scale, systems=tuple(int(i) for i in order[:m]))
        means = gust_window_means(fleet, schemes, gust, recovery=duration, runs=runs,
                                  seed=seed, channel=channel, reset=reset)
        per_count[m] = {}
        for p, name in enumerate(names):
            mean = float(means[p].mean())
            std = float(means[p].std(ddof=1)) if runs > 1 else math.nan
            low, high = confidence_interval(mean, std, runs)
            entry = {"mean": mean, "ci95": [float(low), float(high)]}
            per_count[m][name] = entry
            if name not in worst or mean > worst[name]["mean"]:
                worst[name] = {**entry, "count": m}
    choice = names[0]
    for name in names[1:]:
        if worst[name]["mean"] < worst[choice]["mean"]:
            choice = name
    return choice, {"worst_case": worst, "per_count": per_count,
                    "family": {"scale": scale, "duration": duration, "count_max": count_max,
                               "burn_in": burn_in, "recovery": duration},
                    "runs": runs}
