"""Named experiments, the TOML scenario format and the end-to-end runner.

Experiment modules register themselves on import: add new ones to ``_EXPERIMENT_MODULES``.
"""

from importlib import import_module

from .registry import ExperimentSpec, experiment, experiment_names, get_experiment, list_experiments
from .runner import analyse_model, compare_schemes, paper_check, run
from .scenario import (
    Scenario,
    build_channel,
    build_plant,
    build_policies,
    engine_options,
    load_scenario,
    plant_kinds,
    register_plant,
)

_EXPERIMENT_MODULES = ("synthetic", "cartpole", "schedulers", "swarm")

for _module in _EXPERIMENT_MODULES:
    try:
        import_module(f"{__name__}.{_module}")
    except ModuleNotFoundError as _exc:  # an optional experiment module not written yet
        if _exc.name != f"{__name__}.{_module}":
            raise

__all__ = [
    "ExperimentSpec",
    "Scenario",
    "analyse_model",
    "build_channel",
    "build_plant",
    "build_policies",
    "compare_schemes",
    "engine_options",
    "experiment",
    "experiment_names",
    "get_experiment",
    "list_experiments",
    "load_scenario",
    "paper_check",
    "plant_kinds",
    "register_plant",
    "run",
]
