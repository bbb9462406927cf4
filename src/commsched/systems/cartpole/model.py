"""The MuJoCo model of a fleet of cart-poles: MJCF generation, physics wrapper, state order.

Every MuJoCo call of :mod:`commsched.systems.cartpole` lives in this module; ``mujoco``
itself is imported only when a :class:`CartPolePhysics` is built.

The state of one cart-pole, in SI units, is ordered as :data:`STATE_LABELS` says (cart
position, pole angle, cart velocity, pole angular velocity; see
:mod:`commsched.systems.cartpole`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ...errors import check_int, check_real

__all__ = ["CART_POSITION", "CART_VELOCITY", "MAX_CARTS_PER_MODEL", "POLE_ANGLE",
           "POLE_ANGULAR_VELOCITY", "STATE_DIM", "STATE_LABELS", "CartPoleConstants",
           "CartPolePhysics", "fleet_mjcf"]

#: Names and units of the state components, in state order.
STATE_LABELS: tuple[str, ...] = ("cart position [m]", "pole angle [rad]",
                                 "cart velocity [m/s]", "pole angular velocity [rad/s]")
CART_POSITION, POLE_ANGLE, CART_VELOCITY, POLE_ANGULAR_VELOCITY = range(4)
STATE_DIM = 4

#: Compiling an MJCF model grows faster than linearly in its size (0.26 s for 1000
#: cart-poles, 1.5 s for 2000, 12 s for 5000 on the development machine), so a simulation
#: of more carts is split into models of whole runs with at most this many carts each.
MAX_CARTS_PER_MODEL = 1000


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
        # Validation normalises the values (e.g. ints to floats); the record stays frozen.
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


def fleet_mjcf(count: int, constants: CartPoleConstants, timestep: float,
               cart_masses: np.ndarray) -> str:
    """MJCF text of ``count`` independent cart-poles side by side (y spacing is cosmetic).

    Bodies, joints and motors are named ``cart_i``, ``pole_i``, ``slider_i``, ``hinge_i``
    and ``motor_i``; contacts are disabled.
    """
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
    fleets cheap (one model of 1000 carts instead of 1000 models).

    It wraps the simulator's state (MuJoCo's ``MjData``), which every setter and
    :meth:`step` change.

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
        # MuJoCo loads only when a cart-pole is simulated.
        import mujoco
        self._mujoco = mujoco
        self.count = check_int("count", count, minimum=1)
        timestep = check_real("timestep", timestep, minimum=0.0, strict=True)
        self.constants = constants
        masses = np.full(count, constants.cart_mass) if cart_masses is None else \
            np.broadcast_to(np.asarray(cart_masses, dtype=float), (count,))
        self.model = mujoco.MjModel.from_xml_string(fleet_mjcf(count, constants, timestep,
                                                               masses))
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
