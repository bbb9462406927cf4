"""Fleets of MuJoCo cart-poles under local LQR control (paper Sec. 4.2 and Sec. 3.3).

The state of one cart-pole, in SI units, in this order everywhere (logs, residuals,
identified matrices, estimation errors):

0. cart position, m, along the rail (+x), 0 at the controller's set point;
1. pole angle, rad, 0 upright, positive when the pole leans toward +x;
2. cart velocity, m/s;
3. pole angular velocity, rad/s.

The estimation error ``||e||^2`` is computed on this state as it is, without scaling.

Four modules, as in dm_control's split of physics and task:

:mod:`~commsched.systems.cartpole.model`
    the MuJoCo model: :class:`CartPoleConstants` (the physical constants of one
    cart-pole), the MJCF of one model holding many cart-poles (no contacts between them)
    and :class:`CartPolePhysics`, its wrapper with named accessors and stepping; every
    MuJoCo call of the package lives there;
:mod:`~commsched.systems.cartpole.report`
    what a simulation reports: :class:`BalanceReport` and :class:`PoleFellWarning`;
:mod:`~commsched.systems.cartpole.simulation`
    the simulation of a fleet's timeline
    (:class:`~commsched.systems.cartpole.simulation.Rollout`) and the least-squares
    identification of the closed loop of every phase
    (:func:`~commsched.systems.cartpole.simulation.identify_phase`, with its JSON report);
:mod:`~commsched.systems.cartpole.fleet`
    the controlled fleet, :class:`CartPoleFleet`, the
    :class:`~commsched.systems.base.Plant`: local LQR control with a sine added to the
    input, input noise, mass changes, the held-cart load disturbance, and the ``plant``
    section of ``summary.json`` that :meth:`CartPoleFleet.report` returns.

Why the estimators use an autonomous model: in the paper's setting (Fig. 1) the network
carries only states; the remote estimator predicts with ``xhat(k+1) = A xhat(k)`` (paper
eq. 2) and knows neither the sine nor the noise forces, which the paper adds "to make the
task for the remote state estimators more challenging". By default the identification fits
the same autonomous model, ``x(k+1) ~ A x(k)`` by least squares, as the paper describes;
the fitted ``A`` then also predicts part of the steady sine response (a sinusoid is the
solution of a linear recursion), and the rest of the sine and the noise end up in the
residual ``w(k)``. ``identify_with_sine=True`` instead fits ``x(k+1) ~ A x(k) + b s(k)``
with the logged sine force ``s``, which estimates the closed-loop matrix without that bias;
the estimators still predict with ``A`` alone, so the whole sine stays in ``w``.

Defaults (the paper gives no numbers; these were chosen so that every pole stays well inside
the angle bound, also on carts three times lighter): the classic cart-pole constants,
a 2 ms physics step, a 20 ms controller period, LQR weights ``Q = diag(1, 1, 0.1, 0.1)``,
``R = 0.1``, a 5 N sine at 1 Hz with a random phase per run and cart, 0.3 N force noise
per controller step and 250 settling steps (5 s) before step 0.
"""

from .fleet import (
    CartHold,
    CartPoleFleet,
    FleetMemo,
    MassChange,
    PhaseIdentification,
    Rollout,
    identify_phase,
)
from .model import (
    CART_POSITION,
    CART_VELOCITY,
    MAX_CARTS_PER_MODEL,
    POLE_ANGLE,
    POLE_ANGULAR_VELOCITY,
    STATE_DIM,
    STATE_LABELS,
    CartPoleConstants,
    CartPolePhysics,
)
from .report import BalanceReport, PoleFellWarning

__all__ = ["CART_POSITION", "CART_VELOCITY", "MAX_CARTS_PER_MODEL", "POLE_ANGLE",
           "POLE_ANGULAR_VELOCITY", "STATE_DIM", "STATE_LABELS", "BalanceReport", "CartHold",
           "CartPoleConstants", "CartPoleFleet", "CartPolePhysics", "FleetMemo", "MassChange",
           "PhaseIdentification", "PoleFellWarning", "Rollout", "identify_phase"]
