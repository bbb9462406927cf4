"""commsched: when to communicate in networked estimation under bandwidth constraints.

Implements and extends Baumann and Schön, "On the trade-off between event-based and
periodic state estimation under bandwidth constraints" (IFAC World Congress 2023).
"""

from . import bounds, channels
from .channels import Bernoulli, Channel, GilbertElliott, Ideal
from .engine import simulate
from .errors import CommschedError, ConfigError, DivergenceWarning
from .experiments import Scenario, get_experiment, load_scenario, run
from .policies import (
                       Policy,
                       PolicyContext,
                       Predictive,
                       RoundRobin,
                       ShapedPolicy,
                       check_policy,
                       make_policy,
                       register_policy,
)
from .policies.adaptive import Adaptive
from .results import SimulationResult, load
from .systems import Change, Gust, LinearFleet, Plant, SystemParameters
from .version import __version__

__all__ = [
    "Adaptive",
    "Bernoulli",
    "Change",
    "Channel",
    "CommschedError",
    "ConfigError",
    "DivergenceWarning",
    "GilbertElliott",
    "Gust",
    "Ideal",
    "LinearFleet",
    "Plant",
    "Policy",
    "PolicyContext",
    "Predictive",
    "RoundRobin",
    "Scenario",
    "ShapedPolicy",
    "SimulationResult",
    "SystemParameters",
    "__version__",
    "bounds",
    "channels",
    "check_policy",
    "get_experiment",
    "load",
    "load_scenario",
    "make_policy",
    "register_policy",
    "run",
    "simulate",
]
