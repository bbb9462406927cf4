"""The registry of named experiments (``commsched list``, ``commsched run NAME``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ..errors import ConfigError
from .scenario import Scenario

__all__ = ["ExperimentSpec", "experiment", "experiment_names", "get_experiment",
           "list_experiments"]


@dataclass(frozen=True)
class ExperimentSpec:
    """A registered experiment: a name, a one-line description and a scenario factory.

    Attributes
    ----------
    name : str
    description : str
    factory : callable
        Returns the experiment's frozen :class:`Scenario`.
    paper : bool
        Part of ``commsched reproduce``.
    """

    name: str
    description: str
    factory: Callable[[], Scenario]
    paper: bool = True


_EXPERIMENTS: dict[str, ExperimentSpec] = {}


def experiment(name: str, description: str, *, paper: bool = True
               ) -> Callable[[Callable[[], Scenario]], Callable[[], Scenario]]:
    """Register a scenario factory as the named experiment ``name``.

    Parameters
    ----------
    name : str
        Name for ``commsched run NAME``.
    description : str
        One line for ``commsched list``.
    paper : bool
        Whether ``commsched reproduce`` runs it.

    Examples
    --------
    >>> @experiment("my-fleet", "twenty noisy integrators", paper=False)  # doctest: +SKIP
    ... def my_fleet() -> Scenario:
    ...     return Scenario.from_dict({...})
    """
    def decorate(factory: Callable[[], Scenario]) -> Callable[[], Scenario]:
        _EXPERIMENTS[name] = ExperimentSpec(name, description, factory, paper)
        return factory
    return decorate


def experiment_names(*, paper_only: bool = False) -> tuple[str, ...]:
    """Names of the registered experiments, in registration order.

    Parameters
    ----------
    paper_only : bool
        Only the experiments that ``commsched reproduce`` runs.
    """
    return tuple(n for n, spec in _EXPERIMENTS.items() if spec.paper or not paper_only)


def list_experiments() -> tuple[ExperimentSpec, ...]:
    """All registered experiments."""
    return tuple(_EXPERIMENTS.values())


def get_experiment(name: str) -> Scenario:
    """The scenario of the experiment ``name``.

    Parameters
    ----------
    name : str
        A registered name (:func:`experiment_names`).

    Raises
    ------
    ConfigError
        For an unknown name, listing the known ones.
    """
    if name not in _EXPERIMENTS:
        known = ", ".join(_EXPERIMENTS) or "none"
        hint = (" (a scenario file is read with --config FILE, or load_scenario in Python)"
                if name.endswith(".toml") else "")
        raise ConfigError(f"experiment: unknown experiment {name!r}; expected one of "
                          f"{known}{hint}")
    return _EXPERIMENTS[name].factory()
