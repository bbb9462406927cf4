"""Scenarios: the TOML format, parsed once into typed records, and what builds from them.

A :class:`Scenario` is an immutable, fully resolved and validated scenario: one frozen record
per section of the file (:mod:`commsched.experiments.config`), read by attribute::

    scenario = Scenario.from_file("fleet.toml")
    scenario.network.slots_predictive          # 2
    scenario.policy[0].kind                    # "round-robin"

Any field can also be addressed by a dotted path (``"network.slots_predictive"``,
``"channel.loss"``, ``"policy.0.name"``), which is how the CLI overrides and sweep axes
work; indexing by section gives a read-only mapping like the file's table::

    smaller = scenario.replace({"scenario.runs": 20, "scenario.delta": 0.5})
    smaller.get("scenario.runs")               # 20
    scenario["network"]["slots_periodic"]      # 5

Plants are built by kind (``dynamics.kind``) through a registry, so new plants (the MuJoCo
cart-poles) plug into the same loader: :func:`register_plant`. The format is described by
``docs/scenario.schema.json`` (:mod:`commsched.experiments.schema`).
"""

from __future__ import annotations

import functools
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..channels import Channel
from ..errors import ConfigError, check_choice, check_int
from ..policies.base import Policy
from ..policies.factory import make_policy
from ..seeding import stream
from ..systems.base import Plant
from ..systems.gusts import Gust, check_gusts
from ..systems.linear import Change, LinearFleet
from .config import (
    ChangeSection,
    ChannelSection,
    DetectionSection,
    ExpectSection,
    Frozen,
    GaussianNoise,
    GustSection,
    MatricesDynamics,
    NetworkSection,
    PluginSection,
    PolicySection,
    RandomUniformDynamics,
    Record,
    ScenarioSection,
    SensingSection,
    TwoLevelNoise,
    as_table,
    as_tables,
    freeze,
    parse_noise,
    plain,
)

__all__ = ["PlantKind", "Scenario", "build_channel", "build_plant", "build_policies",
           "check_change_step", "engine_options", "load_scenario", "plant_kind", "plant_kinds",
           "read_toml", "register_plant", "scenario_seed"]

#: The sections of a scenario file, in file order.
SECTIONS = ("scenario", "dynamics", "noise", "sensing", "change", "gust", "network",
            "channel", "policy", "detection", "expect")
#: The policies of a scenario without ``[[policy]]`` tables: the paper's (Sec. 4), the two
#: schemes and the adaptive scheme by each criterion.
DEFAULT_POLICIES = ({"kind": "round-robin"}, {"kind": "predictive"},
                    {"kind": "adaptive", "criterion": "bound"},
                    {"kind": "adaptive", "criterion": "simulation"})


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
        fields by dotted path. ``data["scenario"]`` is the resolved ``[scenario]`` table; a
        kind without ``linear_noise`` resolves ``data["noise"]`` and ``data["change"]`` in
        place.
    build : callable
        ``build(scenario, seed) -> Plant`` with a :class:`numpy.random.SeedSequence`.
    linear_noise : bool
        Whether the kind uses the generic ``noise`` and ``change`` sections.
    record : type, optional
        For the built-in linear kinds: the record class ``[dynamics]`` is parsed into
        (``validate`` is then only an adapter). Only these kinds accept channel changes,
        because their fleet marks a phase for a change of nothing but the channel.
    """

    validate: Callable[[dict], dict]
    build: Callable[[Scenario, np.random.SeedSequence], Plant]
    linear_noise: bool = True
    record: type[RandomUniformDynamics] | type[MatricesDynamics] | None = None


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
        See :class:`PlantKind`. ``build`` reads the resolved sections by indexing the
        scenario (``scenario["dynamics"]``, read-only mappings).
    linear_noise : bool
        Whether the kind uses the generic ``noise`` and ``change`` sections.
    """
    _PLANTS[kind] = PlantKind(validate, build, linear_noise)


def plant_kinds() -> tuple[str, ...]:
    """Registered ``dynamics.kind`` values."""
    return tuple(_PLANTS)


def plant_kind(kind: str) -> PlantKind:
    """How the registered ``dynamics.kind`` ``kind`` is validated and built.

    Parameters
    ----------
    kind : str
        A registered kind (:func:`plant_kinds`).
    """
    return _PLANTS[check_choice("dynamics.kind", kind, plant_kinds())]


def draw_random_uniform(dynamics: RandomUniformDynamics | Mapping, systems: int,
                        state_dim: int, rng: np.random.Generator) -> np.ndarray:
    """Draw ``A`` for a ``random-uniform`` dynamics table.

    Entries are i.i.d. ``U[low, high]``; with ``stable`` the draw is repeated until the
    spectral radius is below 1; with ``spectral_radius`` the matrix is then rescaled to
    exactly that radius. Shape (n, n) when ``shared``, else (N, n, n).

    Parameters
    ----------
    dynamics : RandomUniformDynamics or mapping
        The record, or a mapping with its fields (``low``, ``high``, ``shared``,
        ``stable``, ``spectral_radius``).
    systems, state_dim : int
        ``N`` and ``n``.
    rng : numpy.random.Generator
    """
    if isinstance(dynamics, Mapping):
        dynamics = RandomUniformDynamics(**{key: dynamics[key] for key in
                                            RandomUniformDynamics.field_names()
                                            if key in dynamics})
    low, high = dynamics.low, dynamics.high
    shape = (state_dim, state_dim) if dynamics.shared else (systems, state_dim, state_dim)

    def radius(matrix):
        return np.abs(np.linalg.eigvals(matrix)).max(axis=-1)

    A = rng.uniform(low, high, size=shape)
    if dynamics.stable:
        for _ in range(10_000):
            unstable = radius(A) >= 1.0
            if not np.any(unstable):
                break
            if A.ndim == 2:
                A = rng.uniform(low, high, size=shape)
            else:
                A[unstable] = rng.uniform(low, high,
                                          size=(int(unstable.sum()), state_dim, state_dim))
        else:
            raise ConfigError("dynamics.stable: found no matrix with spectral radius < 1 in "
                              "10000 draws; widen or shift dynamics.low/high")
    if dynamics.spectral_radius is not None:
        current = radius(A)
        if np.any(current == 0):
            raise ConfigError("dynamics.spectral_radius: drew a nilpotent matrix that cannot "
                              "be rescaled")
        A = A * (dynamics.spectral_radius / current)[..., None, None] if A.ndim == 3 \
            else A * (dynamics.spectral_radius / current)
    return A


def _build_linear(scenario: Scenario, seed: np.random.SeedSequence) -> LinearFleet:
    settings, dynamics, noise = scenario.scenario, scenario.dynamics, scenario.noise
    if isinstance(dynamics, MatricesDynamics):
        A = np.array(dynamics.A)
    else:
        A = draw_random_uniform(dynamics, settings.systems, settings.state_dim,
                                np.random.default_rng(seed))
    # A change of nothing but the channel becomes an empty Change: it only marks a phase.
    changes = [Change(step=c.step, systems=c.systems, A=c.A, variance=c.variance,
                      covariance=c.covariance, mean=c.mean) for c in scenario.change]
    sensing = {} if scenario.sensing is None else {
        "C": np.eye(settings.state_dim) if scenario.sensing.C is None
        else np.array(scenario.sensing.C), "R": np.array(scenario.sensing.R),
        "filtering": scenario.sensing.filtering}
    try:
        return LinearFleet(A, covariance=noise.covariance_argument(settings.systems),
                           mean=noise.mean, systems=settings.systems, changes=changes,
                           **sensing)
    except ConfigError as error:
        # The fleet names its own arguments; the file's fields are the sections'.
        message = str(error)
        for own, path in (("C:", "sensing.C:"), ("R:", "sensing.R:"), ("mean:", "noise.mean:"),
                          ("changes (", "change (")):
            if sensing and message.startswith(own):
                raise ConfigError(path + message[len(own):]) from None
        raise


def _validate_with(record: type[RandomUniformDynamics] | type[MatricesDynamics]
                   ) -> Callable[[dict], dict]:
    """The plugin-style ``validate(data) -> dict`` of a built-in kind (for :class:`PlantKind`
    users; the loader parses built-in kinds into their records directly)."""
    def validate(data: dict) -> dict:
        settings = data["scenario"]
        return record.parse("dynamics", data["dynamics"], systems=settings["systems"],
                            state_dim=settings["state_dim"]).to_dict()
    return validate


for _kind, _record in (("random-uniform", RandomUniformDynamics),
                       ("matrices", MatricesDynamics)):
    _PLANTS[_kind] = PlantKind(_validate_with(_record), _build_linear, True, _record)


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


# -- the scenario -------------------------------------------------------------------------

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
            if part not in SECTIONS and depth == 0:
                raise ConfigError(f"{path}: unknown section {part!r}; expected one of "
                                  f"{', '.join(SECTIONS)}")
            node = node.setdefault(part, {})
    last = parts[-1]
    if isinstance(node, list):
        try:
            node[int(last)] = value
        except (ValueError, IndexError):
            raise ConfigError(f"{path}: no entry {last!r}") from None
    else:
        node[last] = value


def _step(change: ChangeSection | PluginSection) -> int:
    return change.step if isinstance(change, ChangeSection) else int(change["step"])


def _channel_timeline(base: ChannelSection, changes: tuple[ChangeSection, ...],
                      systems: int) -> tuple[tuple[int, ChannelSection], ...]:
    """The channel in force from step 0 and from each change of the channel on.

    A change's ``channel`` table updates the channel in force before it; a change to
    another ``kind`` starts from the given fields alone (the old kind's fields do not apply
    to it). Each resulting channel is validated like ``[channel]``.
    """
    timeline = [(0, base)]
    order = sorted(range(len(changes)), key=lambda i: changes[i].step)
    for index in order:
        change = changes[index]
        if change.channel is None:
            continue
        current = timeline[-1][1].to_dict()
        update = plain(change.channel)
        table = update if update.get("kind", current["kind"]) != current["kind"] \
            else {**current, **update}
        section = ChannelSection.parse(f"change[{index}].channel", table, systems=systems)
        if timeline[-1][0] == change.step:
            timeline[-1] = (change.step, section)
        else:
            timeline.append((change.step, section))
    return tuple(timeline)


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated, fully resolved scenario: one typed, frozen record per section.

    Make one with :meth:`from_dict`, :meth:`from_file` or a registered experiment. Read it
    by attribute (``scenario.network.slots_periodic``), by dotted path (:meth:`get`) or, as
    a read-only mapping like the file's table, by section (``scenario["network"]``).

    Attributes
    ----------
    scenario : ScenarioSection
    dynamics : RandomUniformDynamics, MatricesDynamics or PluginSection
    noise : GaussianNoise, TwoLevelNoise or PluginSection
    change : tuple of ChangeSection (or PluginSection)
        In file order.
    network : NetworkSection
    channel : ChannelSection
        The channel from step 0 on (:attr:`channels` has those after changes).
    policy : tuple of PolicySection
    expect : ExpectSection or None
    detection : DetectionSection or None
        How the sensors of policies with ``changes = "detected"`` detect and re-identify
        (the defaults when such a policy has no ``[detection]`` table); None when no
        policy detects and there is no table.
    gust : tuple of GustSection
        The gusts (``[[gust]]``), in file order, which is their order in time.
    sensing : SensingSection or None
        Sensors that measure (``[sensing]``); None: the sensors see their state.
    """

    scenario: ScenarioSection
    dynamics: RandomUniformDynamics | MatricesDynamics | PluginSection
    noise: GaussianNoise | TwoLevelNoise | PluginSection
    change: tuple[ChangeSection | PluginSection, ...]
    network: NetworkSection
    channel: ChannelSection
    policy: tuple[PolicySection, ...]
    expect: ExpectSection | None = None
    detection: DetectionSection | None = None
    gust: tuple[GustSection, ...] = ()
    sensing: SensingSection | None = None

    @classmethod
    def from_dict(cls, mapping: Mapping[str, Any]) -> Scenario:
        """Validate ``mapping`` (the parsed TOML) and fill in defaults.

        Parameters
        ----------
        mapping : mapping
            Sections by name, as :func:`tomllib.load` returns them.

        Raises
        ------
        ConfigError
            naming the first invalid field by dotted path and what was expected.
        """
        raw = as_table("scenario file", mapping)
        for key in raw:
            if key not in SECTIONS:
                raise ConfigError(f"{key}: unknown section; expected one of "
                                  f"{', '.join(SECTIONS)}")
        settings = ScenarioSection.parse("scenario", raw.get("scenario", {}))
        N, n, T = settings.systems, settings.state_dim, settings.steps
        policies = tuple(PolicySection.parse(f"policy[{i}]", table) for i, table in
                         enumerate(as_tables("policy", raw.get("policy", []))
                                   or DEFAULT_POLICIES))
        dynamics_table = as_table("dynamics", raw.get("dynamics", {}))
        kind = check_choice("dynamics.kind", dynamics_table.get("kind", "random-uniform"),
                            plant_kinds())
        dynamics_table["kind"] = kind
        plant = _PLANTS[kind]
        noise_table = as_table("noise", raw.get("noise", {}))
        change_tables = as_tables("change", raw.get("change", []))
        if plant.record is None:
            for index, table in enumerate(change_tables):
                if "channel" in table:
                    raise ConfigError(
                        f"change[{index}].channel: channel changes need a linear fleet "
                        f"(dynamics.kind 'random-uniform' or 'matrices') to mark their "
                        f"phases; dynamics.kind = {kind!r} cannot, give one channel for the "
                        f"whole run in [channel]")
        noise: GaussianNoise | TwoLevelNoise | PluginSection
        changes: tuple[ChangeSection | PluginSection, ...]
        if plant.linear_noise:
            noise = parse_noise("noise", noise_table, systems=N, state_dim=n)
            changes = tuple(ChangeSection.parse(f"change[{i}]", table, systems=N,
                                                state_dim=n, steps=T)
                            for i, table in enumerate(change_tables))
        dynamics: RandomUniformDynamics | MatricesDynamics | PluginSection
        if plant.record is not None:
            dynamics = plant.record.parse("dynamics", dynamics_table, systems=N, state_dim=n)
        else:
            data: dict[str, Any] = {
                "scenario": {key: getattr(settings, key)
                             for key in ScenarioSection.field_names()},
                "dynamics": dynamics_table,
                "noise": noise.to_dict() if plant.linear_noise else noise_table,
                "change": ([c.to_dict() for c in changes] if plant.linear_noise
                           else change_tables)}
            dynamics = PluginSection(plain(plant.validate(data)))
            if not plant.linear_noise:
                noise = PluginSection(plain(data["noise"]))
                changes = tuple(PluginSection(plain(c)) for c in data["change"])
        network = NetworkSection.parse("network", raw.get("network", {}), systems=N,
                                       policies=policies)
        for index, policy in enumerate(policies):
            policy.check_slots(f"policy[{index}]", systems=N, network=network)
        channel = ChannelSection.parse("channel", raw.get("channel", {}), systems=N)
        phases = 1 + len({_step(c) for c in changes})
        expect = ExpectSection.parse_optional("expect", raw.get("expect", {}), phases=phases)
        detection = None
        if raw.get("detection") or any(p.changes == "detected" for p in policies):
            detection = DetectionSection.parse("detection", raw.get("detection", {}))
        gusts = tuple(GustSection.parse(f"gust[{i}]", table, systems=N, state_dim=n, steps=T)
                      for i, table in enumerate(as_tables("gust", raw.get("gust", []))))
        sensing = SensingSection.parse_optional("sensing", raw.get("sensing", {}), systems=N,
                                       state_dim=n)
        scenario = cls(settings, dynamics, noise, changes, network, channel, policies, expect,
                       detection, gusts, sensing)
        scenario.gusts  # noqa: B018 -- their order in time is checked now
        scenario.channels  # noqa: B018 -- channel changes are validated now, not at run time
        # Building the policies checks their own options now, before anything runs.
        build_policies(scenario)
        return scenario

    @classmethod
    def from_file(cls, path: str | Path) -> Scenario:
        """Read and validate a TOML scenario file.

        Parameters
        ----------
        path : str or Path
        """
        return load_scenario(path)

    def __getitem__(self, section: str) -> Any:
        """The section as a read-only mapping like the file's table (tuples for arrays)."""
        if section not in SECTIONS:
            raise KeyError(section)
        value = getattr(self, section)
        return Frozen() if value is None else freeze(plain(value))

    def get(self, path: str) -> Any:
        """The value at a dotted path, e.g. ``"network.slots_predictive"``, as plain data.

        Parameters
        ----------
        path : str
            Sections, fields and 0-based array indices joined by dots
            (``"change.0.variance"``); an unset optional field gives ``None``.
        """
        parts = path.split(".")
        try:
            if parts[0] not in SECTIONS:
                raise KeyError(parts[0])
            node: Any = getattr(self, parts[0])
            for part in parts[1:]:
                if isinstance(node, (tuple, np.ndarray)):
                    node = node[int(part)]
                elif isinstance(node, (Record, PluginSection)):
                    node = node.lookup(part)
                elif isinstance(node, Mapping):
                    node = node[part]
                else:
                    raise KeyError(part)
        except (KeyError, IndexError, ValueError, TypeError):
            raise ConfigError(f"{path}: no such field in the scenario") from None
        return plain(node)

    def replace(self, updates: Mapping[str, Any]) -> Scenario:
        """A new, re-validated scenario with dotted-path fields set to new values.

        Parameters
        ----------
        updates : mapping
            Dotted path -> new value (``{"channel.loss": 0.2}``).
        """
        data = self.to_dict()
        for path, value in updates.items():
            _set(data, path, value)
        return Scenario.from_dict(data)

    def to_dict(self) -> dict:
        """The resolved scenario as plain JSON/TOML-ready data (a deep copy)."""
        return {"scenario": self.scenario.to_dict(), "dynamics": plain(self.dynamics),
                "noise": plain(self.noise),
                **({"sensing": self.sensing.to_dict()} if self.sensing is not None else {}),
                "change": [plain(c) for c in self.change],
                **({"gust": [g.to_dict() for g in self.gust]} if self.gust else {}),
                "network": self.network.to_dict(), "channel": self.channel.to_dict(),
                "policy": [p.to_dict() for p in self.policy],
                **({"detection": self.detection.to_dict()} if self.detection is not None
                   else {}),
                "expect": self.expect.to_dict() if self.expect is not None else {}}

    @property
    def name(self) -> str:
        """The scenario's name (``scenario.name``, or ``"scenario"``)."""
        return self.scenario.name or "scenario"

    @property
    def change_steps(self) -> tuple[int, ...]:
        """Sorted distinct change steps."""
        return tuple(sorted({_step(c) for c in self.change}))

    @functools.cached_property
    def gusts(self) -> tuple[Gust, ...]:
        """The gusts as :func:`commsched.simulate` takes them (validated, in time order)."""
        settings = self.scenario
        return check_gusts([g.build(f"gust[{i}]", systems=settings.systems,
                                    state_dim=settings.state_dim, steps=settings.steps)
                            for i, g in enumerate(self.gust)],
                           systems=settings.systems, state_dim=settings.state_dim,
                           steps=settings.steps, field="gust")

    @functools.cached_property
    def channels(self) -> tuple[tuple[int, ChannelSection], ...]:
        """The channel in force from step 0 and from each step whose change sets it."""
        if not any(isinstance(c, ChangeSection) and c.channel is not None
                   for c in self.change):
            return ((0, self.channel),)
        return _channel_timeline(self.channel, self.change, self.scenario.systems)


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
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what} file ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        # TOML files are UTF-8 by definition; say where the file is not.
        raise ConfigError(f"{path}: the {what} file is not UTF-8 text (TOML files must be "
                          f"UTF-8): undecodable byte at position {exc.start}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read a TOML scenario file; syntax errors name the file and the line.

    Parameters
    ----------
    path : str or Path
        The file; a ``[sweep]`` table in it is ignored. A scenario without
        ``scenario.name`` is named after the file (``fleet.toml``: ``fleet``), which names
        its output folder and titles.

    Raises
    ------
    ConfigError
        For an unreadable file, invalid TOML (with its line) or an invalid field.
    """
    raw = read_toml(path, "scenario")
    raw.pop("sweep", None)  # a sweep file is a scenario plus a [sweep] table
    settings = raw.get("scenario")
    if isinstance(settings, dict) and "name" not in settings:
        settings["name"] = Path(path).stem
    return Scenario.from_dict(raw)


def scenario_seed(scenario: Scenario, purpose: int) -> np.random.SeedSequence:
    """Independent, reproducible streams of one scenario seed: 0 plant, 1 simulation.

    Parameters
    ----------
    scenario : Scenario
    purpose : int
        The stream (0 plant, 1 simulation, 2 the advice's simulated comparison).
    """
    return stream(scenario.scenario.seed, purpose)


def build_plant(scenario: Scenario, seed: np.random.SeedSequence | None = None) -> Plant:
    """Build the scenario's plant.

    Parameters
    ----------
    scenario : Scenario
    seed : SeedSequence, optional
        Source of the plant's random draws (e.g. a random A); by default stream 0 of
        ``scenario.seed``, so the plant does not depend on the number of runs.
    """
    kind = scenario.dynamics["kind"] if isinstance(scenario.dynamics, PluginSection) \
        else scenario.dynamics.kind
    return _PLANTS[kind].build(scenario, scenario_seed(scenario, 0) if seed is None else seed)


def build_policies(scenario: Scenario) -> list[Policy]:
    """Build the scenario's policies, in file order.

    Each gets ``network.slots_periodic``, ``network.slots_predictive`` and its threshold
    (its own ``delta`` or ``scenario.delta``), plus its table's other options.

    Parameters
    ----------
    scenario : Scenario

    Raises
    ------
    ConfigError
        For invalid policy options (naming the table, ``policy[j]``) or duplicate names.
    """
    network, delta = scenario.network, scenario.scenario.delta
    policies = []
    for index, spec in enumerate(scenario.policy):
        field = f"policy[{index}]"
        try:
            policies.append(make_policy(
                spec.kind, slots_periodic=network.slots_periodic,
                slots_predictive=network.slots_predictive,
                delta=delta if spec.delta is None else spec.delta,
                field_name=f"{field}.kind", **spec.factory_options()))
        except ConfigError as exc:
            if str(exc).startswith(field):
                raise
            article = "an" if spec.kind[:1] in "aeiou" else "a"
            raise ConfigError(f"{field}: invalid options for {article} {spec.kind!r} policy "
                              f"({exc})") from None
    names = [p.name for p in policies]
    for index, name in enumerate(names):
        if names.index(name) != index:
            raise ConfigError(f"policy[{index}].name: expected unique policy names, "
                              f"{name!r} is used twice")
    return policies


def build_channel(scenario: Scenario) -> Channel | list[tuple[int, Channel]] | None:
    """The scenario's channel as :func:`commsched.simulate` takes it.

    Parameters
    ----------
    scenario : Scenario

    Returns
    -------
    Channel, list of (step, Channel) or None
        None where every channel is ideal (the engine's default), one channel without
        channel changes, else the channel in force from step 0 and from each change on.
    """
    timeline = scenario.channels
    if all(section.kind == "ideal" for _, section in timeline):
        return None
    if len(timeline) == 1:
        return timeline[0][1].build()
    return [(step, section.build()) for step, section in timeline]


def engine_options(scenario: Scenario) -> dict[str, Any]:
    """The keyword arguments of :func:`commsched.simulate` that the scenario sets beyond
    the plant, policies, runs, steps and seed: ``channel``, ``reset``, ``detection`` and
    ``gusts``.

    Each is left out where it is the engine's default (an ideal channel, ``reset =
    "noise"``), so a scenario without them runs exactly as the engine does by default.

    Parameters
    ----------
    scenario : Scenario
    """
    options: dict[str, Any] = {}
    channel = build_channel(scenario)
    if channel is not None:
        options["channel"] = channel
    if scenario.scenario.reset != "noise":
        options["reset"] = scenario.scenario.reset
    if scenario.detection is not None:
        options["detection"] = scenario.detection.build()
    if scenario.gust:
        options["gusts"] = scenario.gusts
    return options
