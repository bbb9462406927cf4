"""Error bounds of the paper, corrected where it is wrong (docs/semantics.md). Pure functions.

All norms are spectral norms. Shapes: ``A`` is (n, n) (shared) or (N, n, n); ``covariance``
is (N, n, n); results per system have shape (N,).

Known limits, stated here so nobody relies on more than holds:

* Prop. 1 as printed drops a square; :func:`periodic_bound` implements the squared form
  that its proof derives, and it holds (tested in Monte-Carlo).
* Lemma 1 is not a valid bound in general. With ``A_i = I`` (n = 4), variance 0.01 for
  19 systems and 1 for one, ``delta = 0.1``, ``N = 20``, ``K_pred = 2``, the ``"precise"``
  bound is 0.5 while the noisy system's expected squared error is at least
  ``Tr Sigma = 4`` at every step ``k >= 1``. The ``"group-max"`` variant held in every case
  tried but is unproved.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from .errors import check_choice

__all__ = [
    "age_costs",
    "assumption1_holds",
    "bound_criterion",
    "gain",
    "periodic_bound",
    "periodic_expectation",
    "periodic_period",
    "predictive_bound",
    "predictive_period",
    "schedule_expectation",
    "stationary_costs",
]

LemmaVariant = Literal["precise", "printed", "group-max"]
LEMMA_VARIANTS: tuple[str, ...] = ("precise", "printed", "group-max")


def _per_system(A: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    covariance = np.asarray(covariance, dtype=float)
    return np.broadcast_to(np.asarray(A, dtype=float), covariance.shape)


def _traces(covariance: np.ndarray) -> np.ndarray:
    """``Tr Sigma_i`` per system, shape (N,); one trace for a covariance shared by all
    systems (a broadcast view)."""
    covariance = np.asarray(covariance, dtype=float)
    if covariance.shape[0] > 1 and covariance.strides[0] == 0:
        return np.broadcast_to(np.trace(covariance[0]), covariance.shape[:1])
    return np.trace(covariance, axis1=-2, axis2=-1)


def _spectral_norm(matrices: np.ndarray) -> np.ndarray:
    return np.linalg.norm(matrices, ord=2, axis=(-2, -1))


def _norms_per_system(A: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """``||A_i||`` for every system, shape (N,); a shared A is normed once."""
    A = np.asarray(A, dtype=float)
    systems = np.asarray(covariance).shape[0]
    if A.ndim == 2:
        return np.full(systems, _spectral_norm(A))
    return _spectral_norm(A)


def _power_norms(A: np.ndarray, count: int) -> np.ndarray:
    """``||A^m||^2`` for ``m = 0 .. count - 1``: shape (count, N), or (count,) for one A.

    Powers are formed one at a time, so memory stays O(N n^2) whatever ``count``.
    """
    norms = np.empty((count, *A.shape[:-2]))
    power = np.broadcast_to(np.eye(A.shape[-1]), A.shape).copy()
    for m in range(count):
        norms[m] = _spectral_norm(power) ** 2
        power = power @ A
    return norms


def periodic_period(systems: int, slots_periodic: int) -> int:
    """``T_per = ceil(N / K_per)``: steps between two slots of a system under round-robin.

    Parameters
    ----------
    systems : int
        ``N``.
    slots_periodic : int
        ``K_per``.
    """
    return -(-systems // slots_periodic)


def predictive_period(systems: int, slots_predictive: int) -> int:
    """``T_pred = ceil(N / K_pred)`` of Lemma 1.

    Parameters
    ----------
    systems, slots_predictive : int
        ``N`` and ``K_pred``.
    """
    return periodic_period(systems, slots_predictive)


def gain(A: np.ndarray, covariance: np.ndarray, delta: float) -> np.ndarray:
    """Gain of Def. 1: ``zeta_i = ||A_i||^2 delta + Tr Sigma_i``, shape (N,).

    Parameters
    ----------
    A, covariance, delta : ndarray, ndarray, float
        The model, ``A_i`` and ``Sigma_i`` (shapes in the module's notes), and the trigger
        threshold.
    """
    return _norms_per_system(A, covariance) ** 2 * delta + _traces(covariance)


def assumption1_holds(A: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """Assumption 1 for every error: ``||A_i||^2 ||e|| + Tr Sigma_i > ||e||`` for all ``e``.

    As printed it mixes ``||e||`` with ``||A||^2``; it holds for every ``e`` exactly when
    ``Tr Sigma_i > 0`` and ``||A_i|| >= 1``. Systems that violate it are reported, not
    refused.

    Parameters
    ----------
    A, covariance : ndarray
        The model: ``A_i`` and ``Sigma_i`` (shapes in the module's notes).

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    trace = _traces(covariance)
    return (trace > 0) & (_norms_per_system(A, covariance) >= 1.0 - 1e-12)


def periodic_bound(A: np.ndarray, covariance: np.ndarray, delta: float,
                   slots_periodic: int) -> np.ndarray:
    """Prop. 1 (eq. 5), squared form: bound on ``E||e_i(k + T_per)||^2`` after a slot at ``k``.

    .. math::

        B_{\\mathrm{per},i} = \\|A_i^{T}\\|^2 \\delta
            + \\sum_{m=0}^{T-1} \\|A_i^m\\|^2 \\operatorname{Tr}\\Sigma_i,
        \\qquad T = T_\\mathrm{per} = \\lceil N / K_\\mathrm{per} \\rceil

    Parameters
    ----------
    A, covariance : ndarray
        The model: ``A_i`` and ``Sigma_i`` (shapes in the module's notes).
    delta : float
    slots_periodic : int
        ``K_per``.

    Returns
    -------
    ndarray, shape (N,)
    """
    covariance = np.asarray(covariance, dtype=float)
    # A shared (n, n) matrix stays one matrix: its powers are computed once.
    A = np.asarray(A, dtype=float)
    period = periodic_period(covariance.shape[0], slots_periodic)
    with np.errstate(over="ignore", invalid="ignore"):
        norms = _power_norms(A, period + 1)        # (T + 1,) or (T + 1, N)
        trace = _traces(covariance)
        return norms[period] * delta + norms[:period].sum(axis=0) * trace


def periodic_expectation(A: np.ndarray, covariance: np.ndarray, slots_periodic: int,
                         mean: np.ndarray | None = None, reset: str = "noise") -> np.ndarray:
    """Exact ``E||e_i||^2`` just before a round-robin slot at ``delta = 0``, shape (N,).

    At ``delta = 0`` every awarded slot is used, so after a slot the error restarts from
    the noise and, ``T = T_per`` steps later,
    ``e = sum_{m=0}^{T-1} A^m v(k+T-1-m)``, whence

    .. math::

        E_{\\mathrm{per},i} = \\sum_{m=0}^{T-1} \\operatorname{Tr}(A_i^m \\Sigma_i A_i^{m\\top})
            + \\Big\\|\\sum_{m=0}^{T-1} A_i^m \\mu_i\\Big\\|^2 .

    With ``delta > 0`` this is a lower bound of that error and :func:`periodic_bound` an
    upper bound. It holds from the second slot of each system on (the first comes after
    fewer steps).

    Parameters
    ----------
    A, covariance : ndarray
        The model: ``A_i`` and ``Sigma_i`` (shapes in the module's notes).
    slots_periodic : int
        ``K_per``.
    mean : ndarray, shape (N, n), optional
        Noise means ``mu_i``; zero when omitted.
    reset : {"noise", "zero"}
        The reset convention: under ``"zero"`` a delivered message makes the error zero,
        so one step of noise less has accumulated before the next slot (``T - 1`` terms).

    Returns
    -------
    ndarray, shape (N,)
    """
    check_choice("reset", reset, ("noise", "zero"))
    covariance = np.asarray(covariance, dtype=float)
    A = _per_system(A, covariance)
    period = periodic_period(covariance.shape[0], slots_periodic) - (reset == "zero")
    power = np.broadcast_to(np.eye(A.shape[-1]), A.shape).copy()
    spread = np.zeros(covariance.shape[0])
    drift = np.zeros(covariance.shape[:2])
    mean = None if mean is None else np.asarray(mean, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(period):
            spread += np.einsum("nij,njk,nik->n", power, covariance, power)
            if mean is not None:
                drift += np.einsum("nij,nj->ni", power, mean)
            power = power @ A
    return spread if mean is None else spread + np.sum(drift ** 2, axis=-1)


def age_costs(A: np.ndarray, covariance: np.ndarray, horizon: int) -> np.ndarray:
    """``f_i(h) = Tr sum_{m<h} A_i^m Sigma_i A_i^m'`` for ``h = 0, ..., horizon``.

    The expected squared error at age ``h`` (steps since the last delivery) under the
    model with zero-mean noise: what age-based schedulers rank by and what
    :func:`schedule_expectation` averages.

    Parameters
    ----------
    A, covariance : ndarray
        The model: ``A_i`` and ``Sigma_i`` (shapes in the module's notes).
    horizon : int

    Returns
    -------
    ndarray, shape (N, horizon + 1)
    """
    covariance = np.asarray(covariance, dtype=float)
    A = _per_system(A, covariance)
    costs = np.zeros((covariance.shape[0], horizon + 1))
    power = np.broadcast_to(np.eye(A.shape[-1]), A.shape).copy()
    with np.errstate(over="ignore", invalid="ignore"):
        for h in range(horizon):
            costs[:, h + 1] = costs[:, h] + np.einsum("nij,njk,nik->n", power, covariance,
                                                      power)
            power = power @ A
    return costs


def age_table(A: np.ndarray, covariance: np.ndarray, horizon: int) -> np.ndarray:
    """:func:`age_costs` for long horizons: the sums stop where every one has settled (its
    last increment below 1e-18 of it, a stable system) or overflowed, and the rest is filled
    with the settled value (``inf`` after an overflow)."""
    covariance = np.asarray(covariance, dtype=float)
    A = _per_system(A, covariance)
    costs = np.empty((covariance.shape[0], horizon + 1))
    costs[:, 0] = 0.0
    power = np.broadcast_to(np.eye(A.shape[-1]), A.shape).copy()
    with np.errstate(over="ignore", invalid="ignore"):
        for h in range(horizon):
            increment = np.einsum("nij,njk,nik->n", power, covariance, power)
            costs[:, h + 1] = costs[:, h] + increment
            power = power @ A
            if h % 64 == 63 and h + 2 <= horizon:
                value = costs[:, h + 1]
                if np.all((increment <= 1e-18 * value) | ~np.isfinite(value)):
                    costs[:, h + 2:] = np.where(np.isfinite(value), value, np.inf)[:, None]
                    break
    return costs


def distinct_models(A: np.ndarray, covariance: np.ndarray,
                    *extra: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group systems with identical models: alike systems are computed once.

    Parameters
    ----------
    A, covariance : ndarray
        The model: ``A_i`` and ``Sigma_i`` (shapes in the module's notes).
    *extra : ndarray, shape (N, ...)
        Further per-system values that must agree too (e.g. a loss probability).

    Returns
    -------
    first : ndarray of int, shape (C,)
        One representative system of each class.
    inverse : ndarray of int, shape (N,)
        The class of each system (``first[inverse[i]]`` has system ``i``'s model).
    """
    covariance = np.asarray(covariance, dtype=float)
    systems = covariance.shape[0]
    parts = [covariance.reshape(systems, -1)]
    A = np.asarray(A, dtype=float)
    if A.ndim == 3:
        parts.append(A.reshape(systems, -1))
    parts.extend(np.asarray(e, dtype=float).reshape(systems, -1) for e in extra)
    key = np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]
    if systems == 0 or bool(np.all(key == key[:1])):   # one model for all: no sort
        return np.zeros(min(systems, 1), dtype=np.int64), np.zeros(systems, dtype=np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return first.astype(np.int64), inverse.reshape(-1).astype(np.int64)


def stationary_costs(A: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    r"""``lim_h f_i(h) = Tr sum_{m >= 0} A_i^m Sigma_i A_i^m'``: the long-run mean of
    ``E||e_i||^2`` of a system that never delivers a message, shape (N,).

    Finite for a stable ``A_i`` (the trace of the solution of the discrete Lyapunov
    equation ``P = A P A' + Sigma``), ``inf`` where the sum diverges. Computed by doubling,
    ``P <- P + A^(2^j) P A^(2^j)'``.

    Parameters
    ----------
    A, covariance : ndarray
        The model: ``A_i`` and ``Sigma_i`` (shapes in the module's notes).
    """
    covariance = np.asarray(covariance, dtype=float)
    power = _per_system(A, covariance).copy()
    total = covariance.copy()
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(64):
            increment = power @ total @ np.swapaxes(power, -1, -2)
            total = total + increment
            power = power @ power
            small = np.trace(increment, axis1=-2, axis2=-1) <= \
                1e-15 * np.trace(total, axis1=-2, axis2=-1)
            if np.all(small | ~np.isfinite(np.trace(total, axis1=-2, axis2=-1))):
                break
        value = np.trace(total, axis1=-2, axis2=-1)
        converged = np.trace(increment, axis1=-2, axis2=-1) <= 1e-12 * value
    return np.where(np.isfinite(value) & converged, value, np.inf)


def table_slots(table) -> tuple[np.ndarray, np.ndarray]:
    """The slots of a cyclic table as ``(systems, steps)``, sorted by system, then step.

    Parameters
    ----------
    table : CyclicTable
    """
    counts = table.high - table.low
    rows = np.repeat(np.arange(table.cycle, dtype=np.int64), np.diff(table.row_start))
    steps = np.repeat(rows, counts)
    first = np.cumsum(counts) - counts
    systems = np.repeat(table.low - first, counts) + np.arange(int(counts.sum()))
    order = np.lexsort((steps, systems))
    return systems[order], steps[order]


def cumulative_costs(costs: np.ndarray, reset: str = "noise") -> np.ndarray:
    """``F(x)``: the expected squared error summed over the ``x`` steps after a delivery,
    ``sum_{a=1}^{x} f(a)`` (``sum_{a=1}^{x} f(a - 1)`` under the zero reset).

    Parameters
    ----------
    costs : ndarray, shape (..., H + 1)
        ``f(0) .. f(H)`` (:func:`age_costs`).
    reset : {"noise", "zero"}

    Returns
    -------
    ndarray, shape (..., H + 1)
        ``F(0) .. F(H)``; non-finite sums are ``inf``.
    """
    costs = np.nan_to_num(np.asarray(costs, dtype=float), nan=np.inf)
    zero = np.zeros(costs.shape[:-1] + (1,))
    with np.errstate(over="ignore", invalid="ignore"):
        if reset == "zero":
            summed = np.concatenate([zero, np.cumsum(costs[..., :-1], axis=-1)], axis=-1)
        else:
            summed = np.concatenate([zero, np.cumsum(costs[..., 1:], axis=-1)], axis=-1)
    return np.nan_to_num(summed, nan=np.inf)


def loss_terms(loss: float, tolerance: float = 1e-15) -> int:
    """How many previous slots the series of a loss probability keeps: ``p^(m - 1) <=
    tolerance`` for the last (1 for a lossless channel)."""
    if loss <= 0.0:
        return 1
    return int(np.ceil(np.log(tolerance) / np.log(loss))) + 1


#: Entries (slots times series terms) handled at once by :func:`slot_costs`.
_SLOT_CHUNK = 1 << 21


def slot_costs(cumulative: np.ndarray, model: np.ndarray, loss: np.ndarray,
               systems: np.ndarray, steps: np.ndarray, cycle: int, count: int,
               terms: int) -> tuple[np.ndarray, np.ndarray]:
    r"""The long-run mean of ``E||e_i||^2`` of systems with slots in a cyclic schedule.

    For the gap ``g_t`` after slot ``t`` and the sum ``E_{t,m}`` of the ``m`` gaps that end
    with it, the ``g_t`` steps of that gap contribute
    ``sum_m (1 - p) p^(m - 1) (F(E_{t,m}) - F(E_{t,m} - g_t))`` (the last delivery was the
    ``m``-th slot back); the mean over the cycle divides by ``L``.

    Parameters
    ----------
    cumulative : ndarray, shape (C, H + 1)
        :func:`cumulative_costs` of each model class, ``H >= terms * cycle``.
    model : ndarray of int, shape (count,)
        The class of each system.
    loss : ndarray, shape (count,)
        Loss probability of each system (below 1).
    systems, steps : ndarray of int, shape (M,)
        The slots, sorted by system, then step (:func:`table_slots`); a system's slots
        all appear.
    cycle : int
        ``L``.
    count : int
        Number of systems (length of the outputs).
    terms : int
        Previous slots kept in the series (:func:`loss_terms` of the largest loss).

    Returns
    -------
    costs : ndarray, shape (count,)
        Zero for systems without slots (the caller knows what they cost).
    converged : ndarray of bool, shape (count,)
        Whether the last term kept is negligible (always for a lossless channel).
    """
    if systems.shape[0] == 0:
        return np.zeros(count), np.ones(count, dtype=bool)
    per_system, first, entry = _slot_positions(systems, count)
    last = entry - first == per_system[systems] - 1
    gap = steps[np.where(last, first, entry + 1)] - steps + cycle * last
    # Systems with the same model, loss and gaps (in order from their first slot) cost the
    # same: each such pattern is computed once (alike systems of a regular table share
    # a few).
    if systems.shape[0] * terms <= _SLOT_CHUNK // 64:   # small: finding patterns costs more
        return _pattern_costs(cumulative, model, loss, systems, gap, cycle, count, terms)
    shared = _patterns(model, loss, systems, gap, per_system)
    keep = shared[systems] == systems
    value, converged = _pattern_costs(cumulative, model, loss, systems[keep], gap[keep],
                                      cycle, count, terms)
    return value[shared], converged[shared]


def _slot_positions(systems: np.ndarray, count: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For slots sorted by system: each system's slot count (shape (count,)), and per slot
    the index of its system's first slot and its own index (shape (M,))."""
    per_system = np.bincount(systems, minlength=count)
    first = (np.cumsum(per_system) - per_system)[systems]
    return per_system, first, np.arange(systems.shape[0])


def _patterns(model: np.ndarray, loss: np.ndarray, systems: np.ndarray, gap: np.ndarray,
              per_system: np.ndarray) -> np.ndarray:
    """Which systems repeat another's (model, loss, gap sequence): ``shared[i]`` is the
    first system with ``i``'s pattern (``i`` itself for a new one or without slots)."""
    count = model.shape[0]
    served = np.flatnonzero(per_system > 0)
    starts = (np.cumsum(per_system) - per_system)[served]
    position = np.arange(systems.shape[0]) - np.repeat(starts, per_system[served])
    hashes = []
    for base in (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F)):
        powers = np.cumprod(np.full(max(1, int(per_system.max())), base, dtype=np.uint64))
        hashes.append(np.add.reduceat(gap.astype(np.uint64) * powers[position], starts))
    key = np.stack([model[served].astype(np.uint64), per_system[served].astype(np.uint64),
                    np.ascontiguousarray(loss[served], dtype=np.float64).view(np.uint64),
                    *hashes], axis=1)
    shared = np.arange(count)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    shared[served] = served[first[inverse.reshape(-1)]]
    return shared


def _pattern_costs(cumulative: np.ndarray, model: np.ndarray, loss: np.ndarray,
                   systems: np.ndarray, gap: np.ndarray, cycle: int, count: int,
                   terms: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`slot_costs` from each system's gaps (sorted by system, in slot order)."""
    out = np.zeros(count)
    tail = np.zeros(count)
    slots = systems.shape[0]
    if slots == 0:
        return out, np.ones(count, dtype=bool)
    per_system, first, entry = _slot_positions(systems, count)
    own = per_system[systems]
    position = entry - first
    prefix = np.concatenate([[0], np.cumsum(gap)])
    p = loss[systems]
    m = np.arange(1, terms + 1)
    chunk = max(1, _SLOT_CHUNK // terms)
    with np.errstate(over="ignore", invalid="ignore"):
        for lo in range(0, slots, chunk):
            part = slice(lo, min(slots, lo + chunk))
            c = own[part, None]
            rounds, rest = np.divmod(m[None, :], c)
            back = position[part, None] + 1 - rest
            wrap = back < 0
            ending = (rounds * cycle + prefix[entry[part, None] + 1]
                      - prefix[first[part, None] + back + c * wrap] + cycle * wrap)
            weights = (1.0 - p[part, None]) * p[part, None] ** (m[None, :] - 1)
            rows = model[systems[part], None]
            span = cumulative[rows, ending] - cumulative[rows, ending - gap[part, None]]
            span = np.where(np.isnan(span), np.inf, span)
            contribution = np.where(weights > 0, weights * span, 0.0)
            out += np.bincount(systems[part], weights=contribution.sum(axis=1),
                               minlength=count)
            tail += np.bincount(systems[part], weights=contribution[:, -1], minlength=count)
        out = np.where(np.isnan(out), np.inf, out) / cycle
        converged = (loss <= 0.0) | (terms == 1) | (tail / cycle <= 1e-9 * out)
    return out, converged


def schedule_expectation(A: np.ndarray, covariance: np.ndarray, table, loss: Any = 0.0,
                         reset: str = "noise", tolerance: float = 1e-15) -> np.ndarray:
    r"""Exact long-run mean of ``E||e_i(k)||^2`` under a static cyclic schedule at
    ``delta = 0`` with independent message loss, shape (N,).

    At ``delta = 0`` every slot is used. With loss probability ``p_i``, the last delivery
    before step ``k`` came at the ``m``-th previous slot with probability
    ``(1 - p_i) p_i^(m - 1)``; at distance ``d_m(k)`` back, the error has accumulated
    ``d_m(k)`` steps of noise (``d_m(k) - 1`` under the zero reset), so with zero-mean noise

    .. math::

        E\|e_i(k)\|^2 = \sum_{m \ge 1} (1 - p_i) p_i^{m-1} f_i(d_m(k)),
        \qquad f_i(h) = \operatorname{Tr} \sum_{m<h} A_i^m \Sigma_i A_i^{m\top},

    averaged over the ``L`` steps of the cycle. For round-robin in blocks it is
    ``(1 - p) / T sum_{a >= 1} f(a) p^(ceil(a / T) - 1)``. The series converges when
    ``p ||A^L||^2``-growth is below one; where it does not the result is ``inf``. A
    system that never holds a slot (or loses every message) is never reset: its long-run
    mean is :func:`stationary_costs`, finite for a stable ``A_i`` and ``inf`` otherwise.

    Systems with the same model and loss are computed once, and the slots of all systems
    at once (no loop over systems), so large fleets cost what their distinct models do.

    Parameters
    ----------
    A, covariance : ndarray
        The model: ``A_i`` and ``Sigma_i`` (shapes in the module's notes).
    table : CyclicTable
        The schedule (:class:`commsched.policies.shapes.CyclicTable`, e.g.
        ``RoundRobin(K, 0).table(N)``).
    loss : float or ndarray of shape (N,)
        Loss probability per transmitted message (Bernoulli channel).
    reset : {"noise", "zero"}
    tolerance : float
        Weight ``p^(m - 1)`` of the last series term kept.
    """
    check_choice("reset", reset, ("noise", "zero"))
    covariance = np.asarray(covariance, dtype=float)
    A = np.asarray(A, dtype=float)
    systems = covariance.shape[0]
    loss = np.broadcast_to(np.asarray(loss, dtype=float), (systems,))
    first, model = distinct_models(A, covariance)
    A_model = A if A.ndim == 2 else A[first]
    covariance_model = covariance[first]
    slot_system, slot_step = table_slots(table)
    served = (np.bincount(slot_system, minlength=systems) > 0) & (loss < 1.0)
    keep = served[slot_system]
    slot_system, slot_step = slot_system[keep], slot_step[keep]
    out = stationary_costs(A_model, covariance_model)[model]
    if not served.any():
        return out
    terms = loss_terms(float(loss[served].max()), tolerance)
    cycle = table.cycle
    classes = first.shape[0]
    # Age costs per model class up to the longest distance the series reaches, a block of
    # classes at a time so that memory stays bounded for many distinct models.
    for _ in range(2):
        block = max(1, _SLOT_CHUNK // (terms * cycle + 1))
        costs = np.zeros(systems)
        converged = np.ones(systems, dtype=bool)
        for lo in range(0, classes, block):
            hi = min(classes, lo + block)
            inside = (model[slot_system] >= lo) & (model[slot_system] < hi)
            A_block = A_model if A.ndim == 2 else A_model[lo:hi]
            cumulative = cumulative_costs(age_table(A_block, covariance_model[lo:hi],
                                                      terms * cycle), reset)
            part, ok = slot_costs(cumulative, model - lo, loss, slot_system[inside],
                                  slot_step[inside], cycle, systems, terms)
            mine = (model >= lo) & (model < hi)
            costs[mine] = part[mine]
            converged[mine] = ok[mine]
        if np.all(converged[served]) or terms == 1:
            break
        terms *= 4          # a slowly converging series (a lossy unstable system)
    return np.where(served, np.where(converged, costs, np.inf), out)


def predictive_bound(A: np.ndarray, covariance: np.ndarray, delta: float,
                     slots_predictive: int, variant: LemmaVariant = "precise") -> float:
    """Lemma 1 (eq. 6): the paper's bound on the squared error under predictive triggering.

    Systems are sorted by gain ``zeta`` ascending; ``T = ceil(N / K_pred)`` groups of
    ``K_pred`` systems communicate in turn, each group represented by one system ``g_j``:

    * ``"precise"`` (default, the proof idea made exact): ``g_j = (j - 1) K_pred`` (0-based
      sorted index, the lowest gain of group ``j``), ``b_0 = delta``,
      ``b_j = ||A_{g_j}||^2 b_{j-1} + Tr Sigma_{g_j}``, bound ``b_T``.
    * ``"printed"``: eq. (6) as printed, with its index slips: the product starts at
      ``s = j``, and the trace term is read as ``Tr Sigma_j`` of the ``j``-th sorted system
      (the printed ``Sigma_s`` stands outside the product that binds ``s``).
    * ``"group-max"``: ``g_j = min(j K_pred, N) - 1``, the largest gain of each group. Held
      in every case tried, unproved.

    This is not a valid bound in general (see the module docstring for a counterexample).

    Parameters
    ----------
    A, covariance, delta : ndarray, ndarray, float
        The model, ``A_i`` and ``Sigma_i`` (shapes in the module's notes), and the trigger
        threshold.
    slots_predictive : int
        ``K_pred``.
    variant : {"precise", "printed", "group-max"}

    Returns
    -------
    float
    """
    check_choice("variant", variant, LEMMA_VARIANTS)
    systems = covariance.shape[0]
    period = predictive_period(systems, slots_predictive)
    order = np.argsort(gain(A, covariance, delta), kind="stable")
    norms = _norms_per_system(A, covariance)[order] ** 2
    traces = _traces(covariance)[order]
    groups = np.arange(1, period + 1)
    if variant == "group-max":
        representatives = np.minimum(groups * slots_predictive, systems) - 1
    else:
        representatives = (groups - 1) * slots_predictive
    a = norms[representatives]
    if variant == "printed":
        # prod_{j=1}^{T} a_j delta + sum_{j=1}^{T} (prod_{s=j}^{T} a_s) Tr Sigma_j
        tail_products = np.cumprod(a[::-1])[::-1]
        return float(tail_products[0] * delta + np.sum(tail_products * traces[:period]))
    bound = float(delta)
    for a_j, c_j in zip(a, traces[representatives]):
        bound = a_j * bound + c_j
    return float(bound)


def bound_criterion(A: np.ndarray, covariance: np.ndarray, delta: float, slots_periodic: int,
                    slots_predictive: int, variant: LemmaVariant = "precise",
                    filter_error: np.ndarray | None = None
                    ) -> tuple[str, dict[str, float]]:
    """The paper's criterion (Sec. 3.3): predictive iff ``B_pred < max_i B_per_i``.

    Ties go to round-robin.

    Parameters
    ----------
    A, covariance, delta : ndarray, ndarray, float
        The model, ``A_i`` and ``Sigma_i`` (shapes in the module's notes), and the trigger
        threshold.
    slots_periodic, slots_predictive : int
        ``K_per`` and ``K_pred``.
    variant : {"precise", "printed", "group-max"}
        Lemma 1 variant (:func:`predictive_bound`).
    filter_error : ndarray, shape (N,), optional
        Measuring sensors: ``tr Pbar_i``, added to each system's Prop. 1 bound and, at its
        largest, to Lemma 1's (``covariance`` is then the residual covariance ``K S K^T``
        of the error the sensor knows).

    Returns
    -------
    choice : str
        ``"round-robin"`` or ``"predictive"``.
    values : dict
        The two numbers compared, ``{"periodic_worst": ..., "predictive": ...}``.
    """
    periodic = periodic_bound(A, covariance, delta, slots_periodic)
    predictive = predictive_bound(A, covariance, delta, slots_predictive, variant)
    if filter_error is not None:
        periodic = periodic + filter_error
        predictive = float(predictive + np.max(filter_error))
    periodic_worst = float(np.max(periodic))
    choice = "predictive" if predictive < periodic_worst else "round-robin"
    return choice, {"periodic_worst": periodic_worst, "predictive": predictive}
