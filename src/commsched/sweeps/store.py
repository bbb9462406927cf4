"""The output folder of a sweep: manifest, one Parquet part per finished task, resume.

Layout::

    OUT/sweep.json                     manifest: resolved sweep, digest, grid, task list
    OUT/runs/p000012-c0003.parquet     one part per finished runs task
    OUT/criteria/p000012-criteria.parquet  one part per finished criteria task
    OUT/summary.csv, summary.parquet   per grid point and phase (written at the end)
    OUT/phase_diagram.png, .pdf

``runs/`` and ``criteria/`` are Parquet datasets (``pandas.read_parquet(OUT / "runs")``).
A part is written to a hidden temporary name and renamed into place, so a part that exists
is complete; the set of parts *is* the progress, and resuming runs the tasks without one.
Dataset readers skip hidden files, so a temporary left by a crash is never read (it is
deleted on the next start). A lock file keeps two sweeps from writing into one folder.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from ..errors import CommschedError, ConfigError
from ..version import __version__
from .spec import Sweep, Task

__all__ = ["SweepStore"]

MANIFEST = "sweep.json"
RUNS, CRITERIA = "runs", "criteria"
#: Files the sweep writes at the end; removed with ``force`` along with the parts.
OUTPUTS = ("summary.csv", "summary.parquet", "phase_diagram.png", "phase_diagram.pdf")
_LOCK = ".sweep.lock"


def _differences(old: Any, new: Any, path: str = "", limit: int = 5) -> list[str]:
    """Dotted paths where two resolved sweeps differ (at most ``limit``)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in [*old, *(k for k in new if k not in old)]:
            out += _differences(old.get(key), new.get(key), f"{path}.{key}".strip("."), limit)
            if len(out) >= limit:
                break
        return out[:limit]
    return [] if old == new else [path or "(everything)"]


def _write_atomic(path: Path, write) -> None:
    """Write through ``write(temporary_path)``, flush to disk, then rename into place."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(temporary)
        with open(temporary, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()


class SweepStore:
    """Read and write one sweep's output folder (see the module docstring).

    Parameters
    ----------
    directory : path
        The output folder; created by :meth:`open`.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self._lock: Any = None

    # -- opening ----------------------------------------------------------------------------
    def _holds(self, sweep: Sweep) -> bool:
        """Whether the folder's manifest is that of ``sweep``."""
        return (self.directory / MANIFEST).exists() and \
            self.manifest().get("digest") == sweep.digest

    def check(self, sweep: Sweep, *, force: bool = False) -> set[str]:
        """Refuse a folder of a different sweep, writing nothing; return the ids of the
        tasks that count as finished (none when ``force`` will discard what is there).

        Raises
        ------
        ConfigError
            The folder holds results of a different sweep (or parts without a manifest)
            and ``force`` is not set.
        """
        if self._holds(sweep):
            return self.finished(sweep)
        if not force:
            if (self.directory / MANIFEST).exists():
                changed = _differences(self.manifest().get("sweep", {}), sweep.resolved())
                raise ConfigError(
                    f"--out {self.directory}: holds the results of a different sweep "
                    f"(changed: {', '.join(changed)}); pass --force to discard them, or "
                    f"choose another output folder")
            if any(self._part_files(RUNS)) or any(self._part_files(CRITERIA)):
                raise ConfigError(f"--out {self.directory}: holds sweep parts but no "
                                  f"{MANIFEST}; pass --force to discard them")
        return set()

    def open(self, sweep: Sweep, *, force: bool = False) -> set[str]:
        """Take the folder for ``sweep`` (create it, lock it, write the manifest) and
        return the ids of the tasks already finished.

        A folder holding a different sweep is refused unless ``force``, which deletes
        that sweep's files (and only those); see :meth:`check`.

        Raises
        ------
        ConfigError
            As :meth:`check`.
        CommschedError
            Another process is writing a sweep into the folder.
        """
        self.check(sweep, force=force)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._acquire_lock()
        if force and not self._holds(sweep):
            self._discard()
        for sub in (RUNS, CRITERIA):
            (self.directory / sub).mkdir(exist_ok=True)
            for stale in (self.directory / sub).glob(".*.tmp"):
                stale.unlink()  # left by a crash mid-write; we hold the lock
        self._write_manifest(sweep)
        return self.finished(sweep)

    def finished(self, sweep: Sweep) -> set[str]:
        """Ids of the tasks of ``sweep`` whose part exists (and so is complete)."""
        expected = {task.id for task in sweep.tasks()}
        return {p.stem for sub in (RUNS, CRITERIA) for p in self._part_files(sub)} & expected

    def _acquire_lock(self) -> None:
        try:
            import fcntl  # POSIX only: elsewhere the store is not locked
        except ImportError:  # pragma: no cover - not POSIX: no protection, still correct
            return
        handle = open(self.directory / _LOCK, "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            raise CommschedError(f"{self.directory}: another sweep is writing into this "
                                 "folder; wait for it to finish or choose another") from None
        self._lock = handle  # released by close() or when the process ends

    def close(self) -> None:
        """Release the folder."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def _discard(self) -> None:
        for sub in (RUNS, CRITERIA):
            shutil.rmtree(self.directory / sub, ignore_errors=True)
        for name in (MANIFEST, *OUTPUTS):
            (self.directory / name).unlink(missing_ok=True)

    def _write_manifest(self, sweep: Sweep) -> None:
        manifest = {
            "format": sweep.resolved()["format"],
            "commsched_version": __version__,
            "digest": sweep.digest,
            "source": sweep.source,
            "sweep": sweep.resolved(),
            "plot": {"x": sweep.plot.x, "y": sweep.plot.y, "phase": sweep.plot.phase,
                     "scale": sweep.plot.scale},
            "grid": {"axes": [a.path for a in sweep.axes], "shape": list(sweep.shape),
                     "points": [{"point": i, "values": sweep.values(i),
                                 "runs": s.scenario.runs}
                                for i, s in enumerate(sweep.points)]},
            "tasks": [task.to_dict() for task in sweep.tasks()],
        }
        _write_atomic(self.directory / MANIFEST,
                      lambda p: p.write_text(json.dumps(manifest, indent=1) + "\n"))

    def manifest(self) -> dict[str, Any]:
        """The folder's ``sweep.json``."""
        try:
            return json.loads((self.directory / MANIFEST).read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{self.directory / MANIFEST}: cannot read the sweep manifest "
                              f"({exc})") from None

    # -- parts ------------------------------------------------------------------------------
    def _part_files(self, sub: str) -> Iterable[Path]:
        folder = self.directory / sub
        return (p for p in folder.glob("*.parquet") if not p.name.startswith(".")) \
            if folder.is_dir() else iter(())

    def part_path(self, task: Task) -> Path:
        """Where a task's part lives."""
        return self.directory / (CRITERIA if task.kind == "criteria" else RUNS) / \
            f"{task.id}.parquet"

    def write(self, task: Task, columns: dict[str, Any] | list[dict[str, Any]],
              digest: str) -> Path:
        """Write a finished task's part atomically; ``columns`` as from its compute
        function. The part's metadata names the task and the sweep digest."""
        table = (pa.Table.from_pylist(columns) if isinstance(columns, list)
                 else pa.table(columns))
        table = table.replace_schema_metadata({"commsched.sweep": digest,
                                               "commsched.task": task.id})
        path = self.part_path(task)
        _write_atomic(path, lambda p: pq.write_table(table, p))
        return path

    def read_criteria_part(self, task: Task) -> list[dict[str, Any]]:
        """The records of a finished criteria task (as :func:`compute_criteria` gave)."""
        return pq.read_table(self.part_path(task)).to_pylist()

    def read(self, sweep: Sweep, kind: str):
        """All parts of one kind (``"runs"`` or ``"criteria"``) as a DataFrame.

        Only the parts of ``sweep``'s task list are read, and every one must be there.

        Raises
        ------
        CommschedError
            A task has no part (the sweep is not finished).
        """
        paths = [self.part_path(t) for t in sweep.tasks() if t.kind == kind]
        missing = [p.name for p in paths if not p.exists()]
        if missing:
            raise CommschedError(f"{self.directory}: {len(missing)} {kind} parts missing "
                                 f"(e.g. {missing[0]}); run the sweep to finish it")
        dataset = ds.dataset([str(p) for p in paths], format="parquet")
        # Parts written by an older version may lack newer columns (the detection ones):
        # keep the columns every part has, rather than filling a column for some runs only.
        common = None
        for fragment in dataset.get_fragments():
            names = set(fragment.physical_schema.names)
            common = names if common is None else common & names
        columns = [name for name in dataset.schema.names if common is None or name in common]
        frame = dataset.to_table(columns=columns).to_pandas()
        keys = ["point", "run", "phase", "policy"] if kind == RUNS else ["point", "phase"]
        if frame.duplicated(keys).any():
            raise CommschedError(f"{self.directory}: duplicated rows in the {kind} parts")
        return frame.sort_values(keys, kind="stable", ignore_index=True)

    def write_outputs(self, summary, figure=None) -> list[Path]:
        """Write the summary table (CSV and Parquet) and the phase diagram (PNG and PDF)."""
        written = []
        for name, write in (("summary.csv", lambda p: summary.to_csv(p, index=False)),
                            ("summary.parquet", lambda p: summary.to_parquet(p, index=False))):
            _write_atomic(self.directory / name, write)
            written.append(self.directory / name)
        if figure is not None:
            for suffix in ("png", "pdf"):
                path = self.directory / f"phase_diagram.{suffix}"
                _write_atomic(path, lambda p, s=suffix: figure.savefig(p, format=s, dpi=150))
                written.append(path)
        return written
