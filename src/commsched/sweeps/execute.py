"""Running a sweep: in-process, on an embedded ``LocalCluster``, or on an existing Dask cluster.

The client (this process) owns the output folder: workers compute a task and return its
columns, and the client writes the part as soon as the task finishes. So workers need no
shared file system, and one process writes the folder. Every task is a pure function of
the sweep, its grid point and its chunk (seeds included), so the results are bit-identical
whatever the executor, the number of workers or the order in which tasks finish.
"""

from __future__ import annotations

import importlib.metadata
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from .. import resources
from ..errors import ConfigError, check_int
from ..experiments.scenario import Scenario, build_policies
from ..plotting import pyplot
from ..policies.adaptive import Adaptive
from ..progress import Reporter
from ..resources import USABLE_FRACTION, available_memory, estimate, format_bytes, format_seconds
from .analysis import summarise
from .plot import phase_diagram
from .spec import Sweep, Task
from .store import SweepStore
from .tasks import compute_criteria, compute_runs

__all__ = ["SweepOutcome", "SweepSize", "check_sweep_size", "run_sweep", "size_sweep"]

#: System-steps per second assumed when sizing the embedded executor (a cautious rate:
#: the numpy engine's; the compiled engine is faster).
ENGINE_RATE = 1.5e7
#: Below this estimated serial time (seconds) the embedded default runs in-process: a
#: LocalCluster costs about 2 s to start, and small sweeps would not win that back.
IN_PROCESS_SECONDS = 10.0
#: Seconds to wait for a scheduler to answer, and then for its first worker.
CONNECT_TIMEOUT_S = 20


@dataclass(frozen=True)
class SweepOutcome:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    directory : Path
        The output folder.
    tasks, skipped, computed : int
        Tasks in the sweep, finished before this call, and computed by it.
    executor : str
        Where the tasks ran: ``"in-process"``, ``"on a LocalCluster of 2 worker
        processes"``, ``"on the Dask cluster at tcp://..."`` or ``"nothing to run"``.
    wall_time : float
        Seconds for the whole call.
    summary : pandas.DataFrame
        :func:`commsched.sweeps.summarise` of the finished sweep.
    files : list of Path
        The summary tables and figures written.
    """

    directory: Path
    tasks: int
    skipped: int
    computed: int
    executor: str
    wall_time: float
    summary: Any
    files: list[Path] = field(default_factory=list)


def _needs_criteria(scenario: Scenario) -> bool:
    return any(isinstance(p, Adaptive) and p.changes == "known"
               for p in build_policies(scenario))


def _criteria_call(sweep: Sweep, task: Task) -> tuple[Callable, tuple]:
    scenario = sweep.points[task.point]
    seeds = [sweep.criteria_seed(task.point, j) for j in range(1 + len(scenario.change_steps))]
    return compute_criteria, (scenario, task.point, seeds)


def _runs_call(sweep: Sweep, task: Task, criteria: Any) -> tuple[Callable, tuple]:
    return compute_runs, (sweep.points[task.point], task.point, task.chunk, task.first_run,
                          task.runs, sweep.runs_seed(task.point, task.chunk), criteria)


def _task_cost(sweep: Sweep, task: Task) -> float:
    """Estimated system-steps of a task, to choose the embedded executor."""
    point = sweep.points[task.point]
    settings = point.scenario
    if task.kind == "runs":
        return task.runs * settings.steps * settings.systems * len(point.policy)
    # The simulation criterion: 2 schemes, 200 steps, its runs on its (maybe smaller) fleet.
    return estimate(point, simulation=False, files=False).system_steps


@dataclass(frozen=True)
class SweepSize:
    """A sweep's resources, estimated before anything runs (:func:`size_sweep`).

    Attributes
    ----------
    largest : Estimate
        The task with the largest peak memory.
    point : int
        Its grid point.
    system_steps : int
        Of every task together.
    """

    largest: Any
    point: int
    system_steps: int

    @property
    def seconds(self) -> float:
        """Serial time of the whole sweep at the largest task's rate."""
        return self.system_steps / self.largest.rate

    def describe(self) -> str:
        """Two lines: the largest task's memory, the whole sweep's serial time."""
        task = self.largest
        return (f"largest task (grid point {self.point}): peak memory about "
                f"{format_bytes(task.memory)}\n  whole sweep: about "
                f"{format_seconds(self.seconds)} serially ({self.system_steps:.3g} "
                f"system-steps at {task.rate:.2g}/s with the {task.engine} engine)")


def size_sweep(sweep: Sweep) -> SweepSize:
    """Estimate every task of ``sweep`` (memory and system-steps), allocating nothing.

    Parameters
    ----------
    sweep : Sweep
    """
    largest, where, steps = None, 0, 0
    for point, scenario in enumerate(sweep.points):
        chunk = resources.estimate(scenario, runs=min(sweep.runs_per_task,
                                                      scenario.scenario.runs),
                                   files=False, criterion=False)
        criteria = resources.estimate(scenario, simulation=False, files=False)
        chunks = math.ceil(scenario.scenario.runs / sweep.runs_per_task)
        steps += chunks * chunk.system_steps + criteria.system_steps  # and its criteria
        for part in (chunk, criteria):
            if largest is None or part.memory > largest.memory:
                largest, where = part, point
    return SweepSize(largest, where, steps)


def check_sweep_size(sweep: Sweep) -> SweepSize:
    """Refuse a sweep with a task that cannot fit in this machine's memory, naming the grid
    point (before any folder is created or Dask started); return the sizes."""
    size = size_sweep(sweep)
    values = ", ".join(f"{path} = {value!r}" for path, value in sweep.values(size.point).items())
    resources.check(size.largest, what=f"sweep grid point {size.point}"
                    + (f" ({values})" if values else "") + ": one of its tasks")
    return size


class _InProcess:
    """Run the tasks one after the other in this process."""

    description = "in-process"

    def run(self, sweep: Sweep, pending: list[Task],
            stored_criteria: Callable[[int], Any]) -> Iterator[tuple[Task, Any]]:
        criteria: dict[int, Any] = {}
        for task in pending:  # a point's criteria task comes before its chunks
            if task.kind == "criteria":
                function, args = _criteria_call(sweep, task)
            else:
                known = criteria.get(task.point)
                function, args = _runs_call(sweep, task, known if known is not None
                                            else stored_criteria(task.point))
            try:
                result = function(*args)
            except Exception as exc:
                exc.add_note(f"in sweep task {task.id}")
                raise
            if task.kind == "criteria":
                criteria[task.point] = result
            yield task, result


class _Distributed:
    """Submit every task to a Dask cluster and yield them as they finish."""

    def __init__(self, client, description: str) -> None:
        self.client = client
        self.description = description

    def run(self, sweep: Sweep, pending: list[Task],
            stored_criteria: Callable[[int], Any]) -> Iterator[tuple[Task, Any]]:
        # dask loads only for a sweep on a cluster (its import takes seconds).
        from distributed import as_completed
        prefix = f"commsched-{sweep.digest[:12]}"
        futures: dict[Any, Task] = {}
        criteria: dict[int, Any] = {}
        for task in pending:
            if task.kind == "criteria":
                function, args = _criteria_call(sweep, task)
                # Criteria first: chunks of points with adaptive policies wait for them.
                future = self.client.submit(function, *args, key=f"{prefix}-{task.id}",
                                            priority=1)
                criteria[task.point] = future
            else:
                known = criteria.get(task.point)
                function, args = _runs_call(sweep, task, known if known is not None
                                            else stored_criteria(task.point))
                future = self.client.submit(function, *args, key=f"{prefix}-{task.id}")
            futures[future] = task
        try:
            for future in as_completed(list(futures)):
                task = futures.pop(future)
                try:
                    result = future.result()
                except Exception as exc:
                    exc.add_note(f"in sweep task {task.id}")
                    raise
                yield task, result
        finally:
            if futures:  # interrupted or failed: stop what is still queued
                self.client.cancel(list(futures))


def _check_workers(client, address: str, log: Callable[[str], None]) -> int:
    """Wait for workers and check that each has commsched (and the same numpy)."""
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
    except TimeoutError:
        raise ConfigError(f"--scheduler {address}: no worker joined within "
                          f"{CONNECT_TIMEOUT_S} s; start workers with "
                          f"'dask worker {address}'") from None
    mine = {name: importlib.metadata.version(name) for name in ("commsched", "numpy")}
    for name, version in mine.items():
        theirs = client.run(importlib.metadata.version, name, on_error="return")
        missing = [w for w, v in theirs.items() if not isinstance(v, str)]
        if missing:
            raise ConfigError(f"--scheduler {address}: {name} is not installed on the "
                              f"workers {', '.join(sorted(missing))}; install commsched on "
                              "every node")
        other = sorted({v for v in theirs.values() if v != version})
        if other:
            log(f"warning: workers have {name} {', '.join(other)}, this process {version}; "
                "results may differ from a local run")
    return len(client.scheduler_info().get("workers", {}))


@contextmanager
def _executor(sweep: Sweep, pending: list[Task], workers: int | None, scheduler: str | None,
              log: Callable[[str], None], size: SweepSize | None = None):
    if scheduler is not None:
        # dask loads only for a sweep on a cluster (its import takes seconds).
        from distributed import Client
        try:
            client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"--scheduler {scheduler}: cannot connect to a Dask scheduler "
                              f"({exc}); start one with 'dask scheduler'") from None
        try:
            count = _check_workers(client, scheduler, log)
            yield _Distributed(client, f"on the Dask cluster at {scheduler} "
                                      f"({count} workers)")
        finally:
            client.close()
        return
    cores = os.cpu_count() or 1
    if workers is None:
        seconds = sum(_task_cost(sweep, t) for t in pending) / ENGINE_RATE
        workers = 1 if seconds < IN_PROCESS_SECONDS or cores < 2 else min(cores, len(pending))
        if workers > 1 and size is not None:
            # As many worker processes as the largest task fits into memory side by side.
            room = available_memory()
            if room is not None:
                fits = int(USABLE_FRACTION * room // max(size.largest.memory, 1))
                workers = max(1, min(workers, fits))
    if workers == 1:
        yield _InProcess()
        return
    # dask loads only for a sweep on a cluster (its import takes seconds).
    from distributed import Client, LocalCluster
    # One thread per worker process: the step loop holds the GIL between numpy calls, so
    # processes scale with cores and threads would not; and the compiled engine's own
    # threads (numba prange) would only oversubscribe the cores the processes use. No
    # dashboard; the scheduler's HTTP server still starts, on a free loopback port rather
    # than 8787 (which may be taken, and would only earn a warning).
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address=None,
                           env={"NUMBA_NUM_THREADS": "1"},
                           preload=["commsched.sweeps._worker"],  # Ctrl-C is the client's
                           scheduler_kwargs={"dashboard": False,
                                             "dashboard_address": "127.0.0.1:0"},
                           silence_logs=logging.ERROR)
    try:
        with Client(cluster) as client:
            yield _Distributed(client, f"on a LocalCluster of {workers} worker processes")
    finally:
        cluster.close()


def run_sweep(sweep: Sweep, out: str | Path, *, workers: int | None = None,
              scheduler: str | None = None, force: bool = False, progress: bool = True,
              plot: bool = True, on_part: Callable[[Task, Path], None] | None = None,
              log: Callable[[str], None] | None = None) -> SweepOutcome:
    """Run (or resume) a sweep into ``out`` and write its summary and phase diagram.

    Parameters
    ----------
    sweep : Sweep
        From :func:`commsched.sweeps.load_sweep`.
    out : path
        Output folder. Finished tasks found there are skipped; a folder of a different
        sweep is refused unless ``force``.
    workers : int, optional
        1: in-process; more: an embedded ``LocalCluster`` with that many worker processes.
        Default: in-process when the sweep is estimated to take under 10 s serially, else
        one worker process per core.
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://host:8786``); excludes ``workers``.
    force : bool
        Discard the results of a different sweep in ``out``.
    progress : bool
        Show progress on stderr: on a terminal a bar (tqdm) with done/total and the
        time left, elsewhere a line per 10% of the tasks left.
    plot : bool
        Write ``phase_diagram.png`` and ``.pdf``.
    on_part : callable, optional
        ``on_part(task, path)`` after each part is written.
    log : callable, optional
        Receives one-line messages (executor chosen, warnings); default: silent.

    Returns
    -------
    SweepOutcome

    Raises
    ------
    ConfigError
        ``out`` holds a different sweep, or a bad ``workers``/``scheduler``.
    KeyboardInterrupt
        Re-raised after the finished parts are safely written; run again to resume.
    """
    log = log or (lambda message: None)
    started = time.perf_counter()
    if scheduler is not None and workers is not None:
        raise ConfigError("--workers: expected either --workers (embedded LocalCluster) or "
                          "--scheduler (existing cluster), got both")
    if workers is not None:
        workers = check_int("--workers", workers, minimum=1)
    # Every grid point's size first: a task that cannot fit in memory is refused before
    # any folder is created or Dask started.
    size = check_sweep_size(sweep)
    store = SweepStore(out)
    # Refuse a different sweep before starting anything, and write nothing until the
    # executor is up (a bad --scheduler must not leave a folder behind).
    finished = store.check(sweep, force=force)
    tasks = sweep.tasks()
    pending = [t for t in tasks if t.id not in finished]
    description = "nothing to run"
    needs_criteria: dict[int, bool] = {}

    def stored_criteria(point: int) -> Any:
        if point not in needs_criteria:
            needs_criteria[point] = _needs_criteria(sweep.points[point])
        return (store.read_criteria_part(Task("criteria", point))
                if needs_criteria[point] else None)

    try:
        if pending:
            with _executor(sweep, pending, workers, scheduler, log, size) as executor:
                description = executor.description
                finished = store.open(sweep, force=force)
                pending = [t for t in tasks if t.id not in finished]
                log(f"sweep: {len(sweep.points)} grid points, {len(tasks)} tasks "
                    f"({len(finished)} finished before), running {description}")
                # On a terminal a bar; in a pipe or a log, a line per 10% of the tasks
                # left (no carriage returns), as a run reports its stages.
                interactive = progress and sys.stderr.isatty()
                bar = tqdm(total=len(tasks), initial=len(finished), unit="task",
                           desc="sweep", disable=not interactive, file=sys.stderr,
                           smoothing=0.1)
                lines = ExitStack()
                advance = lines.enter_context(
                    Reporter(bar=False, delay=0.0, enabled=progress and not interactive)
                    .stage("sweep", len(pending), "task"))
                try:
                    with closing(executor.run(sweep, pending, stored_criteria)) as results:
                        for task, columns in results:
                            path = store.write(task, columns, sweep.digest)
                            bar.update()
                            advance(1)
                            if on_part is not None:
                                on_part(task, path)
                except KeyboardInterrupt:
                    bar.close()  # end the bar's line before the message
                    lines.close()
                    done = len(store.finished(sweep))
                    log(f"interrupted: {done} of {len(tasks)} tasks are saved in {out}; "
                        "run the same command again to finish the rest")
                    raise
                finally:
                    bar.close()
                    lines.close()
        else:
            store.open(sweep, force=force)  # lock, and record the current plot settings
        summary = summarise(sweep, store.read(sweep, "runs"), store.read(sweep, "criteria"))
        figure = None
        if plot:
            figure = phase_diagram(sweep, summary)
        files = store.write_outputs(summary, figure)
        if figure is not None:
            pyplot().close(figure)
    finally:
        store.close()
    return SweepOutcome(Path(out), len(tasks), len(finished), len(pending), description,
                        time.perf_counter() - started, summary, files)
