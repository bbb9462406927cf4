"""This version against a git revision: ``python -m benchmarks --against REV``.

The revision's ``src`` is taken from git (``git archive``) into a temporary folder with its
own numba cache; each measurement is a fresh process of :mod:`benchmarks.kernel` with one
version's package first on ``PYTHONPATH``, and the two versions alternate (which goes first
swaps every round), so that the machine's drift cancels in their ratios. Per workload and
version the best call of all rounds counts; the ratio is this version's rate over the
revision's (above 1: this version is faster). Then:

- thread scaling: the first and the last row with ``NUMBA_NUM_THREADS=1`` and ``2``,
  alternated, for both versions (per round the best call of each; the median of the
  rounds' ratios, and each round's);
- ``commsched run paper-synthetic --runs 500`` with an empty kernel cache (a fresh
  numba cache folder and kernel folder), and warm ``--runs 1000`` (best of three), for
  both versions.

Timings are only worth something on a quiet machine: hold the machine's lock while it runs.
"""

from __future__ import annotations

import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

from .kernel import DEFAULT_ROWS, ROWS

ROOT = Path(__file__).resolve().parent.parent
#: Rows whose thread scaling is printed.
SCALING_ROWS = ("shared-rr", "paper")


def _this_source() -> Path:
    """The ``src`` folder of the package being benchmarked (this checkout's, or the
    installed one's site folder)."""
    import commsched
    return Path(commsched.__file__).resolve().parent.parent


def checkout(revision: str, folder: Path) -> tuple[Path, str]:
    """``src`` of ``revision`` (git archive) under ``folder``; returns it and the commit."""
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", revision],
                            capture_output=True, text=True, check=True).stdout.strip()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", commit,
                              "src"], capture_output=True, check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(folder, filter="data")
    return folder / "src", commit


class Version:
    """One side of the comparison: its package and its own kernel caches."""

    def __init__(self, name: str, source: Path, cache: Path | None) -> None:
        self.name, self.source, self.cache = name, source, cache

    def environment(self, **extra: str) -> dict[str, str]:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(self.source), str(ROOT)])}
        if self.cache is not None:
            env["NUMBA_CACHE_DIR"] = str(self.cache)
            env["COMMSCHED_CACHE_DIR"] = str(self.cache / "commsched")
        env.update(extra)
        return env

    def time_row(self, row: str, repeats: int, **extra: str) -> dict:
        out = subprocess.run([sys.executable, "-m", "benchmarks.kernel", row, "--repeats",
                              str(repeats)], capture_output=True, text=True, cwd=ROOT,
                             env=self.environment(**extra))
        if out.returncode != 0:
            raise RuntimeError(f"{self.name} {row}: {out.stderr[-2000:]}")
        return json.loads(out.stdout.strip().splitlines()[-1])

    def command(self, arguments: list[str], cold: bool) -> float:
        """Wall seconds of ``commsched ARGS``; ``cold``: with empty kernel caches."""
        with tempfile.TemporaryDirectory(prefix="commsched-cold-") as folder:
            extra = {}
            if cold:
                extra = {"NUMBA_CACHE_DIR": str(Path(folder) / "numba"),
                         "COMMSCHED_CACHE_DIR": str(Path(folder) / "commsched")}
            code = "import sys; from commsched.cli import main; sys.exit(main(sys.argv[1:]))"
            started = time.perf_counter()
            out = subprocess.run([sys.executable, "-c", code, *arguments, "--out",
                                  str(Path(folder) / "out")], capture_output=True, text=True,
                                 cwd=ROOT, env=self.environment(**extra))
            seconds = time.perf_counter() - started
        if out.returncode != 0:
            raise RuntimeError(f"{self.name} commsched {' '.join(arguments)}: "
                               f"{out.stderr[-2000:]}")
        return seconds


def _alternate(items: list, rounds: int, measure) -> list[list]:
    """``measure(item)`` for every item (a version, a thread count) and round, the order
    swapped every round; returns per item the list of rounds' values."""
    values: list[list] = [[] for _ in items]
    for round_ in range(rounds):
        order = list(range(len(items)))
        if round_ % 2:
            order.reverse()
        for index in order:
            values[index].append(measure(items[index]))
    return values


def compare(revision: str, rows: list[str], rounds: int, repeats: int, scaling: bool,
            cold: bool, log=print) -> dict:
    """Run the comparison; returns its numbers (see the module docstring)."""
    with tempfile.TemporaryDirectory(prefix="commsched-against-") as folder:
        source, commit = checkout(revision, Path(folder))
        versions = [Version("this", _this_source(), None),
                    Version(commit, source, Path(folder) / "cache")]
        result: dict = {"revision": commit, "rounds": rounds, "repeats": repeats,
                        "rows": {}, "scaling": {}, "cold": {}}
        for row in rows:
            runs = _alternate(versions, rounds, lambda v, row=row: v.time_row(row, repeats))
            entry = {}
            for version, measured in zip(versions, runs, strict=True):
                entry[version.name] = {
                    "system_steps": measured[0]["system_steps"],
                    "engine": measured[0]["engine"],
                    "best": [min(m["seconds"]) for m in measured],
                    "warm_up": [m["warm_up"] for m in measured]}
            result["rows"][row] = entry
            log(f"  {row}: {format_pair(entry, versions)}")
        if scaling:
            for row in SCALING_ROWS:
                entry = {}
                for version in versions:
                    threads = _alternate([1, 2], rounds, lambda t, v=version, row=row:
                                         v.time_row(row, repeats, NUMBA_NUM_THREADS=str(t)))
                    entry[version.name] = {str(t + 1): [min(m["seconds"]) for m in runs]
                                           for t, runs in enumerate(threads)}
                result["scaling"][row] = entry
                log(f"  {row} threads: " + "; ".join(
                    f"{name} {_speedup(value):.2f}x" for name, value in entry.items()))
        if cold:
            for label, arguments, is_cold, times in (
                    ("cold --runs 500", ["run", "paper-synthetic", "--runs", "500"], True, 1),
                    ("warm --runs 1000", ["run", "paper-synthetic", "--runs", "1000"], False,
                     3)):
                # Warm: the versions' own caches, filled by a first call.
                if not is_cold:
                    for version in versions:
                        version.command(arguments, cold=False)
                values = _alternate(versions, times,
                                    lambda v, a=arguments, c=is_cold: v.command(a, cold=c))
                result["cold"][label] = {v.name: value for v, value in
                                         zip(versions, values, strict=True)}
                log(f"  paper-synthetic {label}: " + "; ".join(
                    f"{v.name} {min(value):.1f} s" for v, value in
                    zip(versions, values, strict=True)))
    return result


def _round_speedups(value: dict) -> list[float]:
    """Each round's best call with 1 thread over its best call with 2 (the two alternate
    within a round, so the machine's drift cancels)."""
    return [one / two for one, two in zip(value["1"], value["2"], strict=True)]


def _speedup(value: dict) -> float:
    """The median of the rounds' speedups: on a machine whose cores differ in speed, a
    one-thread call is fast or slow with the core it lands on, and the best call of all
    rounds would pick the lucky one."""
    return statistics.median(_round_speedups(value))


def format_pair(entry: dict, versions) -> str:
    rates = {name: e["system_steps"] / min(e["best"]) for name, e in entry.items()}
    names = list(entry)
    return (f"{rates[names[0]]:.3g} against {rates[names[1]]:.3g} system-steps/s, "
            f"{rates[names[0]] / rates[names[1]]:.2f}x")


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table: the first column left-aligned, the others right-aligned."""
    rule = "|---|" + "---:|" * (len(header) - 1)
    return [f"| {' | '.join(header)} |", rule, *(f"| {' | '.join(row)} |" for row in rows)]


def format_report(result: dict) -> str:
    """The comparison as Markdown tables."""
    revision = result["revision"]
    lines = [f"This version against {revision}: each figure the best of {result['repeats']} "
             f"calls after a warm-up, in {result['rounds']} rounds of alternated processes; "
             "ratio: this version's rate over the revision's.", ""]
    rows = []
    for row, entry in result["rows"].items():
        this, other = entry["this"], entry[revision]
        rate = this["system_steps"] / min(this["best"])
        base = other["system_steps"] / min(other["best"])
        rounds = [b / a for a, b in zip(this["best"], other["best"], strict=True)]
        rows.append([ROWS[row], f"{rate:.3g}", f"{base:.3g}", f"{rate / base:.2f}",
                     ", ".join(f"{x:.2f}" for x in rounds)])
    lines += _table(["workload", "this", revision, "ratio", "per round"], rows)
    if result["scaling"]:
        lines += ["", "Thread scaling: the rate with 2 threads over the rate with 1 "
                  "(alternated processes; per round the best call of each, then the median "
                  "of the rounds).", ""]
        lines += _table(["workload", "this", "per round", revision, "per round"],
                        [[ROWS[row], f"{_speedup(entry['this']):.2f}",
                          ", ".join(f"{x:.2f}" for x in _round_speedups(entry["this"])),
                          f"{_speedup(entry[revision]):.2f}",
                          ", ".join(f"{x:.2f}" for x in _round_speedups(entry[revision]))]
                         for row, entry in result["scaling"].items()])
    if result["cold"]:
        lines += ["", "`commsched run paper-synthetic` end to end (seconds; cold: empty "
                  "kernel caches; warm: best of three).", ""]
        cold = []
        for label, entry in result["cold"].items():
            this, other = min(entry["this"]), min(entry[revision])
            cold.append([label, f"{this:.1f}", f"{other:.1f}", f"{this / other:.2f}"])
        lines += _table(["command", "this", revision, "ratio"], cold)
    return "\n".join(lines)


def main(revision: str, argv_rows: str | None, rounds: int, repeats: int, scaling: bool,
         cold: bool, json_path: Path | None) -> int:
    rows = list(DEFAULT_ROWS) if not argv_rows else [r.strip() for r in argv_rows.split(",")]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        print(f"--rows: unknown rows {unknown}; expected some of {sorted(ROWS)}",
              file=sys.stderr)
        return 2

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    result = compare(revision, rows, rounds, repeats, scaling, cold, log=log)
    print(format_report(result))
    if json_path is not None:
        json_path.write_text(json.dumps(result, indent=2) + "\n")
    return 0

