"""Announcements: each detecting policy's remote estimators, the models they predict with,
and the messages that a new model takes in place of states until it has arrived."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..systems.base import SystemParameters
from .analysis import mean_ci
from .bank import SensorBank

__all__ = ["Announcements"]


class Announcements:
    """The estimators of ``P`` policies (those ``detecting`` learn of changes by
    detection) over ``R`` runs of ``N`` systems.

    Attributes
    ----------
    est_id, est_flag, pending : (P, R, N) each policy's estimator's model (-1: the model of
        step 0, else a row of the bank's pool), whether its ``A`` differs from the plant's,
        and the messages its announcement still needs (-1: it rides on the next delivered
        state message).
    """

    def __init__(self, bank: SensorBank, detecting: np.ndarray) -> None:
        self.bank = bank
        self.detecting = detecting
        P, runs, N = detecting.size, bank.runs, bank.systems
        self.est_id = np.full((P, runs, N), -1, dtype=np.int64)
        self.est_flag = np.zeros((P, runs, N), dtype=np.bool_)
        self.pending = np.zeros((P, runs, N), dtype=np.int64)
        self._pending_id = np.full((P, runs, N), -1, dtype=np.int64)
        self._pending_since = np.zeros((P, runs, N), dtype=np.int64)
        self._pending_messages = np.zeros((P, runs, N), dtype=np.int64)
        self._pending_list = (np.zeros(0, np.int64),) * 3
        self._completions: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, int,
                                      np.ndarray]] = []

    def start_step(self, everyone: np.ndarray) -> None:
        """The plant's ``A`` changed: ``everyone`` says whose model of step 0 differs."""
        for p in np.flatnonzero(self.detecting):
            self.est_flag[p] = everyone[None, :]
            rows, cols = np.nonzero(self.est_id[p] >= 0)
            if rows.size:
                self.est_flag[p, rows, cols] = self.bank.flags(self.est_id[p, rows, cols],
                                                               cols)

    # -- the numpy engine's stages -------------------------------------------------------
    def consume(self, delivered: np.ndarray) -> np.ndarray:
        """A delivered message of a system whose estimator still awaits model parts
        carries one (and no state). Returns the deliveries of states."""
        if not self._pending_list[0].size:
            return delivered
        part = delivered & (self.pending > 0)
        self.pending -= part
        # A pending -1 rides on the next delivered state message.
        self.pending[delivered & (self.pending < 0)] = 0
        return delivered & ~part

    def save_errors(self, error: np.ndarray) -> dict[int, np.ndarray]:
        """The errors ``e(k)`` (numpy layout (n, P, R, N)) of the estimators whose model
        differs from the plant's, before the reset."""
        saved = {}
        for p in np.flatnonzero(self.detecting):
            rows, cols = np.nonzero(self.est_flag[p])
            if rows.size:
                saved[int(p)] = (rows, cols, error[:, p, rows, cols].T.copy())
        return saved

    def correct(self, advanced: np.ndarray, saved: dict, state_delivered: np.ndarray,
                reset: str) -> None:
        """Add ``(A(k) - A_model) (x(k) - (1 - d) e(k))`` to the propagated errors of
        estimators whose model differs from the plant's (zero reset: ``x(k) - e(k)``, none
        after a delivery): the residual of their own model (``docs/semantics.md``, 8.4)."""
        bank = self.bank
        n = bank.state_dim
        for p, (rows, cols, before) in saved.items():
            delivered = state_delivered[p, rows, cols]
            D = bank.oracle_rows(cols) - bank.model_A(self.est_id[p, rows, cols], cols)
            x = bank.x[rows, cols]
            if reset == "zero":
                keep = ~delivered
                rows, cols, D, x, before = rows[keep], cols[keep], D[keep], x[keep], \
                    before[keep]
                v = x - before
            else:
                v = np.where(delivered[:, None], x, x - before)
            for j in range(n):
                c = D[:, j, 0] * v[:, 0]
                for m in range(1, n):
                    c += D[:, j, m] * v[:, m]
                advanced[j, p, rows, cols] = advanced[j, p, rows, cols] + c

    # -- after every step ----------------------------------------------------------------
    def complete_step(self, step: int, notify: dict) -> None:
        """Complete the announcements whose last message arrived during ``step``."""
        pq, pr, pi = self._pending_list
        if pq.size:
            done = self.pending[pq, pr, pi] == 0
            if done.any():
                self._complete(step, pq[done], pr[done], pi[done], notify)
                self._pending_list = (pq[~done], pr[~done], pi[~done])

    def announce(self, step: int, rows: np.ndarray, cols: np.ndarray, model: np.ndarray,
                 messages: np.ndarray, notify: dict) -> None:
        """Sensors ``(rows, cols)`` took pool rows ``model`` at ``step``: each detecting
        policy's estimator takes it after ``messages`` messages (0: at once)."""
        runs, systems = self.bank.runs, self.bank.systems
        for p in np.flatnonzero(self.detecting):
            self._pending_id[p, rows, cols] = model
            self._pending_since[p, rows, cols] = step + 1
            self._pending_messages[p, rows, cols] = messages
            self.pending[p, rows, cols] = messages
            free = messages == 0
            if free.any():
                self._complete(step, np.full(int(free.sum()), p), rows[free], cols[free],
                               notify)
            waiting = ~free
            if waiting.any():
                pq, pr, pi = self._pending_list
                # A newer model replaces one still being announced.
                keep = ~np.isin(pq * runs * systems + pr * systems + pi,
                                p * runs * systems + rows[waiting] * systems
                                + cols[waiting])
                self._pending_list = (
                    np.concatenate([pq[keep], np.full(int(waiting.sum()), p)]),
                    np.concatenate([pr[keep], rows[waiting]]),
                    np.concatenate([pi[keep], cols[waiting]]))

    def _complete(self, step: int, pq: np.ndarray, pr: np.ndarray, pi: np.ndarray,
                  notify: dict) -> None:
        model = self._pending_id[pq, pr, pi]
        self.est_id[pq, pr, pi] = model
        self.est_flag[pq, pr, pi] = self.bank.flags(model, pi)
        self._pending_id[pq, pr, pi] = -1
        self.pending[pq, pr, pi] = 0
        self._completions.append((step + 1, pq.copy(), pr.copy(), pi.copy(),
                                  self._pending_since[pq, pr, pi].copy(),
                                  self._pending_messages[pq, pr, pi].copy()))
        for p in np.unique(pq):
            notify.setdefault(int(p), []).append(pr[pq == p])

    def estimator_models(self, policy: int, run: int) -> SystemParameters:
        """The models policy ``policy``'s estimators of run ``run`` predict with now
        (what its scheduler knows): ``A``, covariance and mean per system, and for
        measuring sensors the filters' errors ``tr Pbar`` of step 0 (a model
        re-identified from the filter's estimates does not give its filter's error)."""
        bank = self.bank
        N = bank.systems
        A = np.array(np.broadcast_to(bank.A0, (N, bank.state_dim, bank.state_dim)))
        covariance = bank.covariance0.copy()
        mean = bank.mean0.copy()
        ids = self.est_id[policy, run]
        pooled = np.flatnonzero(ids >= 0)
        if pooled.size:
            A[pooled] = bank.pool.A[ids[pooled]]
            covariance[pooled] = bank.pool.covariance[ids[pooled]]
            mean[pooled] = bank.pool.mean[ids[pooled]]
        return SystemParameters(A, covariance, mean, bank.filter_error0)

    def report(self, policy: int, steps: int) -> dict[str, Any]:
        """What announcing the models cost policy ``policy`` over ``steps`` steps."""
        messages, delays = [], []
        for step, pq, _, _, since, count in self._completions:
            mine = pq == policy
            messages.append(count[mine])
            delays.append(step - since[mine])
        messages = np.concatenate(messages) if messages else np.zeros(0)
        delays = np.concatenate(delays) if delays else np.zeros(0)
        waiting = int(np.sum(self._pending_list[0] == policy))
        parts = np.maximum(messages, 0)
        return {"models": int(messages.size), "messages": int(parts.sum()),
                "on_state_messages": int(np.sum(messages < 0)),
                "messages_per_step": float(parts.sum()) / (self.bank.runs * steps),
                "steps_to_model": mean_ci(delays), "pending_at_end": waiting}
