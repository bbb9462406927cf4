"""The ``commsched`` command line: ``list``, ``run``, ``reproduce``, ``advise``, ``sweep``,
``detect-curve``, ``robustness``.

``main(argv) -> int`` runs in-process (tests call it directly). Exit codes: 0 success,
1 unexpected failure, 2 bad input (the message names the field). Heavy modules are
imported inside the commands so that ``commsched --help`` stays fast.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click

from .console import (
    format_advice,
    format_breadth,
    format_detection,
    format_gusts,
    format_summary,
    format_value,
    header_line,
)
from .errors import CommschedError, ConfigError

__all__ = ["cli", "format_breadth", "format_detection", "format_gusts", "format_summary",
           "main"]


def _load(name: str | None, config: str | None):
    # Loaded when the command runs, so that the command line starts fast.
    from .experiments import get_experiment, load_scenario
    if name is None and config is None:
        raise click.UsageError("give an experiment NAME (see 'commsched list') or "
                               "--config FILE")
    if name is not None and config is not None:
        raise click.UsageError("give an experiment NAME (see 'commsched list') or "
                               "--config FILE, not both")
    return load_scenario(config) if config else get_experiment(name)


def _estimate(scenario, per_system: bool, dry_run: bool, quiet: bool, **options):
    """The run's resource estimate: printed for ``dry_run`` (or a long run), refused when
    it cannot fit in memory (exit 2, before anything is allocated or written)."""
    # Loaded when the command runs, so that the command line starts fast.
    from . import resources
    estimate = resources.estimate(scenario, per_system=per_system or None, **options)
    if dry_run:
        click.echo("  " + estimate.describe())
        click.echo("\n".join(estimate.details()))
        try:
            resources.check(estimate, what="the run")
        except resources.ResourceError as exc:
            click.echo(f"  would be refused: {exc}")
        else:
            click.echo("  fits in the memory available")
        return estimate
    resources.check(estimate, what=f"the run of {scenario.name}")
    if not quiet and estimate.seconds >= LONG_RUN_SECONDS:
        click.echo("  " + estimate.describe())
    return estimate


def _run_and_save(scenario, out: Path, *, runs, seed, per_system, figure, quiet,
                  estimate=None, show_progress=True):
    # Loaded when the command runs, so that the command line starts fast.
    from . import progress, resources
    from .experiments import run
    from .experiments.runner import resolve
    scenario = resolve(scenario, runs, seed)
    settings = scenario.scenario
    if estimate is None:
        if not quiet:
            click.echo(header_line(scenario.name, settings.runs, settings.steps, settings.seed))
        estimate = _estimate(scenario, per_system, False, quiet)
    # Loaded when the command runs, so that the command line starts fast.
    from ._fast.driver import compile_seconds
    # Without progress (reproduce's workers) the notes still show: that kernels compiled.
    reporter = progress.Reporter(enabled=not quiet, stages=show_progress)
    compiled = compile_seconds()
    with progress.reporting(reporter), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # divergence is reported in the summary instead
        result = run(scenario, per_system=per_system or None)
        result.save(out, figure=figure)
    seconds = reporter.seconds.get("simulation")
    # A run that compiled the kernels measures their compilation, not the engine's rate.
    if seconds is not None and result.engine is not None and compile_seconds() == compiled:
        size = len(result.policies) * result.runs * result.steps * settings.systems
        resources.record_rate(resources.rate_key(scenario, result.engine), size, seconds)
    summary = result.summary()
    if not quiet:
        click.echo(format_summary(summary, header=False))
        click.echo(f"  wrote {out}/summary.json, timeseries.parquet, statistics.npz"
                   + (", figure.png, figure.pdf" if figure else ""))
    return summary


#: Runs estimated to take at least this long (seconds) print the estimate with the header.
LONG_RUN_SECONDS = 10.0


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="commsched")
def cli() -> None:
    """When to communicate: round-robin versus predictive triggering under bandwidth
    constraints (Baumann and Schön, IFAC 2023), and beyond."""


@cli.command("list")
@click.option("--json", "as_json", is_flag=True, help="Print as JSON.")
def list_command(as_json: bool) -> None:
    """List the named experiments."""
    # Loaded when the command runs, so that the command line starts fast.
    from .experiments import list_experiments
    specs = list_experiments()
    if as_json:
        click.echo(json.dumps([{"name": s.name, "description": s.description,
                                "paper": s.paper} for s in specs], indent=2))
        return
    width = max(len(s.name) for s in specs)
    for spec in specs:
        mark = "*" if spec.paper else " "
        click.echo(f"{mark} {spec.name:<{width}}  {spec.description}")
    click.echo("(* part of 'commsched reproduce')")


_run_options = [
    click.option("--runs", type=int, default=None, help="Monte-Carlo runs (override)."),
    click.option("--seed", type=int, default=None, help="Seed (override)."),
]


def _apply(options):
    def decorate(function):
        for option in reversed(options):
            function = option(function)
        return function
    return decorate


@cli.command("run")
@click.argument("name", required=False)
@click.option("--config", type=click.Path(dir_okay=False), default=None,
              help="TOML scenario file instead of a named experiment.")
@_apply(_run_options)
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Output folder [default: results/NAME; for --config FILE, the "
                   "scenario's name, else the file's name].")
@click.option("--per-system", is_flag=True,
              help="Add one row per system to the time series (columns system and "
                   "system_mean_squared_error).")
@click.option("--no-figure", is_flag=True, help="Skip figure.png and figure.pdf.")
@click.option("--quiet", is_flag=True, help="Print nothing but errors.")
@click.option("--dry-run", is_flag=True,
              help="Print the estimated memory and time, and exit without running.")
def run_command(name, config, runs, seed, out, per_system, no_figure, quiet,
                dry_run) -> None:
    """Run experiment NAME (or --config FILE) and write summary.json,
    timeseries.parquet, statistics.npz (the arrays commsched.load reads back), figure.png
    and figure.pdf. Progress goes to stderr (a bar on a terminal); a run that cannot fit
    in memory is refused before it starts."""
    scenario = _load(name, config)
    if runs is not None or seed is not None:
        # Loaded when the command runs, so that the command line starts fast.
        from .experiments.runner import resolve
        scenario = resolve(scenario, runs, seed)  # validate before anything is written
    settings = scenario.scenario
    if not quiet or dry_run:
        click.echo(header_line(scenario.name, settings.runs, settings.steps, settings.seed))
    estimate = _estimate(scenario, per_system, dry_run, quiet)
    if dry_run:
        return
    out_dir = Path(out) if out else Path("results") / scenario.name
    _run_and_save(scenario, out_dir, runs=None, seed=None, per_system=per_system,
                  figure=not no_figure, quiet=quiet, estimate=estimate)


@cli.command("reproduce")
@click.option("--out", type=click.Path(file_okay=False), default="results",
              show_default=True, help="Output folder; one subfolder per experiment.")
@_apply(_run_options)
@click.option("--only", multiple=True, help="Run only these experiments (repeatable).")
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Experiments run at once, each in a process of its own [default: one "
                   "per core, as many as fit in memory together]; 1 runs them one after "
                   "another in this process, with progress.")
@click.option("--dry-run", is_flag=True,
              help="Print each experiment's estimated memory and time, and exit.")
def reproduce_command(out, runs, seed, only, jobs, dry_run) -> None:
    """Run every paper experiment and write their outputs and a summary table
    (reproduction.md, reproduction.csv). The experiments run side by side, one per core
    (--jobs); each one's numbers are those of a run of its own."""
    # Loaded when the command runs, so that the command line starts fast.
    from .experiments import experiment_names, get_experiment
    from .experiments.runner import resolve
    names = list(only) or list(experiment_names(paper_only=True))
    scenarios = [resolve(get_experiment(name), runs, seed)  # unknown names fail first
                 for name in names]
    if dry_run:
        for scenario in scenarios:
            settings = scenario.scenario
            click.echo(header_line(scenario.name, settings.runs, settings.steps, settings.seed))
            _estimate(scenario, False, True, False)
        return
    # Loaded when the command runs, so that the command line starts fast.
    from . import resources
    estimates = [resources.estimate(scenario) for scenario in scenarios]
    for scenario, estimate in zip(scenarios, estimates, strict=True):
        # Refused before the first experiment runs.
        resources.check(estimate, what=f"the run of {scenario.name}")
    out_dir = Path(out)
    jobs = _reproduce_jobs(estimates) if jobs is None else min(jobs, len(scenarios))
    if jobs > 1:
        summaries = _reproduce_side_by_side(scenarios, estimates, out_dir, jobs)
    else:
        summaries = [_run_and_save(scenario, out_dir / scenario.name, runs=None, seed=None,
                                   per_system=False, figure=True, quiet=False)
                     for scenario in scenarios]
    rows = []
    for summary in summaries:
        for phase in summary["phases"]:
            for policy in summary["policies"]:
                entry = phase["mean_squared_error"][policy]
                low, high = entry["ci95"] if entry["ci95"] else (None, None)
                rows.append({"experiment": summary["experiment"],
                             "phase": f"{phase['start']}-{phase['stop'] - 1}",
                             "policy": policy, "mean_squared_error": entry["mean"],
                             "ci_low": low, "ci_high": high,
                             "transmissions_per_step": phase["transmissions_per_step"][policy],
                             "reproduces_paper": summary["reproduces_paper"]})
    _write_reproduction_table(out_dir, rows)
    click.echo(f"wrote {out_dir}/reproduction.md and reproduction.csv")


def _reproduce_jobs(estimates: Sequence[Any]) -> int:
    """Experiments to run at once by default: one per core this process may use, as many
    as fit in the memory available together (their estimated peaks)."""
    # Loaded when the command runs, so that the command line starts fast.
    from . import resources
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") \
        else (os.cpu_count() or 1)
    jobs = max(1, min(cores, len(estimates)))
    room = resources.available_memory()
    if room is not None:
        largest = sorted((e.memory for e in estimates), reverse=True)
        while jobs > 1 and sum(largest[:jobs]) > resources.USABLE_FRACTION * room:
            jobs -= 1
    return jobs


def _reproduce_one(scenario, out: str) -> tuple[dict[str, Any], str]:
    """One experiment of ``reproduce`` in a worker process: its summary, and what it
    printed (header, notes such as the kernels it compiled, summary, files; no
    progress)."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(printed):
        summary = _run_and_save(scenario, Path(out), runs=None, seed=None, per_system=False,
                                figure=True, quiet=False, show_progress=False)
    return summary, printed.getvalue()


def _startable(pending: Sequence[int], running: Sequence[str], keys: Sequence[str],
               free: int) -> list[int]:
    """Which of the ``pending`` experiments (indices into ``keys``) start now, in order: at
    most ``free``, none with the key of a ``running`` one or of another that starts."""
    busy, out = set(running), []
    for i in pending:
        if len(out) == free:
            break
        if keys[i] not in busy:
            busy.add(keys[i])
            out.append(i)
    return out


def _reproduce_side_by_side(scenarios: Sequence[Any], estimates: Sequence[Any],
                            out_dir: Path, jobs: int) -> list[dict[str, Any]]:
    """Run the experiments in ``jobs`` worker processes; returns their summaries in the
    order given, printing a line as each one starts and its output as it finishes.

    Experiments with the same engine and kind of plant (the same kernels to compile, the
    same rate) run one after another, the others side by side, so that two processes do
    not compile the same kernels at once."""
    # Loaded when the command runs: multiprocessing loads subprocess, which `import
    # commsched` leaves out.
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # Loaded when the command runs, so that the command line starts fast.
    from . import resources
    keys = [resources.rate_key(scenario, estimate.engine)
            for scenario, estimate in zip(scenarios, estimates, strict=True)]
    click.echo(f"running {len(scenarios)} experiments, {jobs} at a time, each in a process "
               f"of its own (--jobs 1: one after another, with progress)")
    summaries: list[Any] = [None] * len(scenarios)
    pending = list(range(len(scenarios)))
    running: dict[Any, int] = {}
    # Fresh processes (not forks of this one, whose threads a fork would not copy).
    with ProcessPoolExecutor(max_workers=jobs,
                             mp_context=multiprocessing.get_context("spawn")) as pool:
        while pending or running:
            for i in _startable(pending, [keys[j] for j in running.values()], keys,
                                jobs - len(running)):
                pending.remove(i)
                running[pool.submit(_reproduce_one, scenarios[i],
                                    str(out_dir / scenarios[i].name))] = i
                click.echo(f"{scenarios[i].name}: started")
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                summary, printed = future.result()
                summaries[running.pop(future)] = summary
                click.echo(printed, nl=False)
    return summaries


def _write_reproduction_table(out_dir: Path, rows: list[dict[str, Any]]) -> None:
    # Loaded when the command runs, so that the command line starts fast.
    import pandas as pd
    frame = pd.DataFrame(rows)
    frame.to_csv(out_dir / "reproduction.csv", index=False)
    lines = ["# commsched reproduce", "",
             "Mean squared error per phase (mean over steps, systems and runs) with 95% CI.",
             "", "| experiment | phase | policy | mean squared error | 95% CI | tx/step | "
             "reproduces paper |", "|---|---|---|---|---|---|---|"]

    def fmt(value):
        return "n/a" if value is None or value != value else f"{value:.4g}"

    for row in rows:
        lines.append(f"| {row['experiment']} | {row['phase']} | {row['policy']} | "
                     f"{fmt(row['mean_squared_error'])} | [{fmt(row['ci_low'])}, "
                     f"{fmt(row['ci_high'])}] | {fmt(row['transmissions_per_step'])} | "
                     f"{row['reproduces_paper']} |")
    (out_dir / "reproduction.md").write_text("\n".join(lines) + "\n")


@cli.command("advise")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option("--no-simulation", is_flag=True, help="Bounds only; skip simulated means.")
def advise_command(file, as_json, no_simulation) -> None:
    """Which scheme to deploy for the fleet in scenario FILE: bounds, exact periodic
    expectations, simulated means and the verdict of each criterion, per phase."""
    # Loaded when the command runs, so that the command line starts fast.
    from . import progress, resources
    from .channels import channel_timeline
    from .experiments import analyse_model, build_plant, load_scenario
    from .experiments.scenario import engine_options, scenario_seed
    scenario = load_scenario(file)
    estimate = resources.estimate(scenario, simulation=False, files=False,
                                  criterion=not no_simulation, report=True)
    resources.check(estimate, what=f"the advice for {scenario.name}")
    plant = build_plant(scenario)
    delta, network = scenario.scenario.delta, scenario.network
    options = engine_options(scenario)
    timeline = channel_timeline(options.get("channel"))
    orders = [p.options.get("order", "blocks") for p in scenario.policy
              if p.kind == "round-robin"]
    # The optimised periodic schedule of the scenario's first such policy (else defaults).
    periodic = next(({**({"slots": p.slots} if p.slots is not None else {}),
                      **{k: v for k, v in p.options.items() if k in ("cycle", "objective")}}
                     for p in scenario.policy if p.kind == "optimised-periodic"), {})
    starts = (0, *plant.change_steps)
    phases = []
    reporter = progress.Reporter()
    with progress.reporting(reporter), progress.task(
            "criterion", 0 if no_simulation else len(starts) * CRITERION_HORIZON):
        for j, start in enumerate(starts):
            seed = scenario_seed(scenario, 2).spawn(len(starts))[j]
            channel = [c for s, c in timeline if s <= start][-1]
            analysis = analyse_model(plant.parameters(start), delta,
                                     network.slots_periodic, network.slots_predictive,
                                     seed=seed, simulate_schemes=not no_simulation,
                                     channel=None if channel.kind == "ideal" else channel,
                                     reset=options.get("reset", "noise"),
                                     order=orders[0] if orders else "blocks",
                                     periodic=periodic)
            phases.append({"start": start, **analysis})
        family = _robust_family(scenario)
        if family is not None and not no_simulation:
            for j, start in enumerate(starts):
                phases[j]["robust"] = _robust_advice(scenario, plant.parameters(start),
                                                     family, seed=scenario_seed(scenario, 3)
                                                     .spawn(len(starts))[j])
                phases[j]["verdict"]["robust"] = phases[j]["robust"]["choice"]
    report = {"scenario": scenario.name, "delta": delta, **network.to_dict(),
              **{k: v for k, v in phases[0].items() if k != "start"}}
    if len(phases) > 1:
        report["phases"] = phases
    if as_json:
        # Loaded when the command runs, so that the command line starts fast.
        from .results import jsonable
        click.echo(json.dumps(jsonable(report), indent=2))
        return
    click.echo(format_advice(report, phases))


def _robust_family(scenario) -> dict[str, Any] | None:
    """The gusts ``advise`` judges robustness against: those of the scenario's first
    adaptive policy with the robust criterion, else of its first gust (up to every system);
    None when it has neither."""
    for spec in scenario.policy:
        if spec.kind == "adaptive" and spec.options.get("criterion") == "robust":
            return {"scale": float(spec.options.get("gust_scale", 10.0)),
                    "duration": int(spec.options.get("gust_duration", 20)),
                    "count_max": spec.options.get("count_max")}
    if scenario.gust:
        gust = scenario.gusts[0]
        return {"scale": gust.scale, "duration": gust.duration, "count_max": None}
    return None


def _robust_advice(scenario, parameters, family: dict[str, Any], seed) -> dict[str, Any]:
    """The robust criterion's worst cases and the breadth index at the family's scale, for
    one model (round-robin against predictive triggering)."""
    # Loaded when the command runs, so that the command line starts fast.
    from .criteria import criterion_runs, robust_criterion
    from .experiments.robustness import breadth_of
    from .policies import Predictive, RoundRobin
    delta, network = scenario.scenario.delta, scenario.network
    choice, details = robust_criterion(parameters, delta, network.slots_periodic,
                                       network.slots_predictive, scale=family["scale"],
                                       duration=family["duration"],
                                       count_max=family["count_max"], seed=seed)
    N = parameters.systems
    step = max(20, 4 * -(-N // network.slots_periodic))
    breadth = breadth_of(parameters, [RoundRobin(network.slots_periodic, delta),
                                      Predictive(network.slots_predictive, delta)],
                         [family["scale"]], slots_periodic=network.slots_periodic,
                         step=step, duration=family["duration"], runs=criterion_runs(N),
                         seed=seed, reset=scenario.scenario.reset)
    entry = breadth["scales"][0]
    return {"choice": choice, "worst_case": details["worst_case"],
            "family": details["family"], "runs": details["runs"],
            "m_star": entry["m_star"], "bracket": entry["bracket"],
            "breadth_exact_first": breadth["exact_first"]}


#: Horizon of the simulation criterion that ``advise`` runs (its default).
CRITERION_HORIZON = 200


@cli.command("sweep")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Output folder [default: results/FILE-STEM]. Re-running into it resumes.")
@click.option("--workers", type=int, default=None,
              help="Worker processes of an embedded Dask LocalCluster; 1 runs in-process "
                   "[default: in-process for small sweeps, else one per core].")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Run on an existing Dask cluster, e.g. tcp://10.0.0.5:8786.")
@click.option("--force", is_flag=True,
              help="Discard the results of a different sweep found in --out.")
@click.option("--quiet", is_flag=True, help="No progress bar; print only errors.")
@click.option("--dry-run", is_flag=True,
              help="Print the estimated memory of the largest task and the sweep's time, "
                   "and exit.")
def sweep_command(file, out, workers, scheduler, force, quiet, dry_run) -> None:
    """Run the parameter sweep in FILE (a scenario plus a [sweep] table) and write
    runs/ and criteria/ (Parquet), sweep.json, summary.csv/.parquet and
    phase_diagram.png/.pdf. Interrupted sweeps resume where they stopped."""
    # Loaded when the command runs, so that the command line starts fast.
    from .sweeps import load_sweep, run_sweep
    from .sweeps.execute import size_sweep
    sweep = load_sweep(file)  # every grid point is validated before anything runs
    if dry_run:
        size = size_sweep(sweep)
        click.echo(f"{file}: {len(sweep.points)} grid points, {len(sweep.tasks())} tasks")
        click.echo("  " + size.describe())
        return
    out_dir = Path(out) if out else Path("results") / Path(file).stem
    said: list[str] = []

    def say(message: str) -> None:
        said.append(message)
        if not quiet:
            click.echo(message, err=True)

    try:
        outcome = run_sweep(sweep, out_dir, workers=workers, scheduler=scheduler,
                            force=force, progress=not quiet, log=say)
    except KeyboardInterrupt:
        if quiet or not any(m.startswith("interrupted") for m in said):
            raise  # nothing said yet: the generic "aborted"
        raise click.exceptions.Exit(130) from None  # "interrupted: ..." said it all
    if quiet:
        return
    summary = outcome.summary
    selected = summary[summary["phase"] == sweep.plot.phase]
    ran = (f"{outcome.computed} run now {outcome.executor}, {outcome.skipped} finished before"
           if outcome.computed else "all finished before")
    click.echo(f"{outcome.directory}: {len(sweep.points)} grid points, {outcome.tasks} tasks "
               f"({ran}) in {outcome.wall_time:.1f} s")
    if sweep.plot.show == "best":
        best = selected["best"].value_counts()
        clear = selected[selected["best_significant"]]["best"].value_counts()
        click.echo(f"  phase {sweep.plot.phase}: lowest error in {len(selected)} cells: "
                   + ", ".join(f"{name} {count} ({clear.get(name, 0)} significant)"
                               for name, count in best.items()))
    elif sweep.plot.show == "difference":
        winners = selected["winner"].value_counts()
        click.echo(f"  phase {sweep.plot.phase}: predictive better in "
                   f"{winners.get('predictive', 0)} of {len(selected)} cells, round-robin in "
                   f"{winners.get('round-robin', 0)}, not significant in "
                   f"{winners.get('tie', 0)}; bound criterion picks predictive in "
                   f"{int((selected['bound_choice'] == 'predictive').sum())}, simulation "
                   f"criterion in {int((selected['simulation_choice'] == 'predictive').sum())}")
    for line in _sweep_detection_lines(summary):
        click.echo(line)
    click.echo("  wrote " + ", ".join(p.name for p in outcome.files)
               + ", sweep.json, runs/, criteria/")


def _sweep_detection_lines(summary: Any) -> list[str]:
    """The range over the cells of the sensors' detection of each phase's change and of
    the false alarms (a sweep with detecting policies), or nothing."""
    # Loaded when the command runs, so that the command line starts fast.
    import numpy as np
    if "false_alarms_per_1000_system_steps" not in summary:
        return []

    def span(values: Any, form: str) -> str:
        values = values[np.isfinite(values)]
        low, high = format(values.min(), form), format(values.max(), form)
        return low if low == high else f"{low}-{high}"

    lines = []
    for phase, rows in summary.groupby("phase"):
        found = rows["detected_fraction"].to_numpy(dtype=float)
        if not np.isfinite(found).any():
            continue
        delay = rows["detection_delay"].to_numpy(dtype=float)
        lines.append(f"  detection of the change at phase {phase}'s start: detected in "
                     f"{span(100 * found, '.0f')}% of runs and systems, mean delay "
                     + (f"{span(delay, '.3g')} steps" if np.isfinite(delay).any() else "-")
                     + f" over the {len(rows)} cells")
    alarms = summary["false_alarms_per_1000_system_steps"].to_numpy(dtype=float)
    lines.append(f"  false alarms per 1000 system-steps: {span(alarms, '.3g')} over the cells")
    return lines


def _scenario_or_experiment(file: str):
    # Loaded when the command runs, so that the command line starts fast.
    from .experiments import experiment_names, get_experiment, load_scenario
    if Path(file).exists():
        return load_scenario(file)
    if file in experiment_names():
        return get_experiment(file)
    raise ConfigError(f"{file}: no such scenario file or experiment (see 'commsched list')")


def _numbers(option: str, text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"{option}: expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise ConfigError(f"{option}: expected comma-separated numbers, got {text!r}")
    return values


@cli.command("detect-curve")
@click.argument("file")
@click.option("--rates", default=None, metavar="R1,R2,...",
              help="False-alarm rates per system per step, comma-separated "
                   "[default: 1e-5,1e-4,3e-4,1e-3,3e-3,1e-2].")
@_apply(_run_options)
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Output folder [default: results/NAME-detect-curve].")
@click.option("--quiet", is_flag=True, help="Print nothing but errors.")
def detect_curve_command(file, rates, runs, seed, out, quiet) -> None:
    """The detectors' operating characteristic for scenario FILE (or a named experiment):
    sweep [detection] false_alarm_rate and plot each change's mean detection delay
    against the measured false alarms per 1000 system-steps. Writes detect_curve.json,
    detect_curve.csv, detect_curve.png and detect_curve.pdf."""
    # Loaded when the command runs, so that the command line starts fast.
    from .detect_curve import DEFAULT_RATES, detection_curve, save_detection_curve
    from .experiments.runner import resolve
    scenario = resolve(_scenario_or_experiment(file), runs, seed)
    values = DEFAULT_RATES if rates is None else _numbers("--rates", rates)
    out_dir = Path(out) if out else Path("results") / f"{scenario.name}-detect-curve"
    curve = detection_curve(scenario, values)
    save_detection_curve(curve, out_dir)
    if quiet:
        return
    click.echo(f"{curve['experiment']}: detectors only, {curve['runs']} runs x "
               f"{curve['steps']} steps")
    for point in curve["points"]:
        alarms = point["false_alarms_per_1000_system_steps"]
        parts = [f"step {c['step']}: delay "
                 + ("-" if c["delay"]["mean"] is None else f"{c['delay']['mean']:.3g}")
                 + f", detected {100 * c['detected_fraction']:.1f}%"
                 for c in point["changes"]]
        click.echo(f"  rate {point['false_alarm_rate']:<8g} false alarms/1000 "
                   f"{format_value(alarms)}   " + "; ".join(parts))
    click.echo(f"  wrote {out_dir}/detect_curve.json, detect_curve.csv, detect_curve.png, "
               "detect_curve.pdf")


@cli.command("robustness")
@click.argument("file")
@click.option("--scales", default=None, metavar="R1,R2,...",
              help="Gust scales (factors on the noise covariance), comma-separated "
                   "[default: 2,5,10].")
@click.option("--duration", type=int, default=None,
              help="Steps of the gust [default: the scenario's first gust's, else 20].")
@click.option("--recovery", type=int, default=None,
              help="Steps after the gust in the compared window [default: the duration].")
@_apply(_run_options)
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Output folder [default: results/NAME-robustness].")
@click.option("--json", "as_json", is_flag=True,
              help='Print a JSON list of {"scale", "m_star", "bracket"}.')
@click.option("--no-figure", is_flag=True, help="Skip robustness.png and robustness.pdf.")
def robustness_command(file, scales, duration, recovery, runs, seed, out, as_json,
                       no_figure) -> None:
    """The breadth index m*(r) of scenario FILE (or a named experiment): for each gust
    scale r, the smallest number of disturbed systems at which the second policy
    (predictive triggering) is no longer below the first (round-robin) over the gust and
    its recovery window; by bisection over nested sets, worst first, with common random
    numbers and paired 95% intervals. Writes robustness.json and robustness.png/.pdf."""
    # Loaded when the command runs, so that the command line starts fast.
    from .experiments.robustness import DEFAULT_SCALES, breadth_index
    from .experiments.runner import resolve
    from .results import jsonable
    scenario = resolve(_scenario_or_experiment(file), runs, seed)
    values = DEFAULT_SCALES if scales is None else _numbers("--scales", scales)
    report = breadth_index(scenario, values, duration=duration, recovery=recovery)
    out_dir = Path(out) if out else Path("results") / f"{scenario.name}-robustness"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "robustness.json").write_text(json.dumps(jsonable(report), indent=2) + "\n")
    if not no_figure:
        # Loaded when the command runs, so that the command line starts fast.
        from .plotting import save_breadth
        save_breadth(report, out_dir)
    if as_json:
        click.echo(json.dumps([{"scale": e["scale"], "m_star": e["m_star"],
                                "bracket": e["bracket"]} for e in report["scales"]]))
        return
    click.echo(format_breadth(report))
    click.echo(f"  wrote {out_dir}/robustness.json"
               + ("" if no_figure else ", robustness.png, robustness.pdf"))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI with ``argv`` (default: ``sys.argv[1:]``) and return the exit code."""
    try:
        # Not standalone, click returns an Exit's code instead of raising it.
        code = cli.main(args=list(sys.argv[1:] if argv is None else argv),
                        prog_name="commsched", standalone_mode=False)
    except ConfigError as exc:
        click.echo(f"error: {exc}", err=True)
        return 2
    except click.exceptions.Exit as exc:
        return int(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        return 130
    except CommschedError as exc:
        click.echo(f"error: {exc}", err=True)
        return 1
    return code if isinstance(code, int) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
