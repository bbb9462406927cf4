"""What the plant gives the detectors: its states, step by step."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from ..systems.base import Plant

__all__ = ["as_stack", "propagate_states", "state_trajectory"]


def propagate_states(A: np.ndarray, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``A x + w`` for states (R, N, n) and ``A`` (1 or N, n, n), summed left to right
    and the residual added last: the operations of the compiled stage."""
    n = x.shape[-1]
    out = np.empty_like(x)
    for j in range(n):
        acc = A[:, j, 0] * x[..., 0]
        for m in range(1, n):
            acc += A[:, j, m] * x[..., m]
        out[..., j] = acc + w[..., j]
    return out


def as_stack(A: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(A[None] if A.ndim == 2 else A, dtype=np.float64)


def state_trajectory(plant: Plant, runs: int, steps: int,
                     rng: np.random.Generator) -> Iterator[tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]]:
    """Yield ``(x(k), w(k), x(k+1))``, each of shape (runs, N, n), for ``k < steps``.

    ``w(k)`` is what :meth:`Plant.residuals` yields for the same generator (so a policy
    that knows the changes sees the very same numbers). A plant with a ``trajectory``
    method (the cart-poles) gives its true states; for any other the states follow the
    model, ``x(k+1) = A(k) x(k) + w(k)`` from ``x(0) = 0``, which is exact for a
    :class:`~commsched.LinearFleet` (its model is its dynamics) started at rest.
    """
    own = getattr(plant, "trajectory", None)
    if callable(own):
        yield from own(runs, steps, rng)
        return
    x = np.zeros((runs, plant.systems, plant.state_dim))
    starts = (0, *plant.change_steps)
    A = as_stack(plant.parameters(0).A)
    for k, w in enumerate(plant.residuals(runs, steps, rng)):
        if k in starts:
            A = as_stack(plant.parameters(k).A)
        following = propagate_states(A, x, w)
        yield x, w, following
        x = following
