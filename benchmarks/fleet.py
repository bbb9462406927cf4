"""Large fleets end to end: ``commsched run --config`` against in-process ``simulate``.

The workloads are the scenario files ``benchmarks/fleet-1e5.toml`` and ``fleet-1e6.toml``:
one shared, stable 4 x 4 A, variance 0.01, T = 300, one run, round-robin, predictive and
the adaptive policy with the simulation criterion. Each measurement runs in a fresh
process, whose peak resident memory is read from the kernel (``os.wait4``):

* ``cli``: ``commsched run --config FILE --quiet`` (interpreter start-up, set-up, the
  criterion, the simulation, files and figure: what a user waits for);
* ``simulate``: :func:`commsched.simulate` of the same fleet and policies in a fresh
  process, the first call there (kernels loaded from numba's cache), timed alone;
* ``pair``: in one process, ``simulate`` with the adaptive policy and with a plain
  predictive policy in its place, in alternation: the criterion's share.

``python benchmarks/fleet.py --config benchmarks/fleet-1e6.toml --mode simulate`` prints
one JSON object (the child's side); :func:`fleet_rows` runs the children and pairs them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if not __package__:                       # run as a script: make the package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

HERE = Path(__file__).resolve().parent
CONFIGS = (HERE / "fleet-1e5.toml", HERE / "fleet-1e6.toml")
#: Targets: end to end over in-process simulate, by fleet size; adaptive over predictive.
CLI_RATIO = {100_000: 1.6, 1_000_000: 1.3}
ADAPTIVE_RATIO = 1.3
PEAK_BYTES = 500 * 10**6


def _scenario(path: Path):
    from commsched.experiments import load_scenario
    return load_scenario(path)


def _workload(path: Path, replace_adaptive: bool = False):
    """Plant, policies and simulate() options of a scenario file, as ``commsched run``
    builds them."""
    from commsched import Predictive
    from commsched.experiments.scenario import (
        build_plant,
        build_policies,
        engine_options,
        scenario_seed,
    )
    from commsched.policies.adaptive import Adaptive
    scenario = _scenario(path)
    settings = scenario.scenario
    policies = build_policies(scenario)
    if replace_adaptive:
        policies = [Predictive(p.predictive.slots, p.delta, name=f"predictive in place of "
                               f"{p.name}") if isinstance(p, Adaptive) else p
                    for p in policies]
    options = dict(runs=settings.runs, steps=settings.steps, seed=scenario_seed(scenario, 1),
                   **engine_options(scenario))
    return build_plant(scenario), policies, options


def _child(path: Path, mode: str, repeats: int) -> dict:
    import commsched
    if mode == "simulate":
        plant, policies, options = _workload(path)
        start = time.perf_counter()
        commsched.simulate(plant, policies, **options)
        return {"seconds": time.perf_counter() - start}
    # pair: warm the kernels first, then alternate the two policy sets
    plant, policies, options = _workload(path)
    _, plain, _ = _workload(path, replace_adaptive=True)
    small = commsched.LinearFleet(plant.A, covariance=0.01, systems=8192)
    commsched.simulate(small, [commsched.Predictive(800, 0.1)], runs=1, steps=3)
    adaptive, predictive = [], []
    for _ in range(repeats):
        for target, out in ((policies, adaptive), (plain, predictive)):
            start = time.perf_counter()
            commsched.simulate(plant, target, **options)
            out.append(time.perf_counter() - start)
    return {"adaptive": adaptive, "predictive": predictive}


def _run_child(arguments: list[str]) -> tuple[float, int, str]:
    """Wall seconds, peak RSS (bytes) and stdout of a fresh process."""
    with tempfile.TemporaryFile(mode="w+") as out:
        start = time.perf_counter()
        process = subprocess.Popen(arguments, stdout=out, stderr=subprocess.DEVNULL)
        _, status, usage = os.wait4(process.pid, 0)
        wall = time.perf_counter() - start
        process.returncode = os.waitstatus_to_exitcode(status)
        if process.returncode != 0:
            raise RuntimeError(f"{' '.join(arguments)} exited with {process.returncode}")
        out.seek(0)
        return wall, usage.ru_maxrss * 1024, out.read()


def _commsched() -> list[str]:
    script = Path(sys.executable).with_name("commsched")
    return [str(script)] if script.exists() else [sys.executable, "-m", "commsched.cli"]


def fleet_rows(quick: bool = False, repeats: int | None = None, log=print) -> list[dict]:
    """Measure every workload: CLI and in-process simulate in alternation, and the
    adaptive / predictive pair in alternation (``repeats`` times each; default 1, 3 with
    ``quick``)."""
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        configs = list(CONFIGS)
        if quick:   # the 1e5 workload at a fiftieth of its size
            text = CONFIGS[0].read_text()
            text = (text.replace("systems = 100000", "systems = 20000")
                    .replace("slots_periodic = 25000", "slots_periodic = 5000")
                    .replace("slots_predictive = 10000", "slots_predictive = 2000")
                    .replace("steps = 300", "steps = 60"))
            configs = [Path(folder) / "fleet-2e4.toml"]
            configs[0].write_text(text)
        for config in configs:
            scenario = _scenario(config)
            systems = scenario.scenario.systems
            row: dict = {"config": config.name, "systems": systems, "cli": [],
                         "cli_peak_rss_bytes": [], "simulate": [],
                         "simulate_peak_rss_bytes": []}
            count = repeats or (3 if quick else 1)
            for _ in range(count):
                wall, rss, out = _run_child([sys.executable, __file__, "--config",
                                             str(config), "--mode", "simulate"])
                row["simulate"].append(json.loads(out.strip().splitlines()[-1])["seconds"])
                row["simulate_peak_rss_bytes"].append(rss)
                wall, rss, _ = _run_child([*_commsched(), "run", "--config", str(config),
                                           "--out", str(Path(folder) / "out"), "--quiet"])
                row["cli"].append(wall)
                row["cli_peak_rss_bytes"].append(rss)
            _, _, out = _run_child([sys.executable, __file__, "--config", str(config),
                                    "--mode", "pair", "--repeats", str(count)])
            row.update(json.loads(out.strip().splitlines()[-1]))
            log(f"  {config.name}: commsched run {min(row['cli']):.1f} s "
                f"(peak {max(row['cli_peak_rss_bytes']) / 1e6:.0f} MB), in-process simulate "
                f"{min(row['simulate']):.1f} s; adaptive {min(row['adaptive']):.1f} s vs "
                f"predictive {min(row['predictive']):.1f} s in one process")
            rows.append(row)
    return rows


def format_fleet(rows: list[dict]) -> str:
    """The rows as a Markdown table (best of the repeats: the least disturbed run)."""
    lines = ["| workload | `commsched run --config` | in-process `simulate` | ratio | "
             "peak RSS of `run` | simulate: adaptive / predictive in its place |",
             "|---|---:|---:|---:|---:|---:|"]
    for row in rows:
        cli, simulate = min(row["cli"]), min(row["simulate"])
        adaptive, predictive = min(row["adaptive"]), min(row["predictive"])
        lines.append(f"| N = {row['systems']:.0e} ({row['config']}) | {cli:.1f} s | "
                     f"{simulate:.1f} s | {cli / simulate:.2f} | "
                     f"{max(row['cli_peak_rss_bytes']) / 1e6:.0f} MB | "
                     f"{adaptive:.1f} s / {predictive:.1f} s = {adaptive / predictive:.2f} |")
    return "\n".join(lines)


def fleet_acceptance(rows: list[dict]) -> list[str]:
    """The end-to-end targets, checked against the rows (informational)."""
    out = []
    for row in rows:
        target = CLI_RATIO.get(row["systems"])
        if target is None:
            continue
        ratio = min(row["cli"]) / min(row["simulate"])
        out.append(f"{'meets' if ratio <= target else 'BELOW'}: N = {row['systems']:.0e}: "
                   f"commsched run --config {ratio:.2f}x in-process simulate (target <= "
                   f"{target}x)")
        if row["systems"] == 1_000_000:
            peak = max(row["cli_peak_rss_bytes"])
            out.append(f"{'meets' if peak <= PEAK_BYTES else 'BELOW'}: N = 1e6: peak memory "
                       f"{peak / 1e6:.0f} MB (target <= {PEAK_BYTES / 1e6:.0f} MB)")
            ratio = min(row["adaptive"]) / min(row["predictive"])
            out.append(f"{'meets' if ratio <= ADAPTIVE_RATIO else 'BELOW'}: N = 1e6: "
                       f"simulate with adaptive-simulation {ratio:.2f}x with predictive in "
                       f"its place (target <= {ADAPTIVE_RATIO}x)")
    return out


def main(argv: list[str] | None = None) -> int:
    """The child's side: print one JSON object."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, required=True)
    parser.add_argument("--mode", choices=["simulate", "pair"], default="simulate")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args(argv)
    result = _child(args.config, args.mode, args.repeats)
    result["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
