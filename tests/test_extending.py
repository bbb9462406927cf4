"""docs/extending.md: its code blocks run as they stand, in both engines, and the new
components work from a scenario file like the built-in ones."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import commsched as cs
from commsched.errors import ConfigError

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "extending.md"


@pytest.fixture(scope="module")
def guide():
    """The namespace left by running the guide's Python blocks in order; the kinds they
    register are removed again afterwards, so other tests see the built-in registries."""
    from commsched.registry import CHANNELS, DETECTORS, POLICIES
    registries = (POLICIES, CHANNELS, DETECTORS)
    before = [set(registry.kinds()) for registry in registries]
    namespace: dict = {}
    blocks = re.findall(r"```python\n(.*?)```", GUIDE.read_text(), flags=re.S)
    assert len(blocks) == 4
    for block in blocks:
        exec(compile(block, str(GUIDE), "exec"), namespace)     # noqa: S102
    yield namespace
    for registry, kinds in zip(registries, before, strict=True):
        for kind in set(registry.kinds()) - kinds:
            registry.unregister(kind)


def test_guide_runs_in_both_engines(guide):
    assert guide["fast"].engine == "numba"
    assert guide["reference"].engine == "numpy"
    np.testing.assert_allclose(guide["fast"].mean, guide["reference"].mean, rtol=1e-12)
    rates = guide["summary"]["loss_rate"]
    assert 0.2 < rates["round-robin"] < 0.35       # mean of 1 - exp(-d / 10), d in 0..8


def test_guide_components_pass_the_contract_and_load_from_a_scenario(guide):
    policy = guide["OldestFirst"](3, 0.1)
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=0.1, systems=12)
    cs.check_policy(policy, cs.PolicyContext(plant=fleet, runs=3, steps=50))
    assert "oldest-first" in cs.policies.policy_kinds()
    assert "distance-loss" in cs.channels.channel_kinds()
    scenario = cs.Scenario.from_dict({
        "scenario": {"systems": 12, "state_dim": 2, "steps": 80, "runs": 20, "delta": 0.0},
        "dynamics": {"kind": "matrices", "A": (0.95 * np.eye(2)).tolist()},
        "noise": {"variance": 0.05},
        "network": {"slots_periodic": 3, "slots_predictive": 2},
        "channel": {"kind": "distance-loss", "distances": list(range(12))},
        "policy": [{"kind": "round-robin"}, {"kind": "oldest-first"}]})
    with pytest.MonkeyPatch.context() as patch:
        # The compiled engine however small the run (backend="auto" takes numpy below it).
        patch.setattr("commsched.pipeline.AUTO_COMPILED_MIN", 0)
        result = cs.run(scenario)
    assert result.engine == "numba"
    assert result.summary()["loss_rate"]["oldest-first"] > 0.1
    with pytest.raises(ConfigError, match=r"channel.reach: expected a number|channel.rech"):
        cs.Scenario.from_dict({**scenario.to_dict(), "channel": {
            "kind": "distance-loss", "distances": list(range(12)), "rech": 3}})
    with pytest.raises(ConfigError, match=r"channel.distances: expected 12 distances"):
        cs.Scenario.from_dict({**scenario.to_dict(), "channel": {
            "kind": "distance-loss", "distances": [1, 2]}})


def test_oldest_first_equals_round_robin_on_identical_systems(guide, helpers):
    """Greedy oldest-first is round-robin in disguise on a symmetric fleet at delta = 0
    (after the start-up tie): the same long-run error within Monte-Carlo error."""
    fleet = cs.LinearFleet(0.95 * np.eye(2), covariance=0.05, systems=9,
                           changes=[cs.Change(step=30)])
    result = cs.simulate(fleet, [cs.RoundRobin(3, 0.0), guide["OldestFirst"](3, 0.0)],
                         runs=2000, steps=200, seed=3)
    per_run = result.phase_run_mean[:, :, 1]
    difference = per_run[0] - per_run[1]
    helpers.assert_within(difference.mean(), 0.0,
                          difference.std(ddof=1) / np.sqrt(difference.size),
                          "round-robin minus oldest-first")


def test_guide_detection_method_runs_in_both_engines(guide):
    """The one-sided CUSUM of the guide: its lower side never alarms, and both engines
    raise the same alarms with it."""
    from commsched.detection import DetectionSettings
    fleet = cs.LinearFleet(0.9 * np.eye(4), covariance=0.05, systems=10,
                           changes=[cs.Change(step=60, systems=[2], variance=0.4)])
    settings = DetectionSettings(method="upper-only", false_alarm_rate=0.01, window=20)
    # (Beside it a predictive policy that knows the change: the kernels of the paper's
    # experiment.)
    policies = [cs.policies.detected(cs.RoundRobin(3, 0.0)), cs.Predictive(2, 0.0)]
    fast, reference = (cs.simulate(fleet, policies, runs=30, steps=150, seed=2,
                                   detection=settings, backend=backend)
                       for backend in ("numba", "numpy"))
    assert fast.engine == "numba" and reference.engine == "numpy"
    np.testing.assert_array_equal(fast.transmissions, reference.transmissions)
    block = fast.summary()["detection"]["round-robin-detected"]
    assert block == reference.summary()["detection"]["round-robin-detected"]
    assert block["calibration"]["threshold_low"] is None           # never alarms
    assert block["changes"][0]["detected_fraction"] > 0.8
