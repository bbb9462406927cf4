"""The breadth index: how many systems a gust may hit before the periodic scheme wins.

For two policies of a scenario, ``P1`` and ``P2`` (round-robin and predictive triggering
when the scenario has both, else its first two), and a gust of scale ``r``, the breadth
index ``m*(r)`` is the smallest number of disturbed systems at which ``P2``'s mean squared
error over the gust and the ``recovery`` steps after it is no longer below ``P1``'s.

The disturbed sets are nested, worst first: the first ``m`` systems of
:func:`commsched.systems.gusts.disturbance_order` (largest periodic cost; alike systems in
index order). Every ``m`` is simulated with the same seed (common random numbers: the same
noise, only the hit systems' noise scaled), and each comparison is decided by the paired
95% interval of the per-run difference ``P2 - P1``: ``P2`` is *significantly lower* when
the interval lies below 0, ``P1`` when it lies above. ``m*`` is found by bisection over
``m`` (assuming that the verdict flips once as ``m`` grows); the *bracket* ``[m_lo, m_hi]``
is the largest ``m`` at which ``P2`` is significantly lower and the smallest at which
``P1`` is (None where there is none up to ``N``).

Where ``P1`` is round-robin at ``delta = 0`` over an ideal channel, its expected error is
exact: each system's error evolves on its own, so the window mean is affine in the
disturbed systems' excess costs (:func:`commsched.criteria.periodic_gust_exact`). That side
is then computed, not simulated, and the simulated ``P1`` serves as a control variate: the
interval is that of ``P2 - E1 - b (P1 - E1)`` with ``b`` the regression coefficient of the
paired runs (never wider than either the paired or the one-sided interval, up to the
estimate of ``b``).

The simulated fleet is the scenario's model in force at the gust's step (its changes
before it are not replayed), from zero error, up to the end of the recovery window.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..criteria import gust_window_means, periodic_gust_exact
from ..errors import ConfigError, check_int, check_real
from ..policies.schedulers import RoundRobin
from ..results import confidence_interval
from ..systems.base import SystemParameters
from ..systems.gusts import Gust, disturbance_order
from ..systems.linear import LinearFleet
from .scenario import Scenario, build_channel, build_plant, build_policies, scenario_seed

__all__ = ["DEFAULT_SCALES", "breadth_index", "breadth_of"]

#: Gust scales of ``commsched robustness`` by default.
DEFAULT_SCALES = (2.0, 5.0, 10.0)
#: Duration of the gust when the scenario has none and none is given.
DEFAULT_DURATION = 20


def _pair(scenario: Scenario, policies: list) -> tuple[int, int]:
    names = [p.name for p in policies]
    if "round-robin" in names and "predictive" in names:
        return names.index("round-robin"), names.index("predictive")
    if len(policies) < 2:
        raise ConfigError("policy: the breadth index compares two policies; the scenario "
                          f"has {len(policies)}")
    return 0, 1


def _interval(values: np.ndarray) -> dict[str, Any]:
    runs = values.size
    mean = float(values.mean())
    std = float(values.std(ddof=1)) if runs > 1 else math.nan
    low, high = confidence_interval(mean, std, runs)
    return {"mean": mean, "ci95": [float(low), float(high)]}


def breadth_index(scenario: Scenario, scales: Sequence[float] = DEFAULT_SCALES, *,
                  duration: int | None = None, recovery: int | None = None,
                  runs: int | None = None, exhaustive: bool = False,
                  grid: int = 6) -> dict[str, Any]:
    """The breadth index ``m*(r)`` of a scenario for each gust scale ``r``.

    Parameters
    ----------
    scenario : Scenario
        Its first ``[[gust]]`` gives the gust's step, duration and mean force (scale and
        systems are the index's); without one the gust starts at step
        ``max(20, 4 ceil(N / K_per))``.
    scales : sequence of float
        The gust scales ``r`` (factors on the noise covariance).
    duration, recovery : int, optional
        The gust's duration (default: the scenario's gust's, else 20) and the steps after
        it in the compared window (default: the duration).
    runs : int, optional
        Replicates (default: ``scenario.runs``).
    exhaustive : bool
        Evaluate every ``m = 1 .. N`` instead of bisecting (``m*`` is then the smallest
        ``m`` at which ``P2`` is not significantly lower).
    grid : int
        Also evaluate this many evenly spaced ``m`` (for the figure; ``m*`` is the
        bisection's either way).

    Returns
    -------
    dict
        JSON-ready: the policies, the gust, the order of the systems, whether the first
        side is exact, and per scale ``m_star``, ``bracket``, ``consistent`` (whether
        every evaluated ``m`` agrees with one flip at ``m*``) and the evaluated counts.
    """
    settings = scenario.scenario
    N = settings.systems
    runs = settings.runs if runs is None else check_int("runs", runs, minimum=2)
    if runs < 2:
        raise ConfigError(f"scenario.runs: the paired intervals need at least 2 runs, got "
                          f"{runs}")
    template = scenario.gusts[0] if scenario.gust else None
    duration = (template.duration if template is not None else DEFAULT_DURATION) \
        if duration is None else check_int("duration", duration, minimum=1)
    slots = scenario.network.slots_periodic
    step = template.step if template is not None else max(20, 4 * -(-N // slots))
    plant = build_plant(scenario)
    policies = build_policies(scenario)
    first, second = _pair(scenario, policies)
    channel = build_channel(scenario)
    if isinstance(channel, list):
        channel = [c for s, c in channel if s <= step][-1]
    known = scenario.policy[first].changes in (None, "known")
    report = breadth_of(plant.parameters(step), [policies[first], policies[second]],
                        scales, slots_periodic=slots, step=step, duration=duration,
                        recovery=recovery, runs=runs, seed=scenario_seed(scenario, 1),
                        channel=channel, reset=settings.reset,
                        mean=None if template is None else template.mean,
                        exhaustive=exhaustive, exact=None if known else False, grid=grid)
    return {"experiment": scenario.name, "seed": settings.seed, **report}


def breadth_of(parameters: SystemParameters, pair: Sequence[Any], scales: Sequence[float],
               *, slots_periodic: int, step: int, duration: int, recovery: int | None = None,
               runs: int, seed: int | np.random.SeedSequence = 0, channel: Any = None,
               reset: str = "noise", mean: Any = None, exhaustive: bool = False,
               exact: bool | None = None, grid: int = 0) -> dict[str, Any]:
    """The breadth index of two policies on one model (:func:`breadth_index`'s work).

    Parameters
    ----------
    parameters : SystemParameters
        The model, simulated from zero error up to ``step + duration + recovery``.
    pair : sequence of two Policy
        ``P1`` and ``P2``.
    scales : sequence of float
    slots_periodic : int
        ``K_per``, of the round-robin schedule that orders the systems (``P1``'s when it
        is round-robin).
    step, duration, recovery : int
        The gust and the steps after it in the window (default: the duration).
    runs : int
    seed : int or SeedSequence
    channel : Channel, optional
    reset : {"noise", "zero"}
    mean : array_like, optional
        The gust's mean force.
    exhaustive : bool
    exact : bool, optional
        Whether ``P1``'s side may be computed exactly (default: where it is round-robin at
        ``delta = 0`` over an ideal channel); False forces simulation.
    grid : int
        Also evaluate this many evenly spaced ``m`` from 1 to ``N`` (for a figure).
    """
    grid = check_int("grid", grid, minimum=0)
    N = parameters.systems
    scales = [check_real(f"scales[{i}]", r, minimum=0.0) for i, r in enumerate(scales)]
    if not scales:
        raise ConfigError("scales: expected at least one gust scale, got none")
    recovery = duration if recovery is None else check_int("recovery", recovery, minimum=0)
    fleet = LinearFleet(parameters.A, covariance=parameters.covariance,
                        mean=parameters.mean, systems=N)
    pair = list(pair)
    periodic = pair[0] if isinstance(pair[0], RoundRobin) else RoundRobin(slots_periodic,
                                                                         0.0)
    table = periodic.table(N)
    order = disturbance_order(parameters.A, parameters.covariance, table)
    possible = (isinstance(pair[0], RoundRobin) and pair[0].delta == 0.0
                and (channel is None or channel.kind == "ideal"))
    exact = possible if exact is None else (exact and possible)
    out_scales = []
    for r in scales:
        base, excess = (periodic_gust_exact(fleet, table, Gust(step, duration, r, mean=mean,
                                                               systems=(0,)),
                                            recovery=recovery, reset=reset)
                        if exact else (None, None))
        cache: dict[int, dict[str, Any]] = {}

        def evaluate(m: int, r: float = r, base: Any = base, excess: Any = excess,
                     cache: dict = cache) -> dict[str, Any]:
            if m in cache:
                return cache[m]
            gust = Gust(step, duration, r, systems=tuple(int(i) for i in order[:m]),
                        mean=mean)
            means = gust_window_means(fleet, pair, gust, recovery=recovery, runs=runs,
                                      seed=seed, channel=channel, reset=reset)
            entry: dict[str, Any] = {"count": m, "first": _interval(means[0]),
                                     "second": _interval(means[1])}
            if exact:
                value = base + float(excess[order[:m]].sum())
                entry["first_exact"] = value
                centred = means[0] - value
                spread = float(np.var(centred, ddof=1))
                slope = (float(np.cov(means[1], means[0])[0, 1]) / spread
                         if spread > 0 else 0.0)
                entry["difference"] = _interval(means[1] - value - slope * centred)
            else:
                entry["difference"] = _interval(means[1] - means[0])
            low, high = entry["difference"]["ci95"]
            entry["second_lower"] = bool(high < 0)
            entry["first_lower"] = bool(low > 0)
            cache[m] = entry
            return entry

        if exhaustive:
            for m in range(1, N + 1):
                evaluate(m)
            below = [m for m in range(1, N + 1) if cache[m]["second_lower"]]
            m_star = next((m for m in range(1, N + 1) if not cache[m]["second_lower"]),
                          None)
            m_lo = max((m for m in below if m_star is None or m < m_star), default=None)
            m_hi = next((m for m in range(1, N + 1) if cache[m]["first_lower"]), None)
        else:
            m_star, m_lo, m_hi = _bisect(evaluate, N)
            for m in np.unique(np.linspace(1, N, grid).round().astype(int)) if grid else ():
                evaluate(int(m))
        # Whether every evaluated m agrees with one flip at m* (the bisection's premise).
        consistent = all(cache[m]["second_lower"] == (m_star is None or m < m_star)
                         for m in cache)
        record: dict[str, Any] = {
            "scale": r, "m_star": m_star, "bracket": [m_lo, m_hi],
            "consistent": bool(consistent),
            "evaluations": [cache[m] for m in sorted(cache)]}
        if exact:
            record["first_exact"] = [base + float(excess[order[:m]].sum())
                                     for m in range(N + 1)]
        out_scales.append(record)
    return {"policies": [p.name for p in pair], "systems": N, "runs": runs,
            "gust": {"step": step, "duration": duration, "recovery": recovery,
                     **({"mean": np.asarray(mean).tolist()} if mean is not None else {})},
            "order": [int(i) for i in order],
            "exact_first": bool(exact),
            "method": "exhaustive" if exhaustive else "bisection",
            "scales": out_scales}


def _bisect(evaluate: Any, systems: int) -> tuple[int | None, int | None, int | None]:
    """``(m_star, m_lo, m_hi)`` by bisection over ``m = 1 .. N``: the smallest ``m`` at
    which the second policy is not significantly lower, the largest below it at which it
    is, the smallest at which the first policy is significantly lower."""
    if evaluate(systems)["second_lower"]:
        return None, systems, None
    # The second policy is lower at 0 (by convention), not at N.
    m_star = _smallest(lambda m: not evaluate(m)["second_lower"], 0, systems)
    m_lo = m_star - 1 if m_star > 1 else None
    if not evaluate(systems)["first_lower"]:
        return m_star, m_lo, None
    if evaluate(m_star)["first_lower"]:
        return m_star, m_lo, m_star
    # The first policy is not lower at m_star, lower at N.
    return m_star, m_lo, _smallest(lambda m: evaluate(m)["first_lower"], m_star, systems)


def _smallest(holds: Any, lo: int, hi: int) -> int:
    """The smallest ``m`` in ``lo + 1 .. hi`` at which a test that turns true once and
    stays true holds, by bisection, given that it holds at ``hi`` and not at ``lo``."""
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if holds(mid):
            hi = mid
        else:
            lo = mid
    return hi
