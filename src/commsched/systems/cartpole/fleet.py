"""The controlled fleet: ``N`` MuJoCo cart-poles under local LQR control, as a plant.

:class:`CartPoleFleet` is the :class:`~commsched.systems.base.Plant` the engine runs: local
LQR control with a sine added to the input, input noise, mass changes, the held-cart load
disturbance, and the least-squares identification of the closed loop of every phase. It
simulates through :class:`~commsched.systems.cartpole.model.CartPolePhysics` (the MuJoCo
model) and reports through :mod:`commsched.systems.cartpole.report`.

The expensive work is explicit:

:class:`Rollout`
    one simulation of a fleet's timeline, an iterator over the logged states that holds
    its :class:`~commsched.systems.cartpole.report.BalanceReport` once it is done;
:func:`identify_phase`
    the identification of one phase (its own simulated logs and least-squares fit),
    returning an immutable :class:`PhaseIdentification`;
:class:`FleetMemo`
    the one mutable part of a fleet: the phases identified so far (each identified once,
    on first use) and the balance check of its last :meth:`CartPoleFleet.residuals`
    simulation. The fleet's settings are frozen.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ...errors import ConfigError, check_bool, check_int, check_real
from ..base import SystemParameters
from .model import (
    CART_POSITION,
    STATE_DIM,
    STATE_LABELS,
    CartPoleConstants,
    CartPolePhysics,
)
from .report import BalanceReport, PoleFellWarning
from .simulation import (
    Configuration,
    PhaseIdentification,
    Rollout,
    identify_phase,
    phase_report,
    read_only,
)

__all__ = ["CartHold", "CartPoleFleet", "FleetMemo", "MassChange", "PhaseIdentification",
           "Rollout", "identify_phase"]



# -- configuration records ---------------------------------------------------------------

@dataclass(frozen=True)
class MassChange:
    """Divide the cart mass of some carts by ``factor`` from ``step`` on (paper Sec. 4.2).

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


# -- validation helpers and the phase record ----------------------------------------------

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


# -- reports -----------------------------------------------------------------------------

def _identification_report(fleet: CartPoleFleet) -> dict[str, Any]:
    """The identification of every phase of ``fleet``, JSON-ready (identifies the phases
    not identified yet).

    Per phase (:func:`phase_report`): its start step and cart masses, the samples per cart,
    per-cart residual RMS and relative residual ``||W||_F / ||X_next||_F``, spectral
    radius and norm of each identified ``A_i``, the residual covariance trace and mean
    norm, and the relative spectral-norm distance to the linearised closed loop ``A - B K``.
    """
    return {
        "method": ("per-cart least squares x(k+1) ~ A_i x(k) + b_i s(k) with the logged "
                   "sine force s" if fleet.identify_with_sine else
                   "per-cart least squares x(k+1) ~ A_i x(k)")
                  + " on logs of each phase; the estimators predict with A_i alone",
        "runs_per_phase": fleet.identification_runs,
        "steps_per_run": fleet.identification_steps,
        "settle_steps": fleet.settle_steps,
        "phases": [phase_report(fleet.identification(j))
                   for j in range(len(fleet.change_steps) + 1)],
    }


def _fleet_report(fleet: CartPoleFleet) -> dict[str, Any]:
    """Everything the summary needs about ``fleet``, JSON-ready.

    The state and its units, the error scaling (none), the physical constants, the
    controller, the holds, the identification of every phase and the balance check of
    the last simulation; ``warnings`` lists fallen poles (shown by the CLI).
    """
    balance = fleet.balance_report()
    gain = fleet.gain
    return {
        "kind": "cartpole",
        "state": list(STATE_LABELS),
        "error": "squared Euclidean norm of the state error in the units above, unscaled",
        "constants": asdict(fleet.constants),
        "physics_timestep_s": fleet.physics_timestep,
        "controller_period_s": fleet.controller_period,
        "controller": {
            "law": "u = -K x + sine + noise, zero-order hold over the controller period, "
                   "clipped to the force limit",
            "force_limit_N": fleet.force_limit,
            "gain": gain.tolist(),
            "design": "discrete-time LQR on the linearised nominal cart-pole",
            "state_cost": list(fleet.state_cost), "input_cost": fleet.input_cost,
            "closed_loop_spectral_radius_nominal": float(np.abs(np.linalg.eigvals(
                fleet.closed_loop_matrix())).max())},
        "holds": [{"system": h.system, "position_m": h.position, "step": h.step,
                   "force_N": float(gain[CART_POSITION] * h.position),
                   "observed": None if balance is None
                   else balance.held_positions().get(h.system)}
                  for h in fleet.holds],
        "identification": _identification_report(fleet),
        "balance": None if balance is None else balance.to_dict(),
        "warnings": [] if balance is None or balance.all_balanced
        else [balance.message()],
    }


class FleetMemo:
    """The one mutable part of a :class:`CartPoleFleet`, kept apart from its frozen settings.

    A fleet's settings never change after construction; this record collects what the
    fleet has computed so far. Only the fleet's own methods write it.

    Attributes
    ----------
    identified : dict of int to PhaseIdentification
        The phases identified so far, by phase index: :func:`identify_phase`, run once per
        phase on first use. A pure memo: the identification is a deterministic function of
        the settings, so keeping it changes no number.
    last_balance : BalanceReport or None
        The balance check of the last :meth:`CartPoleFleet.residuals` simulation, set when
        its last residual is computed and cleared when a new one starts (what
        :meth:`CartPoleFleet.report` puts in ``summary.json``).
    """

    __slots__ = ("identified", "last_balance")

    def __init__(self) -> None:
        self.identified: dict[int, PhaseIdentification] = {}
        self.last_balance: BalanceReport | None = None

    def __repr__(self) -> str:
        return (f"FleetMemo(identified phases {sorted(self.identified)}, "
                f"last_balance={'set' if self.last_balance is not None else None})")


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

    The settings are validated once and frozen. What the fleet computes is kept apart, in
    its :class:`FleetMemo`: the identification of each phase (:func:`identify_phase`, run
    once, on first use by :meth:`parameters`, :meth:`identification` or :meth:`report`)
    and the balance check of its last :meth:`residuals` simulation (what :meth:`report`
    describes).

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
    _configurations: tuple[Configuration, ...] = field(init=False, repr=False)
    #: The one mutable part (identified phases, last balance check): see FleetMemo.
    _memo: FleetMemo = field(init=False, repr=False, compare=False,
                             default_factory=FleetMemo)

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
            set_(self, name, check_bool(name, getattr(self, name)))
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
        set_(self, "_gain", read_only(self._design_gain()))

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

    def _timeline(self) -> tuple[Configuration, ...]:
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
            out.append(Configuration(start, tuple(mass.tolist()), tuple(hold.tolist())))
        return tuple(out)

    def _design_gain(self) -> np.ndarray:
        A, B = self.linearised_model()
        # scipy.linalg loads only for the cart-poles' controller design.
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
    def configurations(self) -> tuple[Configuration, ...]:
        """The fleet's configuration in each phase (phase 0 first), as its timeline gives."""
        return self._configurations

    @property
    def change_steps(self) -> tuple[int, ...]:
        """Steps at which masses change or holds start, ascending."""
        return tuple(c.start for c in self._configurations[1:])

    def _phase_index(self, step: int) -> int:
        starts = [c.start for c in self._configurations]
        return int(np.searchsorted(starts, step, side="right")) - 1

    def parameters(self, step: int) -> SystemParameters:
        """The identified model in force at ``step`` (see :meth:`identification`).

        ``A`` has shape (N, 4, 4): the least-squares closed-loop matrix of each cart;
        ``covariance`` and ``mean`` are the statistics of that model's residuals.
        """
        return self.identification(self._phase_index(step)).parameters

    def identification(self, phase: int) -> PhaseIdentification:
        """The identification of phase ``phase`` (0: from step 0, ``j``: from
        ``change_steps[j - 1]``): :func:`identify_phase`, run on first use and kept in
        the fleet's :class:`FleetMemo`."""
        phase = check_int("phase", phase, minimum=0, maximum=len(self._configurations) - 1)
        identified = self._memo.identified.get(phase)
        if identified is None:
            identified = identify_phase(self, phase)
            self._memo.identified[phase] = identified
        return identified

    #: Gusts act on the carts as forces (:meth:`trajectory`'s ``gusts``).
    takes_gusts = True

    def residuals(self, runs: int, steps: int, rng: np.random.Generator,
                  gusts: Any = None) -> Iterator[np.ndarray]:
        """Simulate ``runs`` replicates of the fleet; yield ``w(k)``, shape (runs, N, 4).

        ``w(k) = x(k+1) - A_model(k) x(k)`` with the identified model in force at ``k``.
        Draws from ``rng``, in this order: initial states (runs, N, 4), sine phase offsets
        (runs, N) if ``random_sine_phase``, then input noise in blocks of steps
        (block, runs, N) (see :class:`Rollout`). From the last residual on,
        :meth:`balance_report` holds the balance check of this simulation; poles that fell
        raise a :class:`PoleFellWarning` just before it is yielded. ``gusts`` (a
        :class:`~commsched.systems.gusts.GustSchedule`) act as forces on the hit carts:
        their input noise scaled by ``sqrt(scale)`` and the gust's mean force (newtons)
        added; the identified models stay those of the fleet without gusts.
        """
        for _, residual, _ in self.trajectory(runs, steps, rng, gusts):
            yield residual

    def trajectory(self, runs: int, steps: int, rng: np.random.Generator,
                   gusts: Any = None) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Like :meth:`residuals`, with the states: yield ``(x(k), w(k), x(k+1))``.

        The sensors' detectors (:mod:`commsched.detection`) need the true states; the
        generator is consumed exactly as by :meth:`residuals`, so the residuals are the
        same numbers.
        """
        runs = check_int("runs", runs, minimum=1)
        steps = check_int("steps", steps, minimum=1)
        phase_of = [self._phase_index(k) for k in range(steps)]
        models = {j: self.parameters(self._configurations[j].start).A for j in set(phase_of)}
        self._memo.last_balance = None
        rollout = Rollout(self, self._configurations, runs, steps, rng, gusts=gusts)
        x = next(rollout)
        for k in range(steps):
            x_next = next(rollout)
            residual = x_next - np.einsum("nij,rnj->rni", models[phase_of[k]], x)
            if k == steps - 1:
                # The rollout has its balance check once it has produced x(steps).
                balance = rollout.balance
                self._memo.last_balance = balance
                if not balance.all_balanced:
                    warnings.warn(balance.message(), PoleFellWarning, stacklevel=3)
            yield x, residual, x_next
            x = x_next

    # -- simulation ----------------------------------------------------------------------
    def simulate_states(self, runs: int, steps: int, rng: np.random.Generator,
                        *, holds: bool = True) -> tuple[np.ndarray, BalanceReport]:
        """Simulate the fleet's timeline and return the logged states.

        Leaves :meth:`balance_report` as it is (that is the last :meth:`residuals`
        simulation's).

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
        rollout = Rollout(self, timeline, runs, steps, rng)
        states = np.stack(list(rollout), axis=1)
        return states, rollout.balance

    # -- reports (built by _identification_report and _fleet_report above) ---------------
    def identification_report(self) -> dict[str, Any]:
        """The identification of every phase, JSON-ready (identifies phases not yet used)."""
        return _identification_report(self)

    def balance_report(self) -> BalanceReport | None:
        """The balance check of the last completed :meth:`residuals` simulation (or None)."""
        return self._memo.last_balance

    def report(self) -> dict[str, Any]:
        """Everything the summary needs about the plant, JSON-ready.

        The state and its units, the error scaling (none), the physical constants, the
        controller, the holds, the identification of every phase and the balance check of
        the last simulation; ``warnings`` lists fallen poles (shown by the CLI).
        """
        return _fleet_report(self)
