"""The step pipeline's records: what the engines' options mean, the channel phases a loop
runs through, and the sums a step loop accumulates. Both engines, the numpy one
(:mod:`commsched.engine`) and the compiled one (:mod:`commsched._fast`), use them."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .channels import Channel

__all__ = ["AUTO_COMPILED_MIN", "BACKENDS", "BACKEND_VARIABLE", "RESETS", "ChannelPhase",
           "Statistics", "compiled_pays_off", "lower_channels", "numpy_forced"]

#: Values of ``simulate(..., backend=...)``.
BACKENDS = ("auto", "numpy", "numba")
#: Environment variable that turns the compiled engine off for ``backend="auto"``.
BACKEND_VARIABLE = "COMMSCHED_BACKEND"
#: Values of ``simulate(..., reset=...)``: what a delivered message does to the error.
RESETS = ("noise", "zero")


#: The smallest simulation, in system-steps (policies x runs x systems x steps), that
#: ``backend="auto"`` gives the compiled engine. The numpy engine advances some 4e6 to 1e7
#: system-steps a second, so it finishes a smaller run in well under a second: less than the
#: compiled engine takes to load its kernel from the cache, and far less than compiling one
#: for a configuration not used before (seconds each).
AUTO_COMPILED_MIN = 2_000_000


def numpy_forced() -> bool:
    """Whether :data:`BACKEND_VARIABLE` turns the compiled engine off (``"numpy"``)."""
    return os.environ.get(BACKEND_VARIABLE, "").strip().lower() == "numpy"


def compiled_pays_off(system_steps: int) -> bool:
    """Whether a simulation of ``system_steps`` is large enough for ``backend="auto"`` to
    take the compiled engine (:data:`AUTO_COMPILED_MIN`)."""
    return system_steps >= AUTO_COMPILED_MIN


@dataclass
class Statistics:
    """The sums a step loop accumulates; :func:`simulate` turns them into a
    :class:`~commsched.SimulationResult` (shapes as there; sums, not means). Both the
    numpy loop and the compiled one (:mod:`commsched._fast`) return one."""

    step_sum: np.ndarray          # (P, T) sum over runs of the run's mean over systems
    step_sum_sq: np.ndarray       # (P, T) sum over runs of its square
    transmit_count: np.ndarray    # (P, T) transmissions summed over runs and systems
    delivered_count: np.ndarray   # (P, T) deliveries summed over runs and systems
    collision_count: np.ndarray   # (P, T) messages lost to contention (random access)
    phase_run: np.ndarray         # (P, R, phases) sum over the phase's steps of run means
    phase_system: np.ndarray      # (P, phases, N) sum over runs and the phase's steps
    system_sum: np.ndarray | None  # (P, T, N) sum over runs
    diverged_step: np.ndarray     # (P,) first step with a non-finite run mean, else -1
    # With gusts: each run's mean over systems at every step, (P, R, T), and per gust the
    # system-steps by age before the step's message, (P, A) (None without gusts).
    run_step_mean: np.ndarray | None = None
    gust_ages: tuple[np.ndarray, ...] | None = None


@dataclass(frozen=True)
class ChannelPhase:
    """The channel in force from ``start`` on, lowered for the fleet (None: ideal)."""

    start: int
    channel: Channel
    shape: object


def lower_channels(timeline: tuple[tuple[int, Channel], ...],
                   systems: int) -> tuple[ChannelPhase, ...]:
    """The channel timeline with each channel lowered to its shape."""
    return tuple(ChannelPhase(start, channel, channel.lower(systems))
                 for start, channel in timeline)
