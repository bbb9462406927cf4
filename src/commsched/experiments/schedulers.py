"""Every scheduler of the library on one heterogeneous fleet, channel and seed.

Not part of the paper: the paper compares round-robin with predictive triggering and
leaves open schedules whose slots depend on the dynamics, contention access and other
criteria. This experiment puts them side by side on twenty systems, each with its own
stable random A, five of them disturbed (thirty times the nominal noise variance), over a
channel that loses 10% of the messages; at step 150 the first ten systems become ten times
noisier, so the schemes that use the models must re-plan. Every policy sees the same noise
and the same channel outcomes.
"""

from __future__ import annotations

from .registry import experiment
from .scenario import Scenario

#: The schedulers compared, in the figure's order: what each needs and costs is in the
#: README's scheduler table.
POLICIES = (
    {"kind": "round-robin"},
    {"kind": "predictive"},
    {"kind": "random-priority"},
    {"kind": "optimised-periodic"},
    {"kind": "max-age"},
    {"kind": "whittle"},
    {"kind": "aloha", "access_probability": 0.2},
    {"kind": "adaptive", "criterion": "simulation",
     "candidates": ["round-robin", "predictive", "optimised-periodic", "whittle"],
     "name": "adaptive-any"},
)


@experiment("schedulers",
            "Beyond the paper: every scheduler on 20 heterogeneous systems (own A each, 5 "
            "disturbed), 10% message loss, systems 0..9 noisier from step 150",
            paper=False)
def schedulers() -> Scenario:
    """Every scheduler on one heterogeneous fleet with a change and a lossy channel."""
    return Scenario.from_dict({
        "scenario": {"name": "schedulers",
                     "description": "Every scheduler of the library on one fleet: 20 "
                                    "systems with their own stable random A (U[-1, 1] "
                                    "entries), variance 0.01 and 0.3 for the last five; "
                                    "systems 0..9 to variance 0.1 at step 150; Bernoulli "
                                    "loss 0.1; K_per = 5, K_pred = 2.",
                     "systems": 20, "state_dim": 4, "steps": 300, "runs": 200, "seed": 1,
                     "delta": 0.1},
        "dynamics": {"kind": "random-uniform", "low": -1.0, "high": 1.0, "shared": False,
                     "stable": True},
        "noise": {"kind": "two-level", "variance": 0.01, "ratio": 30.0, "fraction": 0.25},
        "channel": {"kind": "bernoulli", "loss": 0.1},
        "change": [{"step": 150, "systems": list(range(10)), "variance": 0.1}],
        "network": {"slots_periodic": 5, "slots_predictive": 2},
        "policy": [dict(p) for p in POLICIES],
    })
