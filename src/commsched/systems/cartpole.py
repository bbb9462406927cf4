"""Fleets of MuJoCo cart-poles under local LQR control (paper Sec. 5.2 and Sec. 3.3).

The state of one cart-pole, in SI units, in this order everywhere (logs, residuals,
identified matrices, estimation errors):

0. cart position, m, along the rail (+x), 0 at the controller's set point;
1. pole angle, rad, 0 upright, positive when the pole leans toward +x;
2. cart velocity, m/s;
3. pole angular velocity, rad/s.

The estimation error ``||e||^2`` is computed on this state as it is, without scaling.

Layers, as in dm_control's split of physics and task:

:class:`CartPoleConstants`
    the physical constants of one cart-pole;
:class:`CartPolePhysics`
    one MuJoCo model holding many cart-poles (no contacts between them), with named
    accessors; every MuJoCo call of the package lives in this module;
:class:`CartPoleFleet`
    the :class:`~commsched.systems.base.Plant`: local LQR control with a sine added to the
    input, input noise, mass changes, the held-cart load disturbance, least-squares
    identification of the closed loop and the balance check.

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

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..errors import ConfigError, check_int, check_real
from ..identification import LinearFit, fit_transition, one_step_residuals, residual_statistics
from .base import SystemParameters

__all__ = ["BalanceReport", "CartHold", "CartPoleConstants", "CartPoleFleet",
           "CartPolePhysics", "MassChange", "PoleFellWarning", "STATE_LABELS"]

#: Names and units of the state components, in state order.
STATE_LABELS: tuple[str, ...] = ("cart position [m]", "pole angle [rad]",
                                 "cart velocity [m/s]", "pole angular velocity [rad/s]")
CART_POSITION, POLE_ANGLE, CART_VELOCITY, POLE_ANGULAR_VELOCITY = range(4)
STATE_DIM = 4

#: Compiling an MJCF model grows faster than linearly in its size (0.26 s for 1000
#: cart-poles, 1.5 s for 2000, 12 s for 5000 on the development machine), so a simulation
#: of more carts is split into models of whole runs with at most this many carts each.
MAX_CARTS_PER_MODEL = 1000

#: Steps of input noise drawn in one call; the stream does not depend on it.
_NOISE_BLOCK = 32


class PoleFellWarning(RuntimeWarning):
    """A pole left the stated angle bound: that run's errors are not a balanced cart's."""


# -- physics ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class CartPoleConstants:
    """Physical constants of one cart-pole (defaults: the classic Barto-Sutton cart-pole).

    Attributes
    ----------
    cart_mass : float
        Mass of the cart, kg.
    pole_mass : float
        Mass of the pole, kg.
    pole_half_length : float
        Distance from the hinge to the pole's centre of mass, m; the pole is a uniform
        rod of length ``2 * pole_half_length``.
    gravity : float
        Gravitational acceleration, m/s^2.
    cart_damping : float
        Viscous friction of the slider, N s/m.
    pole_damping : float
        Viscous friction of the hinge, N m s/rad.
    """

    cart_mass: float = 1.0
    pole_mass: float = 0.1
    pole_half_length: float = 0.5
    gravity: float = 9.81
    cart_damping: float = 0.0
    pole_damping: float = 0.0

    def __post_init__(self) -> None:
        for name in ("cart_mass", "pole_mass", "pole_half_length", "gravity"):
            object.__setattr__(self, name, check_real(f"constants.{name}", getattr(self, name),
                                                      minimum=0.0, strict=True))
        for name in ("cart_damping", "pole_damping"):
            object.__setattr__(self, name, check_real(f"constants.{name}", getattr(self, name),
                                                      minimum=0.0))

    @property
    def pole_inertia(self) -> float:
        """Moment of inertia of the pole about its centre of mass, kg m^2 (uniform rod)."""
        return self.pole_mass * (2 * self.pole_half_length) ** 2 / 12


def _mjcf(count: int, constants: CartPoleConstants, timestep: float,
          cart_masses: np.ndarray) -> str:
    """MJCF text of ``count`` independent cart-poles side by side (y spacing is cosmetic)."""
    c = constants
    length = 2 * c.pole_half_length
    inertia = c.pole_inertia
    # The cart's rotational inertia never matters (it only slides); MuJoCo needs it > 0.
    bodies, motors = [], []
    for i in range(count):
        bodies.append(
            f'<body name="cart_{i}" pos="0 {i * 0.5:.1f} 0">'
            f'<joint name="slider_{i}" type="slide" axis="1 0 0" damping="{c.cart_damping!r}"/>'
            f'<inertial pos="0 0 0" mass="{float(cart_masses[i])!r}" '
            'diaginertia="0.01 0.01 0.01"/>'
            '<geom type="box" size="0.2 0.1 0.05" mass="0"/>'
            f'<body name="pole_{i}">'
            f'<joint name="hinge_{i}" type="hinge" axis="0 1 0" damping="{c.pole_damping!r}"/>'
            f'<inertial pos="0 0 {c.pole_half_length!r}" mass="{c.pole_mass!r}" '
            f'diaginertia="{inertia!r} {inertia!r} {1e-6 * inertia!r}"/>'
            f'<geom type="capsule" fromto="0 0 0 0 0 {length!r}" size="0.02" mass="0"/>'
            '</body></body>')
        motors.append(f'<motor name="motor_{i}" joint="slider_{i}" gear="1"/>')
    return (
        '<mujoco model="cartpole-fleet">'
        f'<option timestep="{timestep!r}" gravity="0 0 {-c.gravity!r}">'
        # No contacts at all: carts never touch each other (nor a floor; there is none).
        '<flag contact="disable"/></option>'
        '<default><geom contype="0" conaffinity="0"/></default>'
        f'<worldbody>{"".join(bodies)}</worldbody>'
        f'<actuator>{"".join(motors)}</actuator>'
        '</mujoco>')


def _regular(addresses: np.ndarray) -> slice | np.ndarray:
    """A slice for an arithmetic progression (numpy views, no gather), else the indices."""
    if addresses.size > 1:
        step = int(addresses[1] - addresses[0])
        if step > 0 and np.array_equal(addresses, addresses[0] + step * np.arange(addresses.size)):
            return slice(int(addresses[0]), int(addresses[-1]) + 1, step)
    elif addresses.size == 1:
        return slice(int(addresses[0]), int(addresses[0]) + 1)
    return addresses


class CartPolePhysics:
    """One MuJoCo model and data holding ``count`` independent cart-poles.

    Each cart-pole is a body on a slide joint (the cart, driven by a motor) carrying a body
    on a hinge joint (the pole). Contacts are disabled, so the carts share a model but never
    interact: one ``mj_step`` advances all of them, which is what makes large Monte-Carlo
    fleets cheap (DESIGN Sec. 8).

    Parameters
    ----------
    count : int
        Number of cart-poles.
    constants : CartPoleConstants
    timestep : float
        Physics time step, s.
    cart_masses : array_like, shape (count,), optional
        Cart masses at compile time (default ``constants.cart_mass``).
    """

    def __init__(self, count: int, constants: CartPoleConstants, timestep: float,
                 cart_masses: Any = None) -> None:
        import mujoco
        self._mujoco = mujoco
        self.count = check_int("count", count, minimum=1)
        timestep = check_real("timestep", timestep, minimum=0.0, strict=True)
        self.constants = constants
        masses = np.full(count, constants.cart_mass) if cart_masses is None else \
            np.broadcast_to(np.asarray(cart_masses, dtype=float), (count,))
        self.model = mujoco.MjModel.from_xml_string(_mjcf(count, constants, timestep, masses))
        self.data = mujoco.MjData(self.model)

        def ids(kind: Any, prefix: str) -> np.ndarray:
            return np.array([mujoco.mj_name2id(self.model, kind, f"{prefix}_{i}")
                             for i in range(count)])

        joint, body = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY
        slider, hinge = ids(joint, "slider"), ids(joint, "hinge")
        self._cart_body = ids(body, "cart")
        self._motor = _regular(ids(mujoco.mjtObj.mjOBJ_ACTUATOR, "motor"))
        self._slider_dof = self.model.jnt_dofadr[slider]
        self._hinge_dof = self.model.jnt_dofadr[hinge]
        self._slider_qpos = _regular(self.model.jnt_qposadr[slider])
        self._hinge_qpos = _regular(self.model.jnt_qposadr[hinge])
        self._slider_qvel = _regular(self._slider_dof)
        self._hinge_qvel = _regular(self._hinge_dof)

    # -- named accessors (shape (count,) each) -----------------------------------------
    @property
    def time(self) -> float:
        """Simulated time, s."""
        return float(self.data.time)

    def cart_position(self) -> np.ndarray:
        """Cart positions, m."""
        return self.data.qpos[self._slider_qpos].copy()

    def pole_angle(self) -> np.ndarray:
        """Pole angles, rad (0 upright, positive toward +x)."""
        return self.data.qpos[self._hinge_qpos].copy()

    def cart_velocity(self) -> np.ndarray:
        """Cart velocities, m/s."""
        return self.data.qvel[self._slider_qvel].copy()

    def pole_angular_velocity(self) -> np.ndarray:
        """Pole angular velocities, rad/s."""
        return self.data.qvel[self._hinge_qvel].copy()

    def state(self) -> np.ndarray:
        """States of all carts, shape (count, 4), in the order of :data:`STATE_LABELS`."""
        out = np.empty((self.count, STATE_DIM))
        out[:, CART_POSITION] = self.data.qpos[self._slider_qpos]
        out[:, POLE_ANGLE] = self.data.qpos[self._hinge_qpos]
        out[:, CART_VELOCITY] = self.data.qvel[self._slider_qvel]
        out[:, POLE_ANGULAR_VELOCITY] = self.data.qvel[self._hinge_qvel]
        return out

    def set_state(self, state: np.ndarray) -> None:
        """Set positions and velocities from states of shape (count, 4)."""
        self.data.qpos[self._slider_qpos] = state[:, CART_POSITION]
        self.data.qpos[self._hinge_qpos] = state[:, POLE_ANGLE]
        self.data.qvel[self._slider_qvel] = state[:, CART_VELOCITY]
        self.data.qvel[self._hinge_qvel] = state[:, POLE_ANGULAR_VELOCITY]

    def set_motor_force(self, force: np.ndarray) -> None:
        """Motor force on each cart, N (held until set again)."""
        self.data.ctrl[self._motor] = force

    def set_external_force(self, force: np.ndarray) -> None:
        """External horizontal force on each cart, N (held until set again)."""
        self.data.qfrc_applied[self._slider_dof] = force

    def cart_mass(self) -> np.ndarray:
        """Cart masses, kg."""
        return self.model.body_mass[self._cart_body].copy()

    def set_cart_mass(self, carts: Any, mass: Any) -> None:
        """Change the mass of some carts, effective from the next step.

        ``body_mass`` enters the dynamics directly (MuJoCo rebuilds the inertia from it at
        every step); ``mj_setConst`` then refreshes the quantities derived from it at
        compile time (subtree masses, invweights), so the model equals one compiled with
        the new masses. It runs on a scratch ``MjData``: it overwrites the state it uses.
        """
        self.model.body_mass[self._cart_body[np.asarray(carts, dtype=int)]] = mass
        self._mujoco.mj_setConst(self.model, self._mujoco.MjData(self.model))

    def step(self, count: int = 1) -> None:
        """Advance every cart by ``count`` physics steps (one ``mj_step`` call)."""
        self._mujoco.mj_step(self.model, self.data, count)

    def instability_warnings(self) -> int:
        """How often MuJoCo detected a bad acceleration (and reset the data) so far."""
        return int(self.data.warning[self._mujoco.mjtWarning.mjWARN_BADQACC].number)

    def linearise(self, cart: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """One-physics-step linearisation about the current state of one cart.

        Finite differences of MuJoCo's own discrete-time step (``mjd_transitionFD``,
        centred), so the model includes the integrator's behaviour exactly.

        Returns
        -------
        A : ndarray, shape (4, 4)
        B : ndarray, shape (4, 1)
            ``x(t + dt) ~ A x(t) + B u``, states in the order of :data:`STATE_LABELS`.
        """
        mujoco = self._mujoco
        nv, nu = self.model.nv, self.model.nu
        A = np.zeros((2 * nv, 2 * nv))
        B = np.zeros((2 * nv, nu))
        mujoco.mjd_transitionFD(self.model, self.data, 1e-6, True, A, B, None, None)
        # Tangent-space order is (qpos as dofs, qvel); pick this cart's four coordinates.
        rows = np.array([self._slider_dof[cart], self._hinge_dof[cart],
                         nv + self._slider_dof[cart], nv + self._hinge_dof[cart]])
        motor = np.arange(nu)[self._motor][cart]
        return A[np.ix_(rows, rows)], B[rows, motor][:, None]


# -- configuration records ---------------------------------------------------------------

@dataclass(frozen=True)
class MassChange:
    """Divide the cart mass of some carts by ``factor`` from ``step`` on (paper Sec. 5.2).

    Parameters
    ----------
    step : int
        First controller step whose transition uses the new mass (``x(step + 1)`` is the
        first state it affects), as :class:`commsched.Change`.
    systems : sequence of int
        0-based indices of the carts that change.
    factor : float
        The cart mass in force is divided by it (the paper: 3). Only the cart body changes;
        the pole keeps its mass.
    """

    step: int
    systems: tuple[int, ...]
    factor: float

    def __post_init__(self) -> None:
        # Validated (with field names) by CartPoleFleet; only made immutable here.
        if not isinstance(self.systems, (str, bytes)) and hasattr(self.systems, "__iter__"):
            object.__setattr__(self, "systems", tuple(self.systems))


@dataclass(frozen=True)
class CartHold:
    """Hold one cart at a fixed position by an external force it does not model.

    A constant horizontal force ``F = K_x * position`` on the cart, with ``K_x`` the
    position gain of the local controller (``u = -K x``), makes the upright pole with the
    cart at rest at ``position`` the equilibrium of the closed loop: the disturbance holds
    the cart there against its own controller, and the pole stays balanced. The remote
    estimator keeps the undisturbed identified model, so its residual has a non-zero mean
    (the load disturbance of paper Sec. 3.3, the fixed cart of Mager et al. 2021). A rigid
    position constraint is not used: a cart that cannot move cannot balance its pole.

    Parameters
    ----------
    system : int
        0-based index of the held cart.
    position : float
        Position the cart is held at, m.
    step : int
        First step the force acts (0: from the start; the cart then starts at
        ``position``).
    """

    system: int
    position: float
    step: int = 0


@dataclass(frozen=True, eq=False)
class BalanceReport:
    """Whether every pole stayed within the angle bound in one simulation.

    Attributes
    ----------
    angle_bound : float
        The bound on ``|pole angle|``, rad.
    max_abs_angle : ndarray, shape (R, N)
        Largest ``|pole angle|`` of each run and cart, checked at every controller sample
        (settling steps included).
    exceeded : ndarray of bool, shape (R, N)
        Whether the pole left the bound.
    first_exceeded : ndarray of int, shape (R, N)
        First step with ``|angle| > angle_bound`` where ``exceeded`` (negative: while
        settling, before step 0); meaningless elsewhere.
    instability_warnings : int
        MuJoCo bad-acceleration resets (the simulation itself blew up) over all carts.
    held_position_mean : ndarray, shape (R, N)
        Mean cart position over the logged steps a cart was held (NaN: never held), m.
    saturated_samples : int
        Controller samples (of all runs and carts) whose force command was clipped to the
        motor's limit; non-zero means the closed loop left its linear regime.
    """

    angle_bound: float
    max_abs_angle: np.ndarray
    exceeded: np.ndarray
    first_exceeded: np.ndarray
    instability_warnings: int = 0
    held_position_mean: np.ndarray | None = None
    saturated_samples: int = 0

    @property
    def fallen(self) -> list[tuple[int, int]]:
        """``(run, cart)`` pairs whose pole left the bound, in run-major order."""
        return [(int(r), int(i)) for r, i in np.argwhere(self.exceeded)]

    @property
    def all_balanced(self) -> bool:
        """True when no pole left the bound and MuJoCo reported no instability."""
        return not self.fallen and self.instability_warnings == 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form for ``summary.json``."""
        return {
            "angle_bound_rad": self.angle_bound,
            "checked": "|pole angle| at every controller sample of every run and cart",
            "all_balanced": self.all_balanced,
            "max_abs_angle_rad": float(self.max_abs_angle.max()),
            "max_abs_angle_per_system_rad": self.max_abs_angle.max(axis=0).tolist(),
            "fallen": [{"run": r, "system": i, "first_step": int(self.first_exceeded[r, i]),
                        "max_abs_angle_rad": float(self.max_abs_angle[r, i])}
                       for r, i in self.fallen],
            "instability_warnings": self.instability_warnings,
            "saturated_force_samples": self.saturated_samples,
        }

    def held_positions(self) -> dict[int, dict[str, float]]:
        """Per held cart: mean over runs of its mean position while held, and the range
        over runs, m."""
        if self.held_position_mean is None:
            return {}
        out = {}
        for i in np.flatnonzero(~np.isnan(self.held_position_mean).all(axis=0)):
            values = self.held_position_mean[:, i]
            out[int(i)] = {"mean_position_m": float(values.mean()),
                           "min_run_mean_m": float(values.min()),
                           "max_run_mean_m": float(values.max())}
        return out


def _numbers(value: Any) -> np.ndarray | None:
    if isinstance(value, str):
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None


def _per_system(field_name: str, value: Any, systems: int) -> tuple[float, ...]:
    array = _numbers(value)
    if array is None or array.ndim > 1 or (array.ndim == 1 and array.shape[0] != systems):
        raise ConfigError(f"{field_name}: expected a number or a list of {systems} numbers "
                          f"(one per cart), got {value!r}")
    if not np.all(np.isfinite(array)):
        raise ConfigError(f"{field_name}: expected finite numbers, got {value!r}")
    return tuple(float(v) for v in np.broadcast_to(array, (systems,)))


def _state_vector(field_name: str, value: Any, *, minimum: float | None = None
                  ) -> tuple[float, ...]:
    array = _numbers(value)
    if array is None or array.shape != (STATE_DIM,) or not np.all(np.isfinite(array)):
        raise ConfigError(f"{field_name}: expected {STATE_DIM} finite numbers, one per state "
                          f"component ({', '.join(STATE_LABELS)}), got {value!r}")
    if minimum is not None and np.any(array < minimum):
        raise ConfigError(f"{field_name}: expected numbers >= {minimum}, got {value!r}")
    return tuple(float(v) for v in array)


@dataclass(frozen=True)
class _Configuration:
    """The physical configuration of a fleet from one step on."""

    start: int
    cart_mass: tuple[float, ...]
    hold_position: tuple[float, ...]       # NaN: not held

    @property
    def held(self) -> np.ndarray:
        return ~np.isnan(np.asarray(self.hold_position))

    def without_holds(self) -> _Configuration:
        return _Configuration(self.start, self.cart_mass, (math.nan,) * len(self.cart_mass))


# -- the plant ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class CartPoleFleet:
    """``N`` MuJoCo cart-poles under local LQR control, as a plant for the engine.

    Every cart runs its own controller at the controller period (zero-order hold over
    the physics steps in between):

    .. math::

        u_i(k) = -K x_i(k) + a_i \\sin(2 \\pi f_i t_k + \\varphi_{r,i}) + n_{r,i}(k),
        \\qquad n_{r,i}(k) \\sim \\mathcal N(0, \\sigma_u^2),

    with one gain ``K``, designed by discrete-time LQR on the linearised nominal cart-pole
    and kept when masses change (the local controller is not retuned). Control is local:
    the network carries only states to the remote estimators.

    The remote estimators predict with identified closed-loop matrices: for every phase
    (between change steps) the fleet logs ``identification_runs`` independent runs of
    ``identification_steps`` controller steps with that phase's masses and fits
    ``x(k+1) ~ A_i x(k)`` per cart by least squares
    (:func:`commsched.identification.fit_transition`). A held cart's estimator keeps the
    model identified without the hold; the residual mean and covariance of every cart come
    from logs of the phase as it really is (with the hold), so the criteria of the
    adaptive scheme see the disturbance as a non-zero residual mean.

    :meth:`residuals` then simulates ``runs x N`` carts (in models of at most
    :data:`MAX_CARTS_PER_MODEL` carts) and yields ``w(k) = x(k+1) - A_model(k) x(k)``.

    Parameters
    ----------
    systems : int
        Number of carts ``N``.
    constants : CartPoleConstants
        Nominal physical constants, the same for every cart.
    physics_timestep : float
        MuJoCo time step, s.
    controller_period : float
        Sampling time of the controllers, sensors and estimators (one engine step), s; an
        integer multiple of ``physics_timestep``.
    state_cost : sequence of 4 float
        Diagonal of the LQR state weight ``Q`` (state order of :data:`STATE_LABELS`).
    input_cost : float
        LQR input weight ``R``, 1/N^2.
    sine_amplitude : float or sequence of N float
        Amplitude ``a_i`` of the sine added to each cart's input, N.
    sine_frequency : float or sequence of N float
        Frequency ``f_i``, Hz.
    sine_phase : float or sequence of N float
        Phase of the sine, rad; with ``random_sine_phase`` a uniform random offset per run
        and cart is added.
    random_sine_phase : bool
    input_noise_std : float
        Standard deviation ``sigma_u`` of the force noise, N, drawn per controller step.
    initial_state_std : sequence of 4 float
        Standard deviations of the Gaussian initial state about the equilibrium.
    mass_changes : sequence of MassChange
    holds : sequence of CartHold
    angle_bound : float
        A pole with ``|angle|`` above it (rad) counts as fallen: reported, never averaged
        silently.
    settle_steps : int
        Controller steps simulated before step 0 of every simulation and identification
        log, so that estimation starts in the steady state of the sine-driven closed loop
        (not in the transient of switching the sine on, which no linear model of the
        steady state predicts).
    identify_with_sine : bool
        Whether the identification uses the logged sine force as a known regressor
        (``x(k+1) ~ A x(k) + b s(k)``; the logs are taken at the plant, where the applied
        input is known). Default False: the autonomous fit of the paper, whose ``A`` also
        predicts part of the sine (the sine is correlated with the state). Either way the
        remote estimator predicts with ``A`` alone.
    force_limit : float
        Largest motor force, N: the command is clipped to ``[-force_limit, force_limit]``
        (far above what a balanced cart needs; it keeps the simulation of a fallen pole
        finite). Clipped samples are counted in the balance report.
    identification_runs, identification_steps : int
        Size of the identification logs per phase.
    identification_seed : int or numpy.random.SeedSequence
        Seed of the identification logs (the simulated runs take the engine's generator).

    Examples
    --------
    >>> fleet = CartPoleFleet(systems=4, mass_changes=[MassChange(50, [3], 3.0)])
    >>> fleet.parameters(0).A.shape
    (4, 4, 4)
    """

    systems: int = 20
    constants: CartPoleConstants = field(default_factory=CartPoleConstants)
    physics_timestep: float = 0.002
    controller_period: float = 0.02
    state_cost: Sequence[float] = (1.0, 1.0, 0.1, 0.1)
    input_cost: float = 0.1
    sine_amplitude: Any = 5.0
    sine_frequency: Any = 1.0
    sine_phase: Any = 0.0
    random_sine_phase: bool = True
    input_noise_std: float = 0.3
    initial_state_std: Sequence[float] = (0.05, 0.02, 0.05, 0.05)
    mass_changes: Sequence[MassChange] = ()
    holds: Sequence[CartHold] = ()
    angle_bound: float = 0.5
    settle_steps: int = 250
    identify_with_sine: bool = False
    force_limit: float = 100.0
    identification_runs: int = 16
    identification_steps: int = 1000
    identification_seed: int | np.random.SeedSequence = 0
    _substeps: int = field(init=False, repr=False)
    _gain: np.ndarray = field(init=False, repr=False)
    _configurations: tuple[_Configuration, ...] = field(init=False, repr=False)
    _cache: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        N = check_int("systems", self.systems, minimum=1)
        if not isinstance(self.constants, CartPoleConstants):
            raise ConfigError(f"constants: expected a CartPoleConstants, got "
                              f"{type(self.constants).__name__}")
        dt = check_real("physics_timestep", self.physics_timestep, minimum=0.0, strict=True)
        period = check_real("controller_period", self.controller_period, minimum=0.0,
                            strict=True)
        substeps = round(period / dt)
        if substeps < 1 or abs(substeps * dt - period) > 1e-9 * period:
            raise ConfigError(f"controller_period: expected an integer multiple of "
                              f"physics_timestep = {dt}, got {period}")
        set_(self, "physics_timestep", dt)
        set_(self, "controller_period", period)
        set_(self, "_substeps", int(substeps))
        set_(self, "state_cost", _state_vector("state_cost", self.state_cost, minimum=0.0))
        set_(self, "input_cost", check_real("input_cost", self.input_cost, minimum=0.0,
                                            strict=True))
        set_(self, "sine_amplitude", _per_system("sine_amplitude", self.sine_amplitude, N))
        set_(self, "sine_frequency", _per_system("sine_frequency", self.sine_frequency, N))
        if min(self.sine_frequency) < 0:
            raise ConfigError(f"sine_frequency: expected frequencies >= 0 Hz, got "
                              f"{min(self.sine_frequency)}")
        set_(self, "sine_phase", _per_system("sine_phase", self.sine_phase, N))
        for name in ("random_sine_phase", "identify_with_sine"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name}: expected true or false, got "
                                  f"{getattr(self, name)!r}")
        set_(self, "input_noise_std", check_real("input_noise_std", self.input_noise_std,
                                                 minimum=0.0))
        set_(self, "initial_state_std", _state_vector("initial_state_std",
                                                      self.initial_state_std, minimum=0.0))
        bound = check_real("angle_bound", self.angle_bound, minimum=0.0, strict=True)
        if bound >= math.pi:
            raise ConfigError(f"angle_bound: expected a bound below pi rad, got {bound}")
        set_(self, "angle_bound", bound)
        set_(self, "identification_runs", check_int("identification_runs",
                                                    self.identification_runs, minimum=1))
        set_(self, "identification_steps", check_int("identification_steps",
                                                     self.identification_steps, minimum=10))
        set_(self, "settle_steps", check_int("settle_steps", self.settle_steps, minimum=0))
        set_(self, "force_limit", check_real("force_limit", self.force_limit, minimum=0.0,
                                             strict=True))
        seed = self.identification_seed
        if not isinstance(seed, np.random.SeedSequence):
            seed = np.random.SeedSequence(check_int("identification_seed", seed, minimum=0))
        set_(self, "identification_seed", seed)
        set_(self, "mass_changes", tuple(sorted(self._check_mass_changes(N),
                                                key=lambda c: c.step)))
        set_(self, "holds", self._check_holds(N))
        set_(self, "_configurations", self._timeline())
        set_(self, "_cache", {})
        set_(self, "_gain", self._design_gain())

    # -- validation helpers --------------------------------------------------------------
    def _check_mass_changes(self, systems: int) -> list[MassChange]:
        out = []
        for index, change in enumerate(self.mass_changes):
            name = f"mass_changes[{index}]"
            if not isinstance(change, MassChange):
                raise ConfigError(f"{name}: expected a MassChange, got {type(change).__name__}")
            check_int(f"{name}.step", change.step, minimum=1)
            if not isinstance(change.systems, tuple) or not change.systems:
                raise ConfigError(f"{name}.systems: expected a non-empty list of cart "
                                  f"indices, got {change.systems!r}")
            indices = tuple(check_int(f"{name}.systems[{j}]", i, minimum=0,
                                      maximum=systems - 1)
                            for j, i in enumerate(change.systems))
            factor = check_real(f"{name}.factor", change.factor, minimum=0.0, strict=True)
            out.append(MassChange(int(change.step), indices, factor))
        return out

    def _check_holds(self, systems: int) -> tuple[CartHold, ...]:
        out = []
        for index, hold in enumerate(self.holds):
            name = f"holds[{index}]"
            if not isinstance(hold, CartHold):
                raise ConfigError(f"{name}: expected a CartHold, got {type(hold).__name__}")
            check_int(f"{name}.system", hold.system, minimum=0, maximum=systems - 1)
            check_real(f"{name}.position", hold.position)
            check_int(f"{name}.step", hold.step, minimum=0)
            out.append(hold)
        held = [h.system for h in out]
        if len(set(held)) != len(held):
            raise ConfigError(f"holds: expected each cart held at most once, got systems "
                              f"{held}")
        return tuple(out)

    def _timeline(self) -> tuple[_Configuration, ...]:
        N = self.systems
        starts = sorted({0, *(c.step for c in self.mass_changes),
                         *(h.step for h in self.holds)})
        mass = np.full(N, self.constants.cart_mass)
        hold = np.full(N, math.nan)
        out = []
        for start in starts:
            for change in self.mass_changes:
                if change.step == start:
                    mass[list(change.systems)] /= change.factor
            for h in self.holds:
                if h.step == start:
                    hold[h.system] = h.position
            out.append(_Configuration(start, tuple(mass.tolist()), tuple(hold.tolist())))
        return tuple(out)

    def _design_gain(self) -> np.ndarray:
        A, B = self.linearised_model()
        from scipy.linalg import solve_discrete_are
        Q = np.diag(self.state_cost)
        R = np.array([[self.input_cost]])
        try:
            P = solve_discrete_are(A, B, Q, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ConfigError(f"state_cost: no stabilising LQR gain for state_cost = "
                              f"{list(self.state_cost)}, input_cost = {self.input_cost} "
                              f"({exc})") from None
        return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)[0]

    # -- the linear picture ----------------------------------------------------------------
    def linearised_model(self, cart_mass: float | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Linearisation about the upright rest state over one controller period.

        MuJoCo's one-physics-step Jacobians ``(A_d, B_d)`` composed over the ``s`` physics
        steps of a controller period with the input held: ``A = A_d^s``,
        ``B = sum_{j<s} A_d^j B_d``.

        Parameters
        ----------
        cart_mass : float, optional
            Cart mass, kg (default: the nominal ``constants.cart_mass``).

        Returns
        -------
        A : ndarray, shape (4, 4)
        B : ndarray, shape (4, 1)
        """
        mass = self.constants.cart_mass if cart_mass is None else cart_mass
        physics = CartPolePhysics(1, self.constants, self.physics_timestep, [mass])
        A_step, B_step = physics.linearise()
        A = np.eye(STATE_DIM)
        B = np.zeros((STATE_DIM, 1))
        for _ in range(self._substeps):
            B = A_step @ B + B_step
            A = A_step @ A
        return A, B

    @property
    def gain(self) -> np.ndarray:
        """The LQR state-feedback gain ``K``, shape (4,): ``u = -K x``."""
        return self._gain.copy()

    def closed_loop_matrix(self, cart_mass: float | None = None) -> np.ndarray:
        """``A - B K`` of the linearised cart-pole with the fixed gain, shape (4, 4)."""
        A, B = self.linearised_model(cart_mass)
        return A - B @ self._gain[None, :]

    # -- Plant protocol ------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        """State dimension, 4 (see :data:`STATE_LABELS`)."""
        return STATE_DIM

    @property
    def substeps(self) -> int:
        """Physics steps per controller period."""
        return self._substeps

    @property
    def change_steps(self) -> tuple[int, ...]:
        """Steps at which masses change or holds start, ascending."""
        return tuple(c.start for c in self._configurations[1:])

    def _phase_index(self, step: int) -> int:
        starts = [c.start for c in self._configurations]
        return int(np.searchsorted(starts, step, side="right")) - 1

    def parameters(self, step: int) -> SystemParameters:
        """The identified model in force at ``step`` (identified on first use, then cached).

        ``A`` has shape (N, 4, 4): the least-squares closed-loop matrix of each cart;
        ``covariance`` and ``mean`` are the statistics of that model's residuals.
        """
        return self._identify(self._phase_index(step))[0]

    def residuals(self, runs: int, steps: int,
                  rng: np.random.Generator) -> Iterator[np.ndarray]:
        """Simulate ``runs`` replicates of the fleet; yield ``w(k)``, shape (runs, N, 4).

        ``w(k) = x(k+1) - A_model(k) x(k)`` with the identified model in force at ``k``.
        Draws from ``rng``, in this order: initial states (runs, N, 4), sine phase offsets
        (runs, N) if ``random_sine_phase``, then input noise in blocks of steps
        (block, runs, N). From the last residual on, :meth:`balance_report` holds the
        balance check of this simulation; poles that fell raise a :class:`PoleFellWarning`
        just before it is yielded.
        """
        runs = check_int("runs", runs, minimum=1)
        steps = check_int("steps", steps, minimum=1)
        phase_of = [self._phase_index(k) for k in range(steps)]
        models = {j: self.parameters(self._configurations[j].start).A for j in set(phase_of)}
        self._cache.pop("balance", None)
        trajectory = self._rollout(self._configurations, runs, steps, rng, "balance")
        x = next(trajectory)
        for k in range(steps):
            x_next = next(trajectory)
            residual = x_next - np.einsum("nij,rnj->rni", models[phase_of[k]], x)
            if k == steps - 1:
                report = self._cache["balance"]
                if not report.all_balanced:
                    warnings.warn(self._fallen_message(report), PoleFellWarning,
                                  stacklevel=2)
            yield residual
            x = x_next

    # -- simulation ----------------------------------------------------------------------
    def simulate_states(self, runs: int, steps: int, rng: np.random.Generator,
                        *, holds: bool = True) -> tuple[np.ndarray, BalanceReport]:
        """Simulate the fleet's timeline and return the logged states.

        Parameters
        ----------
        runs, steps : int
        rng : numpy.random.Generator
            Consumed as in :meth:`residuals`.
        holds : bool
            Apply the configured holds (False: the undisturbed fleet).

        Returns
        -------
        states : ndarray, shape (runs, steps + 1, N, 4)
            ``x(0) .. x(steps)`` at the controller period.
        balance : BalanceReport
        """
        runs = check_int("runs", runs, minimum=1)
        steps = check_int("steps", steps, minimum=0)
        timeline = self._configurations if holds else tuple(
            c.without_holds() for c in self._configurations)
        states = np.stack(list(self._rollout(timeline, runs, steps, rng, "states")), axis=1)
        return states, self._cache.pop("states")

    def _rollout(self, timeline: Sequence[_Configuration], runs: int, steps: int,
                 rng: np.random.Generator, record: str,
                 sine_log: list | None = None) -> Iterator[np.ndarray]:
        """Yield ``x(0) .. x(steps)``, each (runs, N, 4), after ``settle_steps`` unlogged
        steps; store a :class:`BalanceReport` under ``self._cache[record]`` at the end.
        With ``sine_log``, append the sine force applied from ``k`` to ``k + 1`` for
        ``k >= 0`` (each (runs, N)).

        ``timeline[0]`` (start 0) is in force while settling. Steps are numbered from
        ``-settle_steps``; the sine's time origin is the start of settling.
        """
        N = self.systems
        std = np.asarray(self.initial_state_std)
        first = timeline[0]
        x = rng.standard_normal((runs, N, STATE_DIM)) * std
        # A cart held from the start starts at its hold position (the closed-loop rest).
        x[:, :, CART_POSITION] += np.nan_to_num(np.asarray(first.hold_position), nan=0.0)
        phase = np.broadcast_to(np.asarray(self.sine_phase), (runs, N)).copy()
        if self.random_sine_phase:
            phase += rng.uniform(0.0, 2 * np.pi, size=(runs, N))
        amplitude = np.asarray(self.sine_amplitude)
        omega = 2 * np.pi * np.asarray(self.sine_frequency) * self.controller_period
        K = self._gain

        # Whole runs per model, so each model's carts are (its runs) x N in run-major order.
        per_model = max(1, MAX_CARTS_PER_MODEL // N)
        chunks = [(r, min(r + per_model, runs)) for r in range(0, runs, per_model)]
        physics = [CartPolePhysics((b - a) * N, self.constants, self.physics_timestep,
                                   np.tile(first.cart_mass, b - a)) for a, b in chunks]
        for (a, b), p in zip(chunks, physics, strict=True):
            p.set_state(x[a:b].reshape(-1, STATE_DIM))

        max_angle = np.abs(x[:, :, POLE_ANGLE])
        held_sum = np.zeros((runs, N))
        saturated = 0
        held_steps = np.zeros(N)
        exceeded = max_angle > self.angle_bound
        first_exceeded = np.where(exceeded, -self.settle_steps, 0)
        settle = self.settle_steps
        starts = {c.start: c for c in timeline[1:]}
        configuration = None
        def balance() -> BalanceReport:
            with np.errstate(invalid="ignore", divide="ignore"):
                held_mean = np.where(held_steps > 0, held_sum / held_steps, np.nan)
            return BalanceReport(self.angle_bound, max_angle, exceeded, first_exceeded,
                                 sum(p.instability_warnings() for p in physics), held_mean,
                                 saturated)

        if steps == 0 and settle == 0:
            self._cache[record] = balance()
        if settle == 0:
            yield x.copy()
        for j in range(settle + steps):
            k = j - settle
            if configuration is None or k in starts:
                previous, configuration = configuration, starts.get(k, first)
                if previous is not None:
                    changed = np.flatnonzero(np.asarray(configuration.cart_mass)
                                             != np.asarray(previous.cart_mass))
                    if changed.size:
                        new_mass = np.asarray(configuration.cart_mass)[changed]
                        for (a, b), p in zip(chunks, physics, strict=True):
                            carts = (np.arange(b - a)[:, None] * N + changed).ravel()
                            p.set_cart_mass(carts, np.tile(new_mass, b - a))
                hold_force = K[CART_POSITION] * np.nan_to_num(
                    np.asarray(configuration.hold_position), nan=0.0)
                for (a, b), p in zip(chunks, physics, strict=True):
                    p.set_external_force(np.tile(hold_force, b - a))
            if j % _NOISE_BLOCK == 0:
                noise = rng.standard_normal((min(_NOISE_BLOCK, settle + steps - j), runs, N))
                noise *= self.input_noise_std
            sine = amplitude * np.sin(omega * j + phase)
            if sine_log is not None and k >= 0:
                sine_log.append(sine)
            force = -(x @ K) + sine + noise[j % _NOISE_BLOCK]
            clipped = np.abs(force) > self.force_limit
            if clipped.any():
                saturated += int(clipped.sum())
                np.clip(force, -self.force_limit, self.force_limit, out=force)
            x = np.empty_like(x)
            for (a, b), p in zip(chunks, physics, strict=True):
                p.set_motor_force(force[a:b].reshape(-1))
                p.step(self._substeps)
                x[a:b] = p.state().reshape(b - a, N, STATE_DIM)
            angle = np.abs(x[:, :, POLE_ANGLE])
            np.maximum(max_angle, angle, out=max_angle)
            # "not <=" also catches NaN.
            newly = ~exceeded & ~(angle <= self.angle_bound)
            first_exceeded[newly] = k + 1
            exceeded |= newly
            if k >= 0:
                held = configuration.held
                held_sum[:, held] += x[:, held, CART_POSITION]
                held_steps[held] += 1
            if k == steps - 1:
                # Stored before the last yield: a consumer (the engine) that takes exactly
                # the states it needs never resumes the generator after it.
                self._cache[record] = balance()
            if k >= -1:
                yield x.copy()

    # -- identification --------------------------------------------------------------------
    def _log(self, configuration: _Configuration, key: tuple[int, ...]
             ) -> tuple[np.ndarray, np.ndarray, BalanceReport]:
        """Identification log of one fixed configuration, after settling: states
        (R, T + 1, N, 4), sine forces (R, T, N) and the balance check."""
        seed = np.random.SeedSequence(self.identification_seed.entropy,
                                      spawn_key=(*self.identification_seed.spawn_key, *key))
        rng = np.random.Generator(np.random.SFC64(seed))
        fixed = (_Configuration(0, configuration.cart_mass, configuration.hold_position),)
        sine: list[np.ndarray] = []
        states = np.stack(list(self._rollout(
            fixed, self.identification_runs, self.identification_steps, rng,
            "identification", sine)), axis=1)
        balance = self._cache.pop("identification")
        if not balance.all_balanced:
            raise ConfigError(
                f"{self._fallen_message(balance)} during the identification runs of the "
                f"configuration from step {configuration.start} (cart masses "
                f"{sorted(set(configuration.cart_mass))} kg); the controller cannot keep "
                "the poles up: lower sine_amplitude or input_noise_std, or raise state_cost")
        return states, np.stack(sine, axis=1), balance

    def _identify(self, phase: int) -> tuple[SystemParameters, dict[str, Any]]:
        cached = self._cache.get(("phase", phase))
        if cached is not None:
            return cached
        configuration = self._configurations[phase]
        undisturbed, sine, balance = self._log(configuration.without_holds(), (phase, 0))
        fit: LinearFit = fit_transition(undisturbed, sine[..., None]
                                        if self.identify_with_sine else None)
        held = configuration.held
        # The estimator predicts with A alone: its residual keeps the sine's share.
        estimator_log = self._log(configuration, (phase, 1))[0] if held.any() else undisturbed
        residual = one_step_residuals(estimator_log, fit.A)
        mean, covariance = residual_statistics(residual)
        report: dict[str, Any] = {
            "start": configuration.start,
            "cart_mass_kg": list(configuration.cart_mass),
            "regression": "x(k+1) ~ A x(k) + b s(k), s the logged sine force"
                          if self.identify_with_sine else "x(k+1) ~ A x(k)",
            "fit": fit.report(),
            "estimator_residual": {
                "from": "logs with the holds, A from logs without" if held.any()
                        else "the identification logs",
                "rms": np.sqrt(np.einsum("rtni,rtni->n", residual, residual)
                               / (residual.shape[0] * residual.shape[1])).tolist(),
                "covariance_trace": np.trace(covariance, axis1=-2, axis2=-1).tolist(),
                "mean_norm": np.linalg.norm(mean, axis=-1).tolist()},
            "held_systems": np.flatnonzero(held).tolist(),
            "identification_max_abs_angle_rad": float(balance.max_abs_angle.max()),
        }
        # How far the identified matrices are from the linearised closed loop, per cart.
        linear = {m: self.closed_loop_matrix(m) for m in set(configuration.cart_mass)}
        reference = np.stack([linear[m] for m in configuration.cart_mass])
        report["distance_to_linearised_closed_loop"] = (
            np.linalg.norm(fit.A - reference, ord=2, axis=(-2, -1))
            / np.linalg.norm(reference, ord=2, axis=(-2, -1))).tolist()
        report["linearised_closed_loop_spectral_radius"] = {
            f"{m:g} kg": float(np.abs(np.linalg.eigvals(a)).max()) for m, a in linear.items()}
        result = (SystemParameters(fit.A, covariance, mean), report)
        self._cache[("phase", phase)] = result
        return result

    # -- reports ---------------------------------------------------------------------------
    def identification_report(self) -> dict[str, Any]:
        """The identification of every phase, JSON-ready (identifies phases not yet used).

        Per phase: its start step and cart masses, the samples per cart, per-cart residual
        RMS and relative residual ``||W||_F / ||X_next||_F``, spectral radius and norm of
        each identified ``A_i``, the residual covariance trace and mean norm, and the
        relative spectral-norm distance to the linearised closed loop ``A - B K``.
        """
        return {
            "method": ("per-cart least squares x(k+1) ~ A_i x(k) + b_i s(k) with the logged "
                       "sine force s" if self.identify_with_sine else
                       "per-cart least squares x(k+1) ~ A_i x(k)")
                      + " on logs of each phase; the estimators predict with A_i alone",
            "runs_per_phase": self.identification_runs,
            "steps_per_run": self.identification_steps,
            "settle_steps": self.settle_steps,
            "phases": [self._identify(j)[1] for j in range(len(self._configurations))],
        }

    def balance_report(self) -> BalanceReport | None:
        """The balance check of the last completed :meth:`residuals` simulation (or None)."""
        return self._cache.get("balance")

    def _fallen_message(self, report: BalanceReport) -> str:
        fallen = report.fallen
        shown = ", ".join(f"(run {r}, cart {i})" for r, i in fallen[:10])
        more = f" and {len(fallen) - 10} more" if len(fallen) > 10 else ""
        text = (f"{len(fallen)} pole(s) left the angle bound of {self.angle_bound} rad"
                + (f": {shown}{more}" if fallen else ""))
        if report.instability_warnings:
            text += f"; MuJoCo reported {report.instability_warnings} unstable step(s)"
        return text

    def report(self) -> dict[str, Any]:
        """Everything the summary needs about the plant, JSON-ready.

        The state and its units, the error scaling (none), the physical constants, the
        controller, the holds, the identification of every phase and the balance check of
        the last simulation; ``warnings`` lists fallen poles (shown by the CLI).
        """
        balance = self.balance_report()
        report: dict[str, Any] = {
            "kind": "cartpole",
            "state": list(STATE_LABELS),
            "error": "squared Euclidean norm of the state error in the units above, unscaled",
            "constants": asdict(self.constants),
            "physics_timestep_s": self.physics_timestep,
            "controller_period_s": self.controller_period,
            "controller": {
                "law": "u = -K x + sine + noise, zero-order hold over the controller period, "
                       "clipped to the force limit",
                "force_limit_N": self.force_limit,
                "gain": self._gain.tolist(),
                "design": "discrete-time LQR on the linearised nominal cart-pole",
                "state_cost": list(self.state_cost), "input_cost": self.input_cost,
                "closed_loop_spectral_radius_nominal": float(np.abs(np.linalg.eigvals(
                    self.closed_loop_matrix())).max())},
            "holds": [{"system": h.system, "position_m": h.position, "step": h.step,
                       "force_N": float(self._gain[CART_POSITION] * h.position),
                       "observed": None if balance is None
                       else balance.held_positions().get(h.system)}
                      for h in self.holds],
            "identification": self.identification_report(),
            "balance": None if balance is None else balance.to_dict(),
            "warnings": [] if balance is None or balance.all_balanced
            else [self._fallen_message(balance)],
        }
        return report
