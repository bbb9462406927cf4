"""Seeding helpers: every random stream of commsched derives from a user's seed here.

Streams are *derived* (a :class:`numpy.random.SeedSequence` with an extended spawn key), not
spawned, so deriving twice gives the same stream: passing one seed to two simulations, or
re-running a task of a sweep, gives bit-identical numbers.
"""

from __future__ import annotations

import numpy as np

from .errors import check_int

__all__ = ["as_seed_sequence", "child_seed", "child_seeds", "make_rng", "stream"]


def as_seed_sequence(seed: int | np.random.SeedSequence) -> np.random.SeedSequence:
    """Return ``seed`` as a :class:`numpy.random.SeedSequence`.

    Parameters
    ----------
    seed : int or numpy.random.SeedSequence
        A non-negative integer, or a sequence (returned as it is).
    """
    if isinstance(seed, np.random.SeedSequence):
        return seed
    return np.random.SeedSequence(check_int("seed", seed, minimum=0))


def child_seed(seed: np.random.SeedSequence, *key: int) -> np.random.SeedSequence:
    """The descendant of ``seed`` at spawn key ``key``, derived without advancing it.

    ``child_seed(s, i)`` equals the ``i``-th child of ``s.spawn`` on a fresh sequence.

    Parameters
    ----------
    seed : numpy.random.SeedSequence
    *key : int
        The path below ``seed``.
    """
    return np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, *key),
                                  pool_size=seed.pool_size)


def child_seeds(seed: np.random.SeedSequence, count: int) -> list[np.random.SeedSequence]:
    """The first ``count`` children of ``seed``, derived without advancing it.

    Equal to ``seed.spawn(count)`` on a fresh sequence, but calling it twice on the same
    object gives the same children, so passing one SeedSequence to two simulations gives
    bit-identical results (``spawn`` would hand out new children each time).

    Parameters
    ----------
    seed : numpy.random.SeedSequence
    count : int
    """
    return [child_seed(seed, i) for i in range(count)]


def stream(seed: int, *key: int) -> np.random.SeedSequence:
    """The stream ``key`` of an integer seed: ``SeedSequence(seed, spawn_key=key)``.

    Parameters
    ----------
    seed : int
        A scenario's or sweep's seed.
    *key : int
        Which stream (e.g. 0 the plant, 1 the simulation of a scenario).
    """
    return np.random.SeedSequence(seed, spawn_key=tuple(key))


def make_rng(seed: np.random.SeedSequence) -> np.random.Generator:
    """The engine's generator: SFC64, the fastest of numpy's bit generators here.

    Parameters
    ----------
    seed : numpy.random.SeedSequence
    """
    return np.random.Generator(np.random.SFC64(seed))
