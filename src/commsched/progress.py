"""Progress of long computations, reported by stages (criterion, simulation, saving).

The library itself prints nothing. A caller that wants progress (the command line) makes
a :class:`Reporter` current with :func:`reporting`; the computations announce their stages
with :func:`task` and advance them, and the reporter shows them:

* on a terminal, a tqdm bar per stage on its stream (stderr), once the run has taken
  ``delay`` seconds (2 s: short runs stay quiet);
* elsewhere (a pipe, a log file), one line per 10% of a stage after the same delay, and no
  carriage-return updates.

A stage opened while another is running (the simulation that the simulation criterion runs
inside the adaptive policy's set-up) reports into the running one, in the same units; a
computation whose steps are none of the running stage's (the criterion that a policy
re-evaluates between steps) runs under :func:`stages_hidden`, and its notes (the kernels
it compiles) still reach the reporter. Without a current reporter :func:`task` yields a
no-op and costs nothing.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import IO

__all__ = ["Reporter", "active", "current", "note", "reporting", "stages_hidden", "task"]

#: Seconds a run has taken before its progress is shown.
DELAY = 2.0
#: Environment variable that sets another delay (seconds; 0 shows progress at once).
DELAY_VARIABLE = "COMMSCHED_PROGRESS_DELAY"

_current: ContextVar[Reporter | None] = ContextVar("commsched_progress", default=None)
#: The reporter that notes go to: the current one, also where its stages are hidden.
_notes: ContextVar[Reporter | None] = ContextVar("commsched_notes", default=None)


def _noop(count: int = 1) -> None:
    return None


def _size(stream: IO[str]) -> dict[str, int]:
    """The terminal's width and height for tqdm; 80 x 24 where it reports none (a new
    pseudo-terminal says 0 x 0, and tqdm would then hide its bar)."""
    try:
        size = os.get_terminal_size(stream.fileno())
        columns, lines = size.columns, size.lines
    except (AttributeError, OSError, ValueError):
        columns = lines = 0
    return {"ncols": columns if columns > 0 else 80, "nrows": lines if lines > 0 else 24}


class _Stage:
    """One stage being reported: a bar, or the 10% lines."""

    def __init__(self, reporter: Reporter, name: str, total: int, unit: str) -> None:
        self.reporter = reporter
        self.name = name
        self.total = max(int(total), 1)
        self.unit = unit
        self.done = 0
        self.started = time.perf_counter()
        self.next_tenth = 1
        self.bar = None
        if reporter.bar:
            # tqdm loads only when a bar is drawn.
            from tqdm.auto import tqdm
            wait = max(0.0, reporter.delay - (self.started - reporter.started))
            self.bar = tqdm(total=self.total, desc=name, unit=unit, file=reporter.stream,
                            delay=wait, leave=True, mininterval=0.2,
                            unit_scale=self.total >= 10_000, **_size(reporter.stream))

    def advance(self, count: int = 1) -> None:
        count = min(int(count), self.total - self.done)
        if count <= 0:
            return
        self.done += count
        if self.bar is not None:
            self.bar.update(count)
            return
        tenth = (10 * self.done) // self.total
        if tenth < self.next_tenth:
            return
        self.next_tenth = tenth + 1
        now = time.perf_counter()
        if now - self.reporter.started < self.reporter.delay:
            return
        elapsed = now - self.started
        left = elapsed * (self.total - self.done) / self.done
        percent = 100 * self.done // self.total
        self.reporter.write(f"{self.name}: {percent}% ({self.done}/{self.total} {self.unit}s, "
                            f"{elapsed:.0f} s, about {left:.0f} s left)")

    def close(self) -> float:
        if self.bar is not None:
            self.bar.close()
        return time.perf_counter() - self.started


class Reporter:
    """Shows the stages of one run on ``stream``.

    Parameters
    ----------
    stream : file, optional
        Where to write (default: ``sys.stderr`` at the time of writing).
    bar : bool, optional
        tqdm bars (default: when ``stream`` is a terminal) or lines per 10%.
    delay : float, optional
        Seconds from the reporter's creation before anything is shown (default: the
        environment variable ``COMMSCHED_PROGRESS_DELAY``, else 2).
    enabled : bool
        False shows nothing (stages are still timed).
    stages : bool
        False shows no stage (they are still timed), only notes.

    Attributes
    ----------
    seconds : dict
        Wall time of each finished top-level stage, by name (repeated stages add up).
    """

    def __init__(self, stream: IO[str] | None = None, *, bar: bool | None = None,
                 delay: float | None = None, enabled: bool = True,
                 stages: bool = True) -> None:
        self._stream = stream
        self.enabled = enabled
        self.stages = stages
        stream = self.stream
        if bar is None:
            isatty = getattr(stream, "isatty", None)
            bar = bool(isatty()) if callable(isatty) else False
        self.bar = bar and enabled and stages
        if delay is None:
            try:
                delay = float(os.environ.get(DELAY_VARIABLE, DELAY))
            except ValueError:
                delay = DELAY
        self.delay = delay
        self.started = time.perf_counter()
        self.seconds: dict[str, float] = {}
        self._stage: _Stage | None = None
        self._lock = threading.Lock()

    @property
    def stream(self) -> IO[str]:
        """The stream written to."""
        return self._stream if self._stream is not None else sys.stderr

    def write(self, message: str) -> None:
        """Write one line, above a bar that is showing."""
        if not self.enabled:
            return
        with self._lock:
            if self.bar:
                # tqdm loads only when a bar is drawn.
                from tqdm.auto import tqdm
                tqdm.write(message, file=self.stream)
            else:
                print(message, file=self.stream, flush=True)

    @contextmanager
    def stage(self, name: str, total: int, unit: str = "step") -> Iterator[Callable[[int], None]]:
        """Report one stage of ``total`` units; yields ``advance(count)``. A stage opened
        inside a running one advances the running one."""
        if self._stage is not None:
            yield self._stage.advance
            return
        stage = _Stage(self, name, total, unit) if self.enabled and self.stages else None
        started = time.perf_counter()
        self._stage = stage if stage is not None else _Quiet()
        try:
            yield self._stage.advance
        finally:
            self._stage = None
            if stage is not None:
                stage.close()
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - started


class _Quiet:
    """A stage of a disabled reporter: timed, never shown."""

    def advance(self, count: int = 1) -> None:
        return None


@contextmanager
def reporting(reporter: Reporter | None) -> Iterator[Reporter | None]:
    """Make ``reporter`` current in this context (None: report nothing)."""
    token, notes = _current.set(reporter), _notes.set(reporter)
    try:
        yield reporter
    finally:
        _current.reset(token)
        _notes.reset(notes)


@contextmanager
def stages_hidden() -> Iterator[None]:
    """Report no stages in this context (a computation whose steps are none of the
    running stage's), while :func:`note` still reaches the current reporter."""
    token = _current.set(None)
    try:
        yield
    finally:
        _current.reset(token)


def active() -> bool:
    """Whether a reporter is current (computations may then report in finer steps)."""
    return _current.get() is not None


@contextmanager
def task(name: str, total: int, unit: str = "step") -> Iterator[Callable[[int], None]]:
    """Announce a stage of ``total`` units to the current reporter; yields ``advance``.

    Parameters
    ----------
    name : str
        What is being done (``"criterion"``, ``"simulation"``, ``"saving"``).
    total : int
        Units of the stage.
    unit : str
        Their name, singular.
    """
    reporter = _current.get()
    if reporter is None:
        yield _noop
        return
    with reporter.stage(name, total, unit) as advance:
        yield advance


def note(message: str) -> None:
    """Tell the user something once (e.g. that the kernels are being compiled): through
    the current reporter (also inside :func:`stages_hidden`), or the ``commsched`` logger
    when there is none."""
    reporter = _notes.get()
    if reporter is not None and reporter.enabled:
        reporter.write(message)
        return
    logging.getLogger("commsched").info(message)


def current() -> Reporter | None:
    """The current reporter, if any."""
    return _current.get()
