"""MuJoCo cart-pole experiments: the paper's Sec. 4.2 and the held cart of Sec. 3.3.

Registers the plant kind ``dynamics.kind = "cartpole"`` for scenario files and the named
experiments ``paper-cartpole`` and ``mager-disturbance``. A cart-pole scenario::

    [scenario]
    systems = 20
    state_dim = 4            # always 4: cart position, pole angle and their velocities
    steps = 300
    delta = 0.01

    [dynamics]
    kind = "cartpole"        # every other field is optional (CartPoleFleet's defaults)
    sine_amplitude = 5.0     # N; a number or one per cart (also sine_frequency, sine_phase)
    controller_period = 0.02 # s
    [[dynamics.hold]]        # a cart held from step 0 (Sec. 3.3, Mager et al. 2021)
    system = 19
    position = 1.0           # m

    [noise]
    input_std = 0.3          # N, force noise per controller step
    initial_state_std = [0.05, 0.02, 0.05, 0.05]

    [[change]]
    step = 100
    systems = [15, 16, 17, 18, 19]
    mass_factor = 3.0        # cart mass divided by 3; or hold_position = 1.0 (m)

The ``[dynamics]`` fields are those of :class:`~commsched.systems.cartpole.CartPoleFleet`
and :class:`~commsched.systems.cartpole.CartPoleConstants` (``cart_mass``, ``pole_mass``,
``pole_half_length``, ``gravity``, ``cart_damping``, ``pole_damping``).

The paper gives no physical, controller or noise values for its cart-poles. The defaults
(documented in :mod:`commsched.systems.cartpole`) were chosen so that every pole stays well
inside the angle bound, also on the lighter carts; the estimation error is the squared norm
of the unscaled state in SI units.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ..errors import ConfigError, check_int, check_real
from ..systems.cartpole import STATE_DIM, CartHold, CartPoleConstants, CartPoleFleet, MassChange
from ..systems.cartpole.measured import MeasuredCartPoles
from .registry import experiment
from .scenario import DEFAULT_POLICIES, Scenario, check_change_step, register_plant
from .synthetic import DETECTED_ADAPTIVE

__all__: list[str] = []

_CONSTANTS = {f.name: f.default for f in dataclasses.fields(CartPoleConstants)}
#: Fleet settings a scenario may give in ``[dynamics]`` (with their defaults); the others
#: come from other sections (``systems``, noise, changes, holds, the identification seed).
_FLEET = {f.name: (f.default if f.default is not dataclasses.MISSING else None)
          for f in dataclasses.fields(CartPoleFleet) if f.init and f.name not in {
              "systems", "constants", "input_noise_std", "initial_state_std",
              "mass_changes", "holds", "identification_seed"}}
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(CartPoleFleet)}
#: ``[noise]`` fields and the fleet fields they set.
_NOISE = {"input_std": "input_noise_std", "initial_state_std": "initial_state_std"}


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _indices(field: str, value: Any, systems: int) -> list[int]:
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{field}: expected a non-empty list of 0-based cart indices, got "
                          f"{value!r}")
    return [check_int(f"{field}[{j}]", i, minimum=0, maximum=systems - 1)
            for j, i in enumerate(value)]


def _validate_hold(field: str, raw: Any, systems: int) -> dict:
    # Holds in [dynamics] act from step 0; a hold from a later step is a [[change]] (so
    # that the scenario's phases are the plant's).
    if not isinstance(raw, dict):
        raise ConfigError(f"{field}: expected a table with system and position, got {raw!r}")
    unknown = set(raw) - {"system", "position"}
    if unknown:
        raise ConfigError(f"{field}.{sorted(unknown)[0]}: unknown field; expected position "
                          "or system (a hold from a later step is a [[change]] with "
                          "hold_position)")
    for key in ("system", "position"):
        if key not in raw:
            raise ConfigError(f"{field}.{key}: required field is missing")
    return {"system": check_int(f"{field}.system", raw["system"], minimum=0,
                                maximum=systems - 1),
            "position": check_real(f"{field}.position", raw["position"])}


def _validate(data: dict) -> dict:
    """Validate and resolve ``dynamics``, ``noise`` and ``change`` of a cart-pole scenario.

    ``noise`` and ``change`` are resolved in place (the generic linear sections do not apply
    to this kind); the resolved ``dynamics`` table is returned. Building the fleet checks
    every value once more, with the same field names.
    """
    scenario = data["scenario"]
    systems, steps = scenario["systems"], scenario["steps"]
    if scenario["state_dim"] != STATE_DIM:
        raise ConfigError(f"scenario.state_dim: expected {STATE_DIM} for dynamics.kind = "
                          f"'cartpole' (cart position, pole angle, their velocities), got "
                          f"{scenario['state_dim']}")
    dynamics = dict(data["dynamics"])
    allowed = {"kind", "hold", *_CONSTANTS, *_FLEET}
    for key in dynamics:
        if key not in allowed:
            raise ConfigError(f"dynamics.{key}: unknown field for dynamics.kind = 'cartpole'; "
                              f"expected one of {', '.join(sorted(allowed))}")
    resolved: dict[str, Any] = {"kind": "cartpole"}
    for key, default in {**_CONSTANTS, **_FLEET}.items():
        resolved[key] = _plain(dynamics.get(key, default))
    holds = dynamics.get("hold", [])
    if isinstance(holds, dict):
        holds = [holds]
    if not isinstance(holds, list):
        raise ConfigError(f"dynamics.hold: expected an array of tables ([[dynamics.hold]]), "
                          f"got {holds!r}")
    resolved["hold"] = [_validate_hold(f"dynamics.hold[{i}]", h, systems)
                        for i, h in enumerate(holds)]

    noise = dict(data["noise"])
    for key in noise:
        if key not in _NOISE:
            raise ConfigError(f"noise.{key}: unknown field for dynamics.kind = 'cartpole'; "
                              f"expected one of {', '.join(sorted(_NOISE))}")
    data["noise"] = {key: _plain(noise.get(key, _DEFAULTS[name]))
                     for key, name in _NOISE.items()}

    changes = []
    for index, change in enumerate(data["change"]):
        field = f"change[{index}]"
        unknown = set(change) - {"step", "systems", "mass_factor", "hold_position"}
        if unknown:
            raise ConfigError(f"{field}.{sorted(unknown)[0]}: unknown field for a cart-pole "
                              "change; expected one of hold_position, mass_factor, step, "
                              "systems")
        step = check_change_step(field, change, steps)
        if "systems" not in change:
            raise ConfigError(f"{field}.systems: required field is missing (the carts that "
                              "change)")
        entry: dict[str, Any] = {"step": step,
                                 "systems": _indices(f"{field}.systems", change["systems"],
                                                     systems)}
        kinds = [key for key in ("mass_factor", "hold_position") if key in change]
        if len(kinds) != 1:
            raise ConfigError(f"{field}: expected exactly one of mass_factor or hold_position, "
                              f"got {kinds or 'neither'}")
        if kinds[0] == "mass_factor":
            entry["mass_factor"] = check_real(f"{field}.mass_factor", change["mass_factor"],
                                              minimum=0.0, strict=True)
        else:
            entry["hold_position"] = check_real(f"{field}.hold_position",
                                                change["hold_position"])
        changes.append(entry)
    data["change"] = changes
    # Build once with a fixed seed, so that every value error surfaces now, named.
    _fleet(resolved, data["noise"], changes, systems, np.random.SeedSequence(0))
    return resolved


def _fleet(dynamics: dict, noise: dict, changes: list[dict], systems: int,
           seed: np.random.SeedSequence) -> CartPoleFleet:
    try:
        constants = CartPoleConstants(**{key: dynamics[key] for key in _CONSTANTS})
    except ConfigError as exc:  # "constants.cart_mass: ..." -> "dynamics.cart_mass: ..."
        raise ConfigError(f"dynamics.{str(exc).removeprefix('constants.')}") from None
    holds = [CartHold(h["system"], h["position"]) for h in dynamics["hold"]]
    mass_changes = []
    for change in changes:
        if "mass_factor" in change:
            mass_changes.append(MassChange(change["step"], tuple(change["systems"]),
                                           change["mass_factor"]))
        else:
            holds.extend(CartHold(i, change["hold_position"], change["step"])
                         for i in change["systems"])
    options = {key: dynamics[key] for key in _FLEET}
    try:
        return CartPoleFleet(systems=systems, constants=constants,
                             input_noise_std=noise["input_std"],
                             initial_state_std=noise["initial_state_std"],
                             mass_changes=mass_changes, holds=holds,
                             identification_seed=seed, **options)
    except ConfigError as exc:
        # Name the scenario's field, not the constructor's.
        message = str(exc)
        for section, name in _NOISE.items():
            if message.startswith(name):
                raise ConfigError(f"noise.{section}{message.removeprefix(name)}") from None
        if message.startswith("holds"):
            raise ConfigError(f"dynamics.hold and change.hold_position: a cart may be held "
                              f"once ({message})") from None
        raise ConfigError(f"dynamics.{message}") from None


def _build(scenario: Scenario, seed: np.random.SeedSequence
           ) -> CartPoleFleet | MeasuredCartPoles:
    fleet = _fleet(scenario["dynamics"], scenario["noise"], scenario["change"],
                   scenario["scenario"]["systems"], seed)
    sensing = scenario.sensing
    if sensing is None:
        return fleet
    if sensing.filtering != "sensor":
        raise ConfigError("sensing.filtering: cart-poles filter at the sensor; expected "
                          f"'sensor', got {sensing.filtering!r}")
    C = np.eye(fleet.state_dim) if sensing.C is None else np.array(sensing.C)
    try:
        return MeasuredCartPoles(fleet, C, np.array(sensing.R))
    except ConfigError as error:
        message = str(error)
        raise ConfigError(message if message.startswith("sensing.")
                          else f"sensing.{message}") from None


register_plant("cartpole", _validate, _build, linear_noise=False)

_PAPER_CLAIM = ("phase 1 (steps 0-99, identical carts): round-robin and predictive "
                "triggering almost identical; phase 2 (100-299, carts 15-19 with a third of "
                "the cart mass): predictive triggering lower; the adaptive scheme follows the "
                "better one (paper Sec. 4.2, Fig. 3)")
_MAGER_CLAIM = ("one cart held 1 m from its set point by a force its estimator does not "
                "model (a non-zero-mean residual): predictive triggering clearly lower than "
                "round-robin (paper Sec. 3.3, citing Mager et al. 2021)")


#: The identified models leave the sine's share in the residual, which is not white: the
#: detectors are calibrated by simulating the fleet without its change. A change of the
#: closed loop needs more data than one of the noise: a refit from 50 steps after the
#: alarm, refined from 150.
_DETECTION = {"method": "cusum", "false_alarm_rate": 1e-3, "window": 50,
              "refine_window": 150, "calibration": "simulation"}


def _cartpoles(name: str, description: str, *, slots: tuple[int, int],
               **sections: Any) -> Scenario:
    """The 20 cart-poles of the paper's Sec. 4.2, 300 steps of 50 runs, ``delta = 0.01``,
    with ``(K_per, K_pred) = slots`` and the given sections."""
    return Scenario.from_dict({
        "scenario": {"name": name, "description": description, "systems": 20,
                     "state_dim": 4, "steps": 300, "runs": 50, "seed": 1, "delta": 0.01},
        "network": {"slots_periodic": slots[0], "slots_predictive": slots[1]},
        **sections,
    })


@experiment("paper-cartpole",
            "Sec. 4.2: 20 MuJoCo cart-poles under LQR with a sine on the input, identified "
            "closed loops, cart mass of carts 15..19 divided by 3 at step 100")
def paper_cartpole() -> Scenario:
    """The paper's cart-pole experiment (Sec. 4.2, Fig. 3)."""
    return _cartpoles(
        "paper-cartpole",
        "Paper Sec. 4.2: 20 MuJoCo cart-poles (one model), local LQR state feedback "
        "with a 5 N, 1 Hz sine and 0.3 N noise added to the force, closed-loop matrices "
        "identified by least squares before and after the change, the cart mass of "
        "carts 15..19 divided by 3 at step 100. K_per = 5, K_pred = 4, delta = 0.01. "
        "Physical, controller and noise values are ours (the paper gives none); the "
        "error is the squared norm of the unscaled state [m, rad, m/s, rad/s].",
        slots=(5, 4),
        dynamics={"kind": "cartpole"},
        change=[{"step": 100, "systems": [15, 16, 17, 18, 19], "mass_factor": 3.0}],
        policy=[*DEFAULT_POLICIES, DETECTED_ADAPTIVE],
        detection=_DETECTION,
        expect={"winners": ["tie", "predictive"], "claim": _PAPER_CLAIM})


@experiment("mager-disturbance",
            "Sec. 3.3 (Mager et al. 2021): 20 MuJoCo cart-poles, cart 19 held 1 m away by "
            "an unmodelled force, K_per = 3, K_pred = 2")
def mager_disturbance() -> Scenario:
    """One cart held at a fixed position while its estimator keeps the undisturbed model."""
    return _cartpoles(
        "mager-disturbance",
        "Paper Sec. 3.3 citing Mager et al. 2021: 20 MuJoCo cart-poles as in "
        "paper-cartpole, no mass change; cart 19 is held at 1 m by a constant force "
        "that makes that position its closed-loop rest, while its remote estimator "
        "keeps the model identified without the force (a non-zero-mean residual). "
        "K_per = 3, K_pred = 2, delta = 0.01.",
        slots=(3, 2),
        dynamics={"kind": "cartpole", "hold": [{"system": 19, "position": 1.0}]},
        policy=list(DEFAULT_POLICIES),
        expect={"winners": ["predictive"], "claim": _MAGER_CLAIM})


#: The measuring sensors of ``paper-cartpole-measured``: cart position and pole angle, with
#: standard deviations of 5 mm and 2 mrad (a linear encoder and an angle encoder of modest
#: resolution); no velocity is measured.
MEASURED_SENSING = {"C": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]],
                    "R": [[0.005 ** 2, 0.0], [0.0, 0.002 ** 2]]}


@experiment("paper-cartpole-measured",
            "paper-cartpole with measuring sensors: cart position (5 mm) and pole angle "
            "(2 mrad) only, a steady-state Kalman filter at each sensor")
def paper_cartpole_measured() -> Scenario:
    """The paper's cart-pole comparison with sensors that measure position and angle."""
    base = paper_cartpole().to_dict()
    base["scenario"].update(name="paper-cartpole-measured", description=(
        "paper-cartpole with measuring sensors: each sensor measures its cart's position "
        "(standard deviation 5 mm) and pole angle (2 mrad), not the velocities, and runs "
        "the steady-state Kalman filter of its identified model; it sends its estimate. "
        "The error is the true one (the filter's own tr Pbar included). K_per = 5, "
        "K_pred = 4, delta = 0.01; paper-cartpole's policies without its detecting "
        "adaptive one."))
    base["sensing"] = MEASURED_SENSING
    base["policy"] = list(DEFAULT_POLICIES)
    base.pop("detection", None)
    base.pop("expect", None)
    return Scenario.from_dict(base)
