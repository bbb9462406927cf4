"""Typed scenario records: unknown options refused everywhere, field types, per-policy
overrides, the channel and reset fields wired to the engine, and the JSON Schema.

In the manner of python-control's ``kwargs_test.py``: every registered policy kind, every
channel kind and every scenario section is given a table with an unknown option, which must
be refused (exit code 2 from the CLI, nothing written) by a message that names the field and
lists the valid ones.
"""

from __future__ import annotations

import inspect
import json
import pickle
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_CHANGE, scenario_text, small_scenario

import commsched
from commsched import ConfigError, Scenario
from commsched.channels import Bernoulli, GilbertElliott, channel_kinds, channel_options
from commsched.cli import main
from commsched.experiments import build_plant, build_policies, get_experiment, plant_kinds
from commsched.experiments.config import (
    ChangeSection,
    ExpectSection,
    GaussianNoise,
    MatricesDynamics,
    NetworkSection,
    RandomUniformDynamics,
    ScenarioSection,
    TwoLevelNoise,
    policy_options,
)
from commsched.experiments.scenario import _PLANTS, build_channel, engine_options, register_plant
from commsched.experiments.schema import main as schema_main
from commsched.experiments.schema import schema_text
from commsched.policies import policy_kinds
from commsched.sweeps import load_sweep
from commsched.sweeps.spec import PlotSettings, SweepSection

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = ROOT / "docs" / "scenario.schema.json"

# The engine with channels, the zero reset and round-robin orders is being merged; the few
# tests that run it wait for it.
_SIMULATE = inspect.signature(commsched.simulate).parameters
needs_channels = pytest.mark.skipif("channel" not in _SIMULATE,
                                    reason="simulate() has no channel= yet")
needs_reset = pytest.mark.skipif("reset" not in _SIMULATE, reason="simulate() has no reset= yet")
needs_order = pytest.mark.skipif(
    "order" not in inspect.signature(commsched.RoundRobin).parameters,
    reason="RoundRobin has no order= yet")

BASE = small_scenario(name="cfg", steps=40, runs=4, changes=[{**SMALL_CHANGE, "step": 20}],
                      policies=("round-robin", "predictive"))
DYNAMICS = '[dynamics]\nkind = "matrices"\nA = [[0.9, 0.1], [0.0, 0.8]]\n'
CARTPOLE = scenario_text({
    "scenario": {"systems": 6, "state_dim": 4, "steps": 40, "runs": 2, "delta": 0.01},
    "dynamics": {"kind": "cartpole"},
    "network": {"slots_periodic": 2, "slots_predictive": 1}})


def scenario(text: str = BASE) -> Scenario:
    return Scenario.from_dict(tomllib.loads(text))


def edit(old: str, new: str, text: str = BASE) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def refused(tmp_path: Path, capsys, text: str, pattern: str, command: str = "run") -> str:
    """The CLI refuses the file with exit code 2, a message matching ``pattern``, and
    writes nothing."""
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    argv = (["run", "--config", str(path), "--no-figure"] if command == "run"
            else [command, str(path)])
    assert main([*argv, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and re.search(pattern, err), err
    assert not out.exists(), "bad input must write no partial results"
    return err


def run_config(tmp_path: Path, text: str) -> dict:
    """Run the scenario file ``text`` by the CLI; the resolved ``config`` of its summary."""
    out = tmp_path / "out"
    path = tmp_path / "ok.toml"
    path.write_text(text)
    assert main(["run", "--config", str(path), "--out", str(out), "--quiet",
                 "--no-figure"]) == 0
    return json.loads((out / "summary.json").read_text())["config"]


def listing(names) -> str:
    return re.escape(", ".join(names))


# -- unknown options, everywhere ---------------------------------------------------------------

@pytest.mark.parametrize("kind", policy_kinds())
def test_every_policy_kind_refuses_an_unknown_option(tmp_path, capsys, kind):
    text = BASE + f'[[policy]]\nkind = "{kind}"\ncolour = "red"\n'
    options = policy_options(kind)
    if options is None:  # a factory without a known signature: its own check, named table
        refused(tmp_path, capsys, text, r"policy\[2\]")
        return
    article = "an" if kind[0] in "aeiou" else "a"
    refused(tmp_path, capsys, text,
            rf"policy\[2\]\.colour: unknown option of {article} '{re.escape(kind)}' policy; "
            rf"expected one of {listing(['kind', *options])}$")


@pytest.mark.parametrize("kind", channel_kinds())
def test_every_channel_kind_refuses_an_unknown_option(tmp_path, capsys, kind):
    valid = listing(["kind", *(channel_options(kind) or ["none"])])
    expected = rf"unknown option of a '{re.escape(kind)}' channel; expected one of: {valid}$"
    refused(tmp_path, capsys, BASE + f'[channel]\nkind = "{kind}"\ncolour = 1\n',
            rf"channel\.colour: {expected}")
    # The same inside a change of the channel.
    refused(tmp_path, capsys, edit("variance = 1.0\n", f'variance = 1.0\nchannel = {{kind = '
                                   f'"{kind}", colour = 1}}\n'),
            rf"change\[0\]\.channel\.colour: {expected}")


SECTIONS = {
    "scenario": (lambda: edit("[scenario]\n", "[scenario]\ncolour = 1\n"), ScenarioSection),
    "dynamics (random-uniform)": (
        lambda: edit(DYNAMICS, '[dynamics]\nkind = "random-uniform"\ncolour = 1\n'),
        RandomUniformDynamics),
    "dynamics (matrices)": (lambda: edit("[dynamics]\n", "[dynamics]\ncolour = 1\n"),
                            MatricesDynamics),
    "noise (gaussian)": (lambda: edit("[noise]\n", "[noise]\ncolour = 1\n"), GaussianNoise),
    "noise (two-level)": (
        lambda: edit("[noise]\nvariance = 0.1\n", '[noise]\nkind = "two-level"\ncolour = 1\n'),
        TwoLevelNoise),
    "change": (lambda: edit("[[change]]\n", "[[change]]\ncolour = 1\n"), ChangeSection),
    "network": (lambda: edit("[network]\n", "[network]\ncolour = 1\n"), NetworkSection),
    "expect": (lambda: BASE + '[expect]\nwinners = ["tie", "tie"]\ncolour = 1\n', ExpectSection),
}


@pytest.mark.parametrize("section", list(SECTIONS))
def test_every_section_refuses_an_unknown_field(tmp_path, capsys, section):
    make, record = SECTIONS[section]
    field = {"change": r"change\[0\]"}.get(section, section.split(" ")[0])
    refused(tmp_path, capsys, make(),
            rf"{field}\.colour: unknown field; expected one of {listing(record.field_names())}$")


def test_every_plant_kind_refuses_an_unknown_dynamics_field(tmp_path, capsys):
    for kind in plant_kinds():
        if _PLANTS[kind].record is not None:
            continue  # the built-in kinds: test_every_section_refuses_an_unknown_field
        assert kind == "cartpole", f"give the test a minimal scenario of plant kind {kind!r}"
        text = edit('kind = "cartpole"\n', 'kind = "cartpole"\ncolour = 1\n', CARTPOLE)
        refused(tmp_path, capsys, text, r"dynamics\.colour: unknown field.*expected one of")


def test_unknown_sections_and_sweep_tables_refused(tmp_path, capsys):
    refused(tmp_path, capsys, BASE + "[colour]\nred = 1\n",
            r"colour: unknown section; expected one of scenario, dynamics, noise, sensing, "
            r"change, gust, network, channel, policy, detection, expect$")
    axes = '[sweep.axes]\n"scenario.delta" = [0.1, 0.2]\n'
    refused(tmp_path, capsys, BASE + "[sweep]\ncolour = 1\n" + axes,
            rf"sweep\.colour: unknown field; expected one of "
            rf"{listing(SweepSection.field_names())}$", command="sweep")
    refused(tmp_path, capsys, BASE + "[sweep]\n" + axes + "[sweep.plot]\ncolour = 1\n",
            rf"sweep\.plot\.colour: unknown field; expected one of "
            rf"{listing(PlotSettings.field_names())}$", command="sweep")


# -- the defects of the untyped loader ---------------------------------------------------------

@pytest.mark.parametrize("edits, pattern", [
    # A policy's own slots obey the rules of [network]: K < N, K_pred <= K_per.
    (('kind = "round-robin"\n', 'kind = "round-robin"\nslots = 6\n'),
     r"policy\[0\]\.slots: expected fewer slots than systems \(K < N = 6\), got 6$"),
    (('kind = "predictive"\n', 'kind = "predictive"\nslots = 3\n'),
     r"policy\[1\]\.slots: expected at most network\.slots_periodic = 2 \(priorities cost "
     r"bandwidth, K_pred <= K_per\), got 3$"),
    (('kind = "predictive"\n', 'kind = "predictive"\nslots = 0\n'),
     r"policy\[1\]\.slots: expected an integer >= 1, got 0$"),
    # A policy's own delta is validated like scenario.delta.
    (('kind = "predictive"\n', 'kind = "predictive"\ndelta = -0.5\n'),
     r"policy\[1\]\.delta: expected a number >= 0(\.0)?, got -0\.5$"),
    (('kind = "predictive"\n', 'kind = "predictive"\ndelta = "0.5"\n'),
     r"policy\[1\]\.delta: expected a number, got '0\.5'$"),
    # Numbers are numbers.
    (("variance = 0.1\n", 'variance = "0.01"\n'),
     r"noise\.variance: expected a number or a \(nested\) list of numbers, got '0\.01'$"),
    (("variance = 1.0\n", 'variance = ["1.0"]\n'),
     r"change\[0\]\.variance: expected a number or a \(nested\) list of numbers"),
    (("A = [[0.9, 0.1], [0.0, 0.8]]", 'A = [[0.9, "0.1"], [0.0, 0.8]]'),
     r"dynamics\.A: expected a number or a \(nested\) list of numbers"),
    (("runs = 4\n", 'runs = "4"\n'), r"scenario\.runs: expected an integer, got '4'$"),
    (('name = "cfg"\n', "name = 3\n"), r"scenario\.name: expected a string, got 3$"),
    # An unknown policy option names the field, not a private function.
    (('kind = "predictive"\n', 'kind = "predictive"\nfoo = 1\n'),
     r"policy\[1\]\.foo: unknown option of a 'predictive' policy; expected one of kind, "),
])
def test_defects_exit_2_naming_the_field(tmp_path, capsys, edits, pattern):
    err = refused(tmp_path, capsys, edit(*edits), pattern)
    assert "_make" not in err and "Traceback" not in err


def test_policy_delta_is_the_policy_threshold(tmp_path):
    text = edit('kind = "predictive"\n', 'kind = "predictive"\ndelta = 0.5\n')
    policies = build_policies(scenario(text))
    assert [p.delta for p in policies] == [0.1, 0.5]
    config = run_config(tmp_path, text)
    assert config["policy"][1] == {"kind": "predictive", "delta": 0.5}
    # An adaptive policy takes its own delta for both of its schemes.
    adaptive = scenario(BASE + '[[policy]]\nkind = "adaptive"\ndelta = 0.3\n')
    assert build_policies(adaptive)[2].delta == 0.3


def test_policy_slots_override_builds_that_budget():
    text = edit('kind = "round-robin"\n', 'kind = "round-robin"\nslots = 3\n')
    assert [p.slots for p in build_policies(scenario(text))] == [3, 1]
    # The network's K < N check applies to the policies that use its value: here none uses
    # K_per (round-robin has its own slots, predictive uses K_pred).
    assert scenario(edit("slots_periodic = 2", "slots_periodic = 6", text)) \
        .network.slots_periodic == 6
    with pytest.raises(ConfigError, match=r"network.slots_periodic: expected fewer slots than "
                                          r"systems \(K < N = 6\) for round-robin, got 6"):
        scenario(edit("slots_periodic = 2", "slots_periodic = 6"))


def test_policy_option_values_are_checked_at_load_naming_the_table():
    with pytest.raises(ConfigError, match=r"policy\[2\]: invalid options for an 'adaptive' "
                                          r"policy \(policy.horizon: expected an integer >= 2"):
        scenario(BASE + '[[policy]]\nkind = "adaptive"\nhorizon = 1\n')


# -- backward compatibility --------------------------------------------------------------------

def test_records_are_read_by_attribute_and_indexing_is_a_read_only_view():
    s = get_experiment("paper-synthetic")
    assert s.network.slots_periodic == 5 and s.scenario.delta == 0.1
    assert s.policy[3].options["criterion"] == "simulation"
    view = s["network"]
    assert view == {"slots_periodic": 5, "slots_predictive": 2}
    with pytest.raises(TypeError):
        view["slots_periodic"] = 3
    assert s["change"][0]["systems"] == (19,)
    assert s.get("dynamics.spectral_radius") is None            # known but unset
    assert s.get("policy.3.criterion") == "simulation"
    with pytest.raises(ConfigError, match="policy.3.colour: no such field"):
        s.get("policy.3.colour")
    with pytest.raises(AttributeError):
        s.network.slots_periodic = 3  # frozen
    again = pickle.loads(pickle.dumps(s))   # sweeps send scenarios to Dask workers
    assert again.to_dict() == s.to_dict()
    assert Scenario.from_dict(s.to_dict()).to_dict() == s.to_dict()


def test_register_plant_keeps_its_calling_convention():
    seen = {}

    def validate(data: dict) -> dict:
        seen["data"] = data
        return {"kind": "test-fleet", "gain": float(data["dynamics"].get("gain", 0.5))}

    def build(s: Scenario, seed):
        return commsched.LinearFleet(s["dynamics"]["gain"] * np.eye(2),
                                     covariance=s["noise"]["variance"],
                                     systems=s["scenario"]["systems"])

    register_plant("test-fleet", validate, build)
    try:
        s = scenario(edit(DYNAMICS, '[dynamics]\nkind = "test-fleet"\ngain = 0.7\n'))
        assert seen["data"]["dynamics"] == {"kind": "test-fleet", "gain": 0.7}
        assert seen["data"]["scenario"]["systems"] == 6
        assert seen["data"]["noise"] == {"kind": "gaussian", "variance": 0.1}
        assert np.asarray(build_plant(s).parameters(0).A).flat[0] == 0.7
        with pytest.raises(ConfigError, match=r"change\[0\]\.channel: channel changes need a "
                                              r"linear fleet"):
            scenario(edit(DYNAMICS, '[dynamics]\nkind = "test-fleet"\n',
                          edit("variance = 1.0\n", "variance = 1.0\nchannel = {}\n")))
    finally:
        del _PLANTS["test-fleet"]


# -- the new fields ----------------------------------------------------------------------------

def test_channel_table_resolved_and_lists_of_n_checked_at_load(tmp_path, capsys):
    s = scenario(BASE + '[channel]\nkind = "gilbert-elliott"\ngood_to_bad = 0.1\n'
                        'bad_to_good = [0.5, 0.5, 0.5, 0.5, 0.5, 0.2]\n')
    assert s.to_dict()["channel"] == {"kind": "gilbert-elliott", "good_to_bad": 0.1,
                                      "bad_to_good": [0.5] * 5 + [0.2], "loss_good": 0.0,
                                      "loss_bad": 1.0}
    assert isinstance(build_channel(s), GilbertElliott)
    refused(tmp_path, capsys, BASE + '[channel]\nkind = "bernoulli"\nloss = [0.1, 0.2]\n',
            r"channel\.loss: expected one value or a list of 6 \(one per system\), got a list "
            r"of 2$")
    refused(tmp_path, capsys, BASE + '[channel]\nkind = "bernoulli"\nloss = 1.5\n',
            r"channel\.loss: expected a probability")
    refused(tmp_path, capsys, BASE + '[channel]\nkind = "bernoulli"\nloss = "0.1"\n',
            r"channel\.loss: expected a number")
    refused(tmp_path, capsys, BASE + '[channel]\nkind = "lossy"\n',
            r"channel\.kind: expected one of 'ideal', 'bernoulli', 'gilbert-elliott'")
    # The ideal channel is the engine's default: nothing is passed for it.
    assert build_channel(scenario()) is None and engine_options(scenario()) == {}


def test_channel_changes_update_the_channel_and_mark_phases(tmp_path, capsys):
    text = (edit("[[change]]\n", '[[change]]\nstep = 10\nchannel = {loss = 0.5}\n\n'
                                 '[[change]]\nstep = 30\nchannel = {kind = "gilbert-elliott", '
                                 'good_to_bad = 0.1, bad_to_good = 0.5}\n\n[[change]]\n')
            + '[channel]\nkind = "bernoulli"\nloss = 0.1\n')
    s = scenario(text)
    assert s.change_steps == (10, 20, 30)
    timeline = [(step, section.to_dict()) for step, section in s.channels]
    assert timeline == [(0, {"kind": "bernoulli", "loss": 0.1}),
                        (10, {"kind": "bernoulli", "loss": 0.5}),
                        (30, {"kind": "gilbert-elliott", "good_to_bad": 0.1,
                              "bad_to_good": 0.5, "loss_good": 0.0, "loss_bad": 1.0})]
    channel = build_channel(s)
    assert [step for step, _ in channel] == [0, 10, 30]
    assert isinstance(channel[1][1], Bernoulli) and channel[1][1].loss.tolist() == [0.5]
    # A change of nothing but the channel is a phase boundary of the plant.
    plant = build_plant(s)
    assert plant.change_steps == (10, 20, 30)
    np.testing.assert_array_equal(plant.parameters(10).covariance, plant.parameters(0).covariance)
    # ... and of the scenario (one expected winner per phase).
    with pytest.raises(ConfigError, match="expect.winners: expected a list of 4 entries"):
        scenario(text + '[expect]\nwinners = ["tie", "tie", "tie"]\n')
    # The changed field is swept like any other, and re-validated.
    assert s.replace({"change.0.channel.loss": 0.7}).channels[1][1].options["loss"] == 0.7
    with pytest.raises(ConfigError, match=r"change\[0\]\.channel\.loss: expected a "
                                          r"probability"):
        s.replace({"change.0.channel.loss": 2.0})
    refused(tmp_path, capsys, edit("variance = 1.0\n", "variance = 1.0\nchannel = 3\n"),
            r"change\[0\]\.channel: expected a table, got int$")


def test_channel_changes_refused_for_plants_that_cannot_mark_a_phase(tmp_path, capsys):
    text = CARTPOLE + "[[change]]\nstep = 10\nchannel = {loss = 0.5}\n"
    refused(tmp_path, capsys, text, r"change\[0\]\.channel: channel changes need a linear "
                                    r"fleet .*dynamics.kind = 'cartpole'")


def test_reset_and_order_fields(tmp_path, capsys):
    s = scenario(edit("delta = 0.1\n", 'delta = 0.1\nreset = "zero"\n'))
    assert s.scenario.reset == "zero" and engine_options(s) == {"reset": "zero"}
    assert scenario().scenario.reset == "noise"
    refused(tmp_path, capsys, edit("delta = 0.1\n", 'delta = 0.1\nreset = "none"\n'),
            r"scenario\.reset: expected one of 'noise', 'zero', got 'none'$")
    if "order" in (policy_options("round-robin") or {}):
        order = scenario(edit('kind = "round-robin"\n',
                              'kind = "round-robin"\norder = "circular"\n'))
        assert order.policy[0].options == {"order": "circular"}


def test_summary_config_holds_channel_and_reset(tmp_path):
    config = run_config(tmp_path, BASE)
    assert config["channel"] == {"kind": "ideal"} and config["scenario"]["reset"] == "noise"


def test_channel_and_reset_reach_simulate(monkeypatch):
    """The wiring scenario -> records -> simulate, without running the engine."""
    seen = {}

    class Stop(Exception):
        pass

    def fake_simulate(plant, policies, **options):
        seen.update(options, plant=plant)
        raise Stop

    monkeypatch.setattr("commsched.experiments.runner.simulate", fake_simulate)
    text = (edit("delta = 0.1\n", 'delta = 0.1\nreset = "zero"\n',
                 edit("[[change]]\n", "[[change]]\nstep = 10\nchannel = {loss = [0, 0, 0, 0, "
                                      "0, 1]}\n\n[[change]]\n"))
            + '[channel]\nkind = "bernoulli"\nloss = 0.2\n')
    with pytest.raises(Stop):
        commsched.run(scenario(text))
    assert seen["reset"] == "zero"
    (start, first), (step, second) = seen["channel"]
    assert (start, step) == (0, 10) and seen["plant"].change_steps == (10, 20)
    assert first.loss.tolist() == [0.2] and second.loss.tolist() == [0, 0, 0, 0, 0, 1]


def test_sweep_over_the_channel_loss(tmp_path, monkeypatch):
    text = (BASE + '[channel]\nkind = "bernoulli"\nloss = 0.1\n'
            + '[sweep]\n[sweep.axes]\n"channel.loss" = [0.0, 0.5]\n')
    sweep = load_sweep(_write(tmp_path, text))
    assert [p.channel.options["loss"] for p in sweep.points] == [0.0, 0.5]
    with pytest.raises(ConfigError, match=r'sweep.axes."channel.loss" = 1.5: makes the '
                                          r"scenario invalid: channel.loss: expected a "
                                          r"probability"):
        load_sweep(_write(tmp_path, text.replace("[0.0, 0.5]", "[0.0, 1.5]")))
    seen = {}

    def fake_simulate(plant, policies, **options):
        seen.update(options)
        raise ConfigError("stop")

    from commsched.sweeps import compute_runs
    monkeypatch.setattr("commsched.sweeps.tasks.simulate", fake_simulate)
    with pytest.raises(ConfigError, match="stop"):
        compute_runs(sweep.points[1], 1, 0, 0, 2, sweep.runs_seed(1, 0))
    assert seen["channel"].loss.tolist() == [0.5]


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(text)
    return path


@needs_channels
def test_lossy_channel_runs_end_to_end(tmp_path):
    lossy = scenario(BASE + '[channel]\nkind = "bernoulli"\nloss = 1.0\n')
    ideal = commsched.run(scenario(), runs=8).summary()
    lost = commsched.run(lossy, runs=8).summary()
    assert lost["config"]["channel"] == {"kind": "bernoulli", "loss": 1.0}
    phase = lambda summary: summary["phases"][0]["mean_squared_error"]["round-robin"]["mean"]  # noqa: E731
    assert phase(lost) > phase(ideal)


@needs_reset
def test_zero_reset_runs_end_to_end():
    zero = commsched.run(scenario(edit("delta = 0.1\n", 'delta = 0.1\nreset = "zero"\n')),
                         runs=8).summary()
    noise = commsched.run(scenario(), runs=8).summary()
    mean = lambda summary: summary["phases"][0]["mean_squared_error"]["round-robin"]["mean"]  # noqa: E731
    assert zero["config"]["scenario"]["reset"] == "zero"
    assert mean(zero) < mean(noise)


@needs_order
def test_circular_round_robin_runs_end_to_end():
    s = scenario(edit('kind = "round-robin"\n', 'kind = "round-robin"\norder = "circular"\n'))
    assert s.policy[0].options == {"order": "circular"}
    assert commsched.run(s, runs=4).summary()["config"]["policy"][0]["order"] == "circular"
    with pytest.raises(ConfigError, match=r"policy\[0\]"):
        scenario(edit('kind = "round-robin"\n', 'kind = "round-robin"\norder = "spiral"\n'))


# -- the JSON Schema ---------------------------------------------------------------------------

def test_schema_file_is_in_sync_with_the_records():
    assert SCHEMA.read_text() == schema_text(), (
        "docs/scenario.schema.json is out of date: run python -m commsched.experiments.schema")


def test_schema_check_command(tmp_path, capsys):
    stale = tmp_path / "schema.json"
    stale.write_text("{}\n")
    assert schema_main(["--check", str(stale)]) == 1
    assert "out of date" in capsys.readouterr().err
    assert schema_main([str(stale)]) == 0 and schema_main(["--check", str(stale)]) == 0


def _validator():
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads(SCHEMA.read_text())
    jsonschema.Draft7Validator.check_schema(schema)
    return jsonschema.Draft7Validator(schema)


@pytest.mark.parametrize("path", sorted((ROOT / "examples").glob("*.toml")),
                         ids=lambda p: p.name)
def test_examples_validate_against_the_schema(path):
    errors = [f"{'.'.join(map(str, e.path))}: {e.message}"
              for e in _validator().iter_errors(tomllib.loads(path.read_text()))]
    assert not errors, errors
    if "[sweep]" in path.read_text():
        load_sweep(path)
    else:
        Scenario.from_file(path)


def test_schema_accepts_what_the_loader_writes_and_refuses_the_defects():
    validator = _validator()
    from commsched.experiments import experiment_names
    for name in experiment_names():
        assert not list(validator.iter_errors(get_experiment(name).to_dict())), name
    assert not list(validator.iter_errors(tomllib.loads(BASE)))
    for bad in (edit("variance = 0.1\n", 'variance = "0.01"\n'),
                edit('kind = "predictive"\n', 'kind = "predictive"\nfoo = 1\n'),
                edit("[network]\n", "[network]\ncolour = 1\n"),
                BASE + '[channel]\nkind = "bernoulli"\nlos = 0.1\n',
                edit("runs = 4\n", "runs = 0\n")):
        assert list(validator.iter_errors(tomllib.loads(bad))), bad
