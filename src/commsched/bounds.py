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
    systems : int
        ``N``.
    slots_predictive : int
        ``K_pred``.
    """
    return -(-systems // slots_predictive)


def gain(A: np.ndarray, covariance: np.ndarray, delta: float) -> np.ndarray:
    """Gain of Def. 1: ``zeta_i = ||A_i||^2 delta + Tr Sigma_i``, shape (N,).

    Parameters
    ----------
    A : ndarray, shape (n, n) or (N, n, n)
        Transition matrices (one shared matrix or one per system).
    covariance : ndarray, shape (N, n, n)
        Noise covariances ``Sigma_i``.
    delta : float
        Trigger threshold.
    """
    return _norms_per_system(A, covariance) ** 2 * delta + _traces(covariance)


def assumption1_holds(A: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """Assumption 1 for every error: ``||A_i||^2 ||e|| + Tr Sigma_i > ||e||`` for all ``e``.

    As printed it mixes ``||e||`` with ``||A||^2``; it holds for every ``e`` exactly when
    ``Tr Sigma_i > 0`` and ``||A_i|| >= 1``. Systems that violate it are reported, not
    refused.

    Parameters
    ----------
    A : ndarray, shape (n, n) or (N, n, n)
        Transition matrices (one shared matrix or one per system).
    covariance : ndarray, shape (N, n, n)
        Noise covariances ``Sigma_i``.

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
    A : ndarray, shape (n, n) or (N, n, n)
    covariance : ndarray, shape (N, n, n)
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
    A : ndarray, shape (n, n) or (N, n, n)
        Transition matrices (one shared matrix or one per system).
    covariance : ndarray, shape (N, n, n)
        Noise covariances ``Sigma_i``.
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
    """``f_i(h) = Tr sum_{m<h} A_i^m Sigma_i A_i^m'`` for ``h = 0 .. horizon``.

    The expected squared error at age ``h`` (steps since the last delivery) under the
    model with zero-mean noise: what age-based schedulers rank by and what
    :func:`schedule_expectation` averages.

    Parameters
    ----------
    A : ndarray, shape (n, n) or (N, n, n)
    covariance : ndarray, shape (N, n, n)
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
    ``p ||A^L||^2``-growth is below one; where it does not (and for a system that never
    holds a slot) the result is ``inf``.

    Parameters
    ----------
    A : ndarray, shape (n, n) or (N, n, n)
    covariance : ndarray, shape (N, n, n)
    table : CyclicTable
        The schedule (:class:`commsched.policies.shapes.CyclicTable`, e.g.
        ``RoundRobin(K, 0).table(N)``).
    loss : float or ndarray of shape (N,)
        Loss probability per transmitted message (Bernoulli channel).
    reset : {"noise", "zero"}
    tolerance : float
        Relative size of the last series term kept.
    """
    check_choice("reset", reset, ("noise", "zero"))
    covariance = np.asarray(covariance, dtype=float)
    A = _per_system(A, covariance)
    systems = covariance.shape[0]
    loss = np.broadcast_to(np.asarray(loss, dtype=float), (systems,))
    cycle = table.cycle
    slot_steps: list[list[int]] = [[] for _ in range(systems)]
    for step in range(cycle):
        for i in table.row(step):
            slot_steps[int(i)].append(step)
    out = np.empty(systems)
    for i in range(systems):
        slots = np.asarray(slot_steps[i])
        if slots.size == 0:
            out[i] = np.inf
            continue
        p = float(loss[i])
        if p >= 1.0:
            out[i] = np.inf
            continue
        # Distances back to the previous slots: the first c from one cycle, then +L.
        steps = np.arange(cycle)[:, None]
        first = np.sort(np.where((steps - slots) % cycle == 0, cycle,
                                 (steps - slots) % cycle), axis=1)      # (L, c)
        rounds = 1 if p == 0.0 else int(np.ceil(np.log(tolerance) / np.log(p))) + 1
        distances = (first[:, None, :] + cycle * np.arange(rounds)[None, :, None]).reshape(
            cycle, -1)                                                   # (L, rounds c)
        weights = (1.0 - p) * p ** np.arange(distances.shape[1])
        ages = distances - (reset == "zero")
        costs = age_costs(A[i], covariance[i:i + 1], int(ages.max()))[0]
        with np.errstate(over="ignore", invalid="ignore"):
            terms = weights * costs[ages]
            value = float(terms.sum(axis=1).mean())
            # The last round of terms must be negligible, else the series diverges.
            tail = float(terms[:, -slots.size:].sum(axis=1).mean()) if p > 0 else 0.0
        out[i] = value if np.isfinite(value) and tail <= 1e-9 * max(value, 1e-300) \
            else np.inf
    return out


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
    A : ndarray, shape (n, n) or (N, n, n)
        Transition matrices (one shared matrix or one per system).
    covariance : ndarray, shape (N, n, n)
        Noise covariances ``Sigma_i``.
    delta : float
        Trigger threshold.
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
                    slots_predictive: int, variant: LemmaVariant = "precise"
                    ) -> tuple[str, dict[str, float]]:
    """The paper's criterion (Sec. 3.3): predictive iff ``B_pred < max_i B_per_i``.

    Ties go to round-robin.

    Parameters
    ----------
    A : ndarray, shape (n, n) or (N, n, n)
        Transition matrices (one shared matrix or one per system).
    covariance : ndarray, shape (N, n, n)
        Noise covariances ``Sigma_i``.
    delta : float
        Trigger threshold.
    slots_periodic, slots_predictive : int
        ``K_per`` and ``K_pred``.
    variant : {"precise", "printed", "group-max"}
        Lemma 1 variant (:func:`predictive_bound`).

    Returns
    -------
    choice : str
        ``"round-robin"`` or ``"predictive"``.
    values : dict
        The two numbers compared, ``{"periodic_worst": ..., "predictive": ...}``.
    """
    periodic_worst = float(np.max(periodic_bound(A, covariance, delta, slots_periodic)))
    predictive = predictive_bound(A, covariance, delta, slots_predictive, variant)
    choice = "predictive" if predictive < periodic_worst else "round-robin"
    return choice, {"periodic_worst": periodic_worst, "predictive": predictive}
