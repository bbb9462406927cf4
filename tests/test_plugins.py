"""Components of another package (tests/plugins/: a scheduler, a channel and a detection
method, each in one file), registered only through entry points, run from a TOML scenario
in both engines with no import by the user."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import scenario_text

import commsched as cs
from commsched.errors import ConfigError
from commsched.experiments import load_scenario
from commsched.registry import CHANNELS, DETECTORS, POLICIES

PLUGINS = Path(__file__).resolve().parent / "plugins"
MODULES = ("weighted_age", "fading_channel", "upper_cusum")

SCENARIO = scenario_text({
    "scenario": {"systems": 12, "state_dim": 2, "steps": 240, "runs": 40, "seed": 5,
                 "delta": 0.0},
    "dynamics": {"kind": "matrices", "A": [[0.9, 0.2], [0.0, 0.8]]},
    "noise": {"variance": 0.05},
    "change": [{"step": 120, "systems": [3, 4], "variance": 0.4}],
    "network": {"slots_periodic": 3, "slots_predictive": 2},
    "channel": {"kind": "fading", "base": 0.05, "slope": 0.25},
    "detection": {"method": "upper-cusum", "ratio": 4.0, "false_alarm_rate": 0.005,
                  "window": 30},
    "policy": [{"kind": "round-robin"},
               {"kind": "weighted-age", "weights": [1, 1, 1, 2, 2, 2, 1, 1, 1, 1, 1, 1]},
               {"kind": "weighted-age", "name": "weighted-age-detected",
                "changes": "detected"}]})


def _reload() -> None:
    for registry in (POLICIES, CHANNELS, DETECTORS):
        registry.reload_entry_points()


@pytest.fixture
def plugins():
    """The plugins' folder on the path (as if installed), the registries reading it; all
    gone again afterwards, so other tests see the built-in registries."""
    sys.path.insert(0, str(PLUGINS))
    _reload()
    yield
    sys.path.remove(str(PLUGINS))
    for name in MODULES:
        sys.modules.pop(name, None)
    _reload()


@pytest.fixture
def scenario_file(tmp_path):
    path = tmp_path / "plugins.toml"
    path.write_text(SCENARIO)
    return path


def test_the_kinds_are_known_from_the_entry_points_alone(plugins):
    assert "weighted-age" in cs.policies.policy_kinds()
    assert "fading" in cs.channels.channel_kinds()
    assert "upper-cusum" in cs.detection.detection_methods()
    assert not any(name in sys.modules for name in MODULES)     # loaded when used only
    assert cs.channels.channel_options("fading") == ("base", "slope")
    assert cs.policies.policy_budget("weighted-age") == ("slots_periodic",)


def test_the_plugins_run_from_a_scenario_in_both_engines(plugins, scenario_file,
                                                         monkeypatch):
    # The compiled engine however small the run (backend="auto" takes numpy below it).
    monkeypatch.setattr("commsched.pipeline.AUTO_COMPILED_MIN", 0)
    compiled = cs.run(load_scenario(scenario_file))
    monkeypatch.setenv("COMMSCHED_BACKEND", "numpy")
    reference = cs.run(load_scenario(scenario_file))
    assert compiled.engine == "numba" and reference.engine == "numpy"
    np.testing.assert_array_equal(compiled.transmissions, reference.transmissions)
    np.testing.assert_array_equal(compiled.delivered, reference.delivered)
    np.testing.assert_allclose(compiled.mean, reference.mean, rtol=1e-12, atol=0)
    summary = compiled.summary()
    assert summary["detection"] == reference.summary()["detection"]
    # The channel: the loss rate of the fading medium, 0.05 + 0.25 * mean(i / 11).
    assert summary["loss_rate"]["round-robin"] == pytest.approx(0.175, abs=0.02)
    # The detection method: one side only, calibrated by commsched's helpers.
    block = summary["detection"]["weighted-age-detected"]
    assert block["settings"]["method"] == "upper-cusum" and block["settings"]["ratio"] == 4.0
    assert block["calibration"]["threshold_low"] is None       # inf: the side never alarms
    assert block["calibration"]["reference_up"] == pytest.approx(
        2 * math.log(4.0) / (1 - 1 / 4.0))
    (change,) = block["changes"]
    assert change["detected_fraction"] > 0.8           # a variance 8 times larger


def test_options_of_the_plugins_are_checked_like_the_built_in_ones(plugins, scenario_file):
    text = scenario_file.read_text()
    bad_channel = scenario_file.with_name("bad_channel.toml")
    bad_channel.write_text(text.replace("slope = 0.25", "slope = 0.25\nreach = 3"))
    with pytest.raises(ConfigError, match=r"channel.reach: unknown option of a 'fading' "
                                          r"channel; expected one of: kind, base, slope"):
        load_scenario(bad_channel)
    bad_method = scenario_file.with_name("bad_method.toml")
    bad_method.write_text(text.replace("ratio = 4.0", "ratio = 4.0\nside = 1"))
    with pytest.raises(ConfigError, match=r"detection.side: unknown field; expected one of "
                                          r"method, .*, ratio"):
        load_scenario(bad_method)
    bad_policy = scenario_file.with_name("bad_policy.toml")
    bad_policy.write_text(text.replace("weights = [", "weight = ["))
    with pytest.raises(ConfigError, match=r"policy\[1\].weight: unknown option"):
        load_scenario(bad_policy)


def test_without_the_package_the_kinds_are_unknown(scenario_file):
    assert "weighted-age" not in cs.policies.policy_kinds()
    with pytest.raises(ConfigError,
                       match=r"policy\[1\].kind: expected one of .*got .weighted-age."):
        load_scenario(scenario_file)
