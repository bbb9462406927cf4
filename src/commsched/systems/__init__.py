"""Plants: fleets of systems whose states the remote estimators track."""

from .base import Plant, SystemParameters, noise_factor
from .gusts import Gust
from .linear import Change, LinearFleet

__all__ = ["Change", "Gust", "LinearFleet", "Plant", "SystemParameters", "noise_factor"]

# MuJoCo cart-pole fleets (mujoco itself is imported only when a model is built).
from .cartpole import (
                       BalanceReport,
                       CartHold,
                       CartPoleConstants,
                       CartPoleFleet,
                       CartPolePhysics,
                       MassChange,
                       PoleFellWarning,
)

__all__ += ["BalanceReport", "CartHold", "CartPoleConstants", "CartPoleFleet",
            "CartPolePhysics", "MassChange", "PoleFellWarning"]
