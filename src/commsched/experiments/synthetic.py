"""The paper's synthetic example (Sec. 4.1), in two readings (``docs/semantics.md``, Sec. 5).

The text describes round-robin and predictive triggering as similar at first, predictive
better after one system becomes noisy (step 100) and round-robin better after fifteen
systems become noisier (step 200). Read literally, the printed parameters make the noise
*decrease* (variance 1 -> 0.5 -> 0.2), and round-robin wins every phase. The reading that
reproduces the described behaviour starts from a small variance, 0.01, and uses a stable
shared A. Both are shipped; ``paper-synthetic`` is the reproducing one.
"""

from __future__ import annotations

from .registry import experiment
from .scenario import DEFAULT_POLICIES, Scenario

_CLAIM = ("phase 1 (steps 0-99): round-robin and predictive close; phase 2 (100-199): "
          "predictive lower; phase 3 (200-299): round-robin lower; the adaptive scheme "
          "follows the better one (paper Sec. 4.1, Fig. 2)")


#: The adaptive scheme without the oracle. Its criterion runs for every run whose models
#: change, so it simulates fewer and shorter replicates than the oracle's (the schemes'
#: differences here are large enough for them).
DETECTED_ADAPTIVE = {"kind": "adaptive", "criterion": "simulation", "changes": "detected",
                     "runs": 5, "horizon": 60}
#: The default detection: the estimators take a provisional model at each alarm, and a
#: 50-step window re-identifies it.
_DETECTION = {"method": "cusum", "false_alarm_rate": 1e-3}


def _synthetic(name: str, description: str, *, variance: float, stable: bool,
               last_group: list[int]) -> Scenario:
    return Scenario.from_dict({
        "scenario": {"name": name, "description": description, "systems": 20,
                     "state_dim": 4, "steps": 300, "runs": 500, "seed": 1, "delta": 0.1},
        "dynamics": {"kind": "random-uniform", "low": -1.0, "high": 1.0, "shared": True,
                     "stable": stable},
        "noise": {"variance": variance},
        "change": [{"step": 100, "systems": [19], "variance": 0.5},
                   {"step": 200, "systems": last_group, "variance": 0.2}],
        "network": {"slots_periodic": 5, "slots_predictive": 2},
        "policy": [*DEFAULT_POLICIES, DETECTED_ADAPTIVE],
        "detection": _DETECTION,
        "expect": {"winners": ["tie", "predictive", "round-robin"], "claim": _CLAIM},
    })


@experiment("paper-synthetic",
            "Sec. 4.1, reproducing reading: 20 systems, variance 0.01, system 19 -> 0.5 at "
            "step 100, systems 5..19 -> 0.2 at step 200, stable shared A")
def paper_synthetic() -> Scenario:
    """The reading of Sec. 4.1 that reproduces the paper's described behaviour."""
    return _synthetic(
        "paper-synthetic",
        "Paper Sec. 4.1, reproducing reading: initial variance 0.01 "
        "(not 1), system 19 to 0.5 at step 100, systems 5..19 to 0.2 at step 200, one "
        "shared A with U[-1,1] entries redrawn until its spectral radius is below 1.",
        variance=0.01, stable=True, last_group=list(range(5, 20)))


@experiment("paper-synthetic-literal",
            "Sec. 4.1 read literally: variance 1, system 19 -> 0.5 at step 100, systems "
            "4..19 (paper i >= 5) -> 0.2 at step 200, unconstrained shared A")
def paper_synthetic_literal() -> Scenario:
    """Sec. 4.1 with the printed parameters; it does not reproduce the described figure."""
    return _synthetic(
        "paper-synthetic-literal",
        "Paper Sec. 4.1 read literally: variance 1 for all, sigma_N = 0.5 at step 100, "
        "sigma_i = 0.2 for paper-i >= 5 (0-based 4..19) at step 200, one shared A with "
        "U[-1,1] entries and no stability constraint. The noise decreases, so this reading "
        "is not expected to show the paper's pattern.",
        variance=1.0, stable=False, last_group=list(range(4, 20)))
