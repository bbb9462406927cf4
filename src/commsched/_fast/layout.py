"""The noise layout of a linear fleet: which random stream draws which normals.

Both engines (the numpy step loop and the compiled kernels) consume the process noise of a
:class:`commsched.LinearFleet` through this layout, so they see the very same numbers and
their results agree bit for bit in the errors and transmissions, whatever the backend, the
thread count or whether traces are kept (same seed, same numbers).

The ``runs x systems`` grid is cut into rectangular *chunks*; each chunk owns one SFC64
stream and draws its standard normals in (step, run, system, component) order. A compiled
kernel can then advance chunks in parallel without any coordination, and a chunk's numbers
do not depend on how many threads there are. The cut depends only on the shape:

* small fleets (``N <= SMALL_FLEET``): a chunk holds ``max(1, CHUNK_SYSTEMS // N)``
  consecutive runs and all systems (replicate-parallel: predictive triggering needs a whole
  run at each step, which then stays inside one chunk);
* large fleets: a chunk holds one run and one of ``BLOCK_MULTIPLE * ceil(N / (
  BLOCK_MULTIPLE * BLOCK_SYSTEMS))`` equal blocks of systems (system-parallel).

The chunk streams are seeded from the generator handed to ``LinearFleet.residuals``: four
raw 64-bit words drawn from it seed a :class:`numpy.random.SeedSequence` whose children seed
the chunks. The constants below are part of the reproducibility contract: changing one
changes every simulated number of a linear fleet.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

__all__ = ["NoiseLayout", "chunk_states", "draw_phase_noise", "noise_layout", "scale_noise"]

#: Largest fleet simulated replicate-parallel (whole runs per chunk).
SMALL_FLEET = 4096
#: Target system-replicates per chunk for small fleets.
CHUNK_SYSTEMS = 1024
#: Target systems per block for large fleets.
BLOCK_SYSTEMS = 32768
#: The number of blocks of a large fleet is a multiple of this, for balanced threads.
BLOCK_MULTIPLE = 8
#: Elements of one block of noise drawn at once by the numpy path (bounds its memory).
_DRAW_ELEMENTS = 1 << 22


@dataclass(frozen=True)
class NoiseLayout:
    """The chunks of a ``runs x systems`` grid; chunk ``c = a * len(system blocks) + b``.

    Attributes
    ----------
    run_edges : ndarray of int64, shape (run blocks + 1,)
        Run block ``a`` is ``run_edges[a] .. run_edges[a + 1] - 1``.
    system_edges : ndarray of int64, shape (system blocks + 1,)
        System block ``b`` is ``system_edges[b] .. system_edges[b + 1] - 1``.
    """

    run_edges: np.ndarray
    system_edges: np.ndarray

    @property
    def run_blocks(self) -> int:
        """Number of run blocks."""
        return len(self.run_edges) - 1

    @property
    def system_blocks(self) -> int:
        """Number of system blocks (1 for a replicate-parallel layout)."""
        return len(self.system_edges) - 1

    @property
    def chunks(self) -> int:
        """Number of chunks, i.e. of independent random streams."""
        return self.run_blocks * self.system_blocks

    @property
    def replicate_parallel(self) -> bool:
        """True when every chunk holds whole runs (all systems)."""
        return self.system_blocks == 1

    def chunk(self, index: int) -> tuple[int, int, int, int]:
        """``(run_start, run_stop, system_start, system_stop)`` of chunk ``index``."""
        a, b = divmod(index, self.system_blocks)
        return (int(self.run_edges[a]), int(self.run_edges[a + 1]),
                int(self.system_edges[b]), int(self.system_edges[b + 1]))


def noise_layout(runs: int, systems: int) -> NoiseLayout:
    """The layout of a fleet of ``systems`` simulated for ``runs`` replicates."""
    if systems <= SMALL_FLEET:
        per_chunk = max(1, CHUNK_SYSTEMS // systems)
        run_edges = np.minimum(np.arange(0, runs + per_chunk, per_chunk), runs)
        run_edges = np.unique(run_edges)
        system_edges = np.array([0, systems])
    else:
        blocks = BLOCK_MULTIPLE * -(-systems // (BLOCK_MULTIPLE * BLOCK_SYSTEMS))
        run_edges = np.arange(runs + 1)
        system_edges = (np.arange(blocks + 1) * systems) // blocks
    return NoiseLayout(run_edges.astype(np.int64), system_edges.astype(np.int64))


def _chunk_seeds(rng: np.random.Generator, layout: NoiseLayout) -> list[np.random.SeedSequence]:
    # Four raw words of the caller's generator: the chunk streams are a function of its
    # state (and advance it), like any other draw from it.
    root = np.random.SeedSequence([int(word) for word in rng.bit_generator.random_raw(4)])
    return root.spawn(layout.chunks)


def chunk_generators(rng: np.random.Generator,
                     layout: NoiseLayout) -> list[np.random.Generator]:
    """One ``Generator(SFC64)`` per chunk, seeded from ``rng``."""
    return [np.random.Generator(np.random.SFC64(seed)) for seed in _chunk_seeds(rng, layout)]


def chunk_states(rng: np.random.Generator, layout: NoiseLayout) -> np.ndarray:
    """The SFC64 states ``(a, b, c, counter)`` of the chunk streams, shape (chunks, 4).

    The same streams as :func:`chunk_generators`, as raw state for a compiled kernel.
    """
    states = np.empty((layout.chunks, 4), dtype=np.uint64)
    for index, seed in enumerate(_chunk_seeds(rng, layout)):
        states[index] = np.random.SFC64(seed).state["state"]["state"]
    return states


def scale_noise(z: np.ndarray, factor: np.ndarray, scale: np.ndarray | None,
                mean: np.ndarray | None) -> np.ndarray:
    """``v = L z + mu`` for standard normals ``z`` of shape (..., S, n), in a fixed order.

    The arithmetic is spelled out (``L_j0 z_0 + L_j1 z_1 + ...`` left to right, then the
    mean) because the compiled kernels repeat it operation for operation: that is what
    makes the two engines agree bit for bit. ``scale`` (isotropic noise) replaces ``L`` by
    a per-system standard deviation; ``mean`` is None when it is zero.

    Parameters
    ----------
    z : ndarray, shape (..., S, n)
    factor : ndarray, shape (S, n, n)
    scale : ndarray, shape (S,), or None
    mean : ndarray, shape (S, n), or None

    Returns
    -------
    ndarray, shape (..., S, n)
    """
    if scale is not None:
        out = z * scale[:, None]
    else:
        n = z.shape[-1]
        out = np.empty_like(z)
        term = np.empty(z.shape[:-1])
        for j in range(n):
            column = out[..., j]
            np.multiply(factor[:, j, 0], z[..., 0], out=column)
            for m in range(1, n):
                np.multiply(factor[:, j, m], z[..., m], out=term)
                column += term
    if mean is not None:
        out += mean
    return out


def draw_phase_noise(generators: list[np.random.Generator], layout: NoiseLayout,
                     runs: int, steps: int, factor: np.ndarray, scale: np.ndarray | None,
                     mean: np.ndarray) -> Iterator[np.ndarray]:
    """Yield the noise of ``steps`` consecutive steps of one phase, shape (runs, N, n) each.

    Each chunk's generator fills its rectangle of the (step, run, system, component) grid,
    a few steps at a time (memory stays bounded for large fleets).
    """
    systems, n = factor.shape[0], factor.shape[-1]
    mean = mean if np.any(mean) else None
    per_draw = max(1, _DRAW_ELEMENTS // (runs * systems * n))
    for start in range(0, steps, per_draw):
        count = min(per_draw, steps - start)
        block = np.empty((count, runs, systems, n))
        for index, generator in enumerate(generators):
            r0, r1, s0, s1 = layout.chunk(index)
            z = generator.standard_normal((count, r1 - r0, s1 - s0, n))
            block[:, r0:r1, s0:s1] = scale_noise(
                z, factor[s0:s1], None if scale is None else scale[s0:s1],
                None if mean is None else mean[s0:s1])
        yield from block
