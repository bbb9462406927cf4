"""The README's figure captions quote what the current code computes.

``python -m docs.figures`` runs every figure's computation (a few minutes), writes
``docs/images/*.png`` and ``docs/images/numbers.json`` and renders the captions into the
README. These tests check, in about 15 s:

* the README's caption blocks are exactly what ``numbers.json`` renders to (every quoted
  number, and every "lower"/"higher"/"close", comes from ``numbers.json``);
* ``numbers.json`` matches a fresh run at the same settings for paper-synthetic (all its
  numbers) and for the cart-pole run with the sine fitted (20 runs); for the sweep, the
  quoted counts follow from the stored cell table, and three cells of it are recomputed
  afresh with the sweep's own seeds.

paper-cartpole (50 runs) and mager-disturbance (50 runs) take too long for the suite:
``COMMSCHED_FIGURES_FULL=1`` adds their fresh runs here, and ``python -m docs.figures
--check`` rechecks everything, the whole sweep included.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HINT = "run `python -m docs.figures` to regenerate the figures, numbers and captions"


def _load_script():
    # docs/ belongs to the repository, not to the installed package.
    spec = importlib.util.spec_from_file_location("docs_figures", ROOT / "docs" / "figures.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


figures = _load_script()


@pytest.fixture(scope="module")
def stored() -> dict:
    numbers = json.loads(figures.NUMBERS.read_text())
    numbers.pop("about")
    return numbers


def test_readme_captions_are_what_the_stored_numbers_render_to(stored):
    quoted = figures.readme_captions(figures.README.read_text())
    rendered = figures.render_captions(stored)
    assert set(rendered) == set(figures.CAPTIONS), "numbers.json lacks a computation"
    for name, text in rendered.items():
        assert quoted.get(name) == text, f"README caption {name!r} differs: {HINT}"


def test_every_image_comes_from_the_script_and_the_readme_shows_only_those():
    made = {f.image for f in figures.FIGURES.values() if f.image}
    assert {p.name for p in figures.IMAGES.glob("*.png")} == made
    shown = set(re.findall(r"\(docs/images/([\w.-]+\.png)\)", figures.README.read_text()))
    assert shown <= made


def test_paper_synthetic_numbers_match_a_fresh_run(stored):
    fresh = figures.compute(["paper-synthetic"], None, log=lambda message: None)
    problems = figures.differences(stored["paper-synthetic"], fresh["paper-synthetic"])
    assert not problems, f"{problems[:5]}: {HINT}"


def test_cartpole_with_the_sine_fitted_matches_a_fresh_run(stored):
    """20 runs: predictive lower before the change, higher after it (the caption says
    what the numbers say)."""
    fresh = figures.compute(["cartpole-sine"], None, log=lambda message: None)
    # The detection's numbers depend on the CPU (figures.CPU_TOLERANCES says why and how
    # much); everything else is compared to 1e-9.
    problems = figures.differences(stored["cartpole-sine"], fresh["cartpole-sine"],
                                   tolerant=figures.tolerances("cartpole-sine"))
    assert not problems, f"{problems[:5]}: {HINT}"


@pytest.mark.skipif(not os.environ.get("COMMSCHED_FIGURES_FULL"),
                    reason="paper-cartpole and mager-disturbance take about a minute; "
                           "set COMMSCHED_FIGURES_FULL=1")
@pytest.mark.parametrize("key", ["paper-cartpole", "mager-disturbance"])
def test_cartpole_figures_match_a_fresh_run(stored, key):
    fresh = figures.compute([key], None, log=lambda message: None)
    problems = figures.differences(stored[key], fresh[key], tolerant=figures.tolerances(key))
    assert not problems, f"{problems[:5]}: {HINT}"


def test_sweep_counts_follow_from_the_stored_cells(stored):
    sweep = stored["sweep-heterogeneity"]
    counts = figures._counts(sweep["cell_table"])
    assert {k: sweep[k] for k in counts} == counts
    # docs/sweeps.md shows the console line of the same sweep.
    line = (f"phase 0: predictive better in {sweep['predictive_better']} of "
            f"{sweep['cells']} cells, round-robin in {sweep['round_robin_better']}, not "
            f"significant in {sweep['not_significant']}; bound criterion picks predictive "
            f"in {sweep['bound_picks_predictive']}, simulation criterion in "
            f"{sweep['simulation_picks_predictive']}")
    assert line in (ROOT / "docs" / "sweeps.md").read_text()


def test_sweep_cells_match_a_fresh_computation(stored):
    """Three cells of different kinds (the bound criterion picks predictive; predictive
    better; round-robin better), each simulated again with the sweep's seeds for its
    grid point and chunks."""
    cells = stored["sweep-heterogeneity"]["cell_table"]

    def first(condition):
        return next(c["point"] for c in cells if condition(c))

    points = sorted({
        first(lambda c: c["bound_choice"] == "predictive"),
        first(lambda c: c["winner"] == "predictive" and c["bound_choice"] != "predictive"),
        first(lambda c: c["winner"] == "round-robin"),
    })
    fresh = figures.sweep_cells(points)
    expected = [c for c in cells if c["point"] in points]
    problems = figures.differences(expected, fresh)
    assert not problems, f"{problems[:5]}: {HINT}"


def test_schedulers_numbers_match_a_fresh_run(stored):
    fresh = figures.compute(["schedulers"], None, log=lambda message: None)
    problems = figures.differences(stored["schedulers"], fresh["schedulers"])
    assert not problems, f"{problems[:5]}: {HINT}"


def test_scheduler_map_counts_follow_from_the_stored_cells_and_cells_recompute(stored):
    sweep = stored["sweep-schedulers"]
    counts = figures._best_counts(sweep["cell_table"])
    assert {k: sweep[k] for k in counts} == counts
    cells = sweep["cell_table"]
    # The first cell of each of the two most frequent winners, simulated again.
    leaders = list(sweep["best"])[:2]
    points = sorted({next(c["point"] for c in cells if c["best"] == name) for name in leaders})
    fresh = figures.sweep_cells(points, figures.SCHEDULERS_SWEEP_FILE)
    problems = figures.differences([c for c in cells if c["point"] in points], fresh)
    assert not problems, f"{problems[:5]}: {HINT}"


def test_swarm_gust_numbers_match_a_fresh_run(stored):
    """The swarm's breadth index (200 runs per gust size) and its run (50 runs)."""
    fresh = figures.compute(["swarm-gust"], None, log=lambda message: None)
    problems = figures.differences(stored["swarm-gust"], fresh["swarm-gust"])
    assert not problems, f"{problems[:5]}: {HINT}"


def test_differences_name_what_changed():
    assert figures.differences({"a": [1.0, "x"]}, {"a": [1.0 + 1e-12, "x"]}) == []
    assert figures.differences({"a": [1.0]}, {"a": [1.1]}) == [
        "a.0: stored 1.0 != fresh 1.1"]
    assert figures.differences({"a": 1}, {"b": 1}) == ["a: only in stored", "b: only in fresh"]
    tolerant = (("*.rate", 0.05),)
    assert figures.differences({"x": {"rate": 2.0, "n": 160}}, {"x": {"rate": 2.06, "n": 157}},
                               tolerant=tolerant) == ["x.n: stored 160 != fresh 157"]
    assert figures.differences({"x": {"rate": 2.0}}, {"x": {"rate": 2.2}},
                               tolerant=tolerant) == ["x.rate: stored 2.0 != fresh 2.2"]


def test_the_paper_experiments_adapt_without_the_oracle(stored):
    """paper-synthetic (500 runs) and paper-cartpole (50 runs), as stored (and checked
    against fresh runs above): every change detected for the changed systems in at least
    95% (synthetic) and 90% (cart-poles) of runs; without the oracle the synthetic error
    stays within 10% of the oracle adaptive's in every phase, and after the cart-poles'
    change the detecting policy keeps predictive triggering's advantage over round-robin."""
    synthetic = stored["paper-synthetic"]
    for change in synthetic["detection"]["adaptive-detected"]["changes"]:
        assert change["min_detected_fraction"] >= 0.95, change
        assert change["mean_delay"] >= 1
    for j in range(len(synthetic["phases"])):
        ratio = figures._phase(synthetic, j, "adaptive-detected") \
            / figures._phase(synthetic, j, "adaptive-simulation")
        assert ratio <= 1.10, (j, ratio)
    cartpole = stored["paper-cartpole"]
    (change,) = cartpole["detection"]["adaptive-detected"]["changes"]
    assert change["systems"] == [15, 16, 17, 18, 19]
    assert change["min_detected_fraction"] >= 0.90, change
    after = {name: figures._phase(cartpole, 1, name)
             for name in ("adaptive-detected", "round-robin", "predictive")}
    assert after["adaptive-detected"] < after["round-robin"], after


def test_detection_map_counts_follow_from_the_stored_cells_and_cells_recompute(stored):
    sweep = stored["sweep-detection"]
    counts = figures._detection_counts(sweep["cell_table"])
    assert {k: sweep[k] for k in counts} == counts
    cells = sweep["cell_table"]
    # The cells of the shortest and of the longest mean delay, simulated again.
    fastest = min(cells, key=lambda c: c["detection_delay"])["point"]
    slowest = max(cells, key=lambda c: c["detection_delay"])["point"]
    points = sorted({fastest, slowest})
    fresh = figures.sweep_cells(points, figures.DETECTION_SWEEP_FILE)
    problems = figures.differences([c for c in cells if c["point"] in points], fresh)
    assert not problems, f"{problems[:5]}: {HINT}"
