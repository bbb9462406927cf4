"""Benchmark suite of commsched's engines.

Run from the repository root::

    python -m benchmarks            # the full table (10 to 20 minutes on 2 shared cores)
    python -m benchmarks --quick    # small sizes, a smoke test for CI (asserts nothing)
    python benchmarks/run.py --json results.json

Prints one table of system-steps per second (one system advanced one step under one
policy), the median of ``--repeats`` runs of :func:`commsched.simulate` (policy set-up
included), for the workloads of :mod:`benchmarks.workloads` under the compiled and the
numpy engine. Each workload also gets its two references, measured in the same run: a
plain Python loop (on a reduced size, reported as a rate; for the schedulers the reference
loop implements: round-robin and predictive triggering) and the rate of drawing its
standard normals alone (the hardware floor); every row shows its ratio to both. A row with
a twin (the same workload without its channel or its detectors, or round-robin on the same
fleet) is timed in alternation with it, and a second table gives their ratio. Then the peak
memory of workload (c) at two horizons, and the command line end to end: ``commsched --help``,
``commsched run paper-synthetic``, and the large-fleet scenarios
``benchmarks/fleet-1e5.toml`` and ``fleet-1e6.toml`` against in-process ``simulate``
(:mod:`benchmarks.fleet`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if not __package__:                       # run as a script: make the package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.fleet import fleet_acceptance, fleet_rows, format_fleet  # noqa: E402
from benchmarks.reference import normals_per_second, plain_loop_rate  # noqa: E402
from benchmarks.workloads import Workload, large_fleet, suite  # noqa: E402

#: Targets (system-steps per second on the 2-core development machine).
TARGETS = {"round-robin": 5e7, "predictive": 3e7, "optimised-periodic": 3e7, "max-age": 3e7,
           "whittle": 3e7, "aloha": 3e7, "random-priority": 3e7}
#: A lossy channel's rate must stay at least this fraction of the same lossless workload's.
LOSSY_FRACTION = 0.8
#: Predictive triggering's rate must stay at least this fraction of round-robin's on the
#: same large fleet.
PREDICTIVE_FRACTION = 0.75
#: The detectors may add at most this fraction to the time of the same workload without them.
DETECTION_OVERHEAD = 0.3
#: Measuring sensors keep at least this fraction of the full-state rate.
SENSING_FRACTION = 0.9
PLAIN_LOOP_FACTOR = 200
CLI_SECONDS = 5.0
HELP_SECONDS = 1.0


def _machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__}
    from commsched._fast import driver
    if driver.available():
        import numba
        info.update(numba=numba.__version__, threads=numba.get_num_threads(),
                    omp_wait_policy=os.environ.get("OMP_WAIT_POLICY"))
    else:
        info["numba"] = f"unavailable ({driver.import_error()!r})"
    return info


def _time(workload: Workload, backend: str, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        workload.simulate(backend)
        times.append(time.perf_counter() - start)
    return times


def _time_paired(workload: Workload, backend: str, repeats: int) -> tuple[list[float],
                                                                          list[float]]:
    """Times of ``workload`` and of its twin (the same workload without its channel or its
    detectors, or round-robin on the same fleet), alternated (the twin first every other
    time), so that the machine's drift cancels in their ratio."""
    twin = workload.twin
    times, twin_times = [], []
    for repeat in range(repeats):
        pairs = [(workload, times), (twin, twin_times)]
        for target, out in (pairs if repeat % 2 == 0 else pairs[::-1]):
            start = time.perf_counter()
            target.simulate(backend)
            out.append(time.perf_counter() - start)
    return times, twin_times


def _plain_loop_applies(workload: Workload) -> bool:
    """Whether the reference loop implements the workload's schedulers (round-robin in
    blocks, predictive triggering)."""
    from commsched import Adaptive, Predictive, RoundRobin
    return all(type(p) in (Predictive, Adaptive) or (type(p) is RoundRobin
                                                     and p.order == "blocks")
               for p in workload.policies)


def _warm_up(engines: list[str], quick: bool = False) -> float:
    """Compile the kernels (first use) or load them from numba's cache; return seconds.
    With ``quick`` none: a smoke test's timings include compilation (a warm-up would
    compile a configuration that no row of it uses)."""
    start = time.perf_counter()
    for backend in engines if not quick else ():
        large_fleet(40, 3, "predictive", shared=True, label="warm-up").simulate(backend)
        large_fleet(8192, 3, "predictive", shared=False, label="warm-up").simulate(backend)
        # The detectors' kernels and their calibrations (computed once per process).
        for rate in (None, 1e-5):
            large_fleet(40, 3, "predictive", shared=True, label="warm-up", detect=True,
                        false_alarm_rate=rate).simulate(backend)
    return time.perf_counter() - start


def _plain_size(workload: Workload, quick: bool) -> dict:
    if workload.plant.systems <= 100:              # (a): the whole fleet, fewer runs
        return {"systems": workload.plant.systems, "runs": 1 if quick else 2,
                "steps": 30 if quick else workload.steps}
    return {"systems": 200 if quick else 2000, "runs": 1, "steps": 5 if quick else 20}


#: The policies whose rows a smoke test (``--quick``) times on the compiled engine.
_QUICK_COMPILED = {"round-robin", "predictive"}


def _compiled_in_quick(workload: Workload) -> bool:
    """Whether ``--quick`` times the workload on the compiled engine: the paper's row, and
    the rows of the paper's two schedulers without a channel or detectors (plain, and
    paired with round-robin). Those need three kernel configurations; each of the others
    needs its own, whose compilation would take most of a smoke test's time (the engines'
    agreement tests compile them). They run on the numpy engine only."""
    if workload.plant.systems <= 100:
        return True
    return (workload.channel is None and workload.notes.get("twin") is None
            and {p.name for p in workload.policies} <= _QUICK_COMPILED)


def benchmark_rows(quick: bool, repeats: int, engines: list[str], normals: float,
                   log=print) -> list[dict]:
    """Time every workload under every engine, with its two reference rates (with
    ``quick``, the compiled engine only where :func:`_compiled_in_quick`)."""
    rows = []
    for workload in suite(quick):
        n, P = workload.plant.state_dim, len(workload.policies)
        floor = normals * P / n
        size = _plain_size(workload, quick)
        plain = plain_loop_rate(workload, **size) if _plain_loop_applies(workload) else None
        label = f"{workload.label}, R={workload.runs}, T={workload.steps}"
        policies = [p.name for p in workload.policies]
        entry = {"workload": label, "policies": policies, "system_steps":
                 workload.system_steps, "plain_loop": plain, "plain_loop_size": size,
                 "normals_floor": floor, "engines": {}}
        if workload.channel is not None:
            entry["channel"] = repr(workload.channel)
        if workload.twin is not None:
            entry["twin"] = f"{workload.twin.label}, R={workload.runs}, T={workload.steps}"
            entry["twin_policies"] = [p.name for p in workload.twin.policies]
            if workload.notes.get("twin"):
                entry["twin_kind"] = workload.notes["twin"]
        for backend in engines:
            if quick and backend == "compiled" and not _compiled_in_quick(workload):
                continue
            reps = repeats if backend != "numpy" else max(1, min(repeats, 3))
            engine = "numba" if backend == "compiled" else backend
            if workload.twin is None or (backend == "numpy" and workload.channel is None
                                         and workload.notes.get("twin") != "detection"):
                times = _time(workload, engine, reps)
            else:
                # A cost relative to the twin is a ratio: the two are timed in alternation.
                times, twin = _time_paired(workload, engine, reps)
                entry.setdefault("paired", {})[backend] = twin
            rate = workload.system_steps / float(np.median(times))
            entry["engines"][backend] = {"rate": rate, "seconds": times}
            log(f"  {label}: {backend} {rate:.3g} system-steps/s "
                f"(median of {reps}: {np.median(times):.3f} s)")
        rows.append(entry)
    return rows


def paired_ratio(row: dict, backend: str = "compiled") -> float:
    """A row's rate over its twin's (the same workload without the channel or the
    detectors, or round-robin on the same fleet), from the median times of the two,
    measured in alternation."""
    rate = row["system_steps"] / float(np.median(row["engines"][backend]["seconds"]))
    twin = row["system_steps"] / float(np.median(row["paired"][backend]))
    return rate / twin


def _twin_name(row: dict) -> str:
    if row.get("twin_kind") == "detection":
        return "the rate without the detectors"
    if row.get("twin_kind") == "sensing":
        return "the rate with full-state sensors"
    return ("the rate without the channel" if row.get("channel")
            else f"{row['twin_policies'][0]}'s rate")


def format_table(rows: list[dict]) -> str:
    """The rows as a Markdown table: each engine and both references per workload."""
    lines = ["| workload | engine | system-steps/s | x plain loop | x floor |",
             "|---|---|---:|---:|---:|"]
    names = {"compiled": "compiled (numba)", "numpy": "numpy"}
    for row in rows:
        plain, floor = row["plain_loop"], row["normals_floor"]
        cells = [(names[b], e["rate"]) for b, e in row["engines"].items()]
        size = row["plain_loop_size"]
        if plain is not None:
            cells.append((f"plain Python loop (N={size['systems']}, R={size['runs']}, "
                          f"T={size['steps']})", plain))
        cells.append(("normals only (floor)", floor))
        for engine, rate in cells:
            times_plain = "n/a" if plain is None else f"{rate / plain:.3g}"
            lines.append(f"| {row['workload']} | {engine} | {rate:.3g} | {times_plain} "
                         f"| {rate / floor:.2f} |")
    notes = [f"{row['workload'].split(',')[0]}: policies {', '.join(row['policies'])}"
             for row in rows if len(row["policies"]) > 1]
    return "\n".join(lines + [""] + notes)


def format_ratios(rows: list[dict]) -> str:
    """The rows with a twin: their rate as a fraction of the twin's, timed in alternation,
    and both as fractions of the normals floor."""
    lines = ["| workload | engine | compared with | ratio | x floor | twin x floor |",
             "|---|---|---|---:|---:|---:|"]
    names = {"compiled": "compiled (numba)", "numpy": "numpy"}
    for row in rows:
        if "paired" not in row:
            continue
        for backend in row["paired"]:
            ratio = paired_ratio(row, backend)
            rate = row["engines"][backend]["rate"]
            floor = row["normals_floor"]
            lines.append(f"| {row['workload']} | {names[backend]} | {_twin_name(row)} | "
                         f"{ratio:.2f} | {rate / floor:.2f} | {rate / ratio / floor:.2f} |")
    return "\n".join(lines)


def memory_rows(quick: bool, log=print) -> list[dict]:
    """Workload (c)'s peak memory at its horizon and at ten times it, in fresh processes."""
    script = Path(__file__).resolve().parent / "memory.py"
    systems, steps = (20_000, 10) if quick else (1_000_000, 100)
    rows = []
    for policy in ("round-robin", "predictive"):
        for horizon in (steps, 10 * steps):
            out = subprocess.run([sys.executable, str(script), "--systems", str(systems),
                                  "--steps", str(horizon), "--policy", policy],
                                 capture_output=True, text=True, check=True)
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            log(f"  memory N={systems} T={horizon} {policy}: engine peak "
                f"{r['engine_peak_bytes'] / 2**20:.1f} MiB in {r['seconds']:.2f} s")
    return rows


def format_memory(rows: list[dict]) -> str:
    """The memory rows as a Markdown table."""
    lines = ["| N | T | policy | engine peak (tracemalloc) | process peak RSS | plant arrays |",
             "|---:|---:|---|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['systems']:.0e} | {r['steps']} | {r['policy']} | "
                     f"{r['engine_peak_bytes'] / 2**20:.1f} MiB | "
                     f"{r['process_peak_rss_bytes'] / 2**20:.0f} MiB | "
                     f"{r['plant_bytes'] / 2**20:.0f} MiB |")
    return "\n".join(lines)


def _commsched_command() -> list[str] | None:
    script = Path(sys.executable).with_name("commsched")
    if script.exists():
        return [str(script)]
    found = shutil.which("commsched")
    return [found] if found else None


def cli_timings(quick: bool, log=print) -> dict | None:
    """Wall times of ``commsched --help`` and ``commsched run paper-synthetic``."""
    command = _commsched_command()
    if command is None:
        log("  commsched command not found: CLI timings skipped")
        return None
    runs = 20 if quick else 1000
    result: dict = {"runs": runs}

    def wall(arguments: list[str]) -> float:
        start = time.perf_counter()
        subprocess.run(command + arguments, capture_output=True, text=True, check=True)
        return time.perf_counter() - start

    result["help"] = [wall(["--help"]) for _ in range(3)]
    with tempfile.TemporaryDirectory() as folder:
        result["run"] = [wall(["run", "paper-synthetic", "--runs", str(runs), "--out",
                               folder]) for _ in range(1 if quick else 3)]
    log(f"  commsched --help: {np.median(result['help']):.2f} s; commsched run "
        f"paper-synthetic --runs {runs}: {np.median(result['run']):.2f} s (median)")
    return result


def acceptance(rows: list[dict], cli: dict | None) -> list[str]:
    """The targets, checked against this run's numbers (informational)."""
    lines = []
    for row in rows:
        compiled = row["engines"].get("compiled")
        if compiled is None:
            continue
        rate = compiled["rate"]
        if row["workload"].startswith("(a)"):
            factor = rate / row["plain_loop"]
            lines.append(f"{'meets' if factor >= PLAIN_LOOP_FACTOR else 'BELOW'}: (a) "
                         f"{factor:.0f}x the plain loop (target {PLAIN_LOOP_FACTOR}x)")
        else:
            if row.get("twin_kind") != "detection":    # its target: what detection adds
                target = TARGETS[row["policies"][0]]
                lines.append(f"{'meets' if rate >= target else 'BELOW'}: {row['workload']}: "
                             f"{rate:.3g} (target {target:.0e})")
            if "paired" not in row or "compiled" not in row["paired"]:
                continue
            ratio = paired_ratio(row)
            if row.get("twin_kind") == "detection":
                added = 1 / ratio - 1
                lines.append(f"{'meets' if added <= DETECTION_OVERHEAD else 'ABOVE'}: "
                             f"{row['workload']}: the detectors add {100 * added:.0f}% to the "
                             f"time, timed in alternation (target at most "
                             f"{100 * DETECTION_OVERHEAD:.0f}%)")
            elif row.get("twin_kind") == "sensing":
                lines.append(f"{'meets' if ratio >= SENSING_FRACTION else 'BELOW'}: "
                             f"{row['workload']}: {ratio:.2f} of the full-state rate, timed "
                             f"in alternation (target {SENSING_FRACTION})")
            elif row.get("channel"):
                lines.append(f"{'meets' if ratio >= LOSSY_FRACTION else 'BELOW'}: "
                             f"{row['workload']}: {ratio:.2f} of the lossless rate, timed "
                             f"in alternation (target {LOSSY_FRACTION})")
            elif row["policies"][0] == "predictive":
                lines.append(f"{'meets' if ratio >= PREDICTIVE_FRACTION else 'BELOW'}: "
                             f"{row['workload']}: {ratio:.2f} of round-robin's rate, timed "
                             f"in alternation (target {PREDICTIVE_FRACTION})")
    if cli is not None and cli["runs"] == 1000:
        run, help_ = float(np.median(cli["run"])), float(np.median(cli["help"]))
        lines.append(f"{'meets' if run < CLI_SECONDS else 'BELOW'}: commsched run "
                     f"paper-synthetic --runs 1000 in {run:.2f} s (target < {CLI_SECONDS} s)")
        lines.append(f"{'meets' if help_ < HELP_SECONDS else 'BELOW'}: commsched --help in "
                     f"{help_:.2f} s (target < {HELP_SECONDS} s)")
    return lines


def main(argv: list[str] | None = None) -> int:
    """Run the suite and print its tables; returns 0 (it asserts nothing about time)."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="small sizes and one repeat, the compiled engine on the "
                             "paper's two schedulers only: a smoke test for CI")
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed runs per row, the median is reported [5; 1 with --quick]")
    parser.add_argument("--engines", default="compiled,numpy",
                        help="comma-separated: compiled, numpy [compiled,numpy]")
    parser.add_argument("--no-memory", action="store_true", help="skip the memory table")
    parser.add_argument("--no-cli", action="store_true", help="skip the CLI timings")
    parser.add_argument("--no-fleet", action="store_true",
                        help="skip the large fleets end to end (benchmarks/fleet-1e*.toml)")
    parser.add_argument("--only-fleet", action="store_true",
                        help="only the large fleets end to end")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    parser.add_argument("--against", metavar="REV", default=None,
                        help="time the kernel workloads of this version and of git revision "
                             "REV in alternation and print the ratios, the thread scaling "
                             "and paper-synthetic's cold compilation (benchmarks/against.py)")
    parser.add_argument("--rounds", type=int, default=3,
                        help="with --against: rounds of alternated processes [3]")
    parser.add_argument("--rows", default=None,
                        help="with --against: comma-separated kernel rows [shared-rr,"
                             "shared-pred,own-rr,own-pred,paper; also: sensing-rr,"
                             "sensing-pred]")
    parser.add_argument("--no-scaling", action="store_true",
                        help="with --against: skip the thread scaling")
    parser.add_argument("--no-cold", action="store_true",
                        help="with --against: skip paper-synthetic end to end")
    args = parser.parse_args(argv)
    if args.against is not None:
        from benchmarks import against
        return against.main(args.against, args.rows, args.rounds, args.repeats or 3,
                            not args.no_scaling, not args.no_cold, args.json)
    repeats = args.repeats or (1 if args.quick else 5)
    engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    from commsched._fast import driver
    if "compiled" in engines and not driver.available():
        print(f"numba unavailable ({driver.import_error()!r}): compiled engine skipped")
        engines.remove("compiled")

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    warm = _warm_up(["numba" if e == "compiled" else e for e in engines], args.quick)
    machine = _machine()
    if args.only_fleet:
        fleet = fleet_rows(args.quick, args.repeats, log=log)
        print(f"# commsched end to end at large fleets{' (quick)' if args.quick else ''}")
        print(", ".join(f"{k}: {v}" for k, v in machine.items()) + "\n")
        print(format_fleet(fleet))
        print("\nTargets:")
        for line in fleet_acceptance(fleet):
            print(f"- {line}")
        if args.json is not None:
            args.json.write_text(json.dumps({"machine": machine, "fleet": fleet}, indent=2)
                                 + "\n")
        return 0
    normals, how = normals_per_second(count=1 << 22 if args.quick else 1 << 25)
    log(f"warm-up (compile or load the kernels): {warm:.1f} s; normals: {normals:.3g}/s "
        f"({how})")
    rows = benchmark_rows(args.quick, repeats, engines, normals, log=log)
    memory = [] if args.no_memory else memory_rows(args.quick, log=log)
    cli = None if args.no_cli else cli_timings(args.quick, log=log)
    fleet = [] if args.no_cli or args.no_fleet else fleet_rows(args.quick, log=log)

    print(f"# commsched benchmarks{' (quick)' if args.quick else ''}")
    print(", ".join(f"{k}: {v}" for k, v in machine.items()))
    print(f"system-steps/s: median of {repeats} runs of simulate() (policy set-up "
          f"included); floor: standard normals at {normals:.3g}/s ({how}), n per "
          "system-step, shared by the policies of a run\n")
    print(format_table(rows))
    print("\nRates relative to a twin timed in alternation (the same workload without its "
          "channel or its detectors, or round-robin on the same fleet), and to the normals "
          "floor\n")
    print(format_ratios(rows))
    if memory:
        print("\nPeak memory of workload (c), fresh process per row (statistics stream: "
              "the engine's peak does not grow with T)\n")
        print(format_memory(memory))
    if cli is not None:
        print(f"\ncommsched --help: {np.median(cli['help']):.2f} s; commsched run "
              f"paper-synthetic --runs {cli['runs']}: {np.median(cli['run']):.2f} s "
              f"(median of {len(cli['run'])}, figure and files included)")
    if fleet:
        print("\nLarge fleets end to end (benchmarks/fleet-1e5.toml, fleet-1e6.toml: shared "
              "4 x 4 A, variance 0.01, T = 300, one run, round-robin + predictive + "
              "adaptive-simulation; fresh process each, best of the repeats)\n")
        print(format_fleet(fleet))
    if not args.quick:
        print("\nTargets:")
        for line in acceptance(rows, cli) + fleet_acceptance(fleet):
            print(f"- {line}")
    if args.json is not None:
        args.json.write_text(json.dumps({"machine": machine, "normals_per_second": normals,
                                         "normals": how, "repeats": repeats, "rows": rows,
                                         "memory": memory, "cli": cli, "fleet": fleet},
                                        indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
