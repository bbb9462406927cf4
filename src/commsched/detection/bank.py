"""The sensor bank: every sensor's state, CUSUM sums and detector model, in the arrays that
the compiled stage reads, and the re-identified models they point to."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ConfigError
from ..systems.base import Plant, noise_factor
from .innovations import check_gain_rank, filter_whitening
from .trajectory import as_stack

__all__ = ["FLAG", "POOLED", "WINDOW", "ModelPool", "SensorBank"]

#: Bits of a detector's status: its model's A differs from the plant's, it is a
#: re-identified model, a window is collecting (0: the model of step 0, nothing to do).
FLAG, POOLED, WINDOW = np.uint8(1), np.uint8(2), np.uint8(4)


class ModelPool:
    """Re-identified models, in arrays that grow by doubling (the compiled stage reads
    them): transition, whitening (inverse Cholesky factor), mean, covariance."""

    def __init__(self, state_dim: int) -> None:
        n = state_dim
        self.size = 0
        self.A = np.zeros((4, n, n))
        self.whitening = np.zeros((4, n, n))
        self.mean = np.zeros((4, n))
        self.covariance = np.zeros((4, n, n))

    def add(self, A: np.ndarray, whitening: np.ndarray, mean: np.ndarray,
            covariance: np.ndarray) -> np.ndarray:
        count = A.shape[0]
        needed = self.size + count
        if needed > self.A.shape[0]:
            capacity = max(needed, 2 * self.A.shape[0])
            for name in ("A", "whitening", "mean", "covariance"):
                old = getattr(self, name)
                new = np.zeros((capacity, *old.shape[1:]))
                new[:self.size] = old[:self.size]
                setattr(self, name, new)
        ids = np.arange(self.size, needed)
        self.A[ids] = A
        self.whitening[ids] = whitening
        self.mean[ids] = mean
        self.covariance[ids] = covariance
        self.size = needed
        return ids


class SensorBank:
    """The sensors of one simulation, ``R`` runs of ``N`` systems.

    Attributes
    ----------
    sensor : (n + 2, R, N) the states ``x(k)`` (``x``, the first ``n``, an (R, N, n) view)
        and the CUSUM sums (``g``, upper and lower, an (R, N, 2) view), one component
        after the other (each contiguous over the systems, for the kernels' vectorised
        pass).
    alarm : (R, N) uint8, set by the stage.
    det_id, det_status : (R, N) the detector's model (-1: the model of step 0, else a row
        of ``pool``) and its bits (``FLAG``, ``POOLED``, ``WINDOW``).
    A0, covariance0, mean0 : the model of step 0; ``isotropic`` with ``inverse_std0``
        (1 or N) for a scalar covariance, else ``whitening0`` (N, n, n).
    oracle_A : the plant's transition matrices now (1 or N, n, n).
    rank : the dimensions ``q`` of the residual under the model: ``n``, or for sensors
        that measure ``p < n`` outputs ``p``: ``x`` is then the filter's estimate, its
        residual ``K nu`` and ``whitening0`` the lower-triangular factor of
        ``(K S K')^+`` (:func:`~commsched.detection.innovations.filter_whitening`), so
        that ``||T r||^2 = nu' S^-1 nu``.
    filter_error0 : ``tr Pbar`` per system of the filters of step 0, or None (sensors
        that see their state).
    """

    def __init__(self, plant: Plant, runs: int) -> None:
        N, n = plant.systems, plant.state_dim
        self.runs, self.systems, self.state_dim = runs, N, n
        self.plant = plant
        self.phase_starts = (0, *plant.change_steps)
        initial = plant.parameters(0)
        self.A0 = as_stack(initial.A)
        self.covariance0 = np.asarray(initial.covariance, dtype=float)
        self.mean0 = np.ascontiguousarray(initial.mean, dtype=np.float64)
        self.rank = n
        self.filter_error0 = initial.filter_error
        sensors = plant.sensor_filter(0) if getattr(plant, "measuring", False) else None
        if sensors is not None and sensors.gain.shape[-1] < n:
            # The filter's residual K nu has rank p: its statistic is nu' S^-1 nu.
            self.rank = sensors.gain.shape[-1]
            self.isotropic = False
            self.inverse_std0 = np.zeros(1)
            rows = filter_whitening(sensors.gain, sensors.innovation)
            self.whitening0 = np.ascontiguousarray(rows[sensors.model])
        else:
            if sensors is not None:
                check_gain_rank(sensors.gain)        # K S K' is then positive definite
            self._factorise(n)
        self.sensor = np.zeros((n + 2, runs, N))
        self.x = np.moveaxis(self.sensor[:n], 0, -1)
        self.g = np.moveaxis(self.sensor[n:], 0, -1)
        self.alarm = np.zeros((runs, N), dtype=np.uint8)
        self.det_id = np.full((runs, N), -1, dtype=np.int64)
        self.det_status = np.zeros((runs, N), dtype=np.uint8)
        self.has_mean0 = bool(np.any(self.mean0))
        self.pool = ModelPool(n)
        self.oracle_A = self.A0
        self._differs0 = np.zeros(self.A0.shape[0], dtype=bool)

    def _factorise(self, n: int) -> None:
        """The whitening of the covariances of step 0: inverse standard deviations for
        scalar covariances, else inverse Cholesky factors."""
        _, scale = noise_factor(self.covariance0)
        if scale is not None:
            if np.any(scale <= 0):
                system = int(np.flatnonzero(scale <= 0)[0])
                raise ConfigError(f"detection: the detectors need positive definite noise "
                                  f"covariances; system {system} has variance 0")
            inverse = 1.0 / scale
            self.isotropic = True
            self.inverse_std0 = np.ascontiguousarray(inverse[:1] if np.all(
                inverse == inverse[0]) else inverse)
            self.whitening0 = np.zeros((1, n, n))
        else:
            try:
                factor = np.linalg.cholesky(self.covariance0)
            except np.linalg.LinAlgError:
                eigen = np.linalg.eigvalsh(self.covariance0).min(axis=1)
                system = int(np.argmin(eigen))
                raise ConfigError(f"detection: the detectors need positive definite noise "
                                  f"covariances; system {system}'s is singular (smallest "
                                  f"eigenvalue {eigen[system]:.3g})") from None
            self.isotropic = False
            self.inverse_std0 = np.zeros(1)
            self.whitening0 = np.ascontiguousarray(np.tril(np.linalg.inv(factor)))

    def model_A(self, ids: np.ndarray, systems: np.ndarray) -> np.ndarray:
        """Transition matrices of models ``ids`` (-1: the initial one of ``systems``)."""
        initial = self.A0[systems if self.A0.shape[0] > 1 else np.zeros_like(systems)]
        return np.where((ids >= 0)[:, None, None], self.pool.A[np.maximum(ids, 0)], initial)

    def oracle_rows(self, systems: np.ndarray) -> np.ndarray:
        """The plant's transition matrices now, of ``systems``."""
        return self.oracle_A[systems if self.oracle_A.shape[0] > 1
                             else np.zeros_like(systems)]

    def flags(self, ids: np.ndarray, systems: np.ndarray) -> np.ndarray:
        """Whether models ``ids`` of ``systems`` differ in ``A`` from the plant's now."""
        out = self._differs0[systems if self._differs0.shape[0] > 1
                             else np.zeros_like(systems)].copy()
        pooled = ids >= 0
        if pooled.any():
            out[pooled] = np.any(self.pool.A[ids[pooled]]
                                 != self.oracle_rows(systems[pooled]), axis=(1, 2))
        return out

    def set_flag(self, rows: Any, cols: Any, flag: np.ndarray) -> None:
        status = self.det_status[rows, cols]
        self.det_status[rows, cols] = (status & ~FLAG) | (np.asarray(flag) * FLAG)

    @property
    def det_flag(self) -> np.ndarray:
        """Whether each detector's model differs in ``A`` from the plant's, (R, N)."""
        return (self.det_status & FLAG) != 0

    def start_step(self, step: int) -> np.ndarray | None:
        """At a change step the plant's ``A`` changes: recompute which models differ.
        Returns, per system, whether its model of step 0 now differs (None: no change)."""
        if step == 0 or step not in self.phase_starts:
            return None
        self.oracle_A = as_stack(self.plant.parameters(step).A)
        if self.oracle_A.shape[0] == self.A0.shape[0]:
            self._differs0 = np.any(self.oracle_A != self.A0, axis=(1, 2))
        else:
            wide = np.broadcast_to(self.A0, self.oracle_A.shape) if self.A0.shape[0] == 1 \
                else self.A0
            self._differs0 = np.any(np.broadcast_to(self.oracle_A, wide.shape) != wide,
                                    axis=(1, 2))
        everyone = np.broadcast_to(self._differs0, (self.systems,)) \
            if self._differs0.shape[0] == 1 else self._differs0
        self.set_flag(slice(None), slice(None), everyone[None, :])
        rows, cols = np.nonzero(self.det_id >= 0)
        if rows.size:
            self.set_flag(rows, cols, self.flags(self.det_id[rows, cols], cols))
        return everyone

    def models(self, ids: np.ndarray, systems: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``A``, covariance, mean and whitening of models ``ids`` (-1: the initial model
        of ``systems``), each stacked (M, ...)."""
        n = self.state_dim
        A = self.model_A(ids, systems)
        covariance = self.covariance0[systems].copy()
        mean = self.mean0[systems].copy()
        if self.isotropic:
            scale = self.inverse_std0[systems if self.inverse_std0.shape[0] > 1
                                      else np.zeros_like(systems)]
            whitening = scale[:, None, None] * np.eye(n)
        else:
            whitening = self.whitening0[systems].copy()
        pooled = ids >= 0
        if pooled.any():
            covariance[pooled] = self.pool.covariance[ids[pooled]]
            mean[pooled] = self.pool.mean[ids[pooled]]
            whitening[pooled] = self.pool.whitening[ids[pooled]]
        return A, covariance, mean, whitening

    def adopt(self, rows: np.ndarray, cols: np.ndarray, model: np.ndarray) -> None:
        """Sensors ``(rows, cols)`` take pool rows ``model`` at once."""
        self.det_id[rows, cols] = model
        self.det_status[rows, cols] |= POOLED
        self.set_flag(rows, cols, self.flags(model, cols))
