"""The window pool: the slots of the windows that collect re-identification data after an
alarm, and each window's sufficient statistics, in the arrays that the compiled stage
reads."""

from __future__ import annotations

import numpy as np

__all__ = ["CHUNK_SLOTS", "REGION_SYSTEMS", "WindowPool"]

#: Sensors (consecutive systems of a run) whose windows take slots from one pool, in
#: chunks of consecutive slots, so that their sums lie close together.
REGION_SYSTEMS, CHUNK_SLOTS = 1024, 16


class WindowPool:
    """Windows of ``R`` runs of ``N`` sensors, one slot per open window.

    Attributes
    ----------
    slot : (R, N) each sensor's window slot, or -1.
    start, length : (W,) the step of a window's first state and its transitions (data
        rows 0 .. length are ``x(start + j)``).
    stage : (W,) 1: a first window, 2: a refining one.
    sums : (W, 3 n^2 + 2 n) each window's sufficient statistics
        (:func:`commsched.identification.window_sums`' layout).
    events : (R, N) uint8 events of windows complete at a step, set by the stage:
        1 dismissed there, 2 for the run to decide.
    owner : (W, 2) the (run, system) of each slot; base : (W,) the detector's model when
        the window opened; decided, moved : (W,) a first window's decision and mean
        replacement, which its refinement keeps.
    """

    def __init__(self, runs: int, systems: int, state_dim: int) -> None:
        n = state_dim
        self.slot = np.full((runs, systems), -1, dtype=np.int64)
        self.start = np.zeros(8, dtype=np.int64)
        self.length = np.zeros(8, dtype=np.int64)
        self.owner = np.full((8, 2), -1, dtype=np.int64)
        self.events = np.zeros((runs, systems), dtype=np.uint8)
        self.stage = np.zeros(8, dtype=np.int64)
        self.base = np.full(8, -1, dtype=np.int64)
        self.decided = np.zeros(8, dtype=np.int64)
        self.moved = np.zeros(8, dtype=bool)
        self.sums = np.zeros((8, 3 * n * n + 2 * n))
        # Free slots per region of sensors (see open), and the slots handed out so far.
        self._free: dict[int, list[int]] = {}
        self._used = 0
        self._regions_per_run = -(-systems // REGION_SYSTEMS)

    def _grow(self) -> int:
        """Double the windows' arrays; returns the first new slot."""
        old = self.start.shape[0]
        self.start = np.concatenate([self.start, np.zeros(old, np.int64)])
        self.length = np.concatenate([self.length, np.zeros(old, np.int64)])
        self.owner = np.concatenate([self.owner, np.full((old, 2), -1, np.int64)])
        for name, fill in (("stage", 0), ("base", -1), ("decided", 0)):
            array = getattr(self, name)
            setattr(self, name, np.concatenate([array, np.full(old, fill, np.int64)]))
        self.moved = np.concatenate([self.moved, np.zeros(old, bool)])
        sums = np.zeros((2 * old, self.sums.shape[1]))
        sums[:old] = self.sums
        self.sums = sums
        return old

    def _regions(self, rows: np.ndarray, cols: np.ndarray) -> list[int]:
        """The slot region of each sensor: runs, then systems by ``REGION_SYSTEMS``."""
        return (rows * self._regions_per_run + cols // REGION_SYSTEMS).tolist()

    def open(self, start: int, rows: np.ndarray, cols: np.ndarray, length: int,
             base: np.ndarray) -> None:
        """Windows of ``length`` transitions from step ``start`` for sensors ``(rows,
        cols)``, whose detectors use models ``base``."""
        # Slots come from the sensor's region, in chunks of consecutive slots: the
        # compiled stage passes over the sensors in order, so the sums it updates stay
        # within a few chunks at a time (scattered slots cost a cache miss each).
        slots = np.empty(rows.size, dtype=np.int64)
        for j, region in enumerate(self._regions(rows, cols)):
            free = self._free.setdefault(region, [])
            if not free:
                if self._used + CHUNK_SLOTS > self.start.shape[0]:
                    self._grow()
                first = self._used
                self._used += CHUNK_SLOTS
                free.extend(range(first + CHUNK_SLOTS - 1, first - 1, -1))
            slots[j] = free.pop()
        self.slot[rows, cols] = slots
        self.start[slots] = start
        self.length[slots] = length
        self.owner[slots, 0] = rows
        self.owner[slots, 1] = cols
        self.stage[slots] = 1
        self.base[slots] = base
        self.sums[slots] = 0.0

    def release(self, slots: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Free the slots of finished windows of sensors ``(rows, cols)``; returns their
        start steps."""
        starts = self.start[slots].copy()
        self.slot[rows, cols] = -1
        for slot, region in zip(slots.tolist(), self._regions(rows, cols), strict=True):
            self._free[region].append(slot)
        self.owner[slots] = -1
        return starts

    def open_windows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Runs, systems and start steps of the windows open now, by slot."""
        slots = np.flatnonzero(self.owner[:, 0] >= 0)
        return self.owner[slots, 0], self.owner[slots, 1], self.start[slots]
