"""Plants: fleets of systems whose states the remote estimators track."""

from .base import Plant, SystemParameters, noise_factor
from .linear import Change, LinearFleet

__all__ = ["Change", "LinearFleet", "Plant", "SystemParameters", "noise_factor"]
