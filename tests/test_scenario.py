"""The scenario loader: defaults, dotted paths, round trips and plant building."""

from __future__ import annotations

import numpy as np
import pytest

from commsched import ConfigError, LinearFleet, Scenario, get_experiment
from commsched.experiments import build_plant
from commsched.experiments.scenario import draw_random_uniform


def _minimal(**sections):
    data = {"scenario": {"systems": 4, "state_dim": 2, "delta": 0.1},
            "network": {"slots_periodic": 2, "slots_predictive": 1}}
    data.update(sections)
    return data


def test_defaults_are_filled_and_round_trip():
    scenario = Scenario.from_dict(_minimal())
    assert scenario["scenario"]["steps"] == 300 and scenario["scenario"]["runs"] == 200
    assert [p["kind"] for p in scenario["policy"]] == ["round-robin", "predictive",
                                                       "adaptive", "adaptive"]
    again = Scenario.from_dict(scenario.to_dict())
    assert again.to_dict() == scenario.to_dict()


def test_replace_by_dotted_path_revalidates():
    scenario = get_experiment("paper-synthetic")
    smaller = scenario.replace({"network.slots_predictive": 1, "scenario.delta": 0.5,
                                "change.0.variance": 0.7})
    assert smaller.get("network.slots_predictive") == 1
    assert smaller.get("change.0.variance") == 0.7
    assert scenario.get("network.slots_predictive") == 2  # immutable original
    with pytest.raises(ConfigError, match="network.slots_periodic: expected fewer slots"):
        scenario.replace({"network.slots_periodic": 20})
    with pytest.raises(ConfigError, match="unknown section 'nework'"):
        scenario.replace({"nework.slots_periodic": 3})
    with pytest.raises(ConfigError, match="network.slots: unknown field"):
        scenario.replace({"network.slots": 3})


def test_random_uniform_stable_and_spectral_radius():
    rng = np.random.default_rng(0)
    dyn = {"low": -1.0, "high": 1.0, "shared": False, "stable": True, "spectral_radius": None}
    A = draw_random_uniform(dyn, 50, 4, rng)
    assert A.shape == (50, 4, 4)
    assert np.abs(np.linalg.eigvals(A)).max() < 1
    dyn.update(shared=True, stable=False, spectral_radius=1.2)
    A = draw_random_uniform(dyn, 50, 4, rng)
    assert A.shape == (4, 4)
    assert np.isclose(np.abs(np.linalg.eigvals(A)).max(), 1.2)


def test_paper_synthetic_plant_matches_design():
    scenario = get_experiment("paper-synthetic")
    plant = build_plant(scenario)
    assert isinstance(plant, LinearFleet)
    assert plant.change_steps == (100, 200)
    assert plant.A.shape == (4, 4) and np.abs(np.linalg.eigvals(plant.A)).max() < 1
    variances = [plant.parameters(k).covariance[:, 0, 0] for k in (0, 100, 200)]
    np.testing.assert_allclose(variances[0], 0.01)
    np.testing.assert_allclose(variances[1], [0.01] * 19 + [0.5])
    np.testing.assert_allclose(variances[2], [0.01] * 5 + [0.2] * 15)
    # The plant draw depends on the seed only, not on the number of runs.
    same = build_plant(scenario.replace({"scenario.runs": 3}))
    np.testing.assert_array_equal(same.A, plant.A)


def test_two_level_noise():
    scenario = Scenario.from_dict(_minimal(
        scenario={"systems": 10, "state_dim": 2, "delta": 0.1},
        noise={"kind": "two-level", "variance": 0.01, "ratio": 50.0, "fraction": 0.2}))
    variances = build_plant(scenario).parameters(0).covariance[:, 0, 0]
    np.testing.assert_allclose(variances, [0.01] * 8 + [0.5] * 2)
    with pytest.raises(ConfigError, match="noise.fraction: expected a fraction"):
        Scenario.from_dict(_minimal(noise={"kind": "two-level", "fraction": 1.5}))


def test_per_system_matrices_and_missing_fields():
    A = [np.eye(2).tolist(), (0.5 * np.eye(2)).tolist(), np.eye(2).tolist(), np.eye(2).tolist()]
    plant = build_plant(Scenario.from_dict(_minimal(dynamics={"kind": "matrices", "A": A})))
    assert plant.A.shape == (4, 2, 2)
    with pytest.raises(ConfigError, match=r"dynamics.A: expected 4 matrices"):
        Scenario.from_dict(_minimal(dynamics={"kind": "matrices", "A": A[:3]}))
    with pytest.raises(ConfigError, match="scenario.delta: required field is missing"):
        Scenario.from_dict({"scenario": {"systems": 4, "state_dim": 2},
                            "network": {"slots_periodic": 2, "slots_predictive": 1}})
    with pytest.raises(ConfigError, match="policy.horizon|invalid options"):
        Scenario.from_dict(_minimal(policy=[{"kind": "adaptive", "horizon": 1}]))
    with pytest.raises(ConfigError, match="unknown option|invalid options"):
        Scenario.from_dict(_minimal(policy=[{"kind": "predictive", "colour": "red"}]))
