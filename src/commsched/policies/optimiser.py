"""Optimised periodic schedules: a static cyclic table computed offline from the models
(the table of :class:`~commsched.policies.periodic.OptimisedPeriodic`).
The optimisation (docs/semantics.md, "Optimised periodic schedules"), for each tried cycle
length ``L``:

1. **cost curves**: for each distinct model, the exact long-run mean ``C(n)`` with ``n``
   slots per cycle spread as evenly as possible (gaps ``floor(L / n)`` and
   ``ceil(L / n)`` in a balanced order), for the channel in force (ideal, or Bernoulli
   loss) and the reset convention; ``C(0)`` is the error of a system never reset;
2. **allocation**: slot counts ``n_i`` with ``sum n_i <= K L`` by marginal (greedy)
   allocation on these curves (``"mean"``), or the smallest worst cost the budget can pay
   for, the rest then spent greedily (``"worst"``); systems with the same model are one
   class, served alike (classes, not systems, are what is computed);
3. **placement**: systems of one class with one count form a group, whose slots follow a
   balanced pattern rotated in time; groups are placed busiest first at the rotation that
   leaves the steps' loads lowest (at most ``K`` per step, one per system), and a group's
   slots go to its members in turn, so each system's slots are evenly spread;
4. **exact cost** of the resulting table (for large fleets only for the few lengths whose
   curves promise most).

The best table over the tried lengths, round-robin's own tables included (so it is never
worse than round-robin in exact cost), then goes through a local search on the exact cost
(move one slot of a row to another system; exchange holders between two rows) when the
fleet is small.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..bounds import (
    age_table,
    cumulative_costs,
    distinct_models,
    loss_terms,
    schedule_expectation,
    slot_costs,
    stationary_costs,
    table_slots,
)
from ..errors import CommschedError, check_choice, check_int
from .shapes import CyclicTable

__all__ = ["OBJECTIVES", "REPORT_ENTRIES", "PeriodicSchedule", "default_cycle", "optimise_schedule"]

#: Values of ``objective``.
OBJECTIVES = ("mean", "worst")
#: Caps up to this long try every cycle length; longer ones a sample of lengths.
_ALL_LENGTHS = 64
_SAMPLED_LENGTHS = 24
#: Every tried length is placed and costed exactly while systems x lengths is at most
#: this; beyond, only the few best by their cost curves.
_EXACT_BUDGET = 20_000
_EXACT_LENGTHS = 3
#: The local search runs when systems x slots per cycle, and the batches of moves and
#: exchanges evaluated per pass, are at most these.
_SEARCH_BUDGET = 50_000
_SEARCH_BATCHES = 1_200
_SEARCH_PASSES = 8
#: Largest table (slot entries) listed in summaries.
REPORT_ENTRIES = 10_000


def default_cycle(systems: int, slots: int) -> int:
    """The default cap on the cycle length: ``max(4 T_per, 32)``, ``T_per = ceil(N / K)``.

    Four round-robin periods let a system get from a quarter of round-robin's rate up to a
    slot at every step; the floor of 32 lets small fleets share slots in uneven ratios.

    Parameters
    ----------
    systems : int
        ``N``.
    slots : int
        ``K_per``.
    """
    return max(4 * (-(-systems // slots)), 32)


@dataclass(frozen=True, eq=False)
class PeriodicSchedule:
    """An optimised cyclic schedule with its exact costs.

    Attributes
    ----------
    table : CyclicTable
        Row ``k mod L`` holds the slots of step ``k``.
    objective : {"mean", "worst"}
        What was minimised.
    system_costs : ndarray, shape (N,)
        Exact long-run mean of ``E||e_i||^2`` at ``delta = 0`` per system
        (:func:`commsched.bounds.schedule_expectation`) over ``channel``.
    round_robin_costs : ndarray, shape (N,)
        The same for round-robin in blocks with the same slots, for comparison.
    channel : str
        The channel the costs are exact for: ``"ideal"`` or ``"bernoulli"``.
    reset : {"noise", "zero"}
    note : str or None
        What the costs leave out (a channel without a closed form, non-zero noise means).
    """

    table: CyclicTable
    objective: str
    system_costs: np.ndarray
    round_robin_costs: np.ndarray
    channel: str
    reset: str
    note: str | None = None

    @property
    def cost(self) -> float:
        """The objective's value: the mean over systems, or the largest system's."""
        return _objective_value(self.system_costs, self.objective)

    @property
    def round_robin_cost(self) -> float:
        """Round-robin's value of the same objective."""
        return _objective_value(self.round_robin_costs, self.objective)

    def describe(self, entries: int = REPORT_ENTRIES) -> dict[str, Any]:
        """The schedule for a summary: cycle, table (omitted beyond ``entries`` slots),
        costs.

        Parameters
        ----------
        entries : int
            Largest number of slot entries listed.
        """
        table = self.table
        size = int((table.high - table.low).sum())
        out: dict[str, Any] = {
            "cycle": table.cycle, "objective": self.objective, "cost": self.cost,
            "mean": _objective_value(self.system_costs, "mean"),
            "worst": _objective_value(self.system_costs, "worst"),
            "round_robin_cost": self.round_robin_cost, "channel": self.channel,
            "reset": self.reset,
            "table": [table.row(k).tolist() for k in range(table.cycle)]
            if size <= entries else None}
        if size > entries:
            out["table_note"] = f"{size} slots per cycle, not listed (more than {entries})"
        if self.note:
            out["note"] = self.note
        return out


def _objective_value(costs: np.ndarray, objective: str) -> float:
    with np.errstate(invalid="ignore", over="ignore"):
        return float(np.mean(costs) if objective == "mean" else np.max(costs))


# -- the problem, by classes of alike systems ------------------------------------------------

class _Classes:
    """Systems with the same model and loss, with what the optimiser needs of each class.

    The loss series keeps :func:`loss_terms` previous slots; where that is not enough (a
    lossy unstable system converges slowly) the costs are recomputed with four times as
    many, as :func:`commsched.bounds.schedule_expectation` does.
    """

    def __init__(self, A: np.ndarray, covariance: np.ndarray, loss: np.ndarray,
                 reset: str, cycle: int) -> None:
        first, self.of = distinct_models(A, covariance, loss)
        self.systems = covariance.shape[0]
        self.count = first.shape[0]
        self.multiplicity = np.bincount(self.of, minlength=self.count)
        self.members = np.argsort(self.of, kind="stable")          # by class, then index
        self.member_start = np.cumsum(self.multiplicity) - self.multiplicity
        self._A = A if A.ndim == 2 else A[first]
        self._covariance = covariance[first]
        self._reset, self._cycle = reset, cycle
        self.loss = loss[first]
        self.stationary = stationary_costs(self._A, self._covariance)
        self.served = self.loss < 1.0
        lossy = self.loss[self.served]
        self.terms = loss_terms(float(lossy.max()) if lossy.size else 0.0)
        self.cumulative = self._table(self.terms)
        self._wide: np.ndarray | None = None

    def _table(self, terms: int) -> np.ndarray:
        return cumulative_costs(age_table(self._A, self._covariance,
                                            terms * self._cycle + 1), self._reset)

    @property
    def wide(self) -> np.ndarray:
        """:attr:`cumulative` for four times the terms (computed when first needed)."""
        if self._wide is None:
            self._wide = self._table(4 * self.terms)
        return self._wide

    def curves(self, cycle: int) -> np.ndarray:
        """``C(n)``, ``n = 0 .. L``, per class (shape (C, L + 1)): the long-run mean with
        ``n`` evenly spread slots per cycle of ``L``."""
        out = np.empty((self.count, cycle + 1))
        out[:, 0] = self.stationary
        value, converged = _even_costs(self.cumulative, self.loss, cycle, self.terms)
        slow = np.flatnonzero(np.any(~converged & np.isfinite(value), axis=1))
        if slow.size:
            value[slow], converged[slow] = _even_costs(self.wide[slow], self.loss[slow],
                                                       cycle, 4 * self.terms)
        out[:, 1:] = np.where(converged, value, np.inf)
        out[~self.served] = self.stationary[~self.served, None]
        return out

    def costs(self, systems: np.ndarray, steps: np.ndarray, cycle: int,
              classes: np.ndarray | None = None) -> np.ndarray:
        """Exact per-system costs of slots ``(systems, steps)`` (sorted by system, then
        step); ``classes`` gives the class of each of ``count`` virtual systems (default:
        the fleet's own)."""
        of = self.of if classes is None else classes
        count = of.shape[0]
        loss = self.loss[of]
        value, converged = slot_costs(self.cumulative, of, loss, systems, steps, cycle,
                                       count, self.terms)
        if self.terms > 1 and np.any(~converged & np.isfinite(value)):
            value, converged = slot_costs(self.wide, of, loss, systems, steps, cycle,
                                           count, 4 * self.terms)
        served = (np.bincount(systems, minlength=count) > 0) & (loss < 1.0)
        return np.where(served, np.where(converged, value, np.inf), self.stationary[of])


#: Elements of one block of the cost-curve computation.
_CURVE_BLOCK = 1 << 21


def _even_costs(cumulative: np.ndarray, loss: np.ndarray, cycle: int, terms: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """The long-run mean with ``n = 1 .. L`` evenly spread slots per cycle, per class:
    ``(values, converged)``, shape (C, L) each.

    For a balanced gap sequence every sum of ``m`` consecutive gaps is ``floor(m L / n)``
    or one more, ``(m L) mod n`` of them the larger, so the cycle's sum
    ``sum_t sum_m (1 - p) p^(m-1) (F(E_{t,m}) - F(E_{t-1,m-1}))`` needs no gaps.
    """
    classes = cumulative.shape[0]
    n = np.arange(1, cycle + 1)
    m = np.arange(terms + 1)
    low = (m * cycle)[None, :] // n[:, None]                     # (L, terms + 1)
    larger = (m * cycle)[None, :] - low * n[:, None]
    p = loss[:, None]
    values = np.empty((classes, cycle))
    converged = np.ones((classes, cycle), dtype=bool)
    block = max(1, _CURVE_BLOCK // (cycle * (terms + 1)))
    with np.errstate(invalid="ignore", over="ignore"):
        weights = (1.0 - p) * p ** (m[None, 1:] - 1)             # (C, terms)
        for lo in range(0, classes, block):
            rows = slice(lo, min(classes, lo + block))
            F = cumulative[rows]
            sums = (n[:, None] - larger)[None] * F[:, low] + np.where(
                larger[None] > 0, larger[None] * F[:, low + 1], 0.0)
            step = np.diff(sums, axis=-1)
            step = np.where(np.isnan(step), np.inf, step)
            w = weights[rows, None, :]
            contribution = np.where(w > 0, w * step, 0.0)
            value = contribution.sum(axis=-1)
            values[rows] = np.where(np.isnan(value), np.inf, value) / cycle
            if terms > 1:
                converged[rows] = contribution[..., -1] <= 1e-9 * value
    return values, converged


# -- allocation ------------------------------------------------------------------------------

def _allocate_mean(curve: np.ndarray, multiplicity: np.ndarray, budget: int,
                   start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Greedy marginal allocation from the levels ``start``: ``(levels, extra)``, every
    member of class ``c`` at ``levels[c]`` slots and ``extra[c]`` of them one more."""
    classes, width = curve.shape
    with np.errstate(invalid="ignore"):
        gains = curve[:, :-1] - curve[:, 1:]
    gains = np.where(np.isnan(gains), np.inf, gains)   # still infinite: more slots needed
    gains[~np.isfinite(curve[:, -1])] = 0.0            # never finite: slots are wasted
    gains = np.minimum.accumulate(np.maximum(gains, 0.0), axis=1)
    remaining = budget - int((start * multiplicity).sum())
    owner, level = np.nonzero(np.arange(width - 1)[None, :] >= start[:, None])
    order = np.lexsort((owner, level, -gains[owner, level]))
    owner = owner[order]
    used = np.cumsum(multiplicity[owner])
    full = used <= remaining
    levels = start + np.bincount(owner[full], minlength=classes)
    extra = np.zeros(classes, dtype=np.int64)
    if not full.all():
        k = int(np.argmin(full))
        extra[owner[k]] = remaining - (int(used[k - 1]) if k > 0 else 0)
    return levels, extra


def _allocate_worst(curve: np.ndarray, multiplicity: np.ndarray, budget: int
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """The fewest slots that bring every class to the smallest worst cost the budget can
    pay for; the rest greedily for the mean. None when no finite worst cost is possible."""
    cycle = curve.shape[1] - 1
    falling = np.minimum.accumulate(curve, axis=1)
    values = np.unique(falling[np.isfinite(falling)])

    def need(t: float) -> np.ndarray:
        return (falling > t).sum(axis=1)

    def feasible(t: float) -> bool:
        levels = need(t)
        return bool(np.all(levels <= cycle)) and int((levels * multiplicity).sum()) <= budget

    if values.size == 0 or not feasible(values[-1]):
        return None
    lo, hi = 0, values.size - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if feasible(values[mid]):
            hi = mid
        else:
            lo = mid + 1
    return _allocate_mean(curve, multiplicity, budget, need(values[lo]))


# -- placement ------------------------------------------------------------------------------

def _place(classes: _Classes, levels: np.ndarray, extra: np.ndarray, cycle: int,
           slots: int) -> tuple[np.ndarray, np.ndarray]:
    """The slots ``(systems, steps)`` of an allocation, at most ``slots`` per step."""
    # Slots per system: the first extra[c] members of class c get one more.
    rank = np.empty(classes.systems, dtype=np.int64)
    rank[classes.members] = np.arange(classes.systems) - np.repeat(
        classes.member_start, classes.multiplicity)
    count = levels[classes.of] + (rank < extra[classes.of])
    count = np.minimum(count, cycle)
    active = np.flatnonzero(count > 0)
    if active.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    # Groups: systems of one class with one count; members in index order.
    key = classes.of[active] * (cycle + 1) + count[active]
    group_key, group_of = np.unique(key, return_inverse=True)
    order = np.lexsort((active, group_of))
    member = active[order]
    size = np.bincount(group_of, minlength=group_key.size)
    first_member = np.cumsum(size) - size
    demand = size * (group_key % (cycle + 1))
    # What a lone system's gaps cost (the lossless sums F), to place it where a step is full.
    gap_cost = classes.cumulative[group_key // (cycle + 1), :cycle + 1]
    placed = _per_step(demand, size, cycle, slots, gap_cost)       # (G, L)
    # A group's slots, in step order, go to its members in turn: each member's slots are
    # then spread like the group's.
    per_group = placed.sum(axis=1)
    flat = placed.ravel()
    groups = np.repeat(np.repeat(np.arange(group_key.size), cycle), flat)
    steps = np.repeat(np.tile(np.arange(cycle), group_key.size), flat)
    turn = np.arange(flat.sum()) - np.repeat(np.cumsum(per_group) - per_group, per_group)
    systems = member[first_member[groups] + turn % size[groups]]
    order = np.lexsort((steps, systems))
    return systems[order], steps[order]


#: Every rotation of a group's pattern is tried for cycles up to this long.
_SHIFTS = 256


def _per_step(demand: np.ndarray, size: np.ndarray, cycle: int, slots: int,
              gap_cost: np.ndarray) -> np.ndarray:
    """Slots of each group at each step, shape (G, L), at most ``slots`` per step and
    ``size`` per group.

    Each group's slots follow a balanced pattern, ``floor((k + 1) D / L) - floor(k D / L)``
    at step ``k`` for a demand ``D``, rotated in time. Groups are placed busiest first,
    each at the rotation that leaves the steps' loads lowest (the largest, then their
    spread). Where no rotation fits, a lone system's slots go to the steps with room
    nearest to evenly spaced positions, at the phase whose gaps cost least
    (``gap_cost[g, gap]``); a larger group's excess moves to the steps with room, evenly.
    """
    groups = demand.shape[0]
    k = np.arange(cycle + 1)
    placed = np.zeros((groups, cycle), dtype=np.int64)
    load = np.zeros(cycle, dtype=np.int64)
    steps = np.arange(cycle)
    for g in np.lexsort((np.arange(groups), -demand)):
        base = np.diff(k * int(demand[g]) // cycle)
        if load.any():
            if cycle <= _SHIFTS:
                shifts = steps
            else:
                # Long cycles: the rotations with the least overlap with the load so far
                # (sum of squares, by FFT correlation), then the exact criteria on those.
                overlap = np.fft.irfft(np.fft.rfft(load) * np.conj(np.fft.rfft(base)),
                                       n=cycle)
                shifts = np.sort(np.argsort(np.round(overlap), kind="stable")[:16])
            trial = load[None, :] + base[(steps[None, :] - shifts[:, None]) % cycle]
            top = trial.max(axis=1)
            spread = (trial.astype(np.float64) ** 2).sum(axis=1)
            best = np.lexsort((shifts, spread, top))[0]
            row = base[(steps - shifts[best]) % cycle]
        else:
            row = base
        excess = np.maximum(load + row - slots, 0)
        if excess.any() and size[g] == 1 and cycle <= _SHIFTS:
            row = _snap(int(demand[g]), slots - load, gap_cost[g], cycle)
        elif excess.any():
            row = row - excess
            room = np.maximum(np.minimum(slots - load - row, size[g] - row), 0)
            spare = np.repeat(steps, room)
            moved = min(int(excess.sum()), spare.size)
            if moved:
                pick = spare[np.linspace(0, spare.size - 1, moved).round().astype(np.int64)]
                row = row + np.bincount(pick, minlength=cycle)
        placed[g] = row
        load += row
    return placed


def _snap(count: int, room: np.ndarray, gap_cost: np.ndarray, cycle: int) -> np.ndarray:
    """``count`` distinct steps with ``room``, near evenly spaced positions, as a 0/1 row:
    of the phases tried (each step with room as the first), the one whose gaps cost
    least."""
    free = np.flatnonzero(room > 0)
    count = min(count, free.size)
    steps = np.arange(cycle)
    anchors = free if free.size <= 64 else free[np.linspace(0, free.size - 1, 64).round()
                                                 .astype(np.int64)]
    best, best_cost = None, np.inf
    for anchor in anchors:
        open_ = room > 0
        chosen = []
        for position in anchor + np.arange(count) * cycle / count:
            distance = np.abs((steps - position + cycle / 2) % cycle - cycle / 2)
            k = int(np.argmin(np.where(open_, distance, np.inf)))
            open_[k] = False
            chosen.append(k)
        chosen.sort()
        gaps = np.diff(np.append(chosen, chosen[0] + cycle))
        with np.errstate(invalid="ignore", over="ignore"):
            cost = float(gap_cost[gaps].sum())
        if best is None or cost < best_cost:
            best, best_cost = chosen, cost
    return np.bincount(np.asarray(best, dtype=np.int64), minlength=cycle)


def _table(systems: np.ndarray, steps: np.ndarray, cycle: int, count: int) -> CyclicTable:
    """A :class:`CyclicTable` from its slots, as runs of consecutive systems per row."""
    order = np.lexsort((systems, steps))
    s, i = steps[order], systems[order]
    if np.any((s[1:] == s[:-1]) & (i[1:] == i[:-1])):
        raise CommschedError("optimised-periodic: a system holds two slots of one step "
                             "(an internal error; please report it)")
    starts = np.ones(s.size, dtype=bool)
    starts[1:] = (s[1:] != s[:-1]) | (i[1:] != i[:-1] + 1)
    first = np.flatnonzero(starts)
    stop = np.append(first[1:], s.size)
    row_start = np.searchsorted(s[first], np.arange(cycle + 1), side="left")
    return CyclicTable(row_start.astype(np.int64), i[first].astype(np.int64),
                       (i[stop - 1] + 1).astype(np.int64), count)


# -- comparing tables -----------------------------------------------------------------------

def _key(costs: np.ndarray, objective: str) -> tuple[int, float, float]:
    """Order of tables: fewer infinite costs, then the objective, then the other measure."""
    finite = np.isfinite(costs)
    values = costs[finite]
    total = float(values.sum()) if values.size else 0.0
    if objective == "mean":
        return int((~finite).sum()), total, float(values.max()) if values.size else 0.0
    return int((~finite).sum()), float(values.max()) if values.size else 0.0, total


def _predicted_key(classes: _Classes, curve: np.ndarray,
                   allocation: tuple[np.ndarray, np.ndarray], objective: str
                   ) -> tuple[int, float, float]:
    """:func:`_key` of an allocation by the cost curves (evenly spread slots)."""
    levels, extra = allocation
    top = np.minimum(levels + 1, curve.shape[1] - 1)
    rows = np.arange(classes.count)
    values = np.concatenate([curve[rows, levels], curve[rows, top]])
    weights = np.concatenate([classes.multiplicity - extra, extra])
    finite = np.isfinite(values) & (weights > 0)
    infinite = int(weights[~np.isfinite(values)].sum())
    total = float((values[finite] * weights[finite]).sum())
    largest = float(values[finite].max()) if finite.any() else 0.0
    if objective == "mean":
        return infinite, total, largest
    return infinite, largest, total


def _better(a: tuple, b: tuple | None) -> bool:
    if b is None:
        return True
    if a[0] != b[0]:
        return a[0] < b[0]
    for x, y in zip(a[1:], b[1:]):
        if abs(x - y) > 1e-12 * max(abs(x), abs(y), 1e-300):
            return x < y
    return False


def _lengths(cap: int, period: int) -> list[int]:
    """Cycle lengths to try: all up to ``_ALL_LENGTHS``; else a sample of the upper half
    (every length has a multiple there) with round-robin's period's multiples."""
    if cap <= _ALL_LENGTHS:
        return list(range(1, cap + 1))
    low = cap // 2 + 1
    picks = set(np.linspace(low, cap, _SAMPLED_LENGTHS).round().astype(int).tolist())
    multiples = [j * period for j in range(1, cap // period + 1) if j * period >= low]
    picks.update(multiples[-8:])
    return sorted(picks)


def _search(classes: _Classes, systems: np.ndarray, steps: np.ndarray, cycle: int,
            slots: int, objective: str) -> tuple[np.ndarray, np.ndarray]:
    """Local search on the exact cost, until no move helps: in each row, the best move of
    one slot from a holder to another system (or of a free slot to a system); for each
    pair of rows, the best exchange of one holder of each."""
    count = classes.systems
    grid = np.zeros((cycle, count), dtype=bool)
    grid[steps, systems] = True

    def column_costs(columns: np.ndarray, owners: np.ndarray) -> np.ndarray:
        virtual, step = np.nonzero(columns)
        return classes.costs(virtual, step, cycle, classes.of[owners])

    def best_of(base: np.ndarray, index: np.ndarray, values: np.ndarray,
                incumbent: tuple) -> int | None:
        keys = _replace_keys(base, index, values, objective)
        j = int(np.lexsort(keys[::-1])[0])
        key = (int(keys[0][j]), float(keys[1][j]), float(keys[2][j]))
        return j if _better(key, incumbent) else None

    costs = classes.costs(systems, steps, cycle)
    for _ in range(_SEARCH_PASSES):
        moved = False
        for k in range(cycle):
            holders = np.flatnonzero(grid[k])
            others = np.flatnonzero(~grid[k])
            if others.size == 0:
                continue
            columns = grid[:, others].T.copy()
            columns[:, k] = True
            gained = column_costs(columns, others)
            lost = np.zeros(0)
            if holders.size:
                columns = grid[:, holders].T.copy()
                columns[:, k] = False
                lost = column_costs(columns, holders)
            # Moves (holder h, receiver j); h = -1 gives a free slot.
            givers = np.arange(-1 if holders.size < slots else 0, holders.size)
            h = np.repeat(givers, others.size)
            j = np.tile(np.arange(others.size), givers.size)
            index = np.stack([np.where(h >= 0, holders[np.maximum(h, 0)], others[j]),
                              others[j]], axis=1)
            values = np.stack([np.where(h >= 0, lost[np.maximum(h, 0)] if lost.size
                                        else 0.0, gained[j]), gained[j]], axis=1)
            pick = best_of(costs, index, values, _key(costs, objective))
            if pick is not None:
                costs = costs.copy()
                costs[index[pick]] = values[pick]
                if h[pick] >= 0:
                    grid[k, holders[h[pick]]] = False
                grid[k, others[j[pick]]] = True
                moved = True
        for a in range(cycle):
            for b in range(a + 1, cycle):
                first = np.flatnonzero(grid[a] & ~grid[b])
                second = np.flatnonzero(grid[b] & ~grid[a])
                if first.size == 0 or second.size == 0:
                    continue
                columns = np.concatenate([grid[:, first].T, grid[:, second].T])
                columns[:first.size, a], columns[:first.size, b] = False, True
                columns[first.size:, b], columns[first.size:, a] = False, True
                after = column_costs(columns, np.concatenate([first, second]))
                i = np.repeat(np.arange(first.size), second.size)
                j = np.tile(np.arange(second.size), first.size)
                index = np.stack([first[i], second[j]], axis=1)
                values = np.stack([after[i], after[first.size + j]], axis=1)
                pick = best_of(costs, index, values, _key(costs, objective))
                if pick is not None:
                    costs = costs.copy()
                    costs[index[pick]] = values[pick]
                    x, y = index[pick]
                    grid[a, x], grid[b, x] = False, True
                    grid[b, y], grid[a, y] = False, True
                    moved = True
        if not moved:
            break
    step, system = np.nonzero(grid)
    order = np.lexsort((step, system))
    return system[order], step[order]


def _replace_keys(costs: np.ndarray, index: np.ndarray, values: np.ndarray,
                  objective: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_key` of ``costs`` with ``costs[index[p]] = values[p]``, for every ``p``
    (``index``, ``values`` of shape (P, r); an index may repeat within a row only with
    the same value)."""
    finite = np.isfinite(costs)
    plain = np.where(finite, costs, 0.0)
    width = index.shape[1]
    # Repeated indices in a row count once.
    once = np.ones(index.shape, dtype=bool)
    for c in range(1, width):
        once[:, c] = np.all(index[:, :c] != index[:, c:c + 1], axis=1)
    new_finite = np.isfinite(values)
    infinite = int((~finite).sum()) + np.sum(np.where(
        once, (~new_finite).astype(np.int64) - (~finite[index]).astype(np.int64), 0), axis=1)
    total = plain.sum() + np.sum(np.where(once, np.where(new_finite, values, 0.0)
                                          - plain[index], 0.0), axis=1)
    # The largest finite cost of the systems not replaced: the first of the top ones
    # that is not in the row.
    ranked = np.where(finite, costs, -np.inf)
    top = np.argsort(ranked, kind="stable")[::-1][:width + 1]
    excluded = np.any(top[None, :, None] == index[:, None, :], axis=2)      # (P, r + 1)
    kept = np.where(excluded, -np.inf, ranked[top][None, :]).max(axis=1)
    largest = np.maximum(kept, np.where(new_finite, values, -np.inf).max(axis=1))
    largest = np.where(np.isfinite(largest), largest, 0.0)
    if objective == "mean":
        return infinite, total, largest
    return infinite, largest, total


# -- the optimiser --------------------------------------------------------------------------

def optimise_schedule(A: np.ndarray, covariance: np.ndarray, slots: int, *,
                      cycle: int | None = None, objective: str = "mean", loss: Any = 0.0,
                      reset: str = "noise", channel: str = "ideal",
                      note: str | None = None) -> PeriodicSchedule:
    """The cyclic table of at most ``cycle`` rows and ``slots`` holders per row that
    minimises the exact long-run mean squared error at ``delta = 0``.

    Parameters
    ----------
    A : ndarray, shape (n, n) or (N, n, n)
        Transition matrices (one shared matrix or one per system).
    covariance : ndarray, shape (N, n, n)
        Noise covariances ``Sigma_i`` (the noise is taken as zero-mean).
    slots : int
        ``K_per``, slots per step.
    cycle : int, optional
        Longest table, ``L <= cycle`` (default :func:`default_cycle`).
    objective : {"mean", "worst"}
        Minimise the mean over systems, or the largest system's long-run mean.
    loss : float or ndarray of shape (N,)
        Bernoulli loss probability per message (0: the ideal channel).
    reset : {"noise", "zero"}
        The reset convention.
    channel : str
        Name of the channel ``loss`` stands for, for the report.
    note : str, optional
        Caveat recorded with the schedule.

    Returns
    -------
    PeriodicSchedule
    """
    check_choice("reset", reset, ("noise", "zero"))
    objective = check_choice("policy.objective", objective, OBJECTIVES)
    slots = check_int("policy.slots", slots, minimum=1)
    covariance = np.asarray(covariance, dtype=float)
    A = np.asarray(A, dtype=float)
    count = covariance.shape[0]
    cap = default_cycle(count, slots) if cycle is None else check_int(
        "policy.cycle", cycle, minimum=1)
    loss = np.array(np.broadcast_to(np.asarray(loss, dtype=float), (count,)))
    classes = _Classes(A, covariance, loss, reset, cap)
    period = -(-count // slots)

    # Allocations for each tried length; where exact costs of every one would be too
    # much work (large fleets), the few best by their cost curves are placed and costed.
    planned = []
    for length in sorted(_lengths(cap, period), reverse=True):
        curve = classes.curves(length)
        allocation = None
        if objective == "worst":
            allocation = _allocate_worst(curve, classes.multiplicity, slots * length)
        if allocation is None:
            allocation = _allocate_mean(curve, classes.multiplicity, slots * length,
                                        np.zeros(classes.count, dtype=np.int64))
        planned.append((_predicted_key(classes, curve, allocation, objective), length,
                        allocation))
    if count * len(planned) > _EXACT_BUDGET:
        planned = sorted(planned, key=lambda plan: (plan[0], plan[1]))[:_EXACT_LENGTHS]
    best, best_key = None, None
    for _, length, allocation in planned:
        systems, steps = _place(classes, *allocation, length, slots)
        key = _key(classes.costs(systems, steps, length), objective)
        if _better(key, best_key) or (best_key is not None and not _better(best_key, key)
                                      and length < best[2]):
            best, best_key = (systems, steps, length), key
    # Round-robin's tables are candidates too: never worse than round-robin.
    for table in (CyclicTable.blocks(count, slots), CyclicTable.circular(count, slots)):
        if table.cycle > cap:
            continue
        systems, steps = table_slots(table)
        key = _key(classes.costs(systems, steps, table.cycle), objective)
        if _better(key, best_key):
            best, best_key = (systems, steps, table.cycle), key
    systems, steps, length = best
    # A pass evaluates L batches of moves (about N K columns each) and L (L - 1) / 2 of
    # exchanges (up to K^2 pairs each).
    if count * slots * length <= _SEARCH_BUDGET and \
            length * (length + 1) // 2 <= _SEARCH_BATCHES:
        systems, steps = _search(classes, systems, steps, length, slots, objective)
    table = _table(systems, steps, length, count)
    blocks = CyclicTable.blocks(count, slots)
    return PeriodicSchedule(
        table=table, objective=objective,
        system_costs=schedule_expectation(A, covariance, table, loss=loss, reset=reset),
        round_robin_costs=schedule_expectation(A, covariance, blocks, loss=loss,
                                               reset=reset),
        channel=channel, reset=reset, note=note)
