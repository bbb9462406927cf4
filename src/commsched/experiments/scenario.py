"""Scenarios: the TOML format of DESIGN Sec. 6, validated once, and what builds from them.

A :class:`Scenario` is an immutable, fully resolved and validated nested mapping with the
same sections as the file (``scenario``, ``dynamics``, ``noise``, ``change``, ``network``,
``policy``, ``expect``). Any field can be addressed by a dotted path
(``"network.slots_predictive"``), which is how the CLI overrides and sweep axes work::

    scenario = Scenario.from_file("fleet.toml")
    smaller = scenario.replace({"scenario.runs": 20, "scenario.delta": 0.5})

Plants are built by kind (``dynamics.kind``) through a registry, so new plants (the MuJoCo
cart-poles) plug into the same loader: :func:`register_plant`.
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import (
    ConfigError,
    as_matrix_stack,
    check_choice,
    check_covariance,
    check_int,
    check_mean,
    check_real,
)
from ..policies.base import Policy, make_policy, policy_kinds
from ..systems.base import Plant
from ..systems.linear import Change, LinearFleet

__all__ = ["PlantKind", "Scenario", "build_plant", "build_policies", "load_scenario",
           "plant_kinds", "read_toml", "register_plant", "scenario_seed"]

_SECTIONS = ("scenario", "dynamics", "noise", "change", "network", "policy", "expect")
_SCENARIO_FIELDS = {"name": None, "description": "", "systems": None, "state_dim": None,
                    "steps": 300, "runs": 200, "seed": 1, "delta": None, "per_system": False}
_NETWORK_FIELDS = ("slots_periodic", "slots_predictive")
_EXPECT_WINNERS = ("tie", "round-robin", "predictive")


def _unknown(section: str, data: Mapping, allowed) -> None:
    for key in data:
        if key not in allowed:
            raise ConfigError(f"{section}.{key}: unknown field; expected one of "
                              f"{', '.join(sorted(allowed))}")


def _table(field: str, value: Any) -> dict:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{field}: expected a table, got {type(value).__name__}")
    return dict(value)


def _tables(field: str, value: Any) -> list[dict]:
    if isinstance(value, Mapping):
        value = [value]
    if not isinstance(value, list):
        raise ConfigError(f"{field}: expected an array of tables ([[{field}]]), got "
                          f"{type(value).__name__}")
    return [_table(f"{field}[{i}]", item) for i, item in enumerate(value)]


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Mapping):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


# -- plant kinds ---------------------------------------------------------------------------

@dataclass(frozen=True)
class PlantKind:
    """How one ``dynamics.kind`` is validated and built.

    Attributes
    ----------
    validate : callable
        ``validate(data) -> dict`` checks and resolves the ``dynamics`` (and, if the kind
        uses them, ``noise`` and ``change``) sections of the whole scenario mapping ``data``
        and returns the resolved ``dynamics`` table; raise :class:`ConfigError` naming
        fields by dotted path.
    build : callable
        ``build(scenario, seed) -> Plant`` with a :class:`numpy.random.SeedSequence`.
    linear_noise : bool
        Whether the kind uses the generic ``noise`` and ``change`` sections.
    """

    validate: Callable[[dict], dict]
    build: Callable[[Scenario, np.random.SeedSequence], Plant]
    linear_noise: bool = True


_PLANTS: dict[str, PlantKind] = {}


def register_plant(kind: str, validate: Callable[[dict], dict],
                   build: Callable[[Scenario, np.random.SeedSequence], Plant],
                   linear_noise: bool = True) -> None:
    """Register a plant kind for ``dynamics.kind`` in scenario files.

    Parameters
    ----------
    kind : str
        The value of ``dynamics.kind``.
    validate, build : callable
        See :class:`PlantKind`.
    linear_noise : bool
        Whether the kind uses the generic ``noise`` and ``change`` sections.
    """
    _PLANTS[kind] = PlantKind(validate, build, linear_noise)


def plant_kinds() -> tuple[str, ...]:
    """Registered ``dynamics.kind`` values."""
    return tuple(_PLANTS)


def _validate_random_uniform(data: dict) -> dict:
    dyn = data["dynamics"]
    allowed = {"kind", "low", "high", "shared", "stable", "spectral_radius"}
    _unknown("dynamics", dyn, allowed)
    low = check_real("dynamics.low", dyn.get("low", -1.0))
    high = check_real("dynamics.high", dyn.get("high", 1.0))
    if not high > low:
        raise ConfigError(f"dynamics.high: expected a number > dynamics.low = {low}, got {high}")
    shared = dyn.get("shared", True)
    stable = dyn.get("stable", False)
    for name, value in (("shared", shared), ("stable", stable)):
        if not isinstance(value, bool):
            raise ConfigError(f"dynamics.{name}: expected true or false, got {value!r}")
    radius = dyn.get("spectral_radius")
    if radius is not None:
        radius = check_real("dynamics.spectral_radius", radius, minimum=0.0, strict=True)
    return {"kind": "random-uniform", "low": low, "high": high, "shared": shared,
            "stable": stable, "spectral_radius": radius}


def _validate_matrices(data: dict) -> dict:
    dyn = data["dynamics"]
    _unknown("dynamics", dyn, {"kind", "A"})
    if "A" not in dyn:
        raise ConfigError("dynamics.A: expected a matrix or a list of N matrices, got nothing")
    scenario = data["scenario"]
    A = as_matrix_stack("dynamics.A", dyn["A"], systems=scenario["systems"],
                        state_dim=scenario["state_dim"])
    return {"kind": "matrices", "A": A.tolist()}


def draw_random_uniform(dynamics: Mapping, systems: int, state_dim: int,
                        rng: np.random.Generator) -> np.ndarray:
    """Draw ``A`` for a ``random-uniform`` dynamics table.

    Entries are i.i.d. ``U[low, high]``; with ``stable`` the draw is repeated until the
    spectral radius is below 1; with ``spectral_radius`` the matrix is then rescaled to
    exactly that radius. Shape (n, n) when ``shared``, else (N, n, n).
    """
    shape = (state_dim, state_dim) if dynamics["shared"] else (systems, state_dim, state_dim)

    def radius(matrix):
        return np.abs(np.linalg.eigvals(matrix)).max(axis=-1)

    A = rng.uniform(dynamics["low"], dynamics["high"], size=shape)
    if dynamics["stable"]:
        for _ in range(10_000):
            unstable = radius(A) >= 1.0
            if not np.any(unstable):
                break
            if A.ndim == 2:
                A = rng.uniform(dynamics["low"], dynamics["high"], size=shape)
            else:
                A[unstable] = rng.uniform(dynamics["low"], dynamics["high"],
                                          size=(int(unstable.sum()), state_dim, state_dim))
        else:
            raise ConfigError("dynamics.stable: found no matrix with spectral radius < 1 in "
                              "10000 draws; widen or shift dynamics.low/high")
    if dynamics["spectral_radius"] is not None:
        current = radius(A)
        if np.any(current == 0):
            raise ConfigError("dynamics.spectral_radius: drew a nilpotent matrix that cannot "
                              "be rescaled")
        A = A * (dynamics["spectral_radius"] / current)[..., None, None] if A.ndim == 3 \
            else A * (dynamics["spectral_radius"] / current)
    return A


def _noise_covariance(noise: Mapping, systems: int, state_dim: int) -> np.ndarray:
    if noise["kind"] == "two-level":
        variances = np.full(systems, noise["variance"])
        disturbed = int(round(noise["fraction"] * systems))
        variances[systems - disturbed:] *= noise["ratio"]
        return variances
    if "covariance" in noise:
        return np.asarray(noise["covariance"], dtype=float)
    return np.asarray(noise["variance"], dtype=float)


def _build_linear(scenario: Scenario, seed: np.random.SeedSequence) -> LinearFleet:
    dyn, s = scenario["dynamics"], scenario["scenario"]
    if dyn["kind"] == "matrices":
        A = np.asarray(dyn["A"], dtype=float)
    else:
        A = draw_random_uniform(dyn, s["systems"], s["state_dim"],
                                np.random.default_rng(seed))
    noise = scenario["noise"]
    changes = [Change(step=c["step"], systems=c.get("systems"), A=c.get("A"),
                      variance=c.get("variance"), covariance=c.get("covariance"),
                      mean=c.get("mean")) for c in scenario["change"]]
    return LinearFleet(A, covariance=_noise_covariance(noise, s["systems"], s["state_dim"]),
                       mean=noise.get("mean"), systems=s["systems"], changes=changes)


register_plant("random-uniform", _validate_random_uniform, _build_linear)
register_plant("matrices", _validate_matrices, _build_linear)


# -- sections -----------------------------------------------------------------------------

def _validate_scenario_section(raw: dict) -> dict:
    _unknown("scenario", raw, _SCENARIO_FIELDS)
    out = {key: raw.get(key, default) for key, default in _SCENARIO_FIELDS.items()}
    for key in ("systems", "state_dim", "delta"):
        if out[key] is None:
            raise ConfigError(f"scenario.{key}: required field is missing")
    out["systems"] = check_int("scenario.systems", out["systems"], minimum=2)
    out["state_dim"] = check_int("scenario.state_dim", out["state_dim"], minimum=1)
    out["steps"] = check_int("scenario.steps", out["steps"], minimum=1)
    out["runs"] = check_int("scenario.runs", out["runs"], minimum=1)
    out["seed"] = check_int("scenario.seed", out["seed"], minimum=0)
    out["delta"] = check_real("scenario.delta", out["delta"], minimum=0.0)
    if not isinstance(out["per_system"], bool):
        raise ConfigError(f"scenario.per_system: expected true or false, got "
                          f"{out['per_system']!r}")
    for key in ("name", "description"):
        if out[key] is not None and not isinstance(out[key], str):
            raise ConfigError(f"scenario.{key}: expected a string, got {out[key]!r}")
    return out


def _validate_noise(raw: dict, systems: int, state_dim: int) -> dict:
    kind = check_choice("noise.kind", raw.get("kind", "gaussian"), ("gaussian", "two-level"))
    if kind == "two-level":
        _unknown("noise", raw, {"kind", "variance", "ratio", "fraction", "mean"})
        out = {"kind": kind,
               "variance": check_real("noise.variance", raw.get("variance", 0.01),
                                      minimum=0.0),
               "ratio": check_real("noise.ratio", raw.get("ratio", 10.0), minimum=0.0),
               "fraction": check_real("noise.fraction", raw.get("fraction", 0.1),
                                      minimum=0.0)}
        if out["fraction"] > 1:
            raise ConfigError(f"noise.fraction: expected a fraction in [0, 1], got "
                              f"{out['fraction']}")
    else:
        _unknown("noise", raw, {"kind", "variance", "covariance", "mean"})
        if "variance" in raw and "covariance" in raw:
            raise ConfigError("noise: expected one of noise.variance or noise.covariance, "
                              "got both")
        out = {"kind": kind}
        if "covariance" in raw:
            out["covariance"] = check_covariance("noise.covariance", raw["covariance"],
                                                 systems=systems, state_dim=state_dim).tolist()
        else:
            variance = raw.get("variance", 1.0)
            check_covariance("noise.variance", variance, systems=systems, state_dim=state_dim)
            out["variance"] = _jsonable(variance)
    if "mean" in raw:
        check_mean("noise.mean", raw["mean"], systems=systems, state_dim=state_dim)
        out["mean"] = _jsonable(raw["mean"])
    return out


def check_change_step(field: str, change: Mapping[str, Any], steps: int) -> int:
    """The ``step`` of a ``[[change]]`` table, which must lie inside the horizon.

    Parameters
    ----------
    field : str
        Dotted path of the change table, e.g. ``"change[0]"``.
    change : mapping
        The table.
    steps : int
        ``scenario.steps``.
    """
    if "step" not in change:
        raise ConfigError(f"{field}.step: required field is missing")
    step = check_int(f"{field}.step", change["step"])
    if not 0 < step < steps:
        raise ConfigError(f"{field}.step: expected a step in 1..{steps - 1} (inside the "
                          f"horizon scenario.steps = {steps}), got {step}")
    return step


def _validate_changes(raw: list[dict], systems: int, state_dim: int, steps: int) -> list[dict]:
    out = []
    for index, change in enumerate(raw):
        field = f"change[{index}]"
        _unknown(field, change, {"step", "systems", "variance", "covariance", "mean", "A"})
        resolved: dict[str, Any] = {"step": check_change_step(field, change, steps)}
        if "systems" in change:
            indices = change["systems"]
            if (not isinstance(indices, list) or not indices
                    or not all(isinstance(i, int) and not isinstance(i, bool) for i in indices)):
                raise ConfigError(f"{field}.systems: expected a non-empty list of 0-based "
                                  f"system indices, got {indices!r}")
            bad = [i for i in indices if not 0 <= i < systems]
            if bad:
                raise ConfigError(f"{field}.systems: expected indices in 0..{systems - 1}, "
                                  f"got {bad[0]}")
            resolved["systems"] = list(indices)
        count = len(resolved.get("systems", range(systems)))
        if "variance" in change and "covariance" in change:
            raise ConfigError(f"{field}: expected one of variance or covariance, got both")
        for key in ("variance", "covariance"):
            if key in change:
                check_covariance(f"{field}.{key}", change[key], systems=count,
                                 state_dim=state_dim)
                resolved[key] = _jsonable(change[key])
        if "mean" in change:
            check_mean(f"{field}.mean", change["mean"], systems=count, state_dim=state_dim)
            resolved["mean"] = _jsonable(change["mean"])
        if "A" in change:
            A = as_matrix_stack(f"{field}.A", change["A"], state_dim=state_dim)
            if A.ndim == 3 and A.shape[0] != count:
                raise ConfigError(f"{field}.A: expected {count} matrices, one per changed "
                                  f"system, got {A.shape[0]}")
            resolved["A"] = A.tolist()
        out.append(resolved)
    return out


def _validate_network(raw: dict, systems: int, policies: list[dict]) -> dict:
    _unknown("network", raw, _NETWORK_FIELDS)
    kinds = {p["kind"] for p in policies}
    out = {}
    for key in _NETWORK_FIELDS:
        if key not in raw:
            raise ConfigError(f"network.{key}: required field is missing")
        out[key] = check_int(f"network.{key}", raw[key], minimum=1)
    needs_periodic = kinds & {"round-robin", "adaptive"}
    needs_predictive = kinds & {"predictive", "adaptive"}
    for key, needed in (("slots_periodic", needs_periodic),
                        ("slots_predictive", needs_predictive)):
        if needed and out[key] >= systems:
            raise ConfigError(f"network.{key}: expected fewer slots than systems (K < N = "
                              f"{systems}) for {', '.join(sorted(needed))}, got {out[key]}")
    if out["slots_predictive"] > out["slots_periodic"]:
        raise ConfigError(
            f"network.slots_predictive: expected at most network.slots_periodic = "
            f"{out['slots_periodic']} (priorities cost bandwidth, K_pred <= K_per), got "
            f"{out['slots_predictive']}")
    return out


def _validate_policies(raw: list[dict]) -> list[dict]:
    if not raw:
        raw = [{"kind": "round-robin"}, {"kind": "predictive"},
               {"kind": "adaptive", "criterion": "bound"},
               {"kind": "adaptive", "criterion": "simulation"}]
    out = []
    for index, policy in enumerate(raw):
        if "kind" not in policy:
            raise ConfigError(f"policy[{index}].kind: required field is missing; expected one "
                              f"of {', '.join(policy_kinds())}")
        check_choice(f"policy[{index}].kind", policy["kind"], policy_kinds())
        out.append(dict(policy))
    return out


def _validate_expect(raw: dict, phases: int) -> dict:
    if not raw:
        return {}
    _unknown("expect", raw, {"winners", "tie_tolerance", "claim"})
    winners = raw.get("winners")
    if not isinstance(winners, list) or len(winners) != phases:
        raise ConfigError(f"expect.winners: expected a list of {phases} entries (one per "
                          f"phase), got {winners!r}")
    for i, w in enumerate(winners):
        check_choice(f"expect.winners[{i}]", w, _EXPECT_WINNERS)
    tolerance = check_real("expect.tie_tolerance", raw.get("tie_tolerance", 0.1), minimum=0.0)
    return {"winners": list(winners), "tie_tolerance": tolerance,
            "claim": str(raw.get("claim", ""))}


# -- the scenario -------------------------------------------------------------------------

def _get(data: Mapping, path: str) -> Any:
    node: Any = data
    for part in path.split("."):
        if isinstance(node, list):
            node = node[int(part)]
        else:
            node = node[part]
    return node


def _set(data: dict, path: str, value: Any) -> None:
    parts = path.split(".")
    node: Any = data
    for depth, part in enumerate(parts[:-1]):
        if isinstance(node, list):
            try:
                node = node[int(part)]
            except (ValueError, IndexError):
                raise ConfigError(f"{path}: no entry {part!r} in {'.'.join(parts[:depth])}"
                                  ) from None
        else:
            if part not in _SECTIONS and depth == 0:
                raise ConfigError(f"{path}: unknown section {part!r}; expected one of "
                                  f"{', '.join(_SECTIONS)}")
            node = node.setdefault(part, {})
    last = parts[-1]
    if isinstance(node, list):
        try:
            node[int(last)] = value
        except (ValueError, IndexError):
            raise ConfigError(f"{path}: no entry {last!r}") from None
    else:
        node[last] = value


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated, fully resolved scenario (see the module docstring).

    Use :meth:`from_dict`, :meth:`from_file` or a registered experiment to make one; index
    it like the file (``scenario["network"]["slots_periodic"]``) or by dotted path
    (:meth:`get`).
    """

    data: dict

    @classmethod
    def from_dict(cls, mapping: Mapping[str, Any]) -> Scenario:
        """Validate ``mapping`` (the parsed TOML) and fill in defaults.

        Raises
        ------
        ConfigError
            naming the first invalid field by dotted path and what was expected.
        """
        raw = copy.deepcopy(dict(mapping))
        _unknown("<file>", raw, _SECTIONS)
        scenario = _validate_scenario_section(_table("scenario", raw.get("scenario", {})))
        policies = _validate_policies(_tables("policy", raw.get("policy", [])))
        data: dict[str, Any] = {"scenario": scenario,
                                "dynamics": _table("dynamics", raw.get("dynamics", {})),
                                "noise": _table("noise", raw.get("noise", {})),
                                "change": _tables("change", raw.get("change", []))}
        kind = check_choice("dynamics.kind", data["dynamics"].get("kind", "random-uniform"),
                            plant_kinds())
        data["dynamics"].setdefault("kind", kind)
        plant = _PLANTS[kind]
        N, n, T = scenario["systems"], scenario["state_dim"], scenario["steps"]
        if plant.linear_noise:
            data["noise"] = _validate_noise(data["noise"], N, n)
            data["change"] = _validate_changes(data["change"], N, n, T)
        data["dynamics"] = plant.validate(data)
        data["network"] = _validate_network(_table("network", raw.get("network", {})), N,
                                            policies)
        data["policy"] = policies
        phases = 1 + len({c["step"] for c in data["change"]})
        data["expect"] = _validate_expect(_table("expect", raw.get("expect", {})), phases)
        # Building the policies checks their options now, before anything runs.
        build_policies(cls(data))
        return cls(data)

    @classmethod
    def from_file(cls, path: str | Path) -> Scenario:
        """Read and validate a TOML scenario file."""
        return load_scenario(path)

    def __getitem__(self, section: str) -> Any:
        return self.data[section]

    def get(self, path: str) -> Any:
        """The value at a dotted path, e.g. ``"network.slots_predictive"``."""
        try:
            return _get(self.data, path)
        except (KeyError, IndexError, ValueError, TypeError):
            raise ConfigError(f"{path}: no such field in the scenario") from None

    def replace(self, updates: Mapping[str, Any]) -> Scenario:
        """A new, re-validated scenario with dotted-path fields set to new values."""
        data = copy.deepcopy(self.data)
        for path, value in updates.items():
            _set(data, path, value)
        return Scenario.from_dict(data)

    def to_dict(self) -> dict:
        """The resolved scenario as plain JSON/TOML-ready data (a deep copy)."""
        return _jsonable(copy.deepcopy(self.data))

    @property
    def name(self) -> str:
        """The scenario's name (``scenario.name``, or ``"scenario"``)."""
        return self.data["scenario"]["name"] or "scenario"

    @property
    def change_steps(self) -> tuple[int, ...]:
        """Sorted distinct change steps."""
        return tuple(sorted({c["step"] for c in self.data["change"]}))


def read_toml(path: str | Path, what: str = "scenario") -> dict[str, Any]:
    """Parse a TOML file; errors name the file (and the line of a syntax error).

    Parameters
    ----------
    path : str or Path
    what : str
        What the file is, for the message (``"cannot read the scenario file"``).

    Raises
    ------
    ConfigError
        For an unreadable file or invalid TOML.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what} file ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read a TOML scenario file; syntax errors name the file and the line.

    Parameters
    ----------
    path : str or Path
        The file; a ``[sweep]`` table in it is ignored.

    Raises
    ------
    ConfigError
        For an unreadable file, invalid TOML (with its line) or an invalid field.
    """
    raw = read_toml(path, "scenario")
    raw.pop("sweep", None)  # a sweep file is a scenario plus a [sweep] table
    return Scenario.from_dict(raw)


def scenario_seed(scenario: Scenario, purpose: int) -> np.random.SeedSequence:
    """Independent, reproducible streams of one scenario seed: 0 plant, 1 simulation."""
    return np.random.SeedSequence(scenario["scenario"]["seed"], spawn_key=(purpose,))


def build_plant(scenario: Scenario, seed: np.random.SeedSequence | None = None) -> Plant:
    """Build the scenario's plant.

    Parameters
    ----------
    scenario : Scenario
    seed : SeedSequence, optional
        Source of the plant's random draws (e.g. a random A); by default stream 0 of
        ``scenario.seed``, so the plant does not depend on the number of runs.
    """
    kind = scenario["dynamics"]["kind"]
    return _PLANTS[kind].build(scenario, scenario_seed(scenario, 0) if seed is None else seed)


def build_policies(scenario: Scenario) -> list[Policy]:
    """Build the scenario's policies, in file order.

    Parameters
    ----------
    scenario : Scenario

    Raises
    ------
    ConfigError
        For invalid policy options or duplicate names.
    """
    network, delta = scenario["network"], scenario["scenario"]["delta"]
    policies = []
    for index, spec in enumerate(scenario["policy"]):
        options = {k: v for k, v in spec.items() if k != "kind"}
        policies.append(make_policy(spec["kind"], slots_periodic=network["slots_periodic"],
                                    slots_predictive=network["slots_predictive"], delta=delta,
                                    field_name=f"policy[{index}].kind", **options))
    names = [p.name for p in policies]
    for index, name in enumerate(names):
        if names.index(name) != index:
            raise ConfigError(f"policy[{index}].name: expected unique policy names, "
                              f"{name!r} is used twice")
    return policies
