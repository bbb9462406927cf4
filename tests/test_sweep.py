"""Parameter sweeps: validation, seeding, Dask execution, crash and resume, outputs.

Sweeps here are tiny (few systems, short horizons, few runs) so that the whole module,
two LocalCluster start-ups included, stays well under two minutes on two cores.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import commsched as cs
from commsched.cli import main
from commsched.errors import CommschedError, ConfigError, DetectionWarning
from commsched.experiments.scenario import build_plant, build_policies, engine_options
from commsched.policies.adaptive import simulation_criterion
from commsched.sweeps import Sweep, SweepStore, compute_runs, load_sweep, run_sweep

SCENARIO = """
[scenario]
name = "tiny"
systems = {systems}
state_dim = 2
steps = {steps}
runs = {runs}
seed = 3
delta = 0.1

[dynamics]
kind = "random-uniform"
stable = true

[noise]
kind = "two-level"
variance = 0.01
ratio = 10.0
fraction = 0.2

[network]
slots_periodic = {slots_periodic}
slots_predictive = {slots_predictive}

[[policy]]
kind = "round-robin"
[[policy]]
kind = "predictive"
{extra_policies}
{changes}
[sweep]
seed = 11
runs_per_task = {runs_per_task}
[sweep.axes]
{axes}
"""

AXES = '"noise.fraction" = [0.2, 0.6]\n"noise.ratio" = [1, 1000]'
ADAPTIVE = '[[policy]]\nkind = "adaptive"\ncriterion = "simulation"\nhorizon = 40\nruns = 8\n'
CHANGE = '[[change]]\nstep = 20\nsystems = [0]\nvariance = 0.5\n'


def sweep_text(*, systems: int = 6, steps: int = 40, runs: int = 12, runs_per_task: int = 4,
               axes: str = AXES, adaptive: bool = True, change: bool = True,
               slots: tuple[int, int] = (2, 1)) -> str:
    return SCENARIO.format(systems=systems, steps=steps, runs=runs, runs_per_task=runs_per_task,
                           axes=axes, extra_policies=ADAPTIVE if adaptive else "",
                           changes=CHANGE if change else "", slots_periodic=slots[0],
                           slots_predictive=slots[1])


def write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def datasets(directory: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The runs and criteria datasets of a finished sweep, in a canonical row order."""
    runs = pd.read_parquet(directory / "runs")
    criteria = pd.read_parquet(directory / "criteria")
    return (runs.sort_values(["point", "run", "phase", "policy"], ignore_index=True),
            criteria.sort_values(["point", "phase"], ignore_index=True))


def assert_identical(first: Path, second: Path) -> None:
    """Bit for bit: same rows, same strings, same float bits (NaN included)."""
    for a, b in zip(datasets(first), datasets(second), strict=True):
        assert list(a.columns) == list(b.columns)
        assert len(a) == len(b)
        for column in a.columns:
            x, y = a[column].to_numpy(), b[column].to_numpy()
            if x.dtype.kind == "f":
                assert np.array_equal(x.view(np.int64), y.view(np.int64)), column
            else:
                assert np.array_equal(x, y), column


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Sweep, Path]:
    """The small sweep run in-process: what every other executor must reproduce."""
    folder = tmp_path_factory.mktemp("reference")
    sweep = load_sweep(write(folder, sweep_text()))
    run_sweep(sweep, folder / "out", workers=1, progress=False)
    return sweep, folder / "out"


@pytest.fixture(scope="module")
def cluster():
    """A real two-process Dask cluster on loopback, standing in for an existing one."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None,
                                  scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}
                                  ) as local:
        yield local


# -- validation ------------------------------------------------------------------------------

@pytest.mark.parametrize("axes, message", [
    ('"network.slot_predictive" = [1, 2]', r'sweep.axes."network.slot_predictive" = 1: .*'
                                           r'network.slot_predictive: unknown field'),
    ('"noise.ratio" = []', r'sweep.axes."noise.ratio": expected a non-empty list'),
    ('"network.slots_periodic" = [2, 6]', r'sweep.axes."network.slots_periodic" = 6: .*'
                                          r'fewer slots than systems \(K < N = 6\)'),
    ('"noise.ratio" = [1, 10, 1]', r'sweep.axes."noise.ratio": expected distinct values'),
    ('"noise.ratio" = 10', r'sweep.axes."noise.ratio": expected a list of values'),
    ('"scenario.runs" = [1, 4]', r'sweep.axes."scenario.runs" = 1: .*at least 2 runs'),
    ('"policy.0.name" = ["rr"]', r"sweep.axes.\"policy.0.name\" = 'rr': .*missing "
                                 r"'round-robin'"),
    ('"network.slots_periodic" = [1, 2]\n"network.slots_predictive" = [2]',
     r"sweep.axes: grid point 0 \(network.slots_periodic = 1, network.slots_predictive = 2\)"
     r" makes the scenario invalid: network.slots_predictive: expected at most"),
])
def test_bad_sweep_files_are_refused_before_anything_runs(tmp_path, capsys, axes, message):
    path = write(tmp_path, sweep_text(axes=axes))
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match=message):
        load_sweep(path)
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 2
    assert "error: sweep.axes" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("edit, message", [
    (("runs_per_task = 4", "runs_per_task = 0"), r"sweep.runs_per_task: expected an integer >= 1"),
    (("runs_per_task = 4", "runs_per_task = 4\nworkers = 2"), r"sweep.workers: unknown field"),
    (("[sweep.axes]", "[sweep.plot]\nx = \"scenario.delta\"\n[sweep.axes]"),
     r"sweep.plot.x: expected one of the axes 'noise.fraction', 'noise.ratio'"),
    (("[sweep.axes]", "[sweep.plot]\nphase = 2\n[sweep.axes]"),
     r"sweep.plot.phase: expected a phase in 0..1"),
])
def test_bad_sweep_table_fields(tmp_path, edit, message):
    path = write(tmp_path, sweep_text().replace(*edit))
    with pytest.raises(ConfigError, match=message):
        load_sweep(path)


def test_unreadable_or_plain_scenario_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read the sweep file"):
        load_sweep(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_sweep(write(tmp_path, "[sweep\n"))
    plain = sweep_text().split("[sweep]")[0]
    with pytest.raises(ConfigError, match=r"sweep: required table is missing"):
        load_sweep(write(tmp_path, plain))


def test_grid_tasks_and_seeds(reference):
    sweep, _ = reference
    assert sweep.shape == (2, 2)
    assert sweep.values(1) == {"noise.fraction": 0.2, "noise.ratio": 1000}
    assert sweep.points[3].get("noise.fraction") == 0.6
    tasks = sweep.tasks()
    assert [t.id for t in tasks[:4]] == ["p000000-criteria", "p000000-c0000", "p000000-c0001",
                                         "p000000-c0002"]
    assert len(tasks) == 4 * (1 + 3)
    assert sweep.runs_seed(1, 2).spawn_key == (0, 1, 2)
    assert sweep.criteria_seed(1, 0).spawn_key == (1, 1, 0)
    # The digest ignores what does not change results (the plot settings) only.
    assert load_sweep(write(Path(sweep.source).parent, sweep_text(), "copy.toml")).digest \
        == sweep.digest


# -- what is stored ----------------------------------------------------------------------------

def test_chunk_is_a_pure_function_of_point_and_chunk(reference):
    sweep, out = reference
    runs, criteria = datasets(out)
    records = criteria[criteria["point"] == 2].to_dict("records")
    task = sweep.tasks()[2 * 4 + 2]                       # point 2, chunk 1
    columns = compute_runs(sweep.points[2], task.point, task.chunk, task.first_run, task.runs,
                           sweep.runs_seed(2, 1), records)
    alone = pd.DataFrame(columns).sort_values(["run", "phase", "policy"], ignore_index=True)
    stored = runs[(runs["point"] == 2) & (runs["chunk"] == 1)].reset_index(drop=True)
    pd.testing.assert_frame_equal(alone, stored, check_exact=True)
    assert sorted(stored["run"].unique()) == [4, 5, 6, 7]
    # Independent streams: chunk 0 of the same point saw other noise.
    other = runs[(runs["point"] == 2) & (runs["chunk"] == 0)]
    assert not np.array_equal(other["mean_squared_error"], stored["mean_squared_error"])


def test_every_run_phase_and_policy_stored_once(reference):
    sweep, out = reference
    runs, criteria = datasets(out)
    policies = ["adaptive-simulation", "predictive", "round-robin"]
    assert len(runs) == 4 * 12 * 2 * len(policies)
    assert not runs.duplicated(["point", "run", "phase", "policy"]).any()
    assert sorted(runs["policy"].unique()) == policies
    assert len(criteria) == 4 * 2
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["digest"] == sweep.digest
    assert [t["id"] for t in manifest["tasks"]] == [t.id for t in sweep.tasks()]
    assert manifest["grid"]["points"][3]["values"] == {"noise.fraction": 0.6, "noise.ratio": 1000}


def test_criteria_are_those_of_the_point_model(reference):
    sweep, out = reference
    _, criteria = datasets(out)
    scenario = sweep.points[1]
    plant = build_plant(scenario)
    for phase, start in enumerate((0, 20)):
        choice, details = simulation_criterion(plant.parameters(start), 0.1, 2, 1, horizon=40,
                                               runs=8, seed=sweep.criteria_seed(1, phase))
        row = criteria[(criteria["point"] == 1) & (criteria["phase"] == phase)].iloc[0]
        assert row["simulation_choice"] == choice
        assert row["simulation_predictive"] == details["predictive"]["mean"]
        assert json.loads(row["decisions"]) == {"adaptive-simulation": choice}


def test_adaptive_policy_follows_the_point_decision(reference):
    sweep, out = reference
    runs, criteria = datasets(out)
    first = runs[runs["phase"] == 0].pivot_table(index=["point", "run"], columns="policy",
                                                 values="mean_squared_error")
    for point in range(4):
        choice = criteria[(criteria["point"] == point) & (criteria["phase"] == 0)][
            "simulation_choice"].iloc[0]
        # Phase 0 starts from zero error, so following a scheme is being that scheme.
        assert np.array_equal(first.loc[point, "adaptive-simulation"], first.loc[point, choice])


def test_adaptive_policy_with_given_decisions(reference):
    """The ``decisions`` option a sweep uses: no criterion is evaluated, wrong lengths fail."""
    from commsched.policies import PolicyContext
    from commsched.policies.adaptive import Adaptive
    sweep, _ = reference
    plant = build_plant(sweep.points[0])                      # change at step 20
    context = PolicyContext(plant=plant, runs=2, steps=40)
    policy = Adaptive(2, 1, 0.1, decisions=["predictive", "round-robin"])
    state = policy.init(context)
    assert state.choices == ("predictive", "round-robin")
    assert list(state.steps) == [0, 20]
    with pytest.raises(ConfigError, match=r"policy.decisions: expected 2 choices"):
        Adaptive(2, 1, 0.1, decisions=["predictive"]).init(context)
    with pytest.raises(ConfigError, match=r"policy.decisions\[0\]: expected one of"):
        Adaptive(2, 1, 0.1, decisions=["periodic"])


def test_summary_and_phase_diagram(reference):
    sweep, out = reference
    summary = pd.read_csv(out / "summary.csv")
    assert len(summary) == 4 * 2
    assert {"noise.fraction", "noise.ratio", "difference", "difference_ci_low", "winner",
            "significant", "bound_choice", "simulation_choice",
            "mean_squared_error[round-robin]",
            "transmissions_per_step[predictive]"} <= set(summary.columns)
    # The paired difference is the difference of the means.
    assert np.allclose(summary["difference"], summary["mean_squared_error[round-robin]"]
                       - summary["mean_squared_error[predictive]"], rtol=1e-12, atol=1e-15)
    significant = summary["significant"]
    assert (summary.loc[significant, "winner"] != "tie").all()
    assert ((summary["difference_ci_low"] > 0) == (summary["winner"] == "predictive")).all()
    # Transmissions per step never exceed the slots (K_per = 2, K_pred = 1).
    assert (summary["transmissions_per_step[round-robin]"] <= 2).all()
    assert (summary["transmissions_per_step[predictive]"] <= 1).all()
    image = pytest.importorskip("matplotlib.image").imread(out / "phase_diagram.png")
    assert image.ndim == 3 and image.shape[0] > 200
    assert (out / "phase_diagram.pdf").stat().st_size > 0
    pd.testing.assert_frame_equal(pd.read_parquet(out / "summary.parquet"), summary,
                                  check_dtype=False)


def test_the_heterogeneous_fleet_favours_predictive(tmp_path):
    """Theory check (paper Sec. 3.3): one heavily disturbed system of twenty is what
    predictive triggering is for; a homogeneous fleet whose errors exceed delta within a
    step is better served by round-robin's five slots than by predictive's one. (Both
    margins are over 20 standard errors of the paired difference.)"""
    axes = '"noise.variance" = [0.1]\n"noise.fraction" = [0.05]\n"noise.ratio" = [1, 1000]'
    text = sweep_text(systems=20, slots=(5, 1), runs=40, runs_per_task=20, steps=150,
                      axes=axes, adaptive=False, change=False)
    outcome = run_sweep(load_sweep(write(tmp_path, text)), tmp_path / "out", workers=1,
                        progress=False, plot=False)
    winners = outcome.summary.set_index("noise.ratio")["winner"]
    assert winners[1] == "round-robin"
    assert winners[1000] == "predictive"


def test_best_policy_map_names_the_lowest_mean_and_its_significance(tmp_path):
    """``show = "best"``: any policies (no round-robin/predictive pair needed); ``best`` is
    the policy of the lowest mean, its margin the paired runner-up minus best."""
    text = sweep_text(systems=8, slots=(2, 1), runs=16, runs_per_task=8, steps=60,
                      axes='"noise.ratio" = [1, 1000]', adaptive=False, change=False)
    text = text.replace('[[policy]]\nkind = "round-robin"\n', "") \
        .replace('[[policy]]\nkind = "predictive"\n',
                 '[[policy]]\nkind = "predictive"\n[[policy]]\nkind = "max-age"\n'
                 '[[policy]]\nkind = "whittle"\n') + '[sweep.plot]\nshow = "best"\n'
    sweep = load_sweep(write(tmp_path, text))
    outcome = run_sweep(sweep, tmp_path / "out", workers=1, progress=False)
    summary = outcome.summary
    assert "difference" not in summary.columns  # no round-robin here
    names = ["predictive", "max-age", "whittle"]
    means = summary[[f"mean_squared_error[{n}]" for n in names]].to_numpy()
    assert list(summary["best"]) == [names[i] for i in means.argmin(axis=1)]
    ordered = np.sort(means, axis=1)
    assert np.allclose(summary["best_margin"], ordered[:, 1] - ordered[:, 0], rtol=1e-9)
    assert ((summary["best_margin_ci_low"] > 0) == summary["best_significant"]).all()
    from commsched.sweeps.plot import phase_diagram
    fig = phase_diagram(sweep, summary)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any(label.startswith(summary["best"].iloc[0]) for label in labels)
    assert (tmp_path / "out" / "phase_diagram.png").stat().st_size > 0


def test_difference_map_needs_the_pair():
    text = sweep_text(adaptive=False).replace('[[policy]]\nkind = "round-robin"\n',
                                              '[[policy]]\nkind = "max-age"\n')
    with pytest.raises(ConfigError, match=r"missing 'round-robin'.*show = \"best\""):
        Sweep.from_dict(__import__("tomllib").loads(text))


# -- executors ---------------------------------------------------------------------------------

def test_existing_cluster_matches_in_process_bit_for_bit(reference, cluster, tmp_path):
    sweep, expected = reference
    outcome = run_sweep(sweep, tmp_path / "out", scheduler=cluster.scheduler_address,
                        progress=False, plot=False)
    assert outcome.executor.startswith("on the Dask cluster at tcp://127.0.0.1:")
    assert outcome.computed == len(sweep.tasks())
    assert_identical(expected, tmp_path / "out")


def test_killed_worker_loses_nothing(reference, cluster, tmp_path):
    """SIGKILL one worker process after the first part: Dask reruns its tasks elsewhere."""
    from distributed import Client
    sweep, expected = reference
    with Client(cluster) as client:
        pids = client.run(os.getpid)
    victim = pids[sorted(pids)[0]]
    written = []

    def kill_once(task, path):
        written.append(task.id)
        if len(written) == 1:
            os.kill(victim, signal.SIGKILL)

    run_sweep(sweep, tmp_path / "out", scheduler=cluster.scheduler_address, progress=False,
              plot=False, on_part=kill_once)
    assert len(written) == len(set(written)) == len(sweep.tasks())
    assert_identical(expected, tmp_path / "out")


def test_embedded_local_cluster_matches_in_process(reference, tmp_path):
    sweep, expected = reference
    outcome = run_sweep(sweep, tmp_path / "out", workers=2, progress=False, plot=False)
    assert outcome.executor == "on a LocalCluster of 2 worker processes"
    assert_identical(expected, tmp_path / "out")


def test_workers_and_scheduler_exclude_each_other(reference, tmp_path):
    sweep, _ = reference
    with pytest.raises(ConfigError, match="--workers: expected either"):
        run_sweep(sweep, tmp_path / "out", workers=2, scheduler="tcp://127.0.0.1:1",
                  progress=False)
    assert not (tmp_path / "out").exists()


def test_unreachable_scheduler_refused_without_writing(reference, tmp_path, monkeypatch,
                                                        capsys):
    sweep, _ = reference
    monkeypatch.setattr("commsched.sweeps.execute.CONNECT_TIMEOUT_S", 1)
    out = tmp_path / "out"
    assert main(["sweep", sweep.source, "--out", str(out), "--scheduler",
                 "tcp://127.0.0.1:9", "--quiet"]) == 2
    assert "--scheduler tcp://127.0.0.1:9: cannot connect" in capsys.readouterr().err
    assert not out.exists()


# -- crash, interrupt, resume, refusal -------------------------------------------------------

def _restore_ctrl_c() -> None:
    """In the child before it starts: Ctrl-C's default disposition. A process started in
    the background of a shell inherits SIGINT ignored, and Python then installs no
    KeyboardInterrupt handler, so the test's SIGINT would do nothing."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(path: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "commsched.cli", "sweep", str(path),
                             "--out", str(out), "--workers", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_restore_ctrl_c)


def _wait_for_parts(process: subprocess.Popen, out: Path, count: int) -> int:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and process.poll() is None:
        parts = len(list((out / "runs").glob("*.parquet"))) if (out / "runs").is_dir() else 0
        if parts >= count:
            return parts
        time.sleep(0.005)
    raise AssertionError(f"the sweep ended or stalled before {count} parts were written: "
                         f"{process.communicate()}")


def test_killed_or_interrupted_sweep_resumes_to_the_same_dataset(tmp_path):
    """Ctrl-C, then SIGKILL of the client mid-run, then a resume: the final dataset equals
    an uninterrupted run, no chunk lost and none duplicated."""
    axes = '"noise.fraction" = [0.05, 0.5]\n"noise.ratio" = [1, 10, 100, 1000]'
    text = sweep_text(systems=20, steps=200, runs=120, runs_per_task=30, axes=axes,
                      adaptive=False, change=False)
    path = write(tmp_path, text)
    sweep = load_sweep(path)
    total = len(sweep.tasks())
    out = tmp_path / "out"

    process = _start(path, out)
    _wait_for_parts(process, out, 3)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert "run the same command again" in err
    assert "aborted" not in err, err
    after_interrupt = len(list((out / "runs").glob("*.parquet")))

    process = _start(path, out)
    parts = _wait_for_parts(process, out, after_interrupt + 3)
    process.kill()
    process.wait(timeout=30)
    stored = len(SweepStore(out).finished(sweep))
    assert parts <= stored < total, "the kill must land mid-run"
    (out / "runs" / ".p000000-c0000.parquet.999.tmp").write_bytes(b"half a part")

    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 0
    assert not list((out / "runs").glob(".*.tmp"))
    run_sweep(sweep, tmp_path / "uninterrupted", workers=1, progress=False, plot=False)
    assert_identical(tmp_path / "uninterrupted", out)
    runs, _ = datasets(out)
    assert not runs.duplicated(["point", "run", "phase", "policy"]).any()
    assert runs.groupby("point")["run"].nunique().eq(120).all()


@pytest.mark.parametrize(("said", "quiet", "expected"), [
    (True, False, "interrupted: 3 of 8 tasks are saved in OUT; run the same command again "
                  "to finish the rest\n"),
    # click ends the terminal's "^C" echo with a blank line before the generic message
    (True, True, "\naborted\n"),       # --quiet: the interruption still says something
    (False, False, "\naborted\n"),     # interrupted before the sweep said anything
])
def test_ctrl_c_during_a_sweep_says_it_once(tmp_path, monkeypatch, capsys, said, quiet,
                                           expected):
    """Ctrl-C mid-sweep: exit 130 with the sweep's own "interrupted ..." line and no
    generic "aborted" after it (the subprocess test above sends a real SIGINT)."""
    def interrupted_sweep(sweep, out, *, log, **options):
        if said:
            log("interrupted: 3 of 8 tasks are saved in OUT; run the same command again "
                "to finish the rest")
        raise KeyboardInterrupt

    monkeypatch.setattr("commsched.sweeps.run_sweep", interrupted_sweep)
    path = write(tmp_path, sweep_text(adaptive=False, change=False))
    quiet_flag = ["--quiet"] if quiet else []
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), *quiet_flag]) == 130
    assert capsys.readouterr().err == expected


def test_changed_sweep_refused_unless_forced(tmp_path, capsys):
    text = sweep_text(adaptive=False, change=False)
    path = write(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 0
    before = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}

    # Only the plot settings changed: accepted, nothing recomputed.
    write(tmp_path, text.replace("[sweep.axes]", '[sweep.plot]\nx = "noise.ratio"\n'
                                                  'y = "noise.fraction"\n[sweep.axes]'))
    outcome = run_sweep(load_sweep(path), out, progress=False)
    assert outcome.computed == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()} == before

    write(tmp_path, text.replace("[1, 1000]", "[1, 100]"))
    capsys.readouterr()
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "holds the results of a different sweep (changed: axes" in err
    assert "--force" in err
    assert main(["sweep", str(path), "--out", str(out), "--quiet", "--force"]) == 0
    run_sweep(load_sweep(path), tmp_path / "fresh", workers=1, progress=False, plot=False)
    assert_identical(tmp_path / "fresh", out)


def test_one_writer_per_folder(reference, tmp_path):
    sweep, _ = reference
    first = SweepStore(tmp_path / "out")
    first.open(sweep)
    try:
        with pytest.raises(CommschedError, match="another sweep is writing"):
            SweepStore(tmp_path / "out").open(sweep)
    finally:
        first.close()


def test_cli_help_lists_sweep(capsys):
    assert main(["--help"]) == 0
    assert "sweep" in capsys.readouterr().out
    assert main(["sweep", "--help"]) == 0
    assert "--scheduler" in capsys.readouterr().out


def test_sweep_in_a_pipe_reports_lines_not_carriage_returns(tmp_path, capsys):
    """Without a terminal (a pipe, a log file) the sweep's progress is a line per 10% of its
    tasks, as a run's stages are, never a bar's carriage-return updates."""
    path = write(tmp_path, sweep_text(adaptive=False, change=False))
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    assert re.search(r"^sweep: 100% \(\d+/\d+ tasks, \d+ s, about 0 s left\)$", err,
                     re.MULTILINE), err


def test_a_sweep_records_the_sensors_detection_per_point(tmp_path, capsys):
    """With a detecting policy the summary has the detection of the change at each
    phase's start and the false alarms: those of one simulation of the same runs."""
    text = sweep_text(systems=6, runs=8, runs_per_task=8, steps=60, adaptive=False,
                      axes='"detection.false_alarm_rate" = [0.001, 0.02]')
    text = text.replace('[[policy]]\nkind = "predictive"\n',
                        '[[policy]]\nkind = "predictive"\nchanges = "detected"\n')
    text = text.replace("variance = 0.5\n", "variance = 5.0\n") + \
        "[detection]\nwindow = 10\n[sweep.plot]\nshow = \"best\"\n"
    path = write(tmp_path, text)
    sweep = load_sweep(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DetectionWarning)
        outcome = run_sweep(sweep, tmp_path / "out", workers=1, progress=False, plot=False)
        summary = outcome.summary.set_index(["point", "phase"])
        first = sweep.points[0]
        direct = cs.simulate(build_plant(first), build_policies(first), runs=8, steps=60,
                             seed=sweep.runs_seed(0, 0), **engine_options(first))
    block = direct.detection["predictive-detected"]
    change = block["changes"][0]
    row = summary.loc[(0, 1)]
    assert row["detected_fraction"] == pytest.approx(change["detected_fraction"])
    assert row["detection_delay"] == pytest.approx(change["delay"]["mean"])
    assert row["detection_delay_ci_low"] == pytest.approx(change["delay"]["ci95"][0])
    alarms = block["false_alarms_per_1000_system_steps"]
    assert row["false_alarms_per_1000_system_steps"] == pytest.approx(alarms["mean"])
    assert row["false_alarms_ci_high"] == pytest.approx(alarms["ci95"][1])
    assert np.isnan(summary.loc[(0, 0), "detected_fraction"])     # no change at step 0
    assert (summary.xs(1, level="phase")["detected_fraction"] >= 0.75).all()
    rates = summary.xs(0, level="phase")["false_alarms_per_1000_system_steps"]
    assert rates[1] > rates[0]
    runs = pd.read_parquet(tmp_path / "out" / "runs")
    assert runs.loc[runs["policy"] == "round-robin",
                    "false_alarms_per_1000_system_steps"].isna().all()
    # The detection diagram: each cell's mean delay of the change (phase 1, the first with
    # one, although the plot's phase is 0) and its false alarms.
    from commsched.sweeps.plot import phase_diagram, plot_detection_diagram
    artists = plot_detection_diagram(sweep, outcome.summary)
    phase1 = outcome.summary[outcome.summary["phase"] == 1].sort_values("point")
    np.testing.assert_allclose(artists["delay"].ravel(), phase1["detection_delay"])
    np.testing.assert_allclose(artists["false_alarms"].ravel(),
                               phase1["false_alarms_per_1000_system_steps"])
    assert len(artists["hatches"]) == int((phase1["detected_fraction"] < 1).sum())
    figure = phase_diagram(sweep, outcome.summary, show="detection")
    assert "detect the change at step 20" in figure._suptitle.get_text()
    # The console gives the range over the cells (the tasks are all finished now).
    capsys.readouterr()
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 0
    console = capsys.readouterr().out
    assert "detection of the change at phase 1's start: detected in" in console
    assert "false alarms per 1000 system-steps: " in console


@pytest.mark.parametrize("edit, message", [
    (("", ""), r"policy: sweep.plot.show = 'detection' maps the sensors' detection; "
               r"expected a policy with changes = \"detected\""),
    (('kind = "predictive"\n', 'kind = "predictive"\nchanges = "detected"\n'),
     r"change: sweep.plot.show = 'detection' maps the detection of a change"),
])
def test_the_detection_diagram_needs_a_detecting_policy_and_a_change(tmp_path, edit, message):
    text = sweep_text(adaptive=False, change=bool(edit[0] == ""),
                      axes='"noise.ratio" = [1, 10]').replace(*edit)
    text += '[sweep.plot]\nshow = "detection"\n'
    with pytest.raises(ConfigError, match=message):
        load_sweep(write(tmp_path, text))


def test_parts_of_an_older_version_drop_the_columns_they_lack(tmp_path):
    """A sweep resumed by a newer version: a column that some parts lack is left out
    for all of them, never filled for some runs only."""
    import pyarrow.parquet as pq
    text = sweep_text(systems=6, runs=8, runs_per_task=4, steps=40, adaptive=False,
                      axes='"noise.ratio" = [1, 10]')
    sweep = load_sweep(write(tmp_path, text))
    run_sweep(sweep, tmp_path / "out", workers=1, progress=False, plot=False)
    store = SweepStore(tmp_path / "out")
    assert "false_alarms_per_1000_system_steps" in store.read(sweep, "runs")
    part = sorted((tmp_path / "out" / "runs").glob("*.parquet"))[-1]
    table = pq.read_table(part)
    pq.write_table(table.drop(["false_alarms_per_1000_system_steps"]), part)
    runs = store.read(sweep, "runs")
    assert "false_alarms_per_1000_system_steps" not in runs
    assert len(runs) == 2 * 8 * 2 * 2          # points x runs x phases x policies
