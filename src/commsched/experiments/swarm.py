"""A swarm hit by gusts: how many systems a disturbance may hit before periodic wins.

Sixty alike drones, each a discretised double integrator (position and velocity, step
0.1 s) under local feedback ``u = -(p + v)``, share a network with the paper's ratios:
``K_per = N / 4`` (15 slots for round-robin, as 5 of 20 in the paper) and
``K_pred = 0.4 K_per`` (6, as 2 of 5). The noise is small against the threshold, so
predictive triggering is the better scheme between gusts. Gusts of ten times the noise
variance, 20 steps each, hit 6, 15, 30 and then all 60 drones (drawn per run), 40 steps
apart; the paper's discussion expects periodic triggering to win once a gust hits enough
of the swarm. ``commsched robustness swarm-gust`` finds that number, the breadth index.
"""

from __future__ import annotations

from .registry import experiment
from .scenario import Scenario

#: Local feedback of each drone: x = (p, v), v(k+1) = v + dt (-p - v), p(k+1) = p + dt v.
_STEP = 0.1
_A = [[1.0, _STEP], [-_STEP, 1.0 - _STEP]]
_SYSTEMS = 60
#: Gusts: (first step, drones hit); each lasts 20 steps with ten times the noise variance.
_GUSTS = ((40, 6), (100, 15), (160, 30), (220, 60))


@experiment("swarm-gust",
            "60 alike drones (double integrators under local feedback), K_per = 15, "
            "K_pred = 6; gusts of 10x the noise hit 6, 15, 30, then all 60 of them",
            paper=False)
def swarm_gust() -> Scenario:
    """The swarm of the paper's discussion under gusts of growing breadth."""
    return Scenario.from_dict({
        "scenario": {"name": "swarm-gust",
                     "description": "60 alike drones, double integrators under local "
                                    "feedback u = -(p + v), dt = 0.1; gusts of 10x the "
                                    "noise variance for 20 steps hit 6, 15, 30 and 60 "
                                    "drones drawn per run, at steps 40, 100, 160, 220.",
                     "systems": _SYSTEMS, "state_dim": 2, "steps": 300, "runs": 200,
                     "seed": 1, "delta": 0.1},
        "dynamics": {"kind": "matrices", "A": _A},
        "noise": {"variance": 0.016},
        "gust": [{"step": step, "duration": 20, "scale": 10.0, "count": count}
                 for step, count in _GUSTS],
        "network": {"slots_periodic": 15, "slots_predictive": 6},
        "policy": [{"kind": "round-robin"}, {"kind": "predictive"},
                   {"kind": "adaptive", "criterion": "simulation"},
                   {"kind": "adaptive", "criterion": "robust", "gust_scale": 10.0,
                    "gust_duration": 20},
                   {"kind": "adaptive", "criterion": "simulation", "changes": "detected",
                    "runs": 5, "horizon": 60}],
    })
